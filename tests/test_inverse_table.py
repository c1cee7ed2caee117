"""The tabulated inverse of r(theta) (many pixels at once) agrees with the safeguarded Newton solve.

Known answers: theta from r(theta) of random angles must come back to 1e-12 rad, including a
polynomial whose derivative vanishes at the end of its monotonic range (the table's flat end, where
the two Newton steps alone cannot converge and the fallback must take over), and NaN beyond it.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.models.base import _bracketed_newton, inverse_table, tabulated_newton
from stereo_fisheye.models.radial import TABLE_MIN_POINTS

LENSES = {
    "gentle": [1.0, -0.02, 0.001, -1e-4, 1e-6],
    "flat end": [1.0, -0.1, 0.0, 0.0, 0.0],  # r' = 1 - 0.3 t^2 = 0 at t = 1.826 (the limit)
    "strong": [0.9, 0.05, -0.01, 0.001, -5e-5],
}


def _camera(name):
    """The 1280 x 960 camera of lens ``name``, its model, parameters and theta limit."""
    cam = sf.CameraModel("kannala_brandt", LENSES[name] + [300.0, 300.0, 640.0, 480.0], image_size=(1280, 960))
    return cam, cam.lens, cam.params, cam.lens.theta_limit(cam.params)


@pytest.mark.parametrize("name", LENSES)
def test_theta_comes_back_from_its_radius(name):
    cam, lens, p, tmax = _camera(name)
    rng = np.random.default_rng(1)
    theta = np.concatenate([rng.uniform(0, tmax, 50_000), tmax * (1 - np.logspace(-12, -1, 200)), [0.0, tmax]])
    r = lens.radius(theta, p)
    back = lens.inverse_radius(r, p)
    assert theta.size >= TABLE_MIN_POINTS  # the tabulated path
    # where r' is tiny (the flat end) theta is ill-determined by r: compare in r, and in theta elsewhere
    assert np.abs(lens.radius(back, p) - r).max() < 1e-13
    steep = lens.radius_derivative(theta, p) > 1e-3
    assert np.abs(back - theta)[steep].max() < 1e-12
    beyond = lens.inverse_radius(np.full(TABLE_MIN_POINTS, lens.radius(np.array(tmax), p) * 1.001), p)
    assert np.isnan(beyond).all()


def test_table_and_bracketed_newton_agree_with_nan_and_negative_input():
    cam = sf.CameraModel("kannala_brandt", LENSES["flat end"] + [300.0, 300.0, 640.0, 480.0], image_size=(1280, 960))
    k = cam.params[:5]
    tmax = cam.lens.theta_limit(cam.params)
    f = functools.partial(cam.lens._radial.r, k=k)
    df = functools.partial(cam.lens._radial.dr_dtheta, k=k)
    rmax = float(f(np.array(tmax)))
    y = np.concatenate([np.linspace(0, rmax, 20_001), [np.nan, -1.0, 1.5 * rmax, np.inf]])
    a = tabulated_newton(f, df, y, tmax, inverse_table(f, df, tmax))
    b = _bracketed_newton(f, df, y, tmax)
    assert np.array_equal(np.isnan(a), np.isnan(b)) and np.isnan(a[-4:]).all()
    ok = np.isfinite(a)
    assert np.abs(f(a[ok]) - y[ok]).max() < 1e-13 and np.abs(f(b[ok]) - y[ok]).max() < 1e-13


def test_many_pixels_unproject_as_few_do():
    cam = sf.CameraModel("kannala_brandt", LENSES["strong"] + [300.0, 300.0, 640.0, 480.0], image_size=(1280, 960))
    q = np.random.default_rng(2).uniform([0, 0], [1280, 960], (3 * TABLE_MIN_POINTS, 2))
    many = cam.unproject(q, nan_ok=True)
    few = np.concatenate([cam.unproject(q[i:i + 100], nan_ok=True) for i in range(0, len(q), 100)])
    both = np.isfinite(many[:, 0])
    assert np.array_equal(both, np.isfinite(few[:, 0]))
    assert np.abs(many[both] - few[both]).max() < 1e-12


@pytest.mark.parametrize("name", LENSES)
def test_ray_table_gives_the_rays_of_the_solve(name):
    # many pixels unproject through a table of sin and cos of theta against r (no solve, no
    # trigonometry); the rays must be those of the solved theta to 1e-13 wherever theta is well
    # determined by r, the same pixels must be valid, and the cells near a flat end of r(theta)
    # (theta ~ sqrt there, no cubic holds it) must be left to the solve
    from stereo_fisheye.models.base import RAY_TABLE_TOL

    cam, lens, p, tmax = _camera(name)
    rng = np.random.default_rng(3)
    theta = np.concatenate([rng.uniform(0, tmax * 1.02, 60_000), [0.0, 1e-9, tmax]])
    rd = lens.radius(np.minimum(theta, tmax), p) * np.where(theta > tmax, 1.01, 1.0)
    phi = rng.uniform(0, 2 * np.pi, rd.size)
    q = np.stack([640 + 300 * rd * np.cos(phi), 480 + 300 * rd * np.sin(phi)], 1)
    v, valid = lens.unproject(q, p)
    assert rd.size >= TABLE_MIN_POINTS
    th = lens.inverse_radius(rd, p)
    ref = np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)], 1)
    assert np.array_equal(valid, np.isfinite(th)) and (~valid).sum() > 0
    # theta from r is good to 1e-13 / r' (the solve's own tolerance is in r): compare rays where r'
    # is not small, and everywhere in r
    steep = valid & (lens.radius_derivative(np.nan_to_num(th), p) > 0.1)
    assert np.abs(v - ref)[steep].max() < 2 * RAY_TABLE_TOL
    back = lens.radius(np.arctan2(np.hypot(v[valid, 0], v[valid, 1]), v[valid, 2]), p)
    assert np.abs(back - rd[valid]).max() < 1e-12
    assert np.allclose(np.linalg.norm(v[valid], axis=1), 1.0, atol=1e-12)
    good = lens._ray_table(p[:5], p)[3]
    assert good[:len(good) // 2].all()  # the steep half of the range is served by the table
    if name == "flat end":
        assert not good[-1]  # r' = 0 at the limit: the solve answers there
