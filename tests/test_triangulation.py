"""Triangulation: exact on truth, optimal under noise, honest covariance, explicit failures."""

from __future__ import annotations

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.geometry.so3 import rodrigues
from stereo_fisheye.measure.solve import TriangulationStatus
from stereo_fisheye.measure.triangulate import Triangulation
from stereo_fisheye.synthetic.render import make_dataset, make_rig

triangulate = sf.triangulate
Status = TriangulationStatus


@pytest.fixture(scope="module")
def rig():
    return make_rig("equisolid", 185, seed=3)


def _scene(rig, n=2000, seed=0, rmin=0.3, rmax=2.0):
    """Random points in view of both cameras, many beyond 90 degrees off either axis."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(4 * n, 3))
    X /= np.linalg.norm(X, axis=1)[:, None]
    X *= rng.uniform(rmin, rmax, (4 * n, 1))
    ql, vl = rig.left.project_valid(X, nan_ok=True)
    qr, vr = rig.right.project_valid(rig.to_right(X), nan_ok=True)
    Xr = rig.to_right(X)
    th_l = np.arctan2(np.hypot(X[:, 0], X[:, 1]), X[:, 2])
    th_r = np.arctan2(np.hypot(Xr[:, 0], Xr[:, 1]), Xr[:, 2])
    margin = np.radians(0.5)  # so that pixel noise keeps the points inside the image circle
    inside = (th_l < rig.left.theta_max - margin) & (th_r < rig.right.theta_max - margin)
    m = np.flatnonzero(vl & vr & inside)[:n]
    assert m.size == n
    return X[m], ql[m], qr[m]


def _cost(rig, X, ql, qr):
    rl = rig.left.project(X, nan_ok=True) - ql
    rr = rig.right.project(rig.to_right(X), nan_ok=True) - qr
    return np.sum(rl**2, axis=1) + np.sum(rr**2, axis=1)


@pytest.mark.parametrize("method", ["midpoint", "optimal"])
def test_exact_on_truth_including_beyond_90_degrees(rig, method):
    X, ql, qr = _scene(rig)
    theta_l = np.degrees(np.arctan2(np.hypot(X[:, 0], X[:, 1]), X[:, 2]))
    assert np.sum(theta_l > 90) > 20  # the scene really has points behind the image plane
    Y = triangulate(rig, ql, qr, method=method)
    assert Y.shape == X.shape
    np.testing.assert_allclose(Y, X, atol=1e-9)


def test_kannala_brandt_rig(rig):
    # a kannala_brandt rig (the calibrated model) fitted to nothing in particular: still exact on truth
    kb = sf.CameraModel("kannala_brandt", [1.0, -0.03, 0.002, 0.0, 0.0, 320.0, 321.0, 640.0, 478.0], (1280, 960),
                        fov=185)
    kbr = sf.CameraModel("kannala_brandt", [1.0, -0.028, 0.0015, 0.0, 0.0, 318.0, 318.5, 642.0, 481.0], (1280, 960),
                         fov=185)
    r2 = sf.StereoRig(kb, kbr, rig.R, rig.t)
    X, ql, qr = _scene(r2, n=300, seed=5)
    for method in ("midpoint", "optimal"):
        np.testing.assert_allclose(triangulate(r2, ql, qr, method=method), X, atol=1e-8)


def test_single_point_shape(rig):
    X = np.array([0.1, 0.05, 0.7])
    Y = triangulate(rig, rig.left.project(X[None])[0], rig.right.project(rig.to_right(X[None]))[0])
    assert Y.shape == (3,)
    np.testing.assert_allclose(Y, X, atol=1e-10)


def test_optimal_minimises_reprojection_error(rig):
    X, ql, qr = _scene(rig, n=500, seed=1)
    rng = np.random.default_rng(2)
    ql = ql + rng.normal(0, 0.5, ql.shape)
    qr = qr + rng.normal(0, 0.5, qr.shape)
    Xo = triangulate(rig, ql, qr, method="optimal", tol=1e-4)
    Xm = triangulate(rig, ql, qr, method="midpoint")
    ok = np.isfinite(Xo).all(1)
    assert ok.sum() >= 495 and np.array_equal(ok, np.isfinite(Xm).all(1))  # a noisy pixel may leave the image circle
    Xo, Xm, ql, qr = Xo[ok], Xm[ok], ql[ok], qr[ok]
    co = _cost(rig, Xo, ql, qr)
    assert np.all(co <= _cost(rig, Xm, ql, qr) + 1e-12)
    # a stationary point: a Gauss-Newton step built from finite-difference Jacobians (no analytic
    # derivative involved) would move the reprojection by less than 1e-3 px
    def resid(Y):
        return np.concatenate([rig.left.project(Y) - ql, rig.right.project(rig.to_right(Y)) - qr], axis=1)

    r0 = resid(Xo)
    h = 1e-6 * np.linalg.norm(Xo, axis=1, keepdims=True)
    J = np.stack([(resid(Xo + h * e) - resid(Xo - h * e)) / (2 * h) for e in np.eye(3)], axis=2)  # (n, 4, 3)
    step = -np.linalg.solve(np.swapaxes(J, 1, 2) @ J, np.einsum("nki,nk->ni", J, r0)[:, :, None])[:, :, 0]
    moved = np.linalg.norm(np.einsum("nki,ni->nk", J, step), axis=1)
    assert moved.max() < 1e-3, moved.max()


@pytest.mark.parametrize("kind,fov", [("equisolid", 185), ("stereographic", 160), ("equidistant", 200)])
def test_converged_to_within_tol(kind, fov):
    """Points accepted after the first step (by the second-order bound) or later are within ``tol``
    px of the fully converged optimum, at any noise level, near and far."""
    r = make_rig(kind, fov, seed=2)
    X, ql, qr = _scene(r, n=3000, seed=15, rmin=0.2, rmax=20.0)
    rng = np.random.default_rng(16)
    for noise in (0.01, 0.3, 2.0):
        a, b = ql + rng.normal(0, noise, ql.shape), qr + rng.normal(0, noise, qr.shape)
        for tol in (1e-3, 1e-4):
            Y = triangulate(r, a, b, tol=tol)
            Z = triangulate(r, a, b, tol=1e-10, max_iter=60)
            ok = np.isfinite(Y).all(1) & np.isfinite(Z).all(1)
            # 2 px of noise on points up to 20 m away turns some rays round (flagged BEHIND)
            assert ok.mean() > (0.99 if noise < 1 else 0.8)
            dl = np.linalg.norm(r.left.project(Y[ok]) - r.left.project(Z[ok]), axis=1)
            dr = np.linalg.norm(r.right.project(r.to_right(Y[ok])) - r.right.project(r.to_right(Z[ok])), axis=1)
            assert np.sqrt(dl**2 + dr**2).max() <= tol, (noise, tol)
    # too few iterations allowed: the points still moving are flagged, not returned half-way
    tr = triangulate(r, a, b, max_iter=2, tol=1e-8, full_output=True)
    nc = tr.status == Status.NOT_CONVERGED
    assert nc.sum() > 10 and np.isnan(tr.points[nc]).all()


def test_full_output_fields(rig):
    X, ql, qr = _scene(rig, n=200, seed=4)
    tr = triangulate(rig, ql, qr, full_output=True)
    assert isinstance(tr, Triangulation)
    assert tr.valid.all() and tr.status_counts() == {"OK": 200}
    assert np.nanmax(tr.reprojection_error) < 1e-8
    # parallax against the angle between the true rays
    c = rig.right_center_in_left
    a, b = X, X - c
    ang = np.arccos(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1))
    np.testing.assert_allclose(tr.parallax, ang, atol=1e-8)


def test_parallel_rays_are_nan_with_flag(rig):
    # points at infinity: the same direction seen from both cameras
    d = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 0.9], [1.0, 0.0, 0.0]])
    ql = rig.left.project(d)
    qr = rig.right.project(d @ rig.R.T)
    tr = triangulate(rig, ql, qr, full_output=True)
    assert np.all(tr.status == Status.PARALLEL)
    assert np.all(np.isnan(tr.points))
    assert np.all(np.isnan(triangulate(rig, ql, qr, method="midpoint")))


def test_intersection_behind_the_cameras_is_nan_with_flag(rig):
    P = np.array([[0.0, 0.0, -1.0], [0.2, 0.1, -0.8]])  # behind the left camera
    v_left = -P  # the left ray points away from P (so the lines meet behind it)
    c = rig.right_center_in_left
    w = -(P - c)  # same for the right camera
    ql = rig.left.project(v_left)
    qr = rig.right.project(w @ rig.R.T)
    for method in ("midpoint", "optimal"):
        tr = triangulate(rig, ql, qr, method=method, full_output=True)
        assert np.all(tr.status == Status.BEHIND), tr.status
        assert np.all(np.isnan(tr.points))


def test_invalid_pixels_are_nan_with_flag(rig):
    X, ql, qr = _scene(rig, n=4, seed=6)
    ql[1] = np.nan
    qr[2] = [5.0, 5.0]  # the image corner: outside the image circle
    tr = triangulate(rig, ql, qr, full_output=True)
    assert list(tr.status) == [Status.OK, Status.INVALID_PIXEL, Status.INVALID_PIXEL, Status.OK]
    assert np.isnan(tr.points[1:3]).all() and np.isfinite(tr.points[[0, 3]]).all()


def test_pixel_covariance_is_honest_and_sigma_estimate(rig):
    X, ql, qr = _scene(rig, n=4000, seed=7)
    rng = np.random.default_rng(8)
    sigma = 0.3
    qln = ql + rng.normal(0, sigma, ql.shape)
    qrn = qr + rng.normal(0, sigma, qr.shape)
    for method in ("optimal", "midpoint"):
        Y, C = triangulate(rig, qln, qrn, method=method, return_covariance=True, pixel_sigma=sigma)
        ok = np.isfinite(Y).all(1)
        assert ok.mean() > 0.998  # a point right on the baseline may come out behind a camera: flagged
        e = Y[ok] - X[ok]
        C = C[ok]
        chi2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e)
        assert 2.85 < chi2.mean() < 3.15, (method, chi2.mean())  # chi-square with 3 dof
        assert 0.93 < np.mean(chi2 < 7.815) < 0.97  # its 95 % quantile
    tr = triangulate(rig, qln, qrn, full_output=True, return_covariance=True)
    assert tr.sigma_estimated and tr.sigma_dof == tr.valid.sum() > 3990
    assert abs(tr.pixel_sigma[0, 0] / sigma - 1) < 0.04
    # the estimated sigma gives the same covariance as the true one, up to the estimate's ratio
    _, C = triangulate(rig, qln, qrn, return_covariance=True, pixel_sigma=sigma)
    np.testing.assert_allclose(tr.covariance, C * (tr.pixel_sigma[0, 0] / sigma) ** 2, rtol=1e-6)
    assert np.isnan(tr.covariance[~tr.valid]).all()


def test_pixel_sigma_weights_the_two_images(rig):
    X, ql, qr = _scene(rig, n=300, seed=9)
    rng = np.random.default_rng(10)
    qrn = qr + rng.normal(0, 1.0, qr.shape)
    tr = triangulate(rig, ql, qrn, pixel_sigma=[1e-3, 1.0], full_output=True)
    # the nearly exact left image dominates: its residual is (almost) zero
    assert np.nanmax(tr.reprojection_error[:, 0]) < 1e-3 * np.nanmax(tr.reprojection_error[:, 1]) + 1e-9
    assert tr.pixel_sigma.shape == (300, 2) and tr.pixel_sigma[0, 0] == 1e-3


def _perturbed(rig, d):
    """The rig with its parameters moved by d = (left params, right params, w, t)."""
    pl, pr = len(rig.left.params), len(rig.right.params)
    L = rig.left.with_params(rig.left.params + d[:pl])
    Rc = rig.right.with_params(rig.right.params + d[pl : pl + pr])
    return sf.StereoRig(L, Rc, rodrigues(d[pl + pr : pl + pr + 3]) @ rig.R, rig.t + d[pl + pr + 3 :])


def test_calibration_sensitivity_matches_finite_differences(rig):
    X, ql, qr = _scene(rig, n=20, seed=11)
    P = len(rig.left.params) + len(rig.right.params) + 6
    tr = triangulate(rig, ql, qr, return_covariance=True, calibration_covariance=np.eye(P) * 1e-8, full_output=True)
    G = tr.calibration_jacobian
    assert G.shape == (20, 3, P) and len(tr.calibration_names) == P
    h = 1e-6
    for k in range(P):
        e = np.zeros(P)
        e[k] = h
        fd = (triangulate(_perturbed(rig, e), ql, qr, tol=1e-9) - triangulate(_perturbed(rig, -e), ql, qr, tol=1e-9)) / (2 * h)
        np.testing.assert_allclose(G[:, :, k], fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_calibration_covariance_is_honest(rig):
    """Draw calibration errors from a covariance, triangulate truth pixels with the wrong rig that
    carries that covariance: the errors follow the reported (pixel-free) covariance."""
    X, ql, qr = _scene(rig, n=50, seed=12, rmax=1.0)
    pl, pr = len(rig.left.params), len(rig.right.params)
    sd = np.concatenate([[1e-4, 0.0, 0.05, 0.1, 0.1], [1e-4, 0.0, 0.05, 0.1, 0.1], [2e-4] * 3, [2e-4] * 3])
    Sigma = np.diag(sd**2)
    rng = np.random.default_rng(13)
    chi2 = []
    for _ in range(40):
        d = rng.normal(0, 1, sd.size) * sd
        wrong = _perturbed(rig, d)
        wrong = sf.StereoRig(wrong.left.with_params(wrong.left.params, covariance=Sigma[:pl, :pl]),
                             wrong.right.with_params(wrong.right.params, covariance=Sigma[pl : pl + pr, pl : pl + pr]),
                             wrong.R, wrong.t, covariance=Sigma[pl + pr :, pl + pr :])
        tr = triangulate(wrong, ql, qr, return_covariance=True, pixel_sigma=1e-6, full_output=True)
        e = tr.points - X
        Cc = tr.covariance_calibration
        chi2.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(Cc + tr.covariance_pixel), e))
    chi2 = np.concatenate(chi2)
    assert 2.6 < chi2.mean() < 3.4, chi2.mean()


def test_joint_covariance_blocks(rig):
    X, ql, qr = _scene(rig, n=5, seed=14)
    cam = rig.left.with_params(rig.left.params, covariance=np.eye(len(rig.left.params)) * 1e-6)
    r2 = sf.StereoRig(cam, rig.right, rig.R, rig.t, covariance=np.eye(6) * 1e-8)
    tr = triangulate(r2, ql, qr, return_covariance=True, pixel_sigma=0.1, full_output=True)
    J = tr.joint_covariance([1, 3])
    assert J.shape == (6, 6)
    np.testing.assert_allclose(J[:3, :3], tr.covariance[1], rtol=1e-10, atol=1e-20)
    S1, S3 = tr.calibration_jacobian[1], tr.calibration_jacobian[3]
    np.testing.assert_allclose(J[:3, 3:], S1 @ tr.calibration_param_covariance @ S3.T, rtol=1e-10, atol=1e-20)
    np.testing.assert_allclose(J, J.T, atol=1e-20)
    assert tr.std().shape == (5, 3)
    plain = triangulate(rig, ql, qr, full_output=True)
    with pytest.raises(sf.InputError):
        plain.joint_covariance()
    with pytest.raises(sf.InputError):
        plain.std()


# -- the joint calibration covariance carried by the rig ------------------------------------------


def _random_joint(rig, seed=0, scale=1e-8):
    """A random positive definite joint covariance over rig.calibration_names (left mu fixed)."""
    rng = np.random.default_rng(seed)
    P = len(rig.calibration_names)
    A = rng.normal(size=(P, P))
    C = (A @ A.T + P * np.eye(P)) * scale
    k = rig.calibration_names.index("left.mu")
    C[k, :] = C[:, k] = 0.0
    return C


def _bare(rig):
    """The rig's geometry without any covariance."""
    return sf.StereoRig(rig.left.with_params(rig.left.params), rig.right.with_params(rig.right.params), rig.R, rig.t)


def test_rig_joint_covariance_fills_the_parts_and_triangulation_uses_it(rig):
    from stereo_fisheye.measure.triangulate import block_diagonal_covariance

    X, ql, qr = _scene(rig, n=6, seed=20)
    C = _random_joint(rig)
    r2 = sf.StereoRig(_bare(rig).left, _bare(rig).right, rig.R, rig.t, joint_covariance=C)
    pl, pr = len(rig.left.params), len(rig.right.params)
    # the parts are the diagonal blocks
    np.testing.assert_array_equal(r2.left.covariance, C[:pl, :pl])
    np.testing.assert_array_equal(r2.right.covariance, C[pl : pl + pr, pl : pl + pr])
    np.testing.assert_array_equal(r2.covariance, C[pl + pr :, pl + pr :])
    np.testing.assert_array_equal(r2.joint_covariance, C)
    assert r2.calibration_names[:pl] == [f"left.{n}" for n in rig.left.param_names]
    assert r2.calibration_names[-6:] == ["rig.w_x", "rig.w_y", "rig.w_z", "rig.t_x", "rig.t_y", "rig.t_z"]
    tr = triangulate(r2, ql, qr, return_covariance=True, pixel_sigma=0.1, full_output=True)
    assert tr.calibration_names == r2.calibration_names
    np.testing.assert_array_equal(tr.calibration_param_covariance, C)
    G = tr.calibration_jacobian
    np.testing.assert_allclose(tr.covariance_calibration, G @ C @ np.swapaxes(G, 1, 2), rtol=1e-10, atol=1e-22)
    # the cross-terms matter: the block-diagonal assembly gives other point covariances
    Bd = block_diagonal_covariance(r2)
    assert np.count_nonzero(Bd) < np.count_nonzero(C)
    tb = triangulate(r2, ql, qr, return_covariance=True, pixel_sigma=0.1, full_output=True, calibration_covariance=Bd)
    assert not np.allclose(tb.covariance_calibration, tr.covariance_calibration, rtol=1e-3)
    # an explicit calibration_covariance wins over the joint one
    E = np.eye(len(C)) * 1e-9
    te = triangulate(r2, ql, qr, return_covariance=True, pixel_sigma=0.1, full_output=True, calibration_covariance=E)
    np.testing.assert_array_equal(te.calibration_param_covariance, E)


def test_a_joint_covariance_that_no_longer_matches_the_cameras_is_dropped(rig):
    from stereo_fisheye.measure.triangulate import block_diagonal_covariance

    X, ql, qr = _scene(rig, n=4, seed=21)
    C = _random_joint(rig, seed=1)
    r2 = sf.StereoRig(_bare(rig).left, _bare(rig).right, rig.R, rig.t, joint_covariance=C)
    r2.covariance = np.eye(6) * 1e-8  # the rig transform's covariance replaced
    assert r2.joint_covariance is None and "joint_covariance" not in r2.to_dict()
    tr = triangulate(r2, ql, qr, return_covariance=True, pixel_sigma=0.1, full_output=True)
    np.testing.assert_array_equal(tr.calibration_param_covariance, block_diagonal_covariance(r2))
    # a camera replaced by one without covariance, or a covariance edited in place: dropped too
    r3 = sf.StereoRig(_bare(rig).left, _bare(rig).right, rig.R, rig.t, joint_covariance=C)
    assert r3.joint_covariance is not None
    r3.right = r3.right.with_params(r3.right.params)
    assert r3.joint_covariance is None
    r4 = sf.StereoRig(_bare(rig).left, _bare(rig).right, rig.R, rig.t, joint_covariance=C)
    r4.left.covariance[0, 0] *= 2
    assert r4.joint_covariance is None
    # the same numbers put back: it holds again; the setter drops it on purpose
    r4.left.covariance[0, 0] /= 2
    assert r4.joint_covariance is not None
    r4.joint_covariance = None
    assert r4.joint_covariance is None and r4.covariance is not None


def test_rig_joint_covariance_round_trip_and_old_files(rig, tmp_path):
    C = _random_joint(rig, seed=2)
    r2 = sf.StereoRig(_bare(rig).left, _bare(rig).right, rig.R, rig.t, joint_covariance=C)
    sf.save_rig(r2, tmp_path / "rig.json")
    back = sf.load_rig(tmp_path / "rig.json")
    np.testing.assert_array_equal(back.joint_covariance, r2.joint_covariance)  # exactly: JSON keeps every digit
    np.testing.assert_array_equal(back.left.covariance, r2.left.covariance)
    d = r2.to_dict()
    assert d["joint_covariance"]["names"] == r2.calibration_names
    # an old file (no joint covariance) still loads, and triangulates with the block-diagonal assembly
    old = dict(d)
    del old["joint_covariance"]
    r_old = sf.StereoRig.from_dict(old)
    assert r_old.joint_covariance is None and r_old.covariance is not None
    # malformed entries are file errors
    for bad, match in ((np.eye(3).tolist(), "names"), ({"names": ["a"], "matrix": C.tolist()}, "calibrated quantities"),
                       ({"names": d["joint_covariance"]["names"], "matrix": (2 * C).tolist()}, "differs"),
                       ({"names": 7, "matrix": C.tolist()}, "invalid rig")):
        with pytest.raises(sf.FileFormatError, match=match):
            sf.StereoRig.from_dict({**d, "joint_covariance": bad})


def test_rig_joint_covariance_bad_input(rig):
    b = _bare(rig)
    C = _random_joint(rig, seed=3)
    P = len(C)

    def make(J, left=b.left, cov=None):
        return sf.StereoRig(left, b.right, rig.R, rig.t, covariance=cov, joint_covariance=J)

    with pytest.raises(sf.InputError, match=rf"\({P}, {P}\)"):
        make(np.eye(6))
    with pytest.raises(sf.InputError, match="numbers"):
        make([["a"] * P] * P)
    nan = C.copy()
    nan[2, 3] = np.nan
    with pytest.raises(sf.InputError, match="finite"):
        make(nan)
    asym = C.copy()
    asym[2, 3] += 1e-9
    with pytest.raises(sf.InputError, match="symmetric"):
        make(asym)
    neg = C.copy()
    neg[0, 0] *= -1
    with pytest.raises(sf.InputError, match="non-negative diagonal"):
        make(neg)
    k = rig.calibration_names.index("left.mu")
    notpsd = C.copy()
    notpsd[0, 2] = notpsd[2, 0] = 1.5 * np.sqrt(C[0, 0] * C[2, 2])  # a correlation of 1.5
    with pytest.raises(sf.InputError, match="semi-definite"):
        make(notpsd)
    zero_row = C.copy()
    zero_row[k, 0] = zero_row[0, k] = 1e-10
    with pytest.raises(sf.InputError, match="zero variance"):
        make(zero_row)
    # parts given that are not the joint one's blocks
    with pytest.raises(sf.InputError, match="covariance \\(rig transform\\) differs"):
        make(C, cov=np.eye(6) * 1e-8)
    other = b.left.with_params(b.left.params, covariance=C[: len(b.left.params), : len(b.left.params)] * 1.01)
    with pytest.raises(sf.InputError, match="left.covariance differs"):
        make(C, left=other)
    with pytest.raises(sf.InputError, match="semi-definite|symmetric|finite"):
        r = make(C)
        r.joint_covariance = np.full((P, P), np.inf)


def _held_out(rig, n=24, seed=42):
    """Points 0.3-1.2 m from the left camera, in view of both (fixed, not the calibration boards)."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(20 * n, 3))
    X[:, 2] = np.abs(X[:, 2]) + 0.3
    X *= rng.uniform(0.3, 1.2, (len(X), 1)) / np.linalg.norm(X, axis=1)[:, None]
    ql, vl = rig.left.project_valid(X, nan_ok=True)
    qr, vr = rig.right.project_valid(rig.to_right(X), nan_ok=True)
    m = np.flatnonzero(vl & vr)[:n]
    assert m.size == n
    return X[m], ql[m], qr[m]


@pytest.mark.slow
def test_monte_carlo_calibration_error_follows_the_joint_covariance_not_the_block_diagonal():
    """Calibrate a rig from noisy projected points 30 times; triangulate the true pixels of fixed
    held-out points with each calibrated rig.  The errors are calibration error alone; their
    spread (points and, above all, distances between them) follows the joint covariance the rig
    carries, and not the block-diagonal one that drops the cross-terms."""
    from stereo_fisheye.measure.triangulate import block_diagonal_covariance

    target = sf.CircleGridTarget(7, 9, 0.04, 0.01)
    truth = make_rig("equisolid", 185.0, seed=0)
    ds = make_dataset(truth, target, 8, render=False, seed=5, distance=(0.2, 0.55), full=True)
    X, ql, qr = _held_out(truth)
    I, J = np.triu_indices(len(X), 1)
    d_true = np.linalg.norm(X[I] - X[J], axis=1)

    def dets(side, seed, noise=0.05):
        rng = np.random.default_rng(seed)
        out = []
        for i in range(len(ds.poses)):
            q, vis = ds.true_points(i, side)
            ids = np.flatnonzero(vis)
            out.append(sf.Detection(q[ids] + rng.normal(0, noise, (ids.size, 2)), ids, truth.left.image_size))
        return out

    chi2 = {"joint": [], "block": []}
    z = {"joint": [], "block": []}
    sd = {"joint": [], "block": []}
    errs = []
    for s in range(30):
        rc = sf.calibrate_rig(dets("left", 1000 + s), dets("right", 2000 + s), target)
        for kind in ("joint", "block"):
            C = None if kind == "joint" else block_diagonal_covariance(rc.rig)
            tr = triangulate(rc.rig, ql, qr, return_covariance=True, pixel_sigma=1e-9, full_output=True,
                             calibration_covariance=C)
            if kind == "joint":
                assert tr.calibration_param_covariance is rc.rig.joint_covariance
            e = tr.points - X
            chi2[kind].append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(tr.covariance_calibration), e))
            u = tr.points[I] - tr.points[J]
            d = np.linalg.norm(u, axis=1)
            g = np.einsum("ni,nip->np", u / d[:, None], tr.calibration_jacobian[I] - tr.calibration_jacobian[J])
            s_d = np.sqrt(np.einsum("np,pq,nq->n", g, tr.calibration_param_covariance, g))
            z[kind].append((d - d_true) / s_d)
            sd[kind].append(s_d)
        errs.append(d - d_true)
    rms = np.sqrt(np.mean(np.square(errs), axis=0))  # observed spread of each distance (m)
    fig = {}
    for kind in ("joint", "block"):
        zz = np.concatenate(z[kind])
        fig[kind] = (np.mean(np.concatenate(chi2[kind])), np.mean(zz**2), np.mean(np.abs(zz) < 1.96),
                     np.median(np.mean(sd[kind], axis=0) / rms))
    cj, zj, covj, rj = fig["joint"]
    cb, zb, covb, rb = fig["block"]
    # joint: points chi-square(3) on average, distances z ~ N(0, 1), predicted/observed spread ~ 1
    assert 2.3 < cj < 3.9, fig
    assert 0.6 < zj < 1.6 and 0.88 < covj < 0.99 and 0.75 < rj < 1.33, fig
    # block-diagonal: the distances' spread is wrong by a large factor (here: overstated)
    assert abs(np.log(rb)) > 0.7 and abs(np.log(zb)) > 4 * abs(np.log(zj)), fig


def test_bad_input(rig):
    q = np.zeros((3, 2))
    with pytest.raises(sf.InputError, match="StereoRig"):
        triangulate(rig.left, q, q)
    with pytest.raises(sf.InputError, match="method"):
        triangulate(rig, q, q, method="dlt")
    with pytest.raises(sf.InputError, match="same shape"):
        triangulate(rig, q, np.zeros((4, 2)))
    with pytest.raises(sf.InputError, match=r"\(N, 2\)"):
        triangulate(rig, np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(sf.InputError, match="numeric"):
        triangulate(rig, [["a", "b"]], [["c", "d"]])
    with pytest.raises(sf.InputError, match="pixel_sigma"):
        triangulate(rig, q, q, pixel_sigma=-1.0)
    with pytest.raises(sf.InputError, match="pixel_sigma"):
        triangulate(rig, q, q, pixel_sigma=np.ones(5))
    with pytest.raises(sf.InputError, match="pixel_sigma"):
        triangulate(rig, q, q, pixel_sigma="x")
    with pytest.raises(sf.InputError, match="calibration_covariance"):
        triangulate(rig, q, q, return_covariance=True, calibration_covariance=np.eye(3))
    with pytest.raises(sf.InputError, match="min_parallax"):
        triangulate(rig, q, q, min_parallax=-1)
    with pytest.raises(sf.InputError, match="max_iter"):
        triangulate(rig, q, q, max_iter=1)


def test_empty_input(rig):
    Y = triangulate(rig, np.zeros((0, 2)), np.zeros((0, 2)))
    assert Y.shape == (0, 3)
    tr = triangulate(rig, np.zeros((0, 2)), np.zeros((0, 2)), return_covariance=True, full_output=True)
    assert tr.covariance.shape == (0, 3, 3)


def test_public_name_works_whatever_is_imported_first():
    import subprocess
    import sys

    code = ("import stereo_fisheye.measure.triangulate\nimport stereo_fisheye as sf, numpy as np\n"
            "rig = sf.synthetic.make_rig(perturb=False)\nX = np.array([[0.1, 0.2, 0.5]])\n"
            "Y = sf.triangulate(rig, rig.left.project(X), rig.right.project(rig.to_right(X)))\n"
            "assert np.allclose(Y, X), Y\nprint('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def _random_covariances(rng, n):
    """(n, 2, 2, 2) anisotropic pixel covariances (left, right), 0.02-0.2 px standard deviations."""
    out = np.empty((n, 2, 2, 2))
    for s in range(2):
        a, b, th = rng.uniform(0.02, 0.2, n), rng.uniform(0.02, 0.2, n), rng.uniform(0, np.pi, n)
        c, si = np.cos(th), np.sin(th)
        Rm = np.stack([np.stack([c, -si], -1), np.stack([si, c], -1)], -2)
        out[:, s] = Rm @ (np.eye(2) * np.stack([a * a, b * b], -1)[:, None, :]) @ Rm.transpose(0, 2, 1)
    return out


def test_anisotropic_pixel_covariance_is_propagated_exactly(rig):
    """Monte Carlo: with per-point anisotropic pixel errors the returned covariance is the spread
    of the points (chi-square mean 3), and ``residual_variance`` the mean squared residual."""
    rng = np.random.default_rng(8)
    X, ql, qr = _scene(rig, n=300, seed=8, rmax=1.2)
    C = _random_covariances(rng, len(X))
    L = np.linalg.cholesky(C)
    chi, r2, r2_exp = [], [], []
    for _ in range(60):
        nl = np.einsum("nij,nj->ni", L[:, 0], rng.normal(size=(len(X), 2)))
        nr = np.einsum("nij,nj->ni", L[:, 1], rng.normal(size=(len(X), 2)))
        t = triangulate(rig, ql + nl, qr + nr, pixel_covariance=C, return_covariance=True, full_output=True)
        assert t.valid.all() and not t.sigma_estimated
        d = t.points - X
        chi.append(np.einsum("ni,nij,nj->n", d, np.linalg.inv(t.covariance_pixel), d))
        r2.append(np.sum(t.reprojection_error**2, axis=1))
        r2_exp.append(t.residual_variance)
    chi = np.concatenate(chi)
    assert 2.9 < chi.mean() < 3.1, chi.mean()  # 18 000 points
    assert np.mean(np.concatenate(r2)) == pytest.approx(np.mean(np.concatenate(r2_exp)), rel=0.04)
    # an isotropic sigma of the same mean variance misstates the points' spread
    s_iso = np.sqrt(0.5 * np.trace(C, axis1=2, axis2=3))
    t_iso = triangulate(rig, ql + nl, qr + nr, pixel_sigma=s_iso, return_covariance=True, full_output=True)
    np.testing.assert_allclose(t_iso.points, t.points, atol=1e-12)  # the same estimate (same weights)
    ratio = np.trace(t.covariance_pixel, axis1=1, axis2=2) / np.trace(t_iso.covariance_pixel, axis1=1, axis2=2)
    assert ratio.min() < 0.7 and ratio.max() > 1.3
    # a common scale of the covariances, recovered from the residuals and applied
    t4 = triangulate(rig, ql + 2 * nl, qr + 2 * nr, pixel_covariance=C, return_covariance=True, full_output=True)
    k = t4.residual_scale()
    assert k == pytest.approx(4.0, rel=0.25)  # 300 residuals, one degree of freedom each
    t4s = t4.with_pixel_scale(k)
    assert t4s.sigma_estimated
    np.testing.assert_allclose(t4s.covariance_pixel, k * t4.covariance_pixel)
    np.testing.assert_allclose(t4s.pixel_sigma, np.sqrt(k) * t4.pixel_sigma)


def test_pixel_covariance_bad_input(rig):
    X, ql, qr = _scene(rig, n=5, seed=9)
    C = np.tile(np.eye(2) * 0.01, (5, 2, 1, 1))
    with pytest.raises(sf.InputError, match="not both"):
        triangulate(rig, ql, qr, pixel_sigma=0.1, pixel_covariance=C)
    with pytest.raises(sf.InputError, match=r"\(N, 2, 2, 2\)"):
        triangulate(rig, ql, qr, pixel_covariance=C[:4])
    bad = C.copy()
    bad[0, 1] = [[0.01, 0.02], [0.02, 0.01]]  # not positive definite
    with pytest.raises(sf.InputError, match="positive definite"):
        triangulate(rig, ql, qr, pixel_covariance=bad)
    with pytest.raises(sf.InputError, match="pixel_covariance"):
        triangulate(rig, ql, qr, pixel_covariance="x")
    t = triangulate(rig, ql, qr, pixel_sigma=0.1, return_covariance=True, full_output=True)
    with pytest.raises(sf.InputError, match="residual_scale needs"):
        t.residual_scale()
    with pytest.raises(sf.InputError, match="variance factor"):
        t.with_pixel_scale(0.0)
