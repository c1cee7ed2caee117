"""Nothing lost, nothing silently wrong: every verb refuses to write over an input or an existing file,
takes back what it wrote when it fails, and refuses nonsense with one line naming the cause.

Each case here failed (data lost, or exit 0 with a wrong answer) before the output guard and the
plausibility checks existed.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.cli import main

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample"
RIG = ROOT / "calibration" / "rigs" / "sample_rig.json"
TARGET = ROOT / "calibration" / "targets" / "circle_grid_9x7_40mm.yaml"


@pytest.fixture
def S(tmp_path):
    """A copy of the sample pairs (two pairs, to keep the verbs fast)."""
    s = tmp_path / "S"
    for side in ("left", "right"):
        (s / side).mkdir(parents=True)
        for name in ("0000.png", "0001.png"):
            shutil.copy(SAMPLE / side / name, s / side / name)
    return s


def _digest(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


# -- data lost before: outputs over inputs ----------------------------------------------------------

def test_report_never_writes_over_a_pair_image(S, tmp_path, capsys):
    before = _digest(S)
    rc = main(["report", "--rig", str(RIG), "--target", str(TARGET), "--pairs", str(S), "-o", str(S / "left" / "0000.png")])
    assert rc == 2
    _one_line_error(capsys, "0000.png", "one of the inputs")
    rc = main(["report", "--rig", str(RIG), "--target", str(TARGET), "--pairs", str(S), "-o", str(tmp_path / "r.html"),
               "--json", str(S / "right" / "0001.png")])
    assert rc == 2
    _one_line_error(capsys, "0001.png", "one of the inputs")
    assert _digest(S) == before and not (tmp_path / "r.html").exists()


def test_synth_never_replaces_real_images(S, capsys):
    before = _digest(S)
    rc = main(["synth", "--out", str(S), "--size", "240x180", "--pairs", "2"])
    assert rc == 2
    _one_line_error(capsys, "0000.png already exists", "--overwrite")
    assert _digest(S) == before


def test_export_of_a_rig_never_replaces_the_input_through_its_derived_names(tmp_path, capsys):
    rig_file = tmp_path / "r-left.json"
    shutil.copy(RIG, rig_file)
    before = rig_file.read_bytes()
    rc = main(["export", "--format", "ros", str(rig_file), "-o", str(tmp_path / "r.json")])
    assert rc == 2
    _one_line_error(capsys, "r-left.json", "one of the inputs")
    assert rig_file.read_bytes() == before and not (tmp_path / "r-right.json").exists()
    # through the API too, whatever overwrite says
    with pytest.raises(sf.InputError, match="one of the inputs"):
        sf.export_camera(sf.load_rig(rig_file), "ros", tmp_path / "r.json", inputs=[rig_file], overwrite=True)
    assert rig_file.read_bytes() == before


def test_measure_batch_never_replaces_inputs_by_rectified_images(tmp_path, S, capsys):
    x = tmp_path / "X"
    shutil.copytree(S, x / "rectified")
    before = _digest(x)
    rc = main(["measure-batch", "--rig", str(RIG), "--target", str(TARGET), "--pairs", str(x / "rectified"),
               "--out", str(x), "--rectified", "--quiet"])
    assert rc == 2
    _one_line_error(capsys, "one of the inputs", "rectified/left/0000.png")
    assert _digest(x) == before


def test_an_existing_output_needs_overwrite_and_inputs_never_get_it(tmp_path, capsys):
    out = tmp_path / "m.json"
    out.write_text("keep me")
    args = ["measure", "--rig", str(RIG), "--target", str(TARGET), str(SAMPLE / "left" / "0000.png"),
            str(SAMPLE / "right" / "0000.png"), "--json", str(out)]
    assert main(args) == 2
    _one_line_error(capsys, "m.json already exists; pass --overwrite")
    assert out.read_text() == "keep me"
    assert main(args + ["--overwrite"]) == 0
    assert json.loads(out.read_text())["format"] == "stereo-fisheye/measurement"
    # --overwrite never reaches an input
    assert main(args[:-1] + [str(RIG), "--overwrite"]) == 2
    _one_line_error(capsys, "one of the inputs")


def test_a_failed_call_takes_back_what_it_wrote(tmp_path, monkeypatch, capsys):
    """A full disk on the second file: the first is removed again, one line, exit 2."""
    import stereo_fisheye.io.files as files

    real = files.write_bytes

    def full_disk(path, data):
        if str(path).endswith(".json"):  # the second file of the call
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(files, "write_bytes", full_disk)
    ply, js = tmp_path / "out" / "m.ply", tmp_path / "out" / "m.json"
    rc = main(["measure", "--rig", str(RIG), "--target", str(TARGET), str(SAMPLE / "left" / "0000.png"),
               str(SAMPLE / "right" / "0000.png"), "--ply", str(ply), "--json", str(js)])
    assert rc == 2
    _one_line_error(capsys, "m.json", "No space left on device")
    assert not ply.exists() and not js.exists() and not (tmp_path / "out").exists()


def test_output_paths_the_file_system_cannot_take_are_one_line(tmp_path, capsys):
    base = ["measure", "--rig", str(RIG), "--target", str(TARGET), str(SAMPLE / "left" / "0000.png"),
            str(SAMPLE / "right" / "0000.png"), "--json"]
    (tmp_path / "folder").mkdir()
    (tmp_path / "afile").write_text("x")
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    for out, needle in ((tmp_path / "folder", "is a folder"), (tmp_path / "afile" / "m.json", "is a file, not a folder"),
                        (tmp_path / ("n" * 300 + ".json"), "longer than 255 bytes"), (loop / "m.json", "")):
        assert main(base + [str(out)]) == 2, out
        _one_line_error(capsys, needle)
    # a symlink loop as an input
    assert main(["measure", "--rig", str(loop), "--target", str(TARGET), str(SAMPLE / "left" / "0000.png"),
                 str(SAMPLE / "right" / "0000.png")]) == 2
    _one_line_error(capsys)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_output_folder_is_one_line(tmp_path, capsys):  # pragma: no cover - not as root
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    assert main(["measure", "--rig", str(RIG), "--target", str(TARGET), str(SAMPLE / "left" / "0000.png"),
                 str(SAMPLE / "right" / "0000.png"), "--json", str(ro / "m.json")]) == 2
    _one_line_error(capsys, "not writable")


def test_detect_overlays_of_equal_names_do_not_collide(S, tmp_path, capsys):
    images = [str(S / side / n) for side in ("left", "right") for n in ("0000.png", "0001.png")]
    rc = main(["detect", *images, "--target", str(TARGET), "--draw", str(tmp_path / "ov")])
    assert rc == 0
    names = sorted(p.name for p in (tmp_path / "ov").iterdir())
    assert names == ["left_0000_detect.png", "left_0001_detect.png", "right_0000_detect.png", "right_0001_detect.png"]


# -- silently wrong before ----------------------------------------------------------------------------

def test_calibrate_rig_with_one_folder_as_both_sides_is_refused(S, tmp_path, capsys):
    rc = main(["calibrate-rig", "--left", str(S / "left"), "--right", str(S / "left"), "--target", str(TARGET),
               "-o", str(tmp_path / "rig.json")])
    assert rc == 2
    _one_line_error(capsys, "left", "the same folder cannot hold both")
    assert not (tmp_path / "rig.json").exists()
    # the API, given the same images as both sides (before: a rig with a 1.4e-15 m baseline)
    views = sorted((S / "left").iterdir()) * 2
    with pytest.raises(sf.InputError, match="identical.*right camera's images"):
        sf.calibrate_rig(views, views, sf.load_target(TARGET))


@pytest.mark.parametrize("scale, needle", [(1000.0, "millimetres"), (1e-12 / 0.12, "less than 1 mm"),
                                           (1e12 / 0.12, "more than 100 m")])
def test_implausible_rig_files_are_refused_unless_told(tmp_path, capsys, scale, needle):
    d = json.loads(RIG.read_text())
    d["t"] = (np.asarray(d["t"]) * scale).tolist()
    d.pop("covariance", None)
    d.pop("joint_covariance", None)
    bad = tmp_path / "rig.json"
    bad.write_text(json.dumps(d))
    with pytest.raises(sf.InputError, match=needle):
        sf.load_rig(bad)
    assert sf.load_rig(bad, check_plausible=False).baseline == pytest.approx(0.12 * scale, rel=0.1)
    rc = main(["measure", "--rig", str(bad), "--target", str(TARGET), str(SAMPLE / "left" / "0000.png"),
               str(SAMPLE / "right" / "0000.png")])
    assert rc == 2
    _one_line_error(capsys, "rig.json", needle, "--allow-implausible")


def test_implausible_target_pitch_is_refused_unless_told(tmp_path, capsys):
    (tmp_path / "t.yaml").write_text("type: circle_grid\nrows: 7\ncols: 9\npitch: 4\nradius: 1.2\n")
    with pytest.raises(sf.InputError, match="outside 1 mm - 1 m"):
        sf.load_target(tmp_path / "t.yaml")
    assert sf.load_target(tmp_path / "t.yaml", check_plausible=False).pitch == 4.0
    rc = main(["detect", str(SAMPLE / "left" / "0000.png"), "--target", str(tmp_path / "t.yaml")])
    assert rc == 2
    _one_line_error(capsys, "t.yaml", "metres")


def test_numbers_beyond_float_range_in_files_are_one_line(tmp_path, capsys):
    text = RIG.read_text().replace('"t": [', '"t": [' + "9" * 400 + ", ", 1)
    d = json.loads(RIG.read_text())
    d["t"][0] = int("9" * 400)
    (tmp_path / "rig.json").write_text(json.dumps(d))
    assert text  # the file is well-formed JSON with a 400-digit integer
    with pytest.raises(sf.FileFormatError, match="rig.json"):
        sf.load_rig(tmp_path / "rig.json")
    (tmp_path / "t.yaml").write_text("type: circle_grid\nrows: 7\ncols: 9\npitch: " + "9" * 400 + "\nradius: 0.01\n")
    with pytest.raises(sf.StereoFisheyeError, match="t.yaml"):
        sf.load_target(tmp_path / "t.yaml")


def test_measure_with_one_image_as_both_sides_is_refused(capsys):
    img = str(SAMPLE / "left" / "0000.png")
    rc = main(["measure", "--rig", str(RIG), "--target", str(TARGET), img, img])
    assert rc == 2
    _one_line_error(capsys, "both the left and the right image")


def test_a_wrongly_paired_report_flags_and_leaves_out_the_pairs(S, tmp_path):
    """Pairs whose images are not one exposure of this rig are refused or flagged; never pooled."""
    (S / "right" / "0000.png").rename(S / "right" / "tmp.png")
    (S / "right" / "0001.png").rename(S / "right" / "0000.png")
    (S / "right" / "tmp.png").rename(S / "right" / "0001.png")
    rep = sf.accuracy_report(sf.load_rig(RIG), sf.pair_files(S / "left", S / "right"), sf.load_target(TARGET))
    assert rep.summary["n_measured"] == 0 and len(rep.failures) + len(rep.flagged) == 2
    for f in rep.failures:
        assert "one pair of this rig" in f["error"]


def test_a_pair_that_does_not_fit_the_rig_is_flagged(monkeypatch):
    """Noise far above the calibration's: flagged with its reason (not measured as if good)."""
    rig = sf.load_rig(RIG)
    rig.meta["calibration"]["rms_px"] = 0.0001  # the pair's noise is now ~100x the calibration's
    m = sf.measure_pair(rig, SAMPLE / "left" / "0000.png", SAMPLE / "right" / "0000.png", sf.load_target(TARGET))
    pc = m.summary["pair_check"]
    assert not pc["fits_rig"] and pc["noise_ratio"] > 3 and "do not fit the rig" in m.warnings[0]
    rig = sf.load_rig(RIG)
    m = sf.measure_pair(rig, SAMPLE / "left" / "0000.png", SAMPLE / "right" / "0000.png", sf.load_target(TARGET))
    assert m.summary["pair_check"]["fits_rig"] and not m.warnings


def _two_board_pair(offsets):
    from stereo_fisheye.geometry.so3 import rodrigues
    from stereo_fisheye.synthetic import RenderOptions, make_rig, render_view

    rig = make_rig("equisolid", 185, (800, 600), 0.12, seed=1)
    t = sf.CircleGridTarget(7, 9, 0.04, 0.012)
    c = np.array([0.16, 0.12, 0.0])
    sides = []
    for cam, to_side in ((rig.left, lambda R, t_: (R, t_)), (rig.right, lambda R, t_: (rig.R @ R, rig.R @ t_ + rig.t))):
        views = []
        for off in offsets:
            R = rodrigues(np.zeros(3))
            Rs, ts = to_side(R, np.asarray(off) - R @ c)
            views.append(render_view(cam, t, Rs, ts, RenderOptions(), seed=0))
        sides.append(np.minimum(*views))
    return rig, t, sides


def test_two_boards_in_view_are_refused_not_mixed_up():
    # before: each side picked a different board and the distances were off by 25 mm, silently
    rig, t, (left, right) = _two_board_pair([(0, -0.2, 0.6), (0, 0.2, 0.6)])
    assert len(sf.detect_circle_grid(left, t)) == 63  # detect finds one of them
    with pytest.raises(sf.MeasurementError, match="more than one circle_grid is in view"):
        sf.measure_pair(rig, left, right, t)


def test_two_checkerboards_in_view_are_refused_one_is_measured():
    # before: no second-board check for checkerboards, so each side could pick a different board
    from stereo_fisheye.synthetic import RenderOptions, make_rig, render_view

    rig = make_rig("equisolid", 185, (640, 480), 0.12, seed=1)
    t = sf.CheckerboardTarget(5, 7, 0.03)
    c = np.array([0.09, 0.06, 0.0])
    sides = []
    for cam, R, tr in ((rig.left, np.eye(3), np.zeros(3)), (rig.right, rig.R, rig.t)):
        sides.append([render_view(cam, t, R, R @ (np.array(off) - c) + tr, RenderOptions(), seed=0)
                      for off in ((0, -0.1, 0.35), (0, 0.1, 0.35))])
    one = sf.measure_pair(rig, sides[0][0], sides[1][0], t)
    assert one.summary["distances"]["mean_abs_mm"] < 0.5
    with pytest.raises(sf.MeasurementError, match="more than one checkerboard is in view"):
        sf.measure_pair(rig, np.minimum(*sides[0]), np.minimum(*sides[1]), t)


def test_grazing_views_say_the_uncertainty_is_not_backed():
    from stereo_fisheye.geometry.so3 import rodrigues
    from stereo_fisheye.synthetic import RenderOptions, make_rig, render_view

    rig = make_rig("equisolid", 185, (800, 600), 0.12, seed=1)
    t = sf.CircleGridTarget(7, 9, 0.04, 0.012)
    c = np.array([0.16, 0.12, 0.0])
    out = {}
    for tilt in (0.0, 76.0):
        R = rodrigues(np.radians([tilt, 0.0, 0.0]))
        tt = np.array([0.0, 0.0, 0.35]) - R @ c
        imgs = [render_view(rig.left, t, R, tt, RenderOptions(), seed=1),
                render_view(rig.right, t, rig.R @ R, rig.R @ tt + rig.t, RenderOptions(), seed=1)]
        out[tilt] = sf.measure_pair(rig, *imgs, t)
    assert out[0.0].summary["pair_check"]["uncertainty_holds"] and not out[0.0].warnings
    assert not out[76.0].summary["pair_check"]["uncertainty_holds"]
    assert "not backed" in out[76.0].warnings[0]


# -- image depth and size ---------------------------------------------------------------------------------

def test_sixteen_bit_images_are_refused_by_jpeg_and_kept_by_png(tmp_path, capsys):
    img16 = (np.arange(64 * 48, dtype=np.uint16) * 17).reshape(48, 64)
    with pytest.raises(sf.InputError, match="16-bit image cannot be written as .jpg"):
        sf.write_image(tmp_path / "a.jpg", img16)
    assert not (tmp_path / "a.jpg").exists()
    sf.write_image(tmp_path / "a.png", img16)
    assert np.array_equal(sf.read_image(tmp_path / "a.png"), img16)
    # through the CLI: refused before any work, one line
    cam = tmp_path / "cam.json"
    sf.save_camera(sf.load_rig(RIG).left, cam)
    big16 = (sf.read_image(SAMPLE / "left" / "0000.png").astype(np.uint16) * 257)
    sf.write_image(tmp_path / "l16.png", big16)
    rc = main(["correct", "--camera", str(cam), str(tmp_path / "l16.png"), "-o", str(tmp_path / "c.jpg"), "--fov", "90"])
    assert rc == 2
    _one_line_error(capsys, "c.jpg", "16-bit")
    assert not (tmp_path / "c.jpg").exists()


def test_float_images_are_scaled_explicitly_not_saturated(tmp_path):
    f = np.linspace(0.0, 1.0, 64 * 48, dtype=np.float32).reshape(48, 64)
    sf.write_image(tmp_path / "f.png", f)
    back = sf.read_image(tmp_path / "f.png")
    assert back.dtype == np.uint16 and back.min() == 0 and back.max() == 65535
    assert np.allclose(back / 65535.0, f, atol=1e-4)  # before: a PNG of 0 and 1
    sf.write_image(tmp_path / "f.tif", f)
    assert np.allclose(sf.read_image(tmp_path / "f.tif"), f)  # TIFF keeps floats
    with pytest.raises(sf.InputError, match="not \\[0, 1\\]"):
        sf.write_image(tmp_path / "g.png", f * 300)


def _png_header_claiming(width: int, height: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 6, 0, 0, 0)  # 16-bit RGBA
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 1000)) + chunk(b"IEND", b"")


def test_image_size_is_checked_from_the_header_before_decoding(tmp_path, monkeypatch):
    p = tmp_path / "huge.png"
    p.write_bytes(_png_header_claiming(60000, 60000))
    with pytest.raises(sf.FileFormatError, match="huge.png: its header says 60000 x 60000 pixels.*"
                                                 "STEREO_FISHEYE_MAX_IMAGE_PIXELS"):
        sf.read_image(p)
    # the limit can be raised (then the truncated data fails to decode, as it should)
    monkeypatch.setenv("STEREO_FISHEYE_MAX_IMAGE_PIXELS", str(60000 * 60000))
    with pytest.raises(sf.FileFormatError, match="huge.png: OpenCV cannot decode it"):
        sf.read_image(p)  # OpenCV's own limit, one line


@pytest.mark.parametrize("fmt", [".png", ".jpg", ".tif", ".bmp", ".pgm", ".webp"])
def test_header_size_reader_agrees_with_the_decoder(tmp_path, fmt):
    import cv2

    from stereo_fisheye.imaging.read import HEADER_BYTES, header_size

    img = (np.random.default_rng(0).random((37, 53)) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(fmt, img)
    assert ok
    assert header_size(buf.tobytes()[:HEADER_BYTES]) == (53, 37)


def test_one_huge_image_in_a_folder_is_reported_and_skipped(tmp_path, capsys):
    """calibrate --images skips bad input: the refused file is named, the others calibrate."""
    from stereo_fisheye.synthetic import RenderOptions, classic_camera, make_dataset

    cam = classic_camera("equisolid", 185.0, (480, 360))
    make_dataset(cam, sf.CircleGridTarget(7, 9, 0.04, 0.012), 5, out_dir=tmp_path / "ds",
                 options=RenderOptions(noise_sigma=1.0), seed=2)
    (tmp_path / "ds" / "images" / "0099.png").write_bytes(_png_header_claiming(60000, 60000))
    sf.save_target(sf.CircleGridTarget(7, 9, 0.04, 0.012), tmp_path / "t.yaml")
    rc = main(["calibrate", "--images", str(tmp_path / "ds" / "images"), "--target", str(tmp_path / "t.yaml"),
               "-o", str(tmp_path / "cam.json"), "--no-redetect"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "0099.png" in out.out + out.err and "60000 x 60000" in out.out + out.err
    assert sf.load_camera(tmp_path / "cam.json").model == "kannala_brandt"


def test_rectify_output_size_is_bounded_by_memory(tmp_path, capsys):
    rc = main(["rectify", "--rig", str(RIG), str(SAMPLE / "left" / "0000.png"), str(SAMPLE / "right" / "0000.png"),
               "-o", str(tmp_path / "r"), "--size", "20000x15000"])
    assert rc == 2
    _one_line_error(capsys, "20000x15000", "GiB")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("args, needle", [(["--size", "0x10"], "1 to 100000"), (["--size", "99999999x2"], "1 to 100000"),
                                          (["--seed", "-1"], "--seed"), (["--pairs", "100000000"], "--pairs"),
                                          (["--fov", "1e9"], "--fov")])
def test_absurd_synth_arguments_are_one_line(tmp_path, capsys, args, needle):
    assert main(["synth", "--out", str(tmp_path / "x"), *args]) == 2
    _one_line_error(capsys, needle)
    assert not (tmp_path / "x").exists()


# -- batch results that changed ---------------------------------------------------------------------------

def test_an_edited_batch_result_is_measured_again(tmp_path, S):
    out = tmp_path / "out"
    kw = dict(out_dir=out, workers=1)
    res = sf.measure_batch(RIG, S, TARGET, **kw)
    assert res.counts["measured"] == 2
    f = out / "pairs" / "0000.json"
    rec = json.loads(f.read_text())
    assert rec["integrity"] and rec["code"] and rec["inputs"]["left"]["sha256"]
    rec["figures"]["distances.max_abs_mm"] = 999.0  # edited by hand
    f.write_text(json.dumps(rec))
    res = sf.measure_batch(RIG, S, TARGET, **kw)
    assert res.counts["measured"] == 1 and res.counts["skipped"] == 1
    assert json.loads(f.read_text())["figures"]["distances.max_abs_mm"] < 10
    # a result of another version of the code is measured again, or kept when asked
    rec = json.loads(f.read_text())
    from stereo_fisheye.measure.batch.records import record_digest

    rec["code"] = "0.0.1+0000000000000000"
    rec["integrity"] = record_digest(rec)
    f.write_text(json.dumps(rec))
    assert sf.measure_batch(RIG, S, TARGET, reuse_other_versions=True, **kw).counts["skipped"] == 2
    assert sf.measure_batch(RIG, S, TARGET, **kw).counts["measured"] == 1
    # an image whose content changed (same size, same time stamp) is measured again
    img = S / "left" / "0001.png"
    st = img.stat()
    data = bytearray(img.read_bytes())
    data[-20] ^= 0xFF
    img.write_bytes(bytes(data))
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns))
    res = sf.measure_batch(RIG, S, TARGET, **kw)
    assert res.counts["measured"] == 1


def test_api_writers_never_write_over_their_inputs(S):
    m = sf.measure_pair(sf.load_rig(RIG), S / "left" / "0000.png", S / "right" / "0000.png", sf.load_target(TARGET))
    before = _digest(S)
    for write in (m.save_json, m.save_ply):
        with pytest.raises(sf.InputError, match="one of the inputs"):
            write(S / "right" / "0000.png")
    rep = sf.accuracy_report(sf.load_rig(RIG), sf.pair_files(S / "left", S / "right"), sf.load_target(TARGET))
    with pytest.raises(sf.InputError, match="one of the inputs"):
        rep.save_json(S / "left" / "0001.png")
    assert _digest(S) == before


def test_a_float_tiff_through_rectify_keeps_its_grey_levels(tmp_path):
    """Before: PNGs of 0 and 1 (only an OpenCV warning).  Now the float image is scaled explicitly."""
    for side in ("left", "right"):
        img = sf.read_image(SAMPLE / side / "0000.png").astype(np.float32) / 255.0
        sf.write_image(tmp_path / f"{side}.tif", img)
        assert sf.read_image(tmp_path / f"{side}.tif").dtype == np.float32
    rc = main(["rectify", "--rig", str(RIG), str(tmp_path / "left.tif"), str(tmp_path / "right.tif"), "-o",
               str(tmp_path / "r")])
    assert rc == 0
    out = sf.read_image(tmp_path / "r" / "left_rect.png")
    assert out.dtype == np.uint16 and len(np.unique(out)) > 200  # grey levels, not {0, 1}
