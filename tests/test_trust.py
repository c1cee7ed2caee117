"""Trust on real captures: the items of the 'trust' issue that are not about uncertainty — names that
say which file a result is about, progress on long phases, help on every option, readable reports."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample"
RIG = ROOT / "calibration" / "rigs" / "sample_rig.json"
TARGET = ROOT / "calibration" / "targets" / "circle_grid_9x7_40mm.yaml"


@pytest.fixture(scope="module")
def renamed_pairs(tmp_path_factory):
    """The sample pairs with left and right files of different names (L-0000.png / R-0000.png)."""
    d = tmp_path_factory.mktemp("named")
    for side, tag in (("left", "L"), ("right", "R")):
        (d / side).mkdir()
        for p in sorted((SAMPLE / side).glob("*.png")):
            shutil.copy(p, d / side / f"{tag}-{p.name}")
    return d


def test_right_camera_results_carry_right_file_names(renamed_pairs):
    left = sorted((renamed_pairs / "left").iterdir())
    right = sorted((renamed_pairs / "right").iterdir())
    rc = sf.calibrate_rig(left, right, sf.load_target(TARGET), names=[p.name for p in left], redetect=False)
    assert [v["view"] for v in rc.right.per_view] == [p.name for p in right]
    assert [v["view"] for v in rc.left.per_view] == [p.name for p in left]
    assert all(v["right"].startswith("R-") for v in rc.per_view)


def test_every_cli_option_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    missing = []
    for verb, p in sub.choices.items():
        for a in p._actions:
            if a.option_strings and a.help in (None, "") and "-h" not in a.option_strings:
                missing.append(f"{verb} {a.option_strings[0]}")
            if not a.option_strings and a.dest != "help" and not a.help:
                missing.append(f"{verb} {a.dest}")
    assert not missing, missing


def test_swapped_images_get_a_hint(capsys):
    rc = main(["measure", "--rig", str(RIG), "--target", str(TARGET), str(SAMPLE / "right" / "0000.png"),
               str(SAMPLE / "left" / "0000.png")])
    assert rc == 2
    assert "left and right look swapped" in capsys.readouterr().err
    # the right order gives no such hint
    rc = main(["measure", "--rig", str(RIG), "--target", str(TARGET), str(SAMPLE / "left" / "0000.png"),
               str(SAMPLE / "right" / "0000.png")])
    assert rc == 0 and "swapped" not in capsys.readouterr().err


def test_cli_errors_name_flags_not_api_keywords():
    from stereo_fisheye.cli import cli_words

    assert cli_words("the rig does not fit (rms 3.1 px > max_rms=2 px)") == "the rig does not fit (rms 3.1 px > --max-rms 2 px)"
    assert cli_words("x: (pass --allow-implausible / check_plausible=False if it is meant)") == \
        "x: (pass --allow-implausible if it is meant)"
    assert cli_words("n_terms=7 is too many") == "--n-terms 7 is too many"


def test_report_header_is_for_people(tmp_path):
    rep = sf.accuracy_report(sf.load_rig(RIG), [(SAMPLE / "left" / "0000.png", SAMPLE / "right" / "0000.png")],
                             sf.load_target(TARGET))
    page = rep.html(rectified=False)
    head = page[page.index("<h1>"): page.index("<h2>")]
    assert "CircleGridTarget(" not in head and "circle grid 7 x 9, pitch 40 mm, radius 12 mm" in head
    assert "Pairs left out of the summary" in page


def test_long_phases_say_so_in_lines_when_not_on_a_terminal(tmp_path, capsys):
    rc = main(["calibrate", "--images", str(SAMPLE / "left"), "--target", str(TARGET), "-o", str(tmp_path / "c.json"),
               "--no-redetect"])
    err = capsys.readouterr().err
    assert rc == 0
    assert "detect: 4/4 done" in err and "fitting the camera" in err  # no silent phase, no bar in a log
    assert "\r" not in err


def test_progress_lines_every_few_seconds(monkeypatch, capsys):
    from stereo_fisheye.cli import common

    monkeypatch.setattr(common, "LINE_EVERY_S", 0.0)
    assert list(common.progress(range(3), total=3, desc="work", then="next phase")) == [0, 1, 2]
    err = capsys.readouterr().err.splitlines()
    assert err[:3] == [e for e in err[:3] if e.startswith("work: ")] and "work: 3/3 done" in err[3]
    assert err[-1] == "next phase ..."
    assert list(common.progress(range(2), disable=True)) == [0, 1] and capsys.readouterr().err == ""


def test_rectify_correct_and_compare_default_to_the_calibrated_field(tmp_path, capsys):
    rig = sf.load_rig(RIG)
    for cam in (rig.left, rig.right):
        cam.meta["calibration"]["theta_max_observed_deg"] = 60.0  # calibrated to 60 deg off axis only
    sf.save_rig(rig, tmp_path / "rig.json")
    rect = sf.rectify_rig(rig, "latlon")
    assert rect.info["field_rule"].startswith("the calibrated field (120.0 deg)")
    lat0, lat1 = rect.info["lat_range_deg"]
    assert -62 < lat0 < -50 and 50 < lat1 < 62  # not the +-89 deg of the whole lens
    full = sf.rectify_rig(rig, "latlon", fov=180)
    assert "beyond the calibrated field" in full.info["beyond_calibrated_field"]
    rc = main(["rectify", "--rig", str(tmp_path / "rig.json"), str(SAMPLE / "left" / "0000.png"),
               str(SAMPLE / "right" / "0000.png"), "-o", str(tmp_path / "r"), "--kind", "latlon", "--fov", "170"])
    out = capsys.readouterr()
    assert rc == 0 and "beyond the calibrated field (120.0 deg)" in out.err
    sf.save_camera(rig.left, tmp_path / "a.json")
    rc = main(["correct", "--camera", str(tmp_path / "a.json"), str(SAMPLE / "left" / "0000.png"), "-o",
               str(tmp_path / "c.png"), "--kind", "latlon"])
    out = capsys.readouterr()
    assert rc == 0 and "field: the calibrated field (120.0 deg)" in out.out
    rc = main(["compare", str(tmp_path / "a.json"), str(tmp_path / "a.json"), "--theta-max", "80"])
    assert rc == 0 and "beyond the calibrated field" in capsys.readouterr().err


def test_decentring_is_chosen_by_default_and_the_pipeline_works_on_it():
    """A 190 deg lens with decentring: the default calibration keeps p1, p2 (cross-validation says so),
    fits to the noise, and measuring with the result works."""
    from stereo_fisheye.synthetic import Decentering, RenderOptions, make_dataset, make_rig

    target = sf.CircleGridTarget(7, 9, 0.04, 0.012)
    rig = make_rig("equidistant", 190.0, (1280, 960), 0.12, seed=1)
    opts = RenderOptions(decentering=Decentering(p1=6e-4, p2=-4e-4))
    ds = make_dataset(rig, target, 12, render=False, seed=6, options=opts, distance=(0.2, 0.55), full=False,
                      max_theta=95.0)
    rng = np.random.default_rng(1)
    sides = {"left": [], "right": []}
    for i in range(len(ds.poses)):
        for side in sides:
            q, vis = ds.true_points(i, side)
            sides[side].append(sf.Detection(q[vis] + rng.normal(0, 0.05, (vis.sum(), 2)), np.flatnonzero(vis),
                                            rig.left.image_size))
    rc = sf.calibrate_rig(sides["left"], sides["right"], target)
    plain = sf.calibrate_rig(sides["left"], sides["right"], target, decentering=False)
    assert rc.rig.left.model == "kannala_brandt_decentered" and "model_choice" in rc.info
    # the noise (0.05 px per axis: 0.0707 px rms over both axes), not the lens's decentring
    assert rc.rms < 0.075 and plain.rms > 1.2 * rc.rms
    m = sf.measure_pair(rc.rig, sides["left"][0], sides["right"][0], target)
    assert m.summary["distances"]["mean_abs_mm"] < 0.5
    assert sf.rectify_rig(rc.rig, "latlon").output_camera.image_size[0] > 100


def test_calibrate_says_whether_the_residuals_show_structure_and_draws_them(tmp_path, capsys):
    rc = main(["calibrate", "--images", str(SAMPLE / "left"), "--target", str(TARGET), "-o", str(tmp_path / "c.json"),
               "--no-redetect", "--residual-plot", str(tmp_path / "rf.png")])
    out = capsys.readouterr().out
    assert rc == 0 and "residual field:" in out and "p = " in out
    assert (tmp_path / "rf.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "residual_field" in sf.load_camera(tmp_path / "c.json").meta["calibration"]
