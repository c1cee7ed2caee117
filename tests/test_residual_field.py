"""The residual field of a calibration: noise shows no structure, a tangential swirl that a radial model
cannot represent is found as tangential structure (ground truth: synthetic detections)."""

from __future__ import annotations

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.synthetic import classic_camera, make_dataset

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.012)


def _dets(swirl_px: float, seed: int = 0):
    cam = classic_camera("equisolid", 185.0, (1280, 960))
    ds = make_dataset(cam, TARGET, 14, render=False, seed=seed, distance=(0.2, 0.55))
    rng = np.random.default_rng(seed)
    c = np.array([639.5, 479.5])
    out = []
    for i in range(len(ds.poses)):
        q, vis = ds.true_points(i)
        q = q[vis]
        d = q - c
        r = np.linalg.norm(d, axis=1, keepdims=True)
        tang = np.stack([d[:, 1], -d[:, 0]], 1) / np.maximum(r, 1e-9)
        # a swirl that changes sign with the radius (a rotation, proportional to r, the poses would absorb)
        q = q + swirl_px * tang * np.sin(2 * np.pi * r / 600.0) + rng.normal(0, 0.1, q.shape)
        out.append(sf.Detection(q, np.flatnonzero(vis), cam.image_size))
    return out


def test_noise_alone_shows_no_structure():
    cal = sf.calibrate_camera(_dets(0.0), TARGET, decentering=False)
    f = cal.residual_field()
    assert f.dof == 2 * len(f.n) and f.n.min() >= 10
    assert f.p_value > 1e-4  # p is uniform under no structure: below 1e-4 once in 10,000 seeds
    assert f.sigma == pytest.approx(0.1, rel=0.15)
    assert cal.camera.meta["calibration"]["residual_field"]["structured"] is False


def test_a_tangential_swirl_is_found_as_tangential_structure():
    cal = sf.calibrate_camera(_dets(0.3), TARGET, decentering=False)
    f = cal.residual_field()
    s = f.summary()
    assert f.structured  # p below 1e-3 (the same data without the swirl: p ~ 0.99)
    # what the fit could not absorb is tangential, as injected; the radial part is noise
    assert s["tangential_rms_px"] > 0.02 and s["tangential_rms_px"] > 2 * s["radial_rms_px"]
    assert "show structure" in f.line(cal.camera.model)
    png = f.png()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10000
