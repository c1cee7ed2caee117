"""End to end on the real GMSL fisheye captures in ../shared/data (checkerboard 8 x 6 inner corners).

The command line calibrates the mono set and the stereo set with no guesses; the results are held
against OpenCV's calibrator on the same corners, against themselves (split halves) and against the
calibrations the data set's source published.  Skipped, with the reason, when the data is absent.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.cli import main
from stereo_fisheye.imaging.read import read_image, write_image
from stereo_fisheye.io.files import list_images, write_json

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
TARGET = REPO / "calibration" / "targets" / "gmsl_checkerboard_8x6.yaml"
MONO = DATA / "ros_gmsl_mono" / "images"
LEFT = DATA / "ros_gmsl_stereo" / "left"
RIGHT = DATA / "ros_gmsl_stereo" / "right"

pytestmark = [
    pytest.mark.real,
    pytest.mark.slow,
    pytest.mark.skipif(not (MONO.is_dir() and LEFT.is_dir() and RIGHT.is_dir()),
                       reason=f"real data set not found at {DATA} (ros_gmsl_mono/, ros_gmsl_stereo/)"),
]


@pytest.fixture(scope="module")
def target():
    return sf.load_target(TARGET)


def _detect_folder(folder, target):
    paths = list_images(folder)
    return [sf.detect_checkerboard(read_image(p, grey=True), target) for p in paths], [p.name for p in paths]


@pytest.fixture(scope="module")
def mono(target):
    return _detect_folder(MONO, target)


@pytest.fixture(scope="module")
def stereo(target):
    return _detect_folder(LEFT, target), _detect_folder(RIGHT, target)


def _inliers(cal, dets):
    out = [None] * len(dets)
    for i, r in enumerate(cal.residuals):
        if r is not None and dets[i] is not None:
            out[i] = dets[i].subset(np.isin(dets[i].ids, np.asarray(r[0])))
    return out


def _opencv_rms(dets, target, size):
    """cv2.fisheye.calibrate on the detections; rms sqrt(mean |e|^2) from its own poses."""
    views = [d for d in dets if d is not None]
    obj = [target.points()[d.ids].reshape(-1, 1, 3) for d in views]
    img = [d.points.reshape(-1, 1, 2) for d in views]
    _, K, D, rv, tv = cv2.fisheye.calibrate(
        obj, img, size, np.eye(3), np.zeros(4),
        flags=cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW,
        criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    e2 = [((cv2.fisheye.projectPoints(o, r, t, K, D)[0] - q).reshape(-1, 2) ** 2).sum(1)
          for o, q, r, t in zip(obj, img, rv, tv)]
    return float(np.sqrt(np.mean(np.concatenate(e2))))


def test_every_image_is_detected_with_the_whole_board(mono, stereo, target):
    for dets, names in (mono, *stereo):
        assert all(d is not None for d in dets), [n for d, n in zip(dets, names) if d is None]
        assert np.mean([len(d) == target.n_points for d in dets]) > 0.95


def test_no_second_checkerboard_is_seen_in_the_real_views(mono, stereo, target):
    # the second-board check measure_pair runs must not refuse real single-board views (clutter,
    # ceiling lights, windows); every third view of each set
    from stereo_fisheye.detect.checkerboard.detector import other_checkerboards

    for (dets, names), folder in zip((mono, *stereo), (MONO, LEFT, RIGHT)):
        for d, n in list(zip(dets, names))[::3]:
            assert other_checkerboards(read_image(folder / n, grey=True), d, target) == 0, n


def test_board_box_holds_every_corner_of_the_real_boards(mono, stereo, target):
    # the crop that speeds up the lattice search must hold the whole board with room to spare (half
    # a corner spacing beyond the outer corners at least), on captures we did not make; where it
    # cannot be drawn the whole image is searched, which must stay rare
    from scipy.spatial import cKDTree

    from stereo_fisheye.detect.checkerboard.junctions import _board_box
    from stereo_fisheye.detect.checkerboard.lattice import _prepare

    n_box = n_all = 0
    for (dets, names), folder in zip((mono, *stereo), (MONO, LEFT, RIGHT)):
        for d, n in zip(dets, names):
            grey, _ = _prepare(read_image(folder / n, grey=True))
            box = _board_box(grey, target.n_points)
            n_all += 1
            if box is None:
                continue
            n_box += 1
            sp = float(np.median(cKDTree(d.points).query(d.points, 2)[0][:, 1]))
            x0, y0, x1, y1 = box
            h, w = grey.shape
            lo = np.maximum(d.points.min(0) - 0.5 * sp, 0)
            hi = np.minimum(d.points.max(0) + 0.5 * sp, [w - 1, h - 1])
            assert x0 <= lo[0] and y0 <= lo[1] and x1 >= hi[0] and y1 >= hi[1], (n, box, lo, hi)
    assert n_box >= 0.9 * n_all, (n_box, n_all)


def test_junction_lattice_agrees_with_opencvs_on_the_real_boards(mono, stereo, target, monkeypatch):
    # the shortcut that links the board's X junctions must serve most whole boards of captures we
    # did not make, and give the corners and ids that OpenCV's lattice gives, up to the few
    # hundredths of a pixel by which the refinement depends on where it starts
    from stereo_fisheye.detect.checkerboard import detector

    n_fast, n_all, moved, more = 0, 0, [], 0
    for (dets, names), folder in zip((mono, *stereo), (MONO, LEFT, RIGHT)):
        for d, n in zip(dets, names):
            n_all += 1
            if d is None or d.info["method"] != "junctions":
                continue
            n_fast += 1
            with monkeypatch.context() as m:
                m.setattr(detector, "_junction_lattice", lambda found, target: None)
                slow = sf.detect_checkerboard(read_image(folder / n, grey=True), target)
            assert slow is not None and set(slow.ids) <= set(d.ids), n
            if len(d) > len(slow):  # a corner more moves its neighbours' board-frame fit
                more += 1
                continue
            moved.append(np.abs(d.points - slow.points).max())
    assert n_fast >= 0.75 * n_all, (n_fast, n_all)
    assert more <= 2  # the shortcut may find a corner that OpenCV's start lost, rarely
    assert np.percentile(moved, 90) < 0.05 and max(moved) < 0.15, np.percentile(moved, [50, 90, 100])


def test_cli_calibrate_mono_set(tmp_path, capsys):
    out = tmp_path / "mono.json"
    rc = main(["calibrate", "--images", str(MONO), "--target", str(TARGET), "-o", str(out), "--no-redetect"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "rms" in text and "wrote" in text
    cam = sf.load_camera(out)
    meta = cam.meta["calibration"]
    assert meta["rms_px"] < 0.45 and meta["n_views"] == 24
    fx, fy = cam.focal_pixels()
    assert fx == pytest.approx(288, abs=4) and fy == pytest.approx(288, abs=4)
    assert cam.covariance is not None
    # the source's own (ROS fisheye calibrator) result for this camera, over the observed field
    ref = sf.import_camera(DATA / "ros_gmsl_mono" / "reference" / "ost.yaml")
    c = sf.compare_cameras(cam, ref, theta_max_deg=meta.get("theta_max_observed_deg", 70.0))
    assert c.rms < 1.5


def test_mono_rms_at_or_below_opencv_on_the_same_corners(mono, target):
    dets, names = mono
    cal = sf.calibrate_camera(dets, target, names=names)
    same = _inliers(cal, dets)
    assert cal.rms <= _opencv_rms(same, target, cal.camera.image_size) * (1 + 1e-3)
    # OpenCV keeps every corner: its rms over all of them is worse
    assert _opencv_rms(dets, target, cal.camera.image_size) > cal.rms


def _halves_comparison(a, b):
    """compare_cameras of two half calibrations with their stated and with their formal covariances."""
    from stereo_fisheye.calibrate.results import _with_covariance

    tmax = min(a.info["theta_max_observed_deg"], b.info["theta_max_observed_deg"])
    c = sf.compare_cameras(a.camera, b.camera, theta_max_deg=tmax)
    cf = sf.compare_cameras(_with_covariance(a.camera, a.covariance_formal),
                            _with_covariance(b.camera, b.covariance_formal), theta_max_deg=tmax)
    return c, cf


def test_mono_split_halves_agree_within_their_uncertainty(mono, target):
    """The even and the odd views of the mono set (12 + 12).

    The formal covariances (independent residuals) say the halves should agree to a median of
    0.56 px; they differ by 0.81 px rms (mv by 1.8 px, u0 by 3.5 px), mean chi-square 28.9.  The
    views scatter more than pixel noise predicts; the stated (view-clustered) covariance sees it
    (inflation ~13-21 in variance) and the halves agree within it."""
    dets, names = mono
    a = sf.calibrate_camera(dets[0::2], target, names=names[0::2])
    b = sf.calibrate_camera(dets[1::2], target, names=names[1::2])
    c, cf = _halves_comparison(a, b)
    assert c.within_uncertainty() is True
    assert c.consistency["mean_chi2"] < 3.0
    assert c.rms < 1.5
    # the formal covariances do not hold: the reason for the stated ones
    assert cf.within_uncertainty() is False and cf.consistency["mean_chi2"] > 10
    for cal in (a, b):
        u = cal.info["uncertainty"]
        assert u["n_views"] == 12 and u["max_variance_ratio"] > 4
        assert all(r > 1.5 for r in u["std_ratio"].values())
        assert np.all(cal.param_std >= cal.param_std_formal)


def test_stereo_split_halves_agree_within_their_uncertainty(stereo, target):
    """Each camera of the stereo set alone, even / odd views (23 + 23), through sf.split_halves."""
    for dets, names in stereo:
        d = sf.split_halves(dets, target, names=names)["difference"]
        assert d["within_uncertainty"] is True and d["mean_chi2"] < 3.0, d
        assert d["inflation"]["a"] > 2 and d["inflation"]["b"] > 2, d


def test_auto_takes_the_spline_only_where_its_halves_agree(tmp_path, capsys):
    """The right camera of the stereo set, `calibrate --model auto`: the spline's held-out error is lower
    than the plain model's (0.299 against 0.322 px), so the choice rests on its split halves: fits to the
    even and the odd views 0.60-0.67 px apart (~0.57 expected), 81-86 % of the field within their 95 %
    bound, against the 85 % the rule asks.  This set sits on that boundary: corner moves far below the
    pixel noise (the lattice searched on a crop, 1e-4-0.06 px) carried it across.  So what is asserted is
    that the choice follows the halves' verdict, whichever it is, that the report says so, and that the
    camera file records it (test_spline.py holds both verdicts on clear synthetic cases)."""
    out = tmp_path / "right.json"
    rc = main(["calibrate", "--images", str(RIGHT), "--target", str(TARGET), "-o", str(out), "--no-redetect",
               "--model", "auto"])
    assert rc == 0
    text = capsys.readouterr().out
    spline = "kannala_brandt_spline"
    cam = sf.load_camera(out)
    ch = cam.meta["calibration"]["model_choice"]
    assert ch[spline] < ch["kannala_brandt"]  # held-out error alone would take the spline
    h = ch["split_halves"][spline]
    assert f"{spline}: its fits to the even and the odd views differ by" in text
    assert 0.7 < h["frac_within_95"] < 0.95  # the boundary case described above
    assert h["agree"] is bool(h["frac_within_95"] >= 0.85)
    if h["agree"]:
        assert cam.model == ch["chosen"] == spline and "determined by the data, taken" in text
    else:
        assert cam.model == ch["chosen"] == "kannala_brandt" and "not determined by the data, not taken" in text


def test_rig_halves_agree_within_their_uncertainty(stereo, target):
    """Two rig calibrations from the even and the odd pairs: cameras and rig transform.

    Formal: the right cameras differ by mean chi-square 13 and the rig transforms by chi-square
    91 (6 dof); stated: 1.5 and 9.8 (95 % of chi-square(6) is below 12.6)."""
    from scipy.stats import chi2

    from stereo_fisheye.geometry.so3 import rotation_vector

    (dl, names), (dr, _) = stereo
    h = [sf.calibrate_rig(dl[k::2], dr[k::2], target, names=names[k::2], redetect=False) for k in (0, 1)]
    for side in ("left", "right"):
        c, _ = _halves_comparison(getattr(h[0], side), getattr(h[1], side))
        assert c.within_uncertainty() is True and c.consistency["mean_chi2"] < 3.0, (side, c.consistency)
    d = np.r_[rotation_vector(h[0].rig.R @ h[1].rig.R.T), h[0].rig.t - h[1].rig.t]
    stated = d @ np.linalg.solve(h[0].covariance + h[1].covariance, d)
    formal = d @ np.linalg.solve(h[0].covariance_formal + h[1].covariance_formal, d)
    assert stated < chi2.ppf(0.95, 6) < formal, (stated, formal)
    for rc in h:
        u = rc.rig.meta["calibration"]["uncertainty"]
        assert u["max_variance_ratio"] > 2 and set(u["std_ratio"]) == {"rx", "ry", "rz", "tx", "ty", "tz"}


def test_random_split_halves_are_consistent_on_average(mono, stereo, target):
    """Even / odd is one split of many, and a kind one (neighbouring frames look alike).

    Over 8 random halves of each set (mono / left / right) the formal covariances are off by an
    order of magnitude: mean chi-square 42 / 20 / 19.  The stated ones: 4.1 / 2.7 / 3.1 (medians
    3.6 / 2.1 / 2.2; 80 / 93 / 84 % of the image within the 95 % bound; over 20 other splits
    3.7 / 3.1 / 3.2).  2 is the ideal, but one comparison scatters widely (0.4 to 9 here): the
    same test on synthetic halves with per-view correlated errors, where the covariance is known
    to be about right, gives 2.7.  What is left is a limitation, not noise: a half whose views
    all sit in the middle of the image (split 0 of the mono set: none at the top or the left)
    states too little (chi-square 9.8, and 9.0 even where both halves have data): errors its
    views share, they cannot show by disagreeing with each other."""
    for dets, _ in (mono, *stereo):
        rng = np.random.default_rng(1)
        n = len(dets)
        chi_s, chi_f, within = [], [], []
        for _ in range(8):
            p = rng.permutation(n)
            a = sf.calibrate_camera([dets[i] for i in np.sort(p[: n // 2])], target)
            b = sf.calibrate_camera([dets[i] for i in np.sort(p[n // 2:])], target)
            c, cf = _halves_comparison(a, b)
            chi_s.append(c.consistency["mean_chi2"])
            chi_f.append(cf.consistency["mean_chi2"])
            within.append(c.consistency["frac_within_95"])
        assert np.median(chi_s) < 4.5 and np.mean(chi_s) < 5.5 and np.mean(within) > 0.7, (chi_s, within)
        assert np.mean(chi_f) > 15.0 and np.mean(chi_f) > 4 * np.mean(chi_s), (chi_f, chi_s)


def test_cli_calibrate_rig_stereo_set(tmp_path, capsys):
    out = tmp_path / "rig.json"
    rc = main(["calibrate-rig", "--left", str(LEFT), "--right", str(RIGHT), "--target", str(TARGET), "-o", str(out),
               "--no-redetect"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "rig: X_right = R X_left + t" in text
    rig = sf.load_rig(out)
    meta = rig.meta["calibration"]
    # 0.039 m squares (inferred, see the target file): the source published 0.117 (its units)
    assert rig.baseline == pytest.approx(0.117, abs=0.004)
    assert meta["rms_left_px"] < 0.40 and meta["rms_right_px"] < 0.42
    assert meta["n_pairs"] >= 40
    # pairs whose two images disagree with the rig (the board moved between the two exposures)
    flagged = {r["view"] for r in meta["rejected"] if "relative pose differs from the rig" in r["reason"]}
    assert {"left-0015.png", "left-0019.png"} <= flagged


def test_stereo_per_camera_rms_at_or_below_opencv(stereo, target):
    for dets, names in stereo:
        cal = sf.calibrate_camera(dets, target, names=names)
        assert cal.rms <= _opencv_rms(_inliers(cal, dets), target, cal.camera.image_size) * (1 + 1e-3)
        rej = [r for r in cal.rejected if r.get("ids") is None]
        assert len(rej) <= 4 and all(r["reason"] for r in rej)


def test_unsynchronised_pairs_are_flagged_as_pairs(stereo, target):
    (dl, names), (dr, _) = stereo
    rc = sf.calibrate_rig(dl, dr, target, names=names, redetect=False)
    # each view of these pairs fits its own camera; together they disagree with the rig by
    # 0.7-2.8 degrees / 3-20 mm (relative poses from the two mono calibrations)
    for name in ("left-0004.png", "left-0012.png", "left-0024.png", "left-0035.png", "left-0042.png",
                 "left-0045.png", "left-0015.png", "left-0019.png"):
        mine = [r for r in rc.rejected if r["view"] == name and r.get("ids") is None]
        assert [r["side"] for r in mine] == ["pair"], (name, mine)
        assert "pair disagrees with the rig (board moved between exposures?)" in mine[0]["reason"]
        assert " deg / " in mine[0]["reason"] and "Mahalanobis distance" in mine[0]["reason"]
        row = next(v for v in rc.per_view if v["view"] == name)
        assert row["n_left"] >= 40 and row["n_right"] >= 40  # both views still calibrate their cameras
    # one entry per view, side and kind
    keys = [(r["view"], r["side"], r.get("ids") is None) for r in rc.rejected]
    assert len(keys) == len(set(keys))
    # close, blurred boards: a truthful reason, not "mislabelled ids"
    for name in ("left-0040.png", "left-0041.png"):
        reasons = [r["reason"] for r in rc.rejected if r["view"] == name and r.get("ids") is None]
        assert reasons and all("systematic" in x and "the board is close" in x for x in reasons), reasons
    assert rc.left.rms < 0.35 and rc.right.rms < 0.37
    assert rc.rig.baseline == pytest.approx(0.117, abs=0.004)


# -- bad input: a folder a user might hand over --------------------------------------------------


@pytest.fixture(scope="module")
def messy_folder(tmp_path_factory, target):
    d = tmp_path_factory.mktemp("messy")
    for p in list_images(MONO)[:8]:
        shutil.copy(p, d / p.name)
    img = read_image(list_images(MONO)[8])
    write_image(d / "colour-0008.png", cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))  # a colour file among grey ones
    shutil.copy(list_images(MONO)[3], d / "copy-of-left-0003.png")  # a duplicated frame
    (d / "notes.txt").write_text("not an image\n")
    # a board of another size than the target file says (9 x 5 inner corners)
    from stereo_fisheye.synthetic.render import RenderOptions, render_view

    cam = sf.CameraModel("equidistant", [1.0, 290.0, 290.0, 399.5, 251.5], (800, 503), fov=190)
    other = sf.CheckerboardTarget(5, 9, 0.04)
    write_image(d / "otherboard.png", render_view(cam, other, np.eye(3), np.array([-0.16, -0.08, 0.4]),
                                                     RenderOptions(supersample=2)))
    return d


@pytest.fixture(scope="module")
def messy_run(messy_folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("messy_out") / "cam.json"
    rc = main(["calibrate", "--images", str(messy_folder), "--target", str(TARGET), "-o", str(out), "--no-redetect"])
    return rc, out


def test_messy_folder_calibrates_with_what_is_valid(messy_run):
    rc, out = messy_run
    assert rc == 0
    meta = sf.load_camera(out).meta["calibration"]
    views = {v["view"] for v in meta["per_view"]}
    assert "colour-0008.png" in views  # colour and grey files mix
    rejected = {r["view"]: r["reason"] for r in meta["rejected"] if r.get("ids") is None}
    assert "wrong target file" in rejected["otherboard.png"]  # the wrong board is named, with the real reason


def test_wrong_board_reason_from_the_detector(messy_folder, target):
    from stereo_fisheye.detect.checkerboard.detector import detect_checkerboard_verbose

    det, info = detect_checkerboard_verbose(read_image(messy_folder / "otherboard.png"), target)
    assert det is None and "wrong target file" in info["reason"]


def test_messy_folder_duplicate_frame_is_reported(messy_run):
    _, out = messy_run
    meta = sf.load_camera(out).meta["calibration"]
    # the first in file order (natural sort: copy-of-... first) is used, the other named as its duplicate
    reasons = [r["reason"] for r in meta["rejected"] if r["view"] == "left-0003.png"]
    assert reasons == ["duplicate of copy-of-left-0003.png (identical image content): used once"]
    assert "copy-of-left-0003.png" in {v["view"] for v in meta["per_view"]}
    assert "left-0003.png" not in {v["view"] for v in meta["per_view"]}


def test_messy_folder_messages_name_each_file(messy_folder, tmp_path, capsys, target):
    rc = main(["calibrate", "--images", str(messy_folder), "--target", str(TARGET), "-o", str(tmp_path / "c.json"),
               "--no-redetect"])
    err = capsys.readouterr().err
    assert rc == 0
    assert "notes.txt: skipped, not an image file" in err
    assert "left-0003.png: duplicate of copy-of-left-0003.png" in err
    assert "otherboard.png: no target detected:" in err and "wrong target file" in err
    assert "continuing with 9 of 11 image files" in err


def test_unreadable_and_odd_sized_files_are_skipped(tmp_path, capsys):
    for p in list_images(MONO)[:6]:
        shutil.copy(p, tmp_path / p.name)
    (tmp_path / "broken.png").write_bytes(b"not a png at all")
    write_image(tmp_path / "small.png", cv2.resize(read_image(list_images(MONO)[7]), (640, 402)))
    rc = main(["calibrate", "--images", str(tmp_path), "--target", str(TARGET), "-o", str(tmp_path / "c.json"),
               "--no-redetect"])
    err = capsys.readouterr().err
    assert rc == 0
    assert "broken.png: skipped, unreadable:" in err
    assert "small.png: skipped: image size (640, 402) differs from the majority (800, 503) (6 views)" in err
    meta = sf.load_camera(tmp_path / "c.json").meta["calibration"]
    assert meta["n_views"] == 6


def test_cli_calibrate_rig_skips_an_unreadable_file_and_continues(tmp_path, capsys):
    import shutil

    left, right = tmp_path / "left", tmp_path / "right"
    left.mkdir()
    right.mkdir()
    names = sorted(p.name for p in LEFT.iterdir())[:12]
    for n in names:
        shutil.copy(LEFT / n, left / n)
        shutil.copy(RIGHT / n.replace("left", "right"), right / n.replace("left", "right"))
    (right / names[3].replace("left", "right")).write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    out = tmp_path / "rig.json"
    rc = main(["calibrate-rig", "--left", str(left), "--right", str(right), "--target", str(TARGET), "-o", str(out),
               "--no-redetect"])
    assert rc == 0
    rig = sf.load_rig(out)
    reasons = [r["reason"] for r in rig.meta["calibration"]["rejected"] if r.get("side") == "right"]
    assert any("unreadable" in r and names[3].replace("left", "right") in r for r in reasons), reasons
    assert rig.baseline == pytest.approx(0.117, abs=0.006)


def _write_detections(path, dets, names):
    write_json(path, {"format": "stereo-fisheye/detections", "version": 1,
                         "images": [{"image": n, "detection": None if d is None else d.to_dict()}
                                    for d, n in zip(dets, names)]})


def test_cli_calibrate_mono_set_with_board_warp(mono, target, tmp_path, capsys):
    """The GMSL checkerboard is bowed by ~1 mm along its columns: fitting that lowers the rms below
    the flat fit's and below OpenCV's on the same corners; the deflection is in the saved camera."""
    dets, names = mono
    _write_detections(tmp_path / "dets.json", dets, names)
    out = tmp_path / "mono.json"
    rc = main(["calibrate", "--detections", str(tmp_path / "dets.json"), "--target", str(TARGET), "-o", str(out),
               "--board-warp"])
    assert rc == 0
    text = capsys.readouterr().out
    cam = sf.load_camera(out)
    meta = cam.meta["calibration"]
    d = meta["board_deflection"]
    c, s = d["c_mm"], d["std_mm"]
    assert f"board deflection: c_x {c[0]:.3f} +- {s[0]:.3f} mm, c_y {c[1]:.3f} +- {s[1]:.3f} mm" in text
    assert -1.5 < c[1] < -0.8 and abs(c[1]) > 4 * s[1]  # mm: a real bow, well above its stated std
    assert abs(c[0]) < 1.0
    flat = sf.calibrate_camera(dets, target, names=names)
    assert meta["rms_px"] < flat.rms - 0.03
    warped = sf.calibrate_camera(dets, target, names=names, board_warp=True)
    assert warped.rms == pytest.approx(meta["rms_px"], rel=1e-9)
    assert meta["rms_px"] < _opencv_rms(_inliers(warped, dets), target, cam.image_size)
    fx, fy = cam.focal_pixels()
    assert fx == pytest.approx(288, abs=4) and fy == pytest.approx(288, abs=4)


def test_cli_calibrate_rig_stereo_set_with_board_warp(stereo, target, tmp_path, capsys):
    """One deflection for the board both cameras see: the mono set's bow again, lower rms per camera."""
    out = tmp_path / "rig.json"
    rc = main(["calibrate-rig", "--left", str(LEFT), "--right", str(RIGHT), "--target", str(TARGET), "-o", str(out),
               "--no-redetect", "--board-warp"])
    assert rc == 0
    text = capsys.readouterr().out
    rig = sf.load_rig(out)
    meta = rig.meta["calibration"]
    d = meta["board_deflection"]
    c, s = d["c_mm"], d["std_mm"]
    assert f"board deflection: c_x {c[0]:.3f} +- {s[0]:.3f} mm, c_y {c[1]:.3f} +- {s[1]:.3f} mm" in text
    assert -1.5 < c[1] < -0.8 and abs(c[0]) < 1.0
    assert rig.left.meta["calibration"]["board_deflection"] == d
    (dl, nl), (dr, _) = stereo
    flat = sf.calibrate_rig(dl, dr, target, names=nl, redetect=False)
    assert meta["rms_left_px"] < flat.left.rms - 0.03 and meta["rms_right_px"] < flat.right.rms - 0.03
    assert rig.baseline == pytest.approx(flat.rig.baseline, abs=1e-3)


@pytest.fixture(scope="module")
def gmsl_rig(stereo, target):
    (dl, nl), (dr, nr) = stereo
    return sf.calibrate_rig(dl, dr, target, names=nl).rig, (dl, nl), (dr, nr)


def test_report_on_real_pairs_leaves_out_pairs_that_do_not_fit_and_its_uncertainty_holds(gmsl_rig, target):
    """The report over the real GMSL pairs with the rig calibrated from them: the pairs whose two images
    are not one exposure (pixel noise many times the calibration's) are left out and named, the pairs the
    calibration flagged are listed, and on the pairs kept the stated 95 % intervals cover the errors.

    Bound: distances of one pair share one board and one detection, so the independent samples are the
    pairs, not the ~1100 distances each; with n kept pairs of true coverage 0.95 the pooled share stays
    above the binomial 0.1 % quantile of n trials (computed, not tuned), and below 0.995 (not inflated)."""
    from scipy.stats import binom

    rig, (dl, nl), (dr, nr) = gmsl_rig
    rep = sf.accuracy_report(rig, list(zip(dl, dr)), target, names=nl)
    left_out = {f["pair"] for f in rep.flagged}
    assert {"left-0035.png", "left-0042.png", "left-0004.png", "left-0024.png"} <= left_out  # 2-6 px noise
    assert all("do not fit the rig" in " ".join(f["reasons"]) for f in rep.flagged)
    assert {"left-0015.png", "left-0019.png"} <= {f["view"] for f in rep.calibration_flagged}
    n = rep.summary["n_measured"]
    cov = rep.summary["distances"]["coverage_95"]
    assert n >= 30
    assert binom.ppf(0.001, n, 0.95) / n <= cov <= 0.995, cov


@pytest.mark.parametrize("cal_half", [0, 1])
def test_uncertainty_holds_on_real_pairs_held_out_from_the_calibration(stereo, target, cal_half):
    """The rig calibrated on one half of the GMSL pairs (even or odd), the report on the other half:
    the pairs that do not fit the rig (noise, or board poses that disagree with the rig as the
    calibration's own pairs did not) are left out, and on the pairs kept the stated 95 % intervals cover
    the errors.  Bound as above: the independent samples are the pairs; with n kept pairs of true
    coverage 0.95 the pooled share stays above the binomial 0.1 % quantile of n trials and below 0.995.
    Before the pose test, two pairs whose board moved between the exposures (2 % and 19 % inside)
    took the held-out coverage to 87 %."""
    from scipy.stats import binom

    (dl, nl), (dr, nr) = stereo
    rig = sf.calibrate_rig(dl[cal_half::2], dr[cal_half::2], target, names=nl[cal_half::2]).rig
    k = 1 - cal_half
    rep = sf.accuracy_report(rig, list(zip(dl[k::2], dr[k::2])), target, names=nl[k::2])
    n = rep.summary["n_measured"]
    cov = rep.summary["distances"]["coverage_95"]
    assert n >= 12
    assert binom.ppf(0.001, n, 0.95) / n <= cov <= 0.995, (n, cov)
    if cal_half == 0:  # the two moved boards are named with the pose reason
        moved = {f["pair"]: " ".join(f["reasons"]) for f in rep.flagged}
        assert all("board poses the two cameras see alone differ" in moved.get(p, "")
                   for p in ("left-0041.png", "left-0045.png")), moved
    print(f"held out (calibrated on the {'even' if cal_half == 0 else 'odd'} pairs): {n} kept, "
          f"coverage {cov:.4f}")
