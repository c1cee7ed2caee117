"""Redetection with a refined camera redoes only the bias correction (the image work is done once).

Known answer: correcting the first, camera-free detection through a camera gives exactly what
detecting the image again with that camera gives; a calibration from images processes each image
once however many redetection rounds it runs, and ends where it ended when it detected again.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.detect.circles import detector as circ
from stereo_fisheye.detect.circles.detector import bias_correct

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample"
T = sf.load_target(ROOT / "calibration" / "targets" / "circle_grid_9x7_40mm.yaml")


@pytest.mark.parametrize("side", ["left", "right"])
def test_bias_correct_equals_detecting_again_with_the_camera(side):
    rig = sf.load_rig(ROOT / "calibration" / "rigs" / "sample_rig.json")
    cam = getattr(rig, side)
    for i in range(2):
        img = sf.read_image(SAMPLE / side / f"{i:04d}.png")
        again = sf.detect_circle_grid(img, T, cam)
        raw = sf.detect_circle_grid(img, T)
        assert raw.edges is not None and not raw.info["bias_corrected"]
        fixed = bias_correct(raw, T, cam)
        assert np.array_equal(fixed.ids, again.ids) and np.array_equal(fixed.points, again.points)
        assert fixed.info["bias_corrected"] and fixed.info["board_in_cam"] == again.info["board_in_cam"]
        assert np.abs(fixed.points - raw.points).max() > 0.01  # the correction is not nothing


def test_bias_correct_refuses_what_it_cannot_redo():
    rig = sf.load_rig(ROOT / "calibration" / "rigs" / "sample_rig.json")
    img = sf.read_image(SAMPLE / "left" / "0000.png")
    corrected = sf.detect_circle_grid(img, T, rig.left)
    with pytest.raises(sf.InputError, match="made without a camera"):
        bias_correct(corrected, T, rig.left)
    plain = sf.Detection(corrected.points, corrected.ids, corrected.image_size)  # no edges (e.g. from a file)
    with pytest.raises(sf.InputError, match="with its edges"):
        bias_correct(plain, T, rig.left)


def test_calibration_rounds_process_each_image_once(monkeypatch):
    monkeypatch.setenv("STEREO_FISHEYE_WORKERS", "1")  # counted in this process
    calls = []
    orig = circ.find_blobs

    def counting(grey, *a, **k):
        calls.append(grey.shape)
        return orig(grey, *a, **k)

    monkeypatch.setattr(circ, "find_blobs", counting)
    L = sorted((SAMPLE / "left").glob("*.png"))
    R = sorted((SAMPLE / "right").glob("*.png"))
    rc = sf.calibrate_rig(L, R, T, decentering=False, max_rms=None)
    first = len(calls)
    assert first >= len(L) + len(R)
    assert rc.rig.meta["calibration"]["redetect_rounds"] >= 1
    # one pass over the images (a second window only where the first does not label every circle)
    assert first <= 2 * (len(L) + len(R))
    # the same calibration detecting the images again in every round
    monkeypatch.setattr("stereo_fisheye.calibrate.views._redetect",
                        lambda raw, src, target, camera, detector: sf.detect_circle_grid(src, target, camera))
    calls.clear()
    again = sf.calibrate_rig(L, R, T, decentering=False, max_rms=None)
    assert len(calls) > first
    assert again.rms == pytest.approx(rc.rms, rel=1e-9)
    assert np.allclose(again.rig.left.params, rc.rig.left.params, rtol=1e-9, atol=1e-9)


def test_detection_over_the_cores_gives_what_one_process_gives(monkeypatch):
    """The first detection of a calibration runs in forked workers (one per core): same detections, in
    order, progress per view, and a worker's error reaches the caller as its own type."""
    from stereo_fisheye.calibrate import views

    L = sorted((SAMPLE / "left").glob("*.png"))
    R = sorted((SAMPLE / "right").glob("*.png"))
    imgs_l = [sf.read_image(p) for p in L]
    imgs_r = [sf.read_image(p) for p in R]
    out = {}
    for workers in ("1", "2"):
        monkeypatch.setenv("STEREO_FISHEYE_WORKERS", workers)
        seen = []

        def progress(it):
            for i in it:
                seen.append(i)
                yield i

        out[workers] = views._detect_pairs(imgs_l, imgs_r, imgs_l, imgs_r, T, None, None, progress)
        assert sorted(seen) == list(range(len(L)))
    for a, b in zip(out["1"][0] + out["1"][1], out["2"][0] + out["2"][1]):
        assert np.array_equal(a.ids, b.ids) and np.array_equal(a.points, b.points)
        assert a.edges is not None and np.array_equal(a.edges[0], b.edges[0])

    def boom(i):
        raise sf.InputError(f"view {i}: refused")

    monkeypatch.setenv("STEREO_FISHEYE_WORKERS", "2")
    with pytest.raises(sf.InputError, match="refused"):
        views._map_views(boom, 6)
    monkeypatch.setenv("STEREO_FISHEYE_WORKERS", "two")
    with pytest.raises(sf.InputError, match="STEREO_FISHEYE_WORKERS"):
        views.detection_workers()
