"""Known answers for the extra registry entries: kannala_brandt_decentered and pinhole_brown."""

from __future__ import annotations

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.models.registry import get_model
from stereo_fisheye.synthetic.render import Decentering, classic_camera


def _rays(rng, theta_max, n=500):
    th = rng.uniform(0, theta_max, n)
    ph = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)


@pytest.mark.parametrize("n_terms", [1, 2, 3, 4, 5])
def test_decentered_variants_round_trip_and_jacobians(n_terms):
    m = get_model("kannala_brandt_decentered", n_params=n_terms + 6)
    assert m.param_names == tuple(f"k{i + 1}" for i in range(n_terms)) + ("p1", "p2", "mu", "mv", "u0", "v0")
    p = np.array([1.0, -0.02, 0.002, -0.0002, 1e-5][:n_terms] + [3e-4, -2e-4, 300.0, 302.0, 640.3, 480.9])
    rng = np.random.default_rng(n_terms)
    v = _rays(rng, min(m.theta_limit(p), np.pi) * 0.98)
    q, valid = m.project(v * rng.uniform(0.2, 5, (len(v), 1)), p)
    assert valid.all()
    v2, ok = m.unproject(q, p)
    assert ok.all() and np.max(np.abs(v2 - v)) < 1e-9
    q0, Jp, Jk, _ = m.project_jacobians(v, p)
    h = 1e-7
    for j in range(len(p)):
        dp = np.zeros(len(p))
        dp[j] = h * max(1.0, abs(p[j]))
        num = (m.project(v, p + dp)[0] - m.project(v, p - dp)[0]) / (2 * dp[j])
        assert np.allclose(Jk[:, :, j], num, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(num).max())), m.param_names[j]


def test_decentered_without_decentring_is_kannala_brandt():
    kb = sf.CameraModel("kannala_brandt", [1.0, -0.03, 0.001, 300, 300, 640, 480], (1280, 960))
    dec = sf.CameraModel("kannala_brandt_decentered", [1.0, -0.03, 0.001, 0.0, 0.0, 300, 300, 640, 480], (1280, 960))
    assert dec.n_terms == 3
    v = _rays(np.random.default_rng(0), np.radians(100))
    assert np.max(np.abs(kb.project(v) - dec.project(v))) < 1e-12
    assert dec.focal_pixels() == pytest.approx(kb.focal_pixels())


def test_decentered_contains_the_renderers_decentring_exactly():
    """synthetic.Decentering(p1, p2) on a classic camera = our model with p_i / k1 on its polynomial fit."""
    cam = classic_camera("equidistant", 200.0)
    d = Decentering(p1=4e-4, p2=-3e-4)
    f, mu, mv, u0, v0 = cam.params
    # equidistant r = f theta is kannala_brandt with k1 = f exactly
    dec = sf.CameraModel("kannala_brandt_decentered", [f, d.p1 / f, d.p2 / f, mu, mv, u0, v0], cam.image_size)
    v = _rays(np.random.default_rng(1), np.radians(99))
    want = d.apply(cam, cam.project(v))
    assert np.max(np.abs(dec.project(v) - want)) < 1e-9


def test_decentered_valid_range_shrinks_with_large_decentring():
    m = get_model("kannala_brandt_decentered")
    p = m.example_params()
    p_big = p.copy()
    p_big[5], p_big[6] = 0.05, 0.0
    assert m.theta_limit(p_big) < m.theta_limit(p)
    th = m.theta_limit(p_big) + 0.05
    q, valid = m.project(np.array([[np.sin(th), 0, np.cos(th)]]), p_big)
    assert not valid[0] and np.all(np.isnan(q))


def test_pinhole_brown_without_distortion_is_perspective():
    ph = sf.CameraModel("pinhole_brown", [1.0, 0, 0, 0, 0, 0, 400, 401, 640, 480], (1280, 960))
    pe = sf.CameraModel("perspective", [1.0, 400, 401, 640, 480], (1280, 960))
    v = _rays(np.random.default_rng(2), np.radians(80))
    assert np.max(np.abs(ph.project(v) - pe.project(v))) < 1e-9
    assert ph.focal_pixels() == pytest.approx((400.0, 401.0))


def test_pinhole_brown_equals_opencv_with_p1_p2_swapped():
    cv2 = pytest.importorskip("cv2")
    f, k1, k2, k3, p1, p2 = 1.0, -0.21, 0.05, -0.004, 4e-4, -7e-4
    mu, mv, u0, v0 = 500.0, 498.0, 641.0, 477.0
    cam = sf.CameraModel("pinhole_brown", [f, k1, k2, k3, p1, p2, mu, mv, u0, v0], (1280, 960))
    v = _rays(np.random.default_rng(3), np.radians(50))
    K = np.array([[mu * f, 0, u0], [0, mv * f, v0], [0, 0, 1.0]])
    # OpenCV's (k1, k2, p1, p2, k3) with p1 <-> p2 relative to the paper's eq 3
    theirs, _ = cv2.projectPoints(v.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.array([k1, k2, p2, p1, k3]))
    assert np.max(np.abs(cam.project(v) - theirs.reshape(-1, 2))) < 1e-9


def test_pinhole_brown_cannot_see_90_degrees():
    cam = sf.CameraModel("pinhole_brown", get_model("pinhole_brown").example_params(), (1280, 960))
    assert cam.theta_max < np.pi / 2
    q = cam.project([[1.0, 0.0, 0.0], [1.0, 0.0, -0.2], [0.0, 0.0, 1.0]])
    assert np.all(np.isnan(q[:2])) and np.all(np.isfinite(q[2]))


def test_pinhole_brown_bad_parameters():
    with pytest.raises(sf.ModelError, match="focal length f must be > 0"):
        sf.CameraModel("pinhole_brown", [0.0, 0, 0, 0, 0, 0, 400, 400, 640, 480], (1280, 960))
    with pytest.raises(sf.ModelError, match="mu, mv must be > 0"):
        sf.CameraModel("pinhole_brown", [1.0, 0, 0, 0, 0, 0, -400, 400, 640, 480], (1280, 960))
    with pytest.raises(sf.ModelError, match="takes 10 parameters"):
        sf.CameraModel("pinhole_brown", [1.0, 400, 400, 640, 480], (1280, 960))
    with pytest.raises(sf.ModelError, match="not finite"):
        sf.CameraModel("pinhole_brown", [1.0, np.nan, 0, 0, 0, 0, 400, 400, 640, 480], (1280, 960))


def test_decentered_bad_parameter_count():
    with pytest.raises(sf.ModelError, match="one of"):
        sf.CameraModel("kannala_brandt_decentered", [1.0, 0.0, 300, 300, 640, 480], (1280, 960))


def test_pinhole_brown_strong_barrel_distortion_limits_the_range():
    # g = 1 - 0.3 r^2: d(r g)/dr = 1 - 0.9 r^2 vanishes at r = 1.054 (46.5 degrees)
    m = get_model("pinhole_brown")
    p = np.array([1.0, -0.3, 0, 0, 0, 0, 400, 400, 640, 480])
    assert np.degrees(m.theta_limit(p)) == pytest.approx(np.degrees(np.arctan(np.sqrt(1 / 0.9))), abs=0.05)
    # pixels beyond the image of the turning point unproject to NaN, never to the wrong root
    r_turn = 400 * np.sqrt(1 / 0.9) * (1 - 0.3 / 0.9)
    v, ok = m.unproject(np.array([[640 + 0.99 * r_turn, 480.0], [640 + 1.02 * r_turn, 480.0]]), p)
    assert ok[0] and not ok[1] and np.all(np.isnan(v[1]))
