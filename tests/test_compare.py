"""compare_cameras: projection difference over the image, fitted rotation, uncertainty consistency."""

from __future__ import annotations

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.compare import _difference_jacobians, _fit_rotation
from stereo_fisheye.geometry.so3 import rodrigues

SIZE = (640, 400)


@pytest.fixture(scope="module")
def cam():
    return sf.CameraModel("kannala_brandt", [1.0, -0.03, 0.002, -0.0002, 0.00001, 210.0, 211.0, 319.6, 199.2], SIZE)


def test_identical_cameras_differ_by_nothing(cam):
    c = sf.compare_cameras(cam, cam)
    assert c.max < 1e-9 and c.rotation_deg < 1e-9
    assert c.difference.shape == (c.v.size, c.u.size)
    assert c.within_uncertainty() is None  # no covariances


def test_principal_point_shift_without_and_with_rotation(cam):
    b = cam.with_params(cam.params + np.r_[0, 0, 0, 0, 0, 0, 0, 0.5, 0])
    c = sf.compare_cameras(cam, b, fit_rotation=False)
    assert c.max == pytest.approx(0.5, abs=1e-9) and c.median == pytest.approx(0.5, abs=1e-9)
    assert not c.fit_rotation and c.rotation_deg == 0
    # a small rotation of the frame takes up most of a principal-point shift
    c2 = sf.compare_cameras(cam, b)
    assert c2.rms < 0.5 * c.rms and c2.rotation_deg > 0.05


def test_rotation_fit_recovers_a_known_rotation(cam):
    R0 = rodrigues(np.radians([0.3, -0.5, 0.2]))
    rng = np.random.default_rng(0)
    q = rng.uniform([0, 0], SIZE, (300, 2))
    rays = cam.unproject(q)
    qb = cam.project(rays @ R0.T)  # B sees the ray R0 v where A saw v
    R = _fit_rotation(cam, rays, qb)
    assert np.abs(R - R0).max() < 1e-9


def test_theta_limit_and_step(cam):
    c = sf.compare_cameras(cam, cam, theta_max_deg=40, step_px=10)
    assert c.theta_max_deg == pytest.approx(40)
    assert c.u[1] - c.u[0] == 10
    full = sf.compare_cameras(cam, cam, step_px=10)
    assert c.n < full.n


def test_default_angle_is_the_observed_one(cam):
    a = cam.with_params(cam.params, meta={"calibration": {"theta_max_observed_deg": 55.0}})
    b = cam.with_params(cam.params, meta={"calibration": {"theta_max_observed_deg": 62.0}})
    assert sf.compare_cameras(a, b).theta_max_deg == pytest.approx(55.0)
    assert sf.compare_cameras(a, cam).theta_max_deg > 90  # one camera does not say: the valid range
    assert sf.compare_cameras(a, b, theta_max_deg=30).theta_max_deg == pytest.approx(30.0)


def _with_cov(cam, cov):
    return cam.with_params(cam.params, covariance=cov)


def test_uncertainty_consistency_is_calibrated(cam):
    """Parameter differences drawn from the two stated covariances give chi-square(2) differences
    (mean 2, 95 % within the bound); differences three times larger do not pass."""
    P = cam.params.size
    rng = np.random.default_rng(5)
    A = rng.normal(size=(P, P))
    S = A @ A.T
    scale = np.r_[1e-3, 3e-4, 1e-4, 2e-5, 5e-6, 0.0, 0.05, 0.08, 0.08]  # mu is the gauge: fixed
    cov = S * np.outer(scale, scale) / P
    a = _with_cov(cam, cov)
    L = np.linalg.cholesky(2 * cov + 1e-30 * np.eye(P))
    means, fracs, big = [], [], []
    for _ in range(40):
        delta = L @ rng.normal(size=P)
        delta[5] = 0.0
        b = _with_cov(cam.with_params(cam.params + delta), cov)
        c = sf.compare_cameras(a, b, fit_rotation=False, step_px=20, theta_max_deg=80)
        means.append(c.consistency["mean_chi2"])
        fracs.append(c.consistency["frac_within_95"])
        b3 = _with_cov(cam.with_params(cam.params + 3 * delta), cov)
        big.append(sf.compare_cameras(a, b3, fit_rotation=False, step_px=20, theta_max_deg=80).within_uncertainty())
    assert 1.5 < np.mean(means) < 2.5
    assert 0.9 < np.mean(fracs) < 0.99
    assert np.mean(big) < 0.5
    assert c.sigma is not None and np.nanmedian(c.sigma) == pytest.approx(c.consistency["median_sigma_px"])



def _signed_difference(a, b, q, fit_rotation):
    """``B(R A^-1(q)) - q`` with R refitted for these parameters (the function compare propagates)."""
    rays = a.unproject(q)
    R = _fit_rotation(b, rays, q) if fit_rotation else np.eye(3)
    return b.project(rays @ R.T) - q


@pytest.mark.parametrize("fit_rotation", [False, True])
def test_difference_jacobians_match_finite_differences(cam, fit_rotation):
    """The propagated Jacobians are those of the whole unproject-with-A, fit-rotation,
    project-with-B function, the rotation's dependence on both parameter sets included."""
    rng = np.random.default_rng(2)
    b = cam.with_params(cam.params + np.r_[0, 2e-6, -1e-6, 0, 0, 0, 1e-4, 2e-4, -1e-4])  # residuals ~1e-4 px
    q = rng.uniform([20, 20], np.subtract(SIZE, 20), (60, 2))
    rays = cam.unproject(q)
    R = _fit_rotation(b, rays, q) if fit_rotation else np.eye(3)
    Ga, Gb = _difference_jacobians(cam, b, rays, R, np.ones(len(q), bool), fit_rotation)
    steps = np.r_[1e-6, 1e-6, 1e-7, 1e-8, 1e-9, 1e-4, 1e-4, 1e-4, 1e-4]
    for which, G in (("a", Ga), ("b", Gb)):
        for k in (0, 1, 2, 6, 7, 8):
            dp = np.zeros(cam.params.size)
            dp[k] = steps[k]
            pa, pb = (cam.params, b.params)
            if which == "a":
                up = _signed_difference(cam.with_params(pa + dp), b, q, fit_rotation)
                dn = _signed_difference(cam.with_params(pa - dp), b, q, fit_rotation)
            else:
                up = _signed_difference(cam, b.with_params(pb + dp), q, fit_rotation)
                dn = _signed_difference(cam, b.with_params(pb - dp), q, fit_rotation)
            num = (up - dn) / (2 * steps[k])
            scale = np.abs(num).max()
            assert np.abs(G[:, :, k] - num).max() < 2e-4 * scale + 1e-9, (which, k)
    if fit_rotation:  # a principal-point move is mostly a rotation: little of it is left
        assert np.abs(Gb[:, :, 7]).max() < 0.5


def test_uncertainty_consistency_with_and_without_the_fitted_rotation(cam):
    """Two cameras drawn from known Gaussians around one true camera: the observed differences
    are as large as predicted (mean chi-square 2, 95 % inside the bound) whether or not the
    rotation is fitted.  The covariance is dominated by the principal point, which the fitted
    rotation mostly absorbs: a prediction that ignores the fit expects far too much."""
    P = cam.params.size
    rng = np.random.default_rng(1)
    A = rng.normal(size=(P, P))
    scale = np.r_[0.0, 3e-4, 1e-4, 2e-5, 5e-6, 0.05, 0.05, 0.3, 0.3]
    cov_a = A @ A.T * np.outer(scale, scale) / P
    B = rng.normal(size=(P, P))
    cov_b = 2.0 * B @ B.T * np.outer(scale, scale) / P  # the two need not be alike
    roots = []
    for cov in (cov_a, cov_b):
        w, V = np.linalg.eigh(cov)
        roots.append(V * np.sqrt(np.clip(w, 0, None)))
    stats = {}
    for fit in (False, True):
        means, fracs, sig, big = [], [], [], []
        for _ in range(100):
            pa = cam.params + roots[0] @ rng.normal(size=P)
            db = roots[1] @ rng.normal(size=P)
            a = cam.with_params(pa, covariance=cov_a)
            c = sf.compare_cameras(a, cam.with_params(cam.params + db, covariance=cov_b),
                                   fit_rotation=fit, step_px=32, theta_max_deg=80)
            means.append(c.consistency["mean_chi2"])
            fracs.append(c.consistency["frac_within_95"])
            sig.append(c.consistency["median_sigma_px"])
            if len(big) < 20:  # the difference of parameter vectors five times too far apart
                b5 = cam.with_params(pa + 5 * (cam.params + db - pa), covariance=cov_b)
                big.append(sf.compare_cameras(a, b5, fit_rotation=fit, step_px=32,
                                              theta_max_deg=80).within_uncertainty())
        stats[fit] = (np.mean(means), np.mean(fracs), np.median(sig), np.mean(big))
    for fit, (mean_chi2, frac, _, big) in stats.items():
        assert 1.6 < mean_chi2 < 2.4, (fit, mean_chi2)  # 100 draws: about +-0.2
        assert 0.92 < frac < 0.98, (fit, frac)
        assert big < 0.2, (fit, big)
    assert stats[True][2] < 0.3 * stats[False][2]  # the rotation takes up most of the expected difference


def test_figure_png(cam):
    cov = np.diag(np.r_[1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 0, 0.01, 0.01, 0.01])
    b = cam.with_params(cam.params + np.r_[0, 0, 0, 0, 0, 0, 0.3, 0, 0], covariance=cov)
    c = sf.compare_cameras(_with_cov(cam, cov), b)
    png = c.png("test")
    assert png[:4] == b"\x89PNG" and len(png) > 5000
    s = c.summary()
    assert set(s) >= {"rms_px", "p95_px", "max_px", "consistency", "rotation_deg"}


def test_other_models_compare(cam):
    from stereo_fisheye.synthetic.render import classic_camera

    eq = classic_camera("equisolid", 190.0, SIZE)
    c = sf.compare_cameras(eq, cam, fit_rotation=False)
    assert c.max > 1 and np.isfinite(c.rms)


def test_rays_the_other_model_cannot_project_are_counted(cam):
    """A 190 degree lens against a perspective model (nothing at or beyond 90 degrees): those rays are
    counted, not silently dropped; the statistics are over the rest."""
    from stereo_fisheye.synthetic.render import classic_camera

    wide = classic_camera("equisolid", 190.0, SIZE)
    pin = sf.CameraModel("perspective", [1.0, 150.0, 150.0, 399.5, 299.5], SIZE)
    c = sf.compare_cameras(wide, pin, fit_rotation=False, theta_max_deg=95.0)
    uu, vv = np.meshgrid(c.u, c.v)
    rays, ok = wide.unproject_valid(np.stack([uu.ravel(), vv.ravel()], -1))
    th = np.degrees(np.arccos(np.clip(rays[:, 2], -1, 1)))
    beyond = ok & (th <= 95.0) & (th >= 90.0)
    assert beyond.sum() > 0 and c.n_unprojectable == int(beyond.sum())
    assert c.n == int((ok & (th < 90.0)).sum()) and c.summary()["n_unprojectable"] == c.n_unprojectable
    assert c.theta_max_deg < 90.0  # the statistics: over the field both cover
    assert sf.compare_cameras(cam, cam).n_unprojectable == 0


def test_bad_input(cam):
    other = sf.CameraModel("equidistant", [1.0, 200.0, 200.0, 399.5, 299.5], (800, 600))
    with pytest.raises(sf.InputError, match="image sizes"):
        sf.compare_cameras(cam, other)
    with pytest.raises(sf.InputError, match="CameraModel"):
        sf.compare_cameras(cam, "b.json")
    with pytest.raises(sf.InputError, match="step_px"):
        sf.compare_cameras(cam, cam, step_px=0)
    with pytest.raises(sf.InputError, match="theta_max_deg"):
        sf.compare_cameras(cam, cam, theta_max_deg=-3)
    tiny = sf.CameraModel("equidistant", [1.0, 200.0, 200.0, 5000.0, 5000.0], SIZE, fov=10)
    with pytest.raises(sf.InputError, match="no grid point"):
        sf.compare_cameras(tiny, tiny)
