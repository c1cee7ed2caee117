"""Calibration against ground truth: the renderer's true projections plus noise, and rendered images."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.calibrate.problem import (
    WARP_MODEL,
    Layout,
    Observations,
    State,
    evaluate,
    jacobian_sparse,
    warp_basis,
)
from stereo_fisheye.calibrate.solver import apply_step, levenberg_marquardt
from stereo_fisheye.calibrate.uncertainty import covariance
from stereo_fisheye.geometry.so3 import rodrigues, rotation_vector
from stereo_fisheye.synthetic.render import (
    Decentering,
    RenderOptions,
    _look_rotation,
    classic_camera,
    make_dataset,
    make_rig,
    true_projections,
)

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.01)
LENSES = [("stereographic", 160.0), ("equisolid", 185.0), ("equidistant", 200.0)]
NOISE = 0.02  # px, what a good circle-centre detector achieves


def _projection_difference(a, b, theta_max_deg):
    """Pixel difference of two cameras over ``a``'s image up to ``theta_max_deg``, no rotation fitted."""
    c = sf.compare_cameras(a, b, fit_rotation=False, theta_max_deg=theta_max_deg, step_px=8.0, uncertainty=False)
    # rays of ``a`` within the angle that ``b`` cannot project at all (compare_cameras leaves them out)
    w, h = a.image_size
    uu, vv = np.meshgrid(np.arange(0, w, 8.0), np.arange(0, h, 8.0))
    ray, ok = a.unproject_valid(np.stack([uu.ravel(), vv.ravel()], -1))
    ok &= np.degrees(np.arccos(np.clip(ray[:, 2], -1, 1))) <= theta_max_deg
    _, ok_b = b.project_valid(ray[ok])
    return {"rms": c.rms, "max": c.max, "p95": c.p95, "n": c.n, "n_invalid": int((~ok_b).sum())}


@lru_cache(maxsize=None)
def _rig(kind="equisolid", fov=185.0):
    return make_rig(kind, fov)


@lru_cache(maxsize=None)
def _data(kind="equisolid", fov=185.0, n=12, seed=1, full=False):
    """Board poses 0.2-0.55 m away; partial boards reaching the edge of the image circle."""
    rig = _rig(kind, fov)
    return make_dataset(rig, TARGET, n, render=False, seed=seed, distance=(0.2, 0.55), full=full,
                                  max_theta=None if full else 0.97 * fov / 2)


def _dets(ds, side="left", noise=NOISE, seed=0, size=None):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(len(ds.poses)):
        q, vis = ds.true_points(i, side)
        ids = np.flatnonzero(vis)
        out.append(sf.Detection(q[ids] + rng.normal(0, noise, (ids.size, 2)), ids, size or (1280, 960)))
    return out


def _rot_err_deg(R1, R2):
    return float(np.degrees(np.linalg.norm(rotation_vector(R1 @ R2.T))))


# -- accuracy against the truth -------------------------------------------------------------------


@pytest.mark.parametrize("kind,fov", LENSES)
def test_calibrate_camera_without_guesses_on_three_lenses(kind, fov):
    ds = _data(kind, fov)
    cal = sf.calibrate_camera(_dets(ds), TARGET)
    truth = _rig(kind, fov).left
    field = _projection_difference(truth, cal.camera, 85.0)
    assert field["rms"] <= 0.05 and field["n_invalid"] == 0, field
    # the fit reaches the noise floor: rms of |e| for isotropic noise is sigma * sqrt(2)
    assert cal.rms == pytest.approx(NOISE * np.sqrt(2), rel=0.15)
    assert cal.sigma == pytest.approx(NOISE, rel=0.2)
    assert cal.rejected == []
    assert len(cal.per_view) == len(ds.poses) and all(v["n"] >= 6 for v in cal.per_view)
    # the gauge: mu held at its seed value, only the products with mu are calibrated
    assert cal.param_std[cal.param_names.index("mu")] == 0.0
    fx, _ = cal.camera.focal_pixels()
    assert fx == pytest.approx(truth.focal_pixels()[0], rel=2e-3)
    # board poses recovered
    for i, (R, t) in enumerate(ds.poses):
        Rc, tc = cal.poses[i]
        assert _rot_err_deg(Rc, R) < 0.05 and np.linalg.norm(tc - t) < 1e-3


@pytest.mark.parametrize("kind,fov", LENSES)
def test_calibrate_rig_meets_the_targets(kind, fov):
    ds = _data(kind, fov, n=14)
    rig = _rig(kind, fov)
    rc = sf.calibrate_rig(_dets(ds, "left", seed=1), _dets(ds, "right", seed=2), TARGET)
    assert _rot_err_deg(rc.rig.R, rig.R) <= 0.01
    assert np.linalg.norm(rc.rig.t - rig.t) <= 1e-4  # 0.1 mm
    for mine, true in ((rc.rig.left, rig.left), (rc.rig.right, rig.right)):
        assert _projection_difference(true, mine, 85.0)["rms"] <= 0.05
    assert rc.rms == pytest.approx(NOISE * np.sqrt(2), rel=0.15)
    # X_right = R X_left + t: a board point seen by both cameras
    R, t = rc.poses[0]
    p_left = TARGET.points()[:3] @ R.T + t
    q_right = rc.rig.right.project(rc.rig.to_right(p_left))
    q_true, _ = ds.true_points(0, "right")
    assert np.nanmax(np.abs(q_right - q_true[:3])) < 0.1
    # the rig's covariance is set and small
    assert rc.rig.covariance is not None and rc.rig.covariance.shape == (6, 6)
    assert np.all(rc.rig_std[:3] < np.radians(0.01)) and np.all(rc.rig_std[3:] < 1e-4)
    assert rc.left.camera.covariance is not None and rc.right.param_std.shape == (rc.right.camera.params.size,)
    assert rc.rig.meta["calibration"]["n_pairs"] == 14
    _check_joint_blocks(rc)


def _check_joint_blocks(rc):
    """The joint covariance's diagonal blocks are exactly the per-camera and rig covariances."""
    pl, pr = rc.rig.left.params.size, rc.rig.right.params.size
    names = rc.joint_names
    assert names == rc.rig.calibration_names and len(names) == pl + pr + 6
    assert names[:pl] == [f"left.{n}" for n in rc.rig.left.param_names] and names[pl + pr] == "rig.w_x"
    np.testing.assert_array_equal(rc.rig.joint_covariance, rc.joint_covariance)
    for C, cl, cr, cg in ((rc.joint_covariance, rc.left.covariance, rc.right.covariance, rc.covariance),
                          (rc.joint_covariance_formal, rc.left.covariance_formal, rc.right.covariance_formal,
                           rc.covariance_formal)):
        assert C.shape == (pl + pr + 6,) * 2 and np.array_equal(C, C.T)
        np.testing.assert_array_equal(C[:pl, :pl], cl)
        np.testing.assert_array_equal(C[pl : pl + pr, pl : pl + pr], cr)
        np.testing.assert_array_equal(C[pl + pr :, pl + pr :], cg)
        assert np.linalg.eigvalsh(C)[0] > -1e-12 * np.abs(C).max()
        for side in ("left", "right"):  # the gauge: zero rows
            k = names.index(f"{side}.mu")
            assert not C[k].any() and not C[:, k].any()
    np.testing.assert_array_equal(rc.rig.left.covariance, rc.left.covariance)
    np.testing.assert_array_equal(rc.rig.covariance, rc.covariance)
    # the cross-terms are there, and strong (what the block-diagonal assembly drops): the two
    # principal points move together (|corr| ~0.8), the right one against the rig rotation (~0.7)
    C = rc.joint_covariance
    d = np.sqrt(np.diag(C))
    corr = C / np.outer(np.where(d > 0, d, 1.0), np.where(d > 0, d, 1.0))
    assert np.abs(corr[:pl, pl : pl + pr]).max() > 0.5
    assert np.abs(corr[pl : pl + pr, pl + pr :]).max() > 0.4


def test_joint_covariance_columns_follow_the_adjustments_own_updates():
    """The joint covariance's rows are the adjustment's parameter increments, mapped to the names
    triangulation uses: a small LM step (calib_core.apply_step, R_rig <- exp(dw) R_rig) changes a
    triangulated point by the calibration Jacobian triangulation computes, on a rig turned by 35
    degrees (where a right-multiplied rotation increment would differ)."""
    from stereo_fisheye.calibrate.results import _joint_columns

    truth = _rig()
    R = rodrigues(np.radians([5.0, 35.0, -10.0])) @ truth.R
    rig = sf.StereoRig(truth.left, truth.right, R, truth.t)
    ds = _data(n=3)
    lens = [rig.left.lens, rig.right.lens]
    free = [np.array([n != "mu" for n in rig.left.param_names])] * 2
    st = State(lens, [rig.left.params.copy(), rig.right.params.copy()], free,
                          np.array([p[0] for p in ds.poses]), np.array([p[1] for p in ds.poses]),
                          np.ones(3, bool), rig.R.copy(), rig.t.copy(), True)
    layout = Layout(st)
    cols = _joint_columns(layout)
    assert cols.size == len(rig.calibration_names) and np.all(cols[free[0].size * 2 :] >= 0)
    # points seen by both cameras, off-axis, and their exact pixels
    rng = np.random.default_rng(3)
    X = np.c_[rng.uniform(-0.3, 0.3, (40, 2)), rng.uniform(0.4, 0.9, 40)]
    ql, vl = rig.left.project_valid(X, nan_ok=True)
    qr, vr = rig.right.project_valid(rig.to_right(X), nan_ok=True)
    ok = vl & vr
    assert ok.sum() >= 10
    ql, qr = ql[ok], qr[ok]
    P = len(rig.calibration_names)
    tr = sf.triangulate(rig, ql, qr, return_covariance=True, pixel_sigma=1e-6, calibration_covariance=np.eye(P),
                        full_output=True)
    for j in range(layout.n_cam):  # one parameter increment at a time
        dc = np.zeros(layout.n_cam)
        dc[j] = h = 1e-6 if j >= layout.rig_col else 1e-4
        moved = []
        for sgn in (1, -1):
            s2 = apply_step(st, sgn * dc, np.zeros((layout.n_pose, 6)), layout)
            r2 = sf.StereoRig(rig.left.with_params(s2.intr[0]), rig.right.with_params(s2.intr[1]), s2.R_rig, s2.t_rig)
            moved.append(sf.triangulate(r2, ql, qr, tol=1e-10))
        fd = (moved[0] - moved[1]) / (2 * h)
        k = int(np.flatnonzero(cols == j)[0])
        np.testing.assert_allclose(tr.calibration_jacobian[:, :, k], fd, rtol=1e-4,
                                   atol=1e-5 * np.abs(fd).max(), err_msg=rig.calibration_names[k])
    # the other convention would be caught: exp(dw) R differs from R exp(dw) by far more than that
    w = np.array([1e-6, 0.0, 0.0])
    assert np.abs(rodrigues(w) @ R - R @ rodrigues(w)).max() > 0.3e-6


@pytest.mark.slow
def test_param_std_matches_the_spread_over_20_noise_seeds():
    ds = _data("equidistant", 200.0, n=8, seed=4)
    est, std = [], []
    for s in range(20):
        cal = sf.calibrate_camera(_dets(ds, noise=0.05, seed=100 + s), TARGET)
        est.append(cal.camera.params)
        std.append(cal.param_std)
    spread = np.std(est, axis=0, ddof=1)
    reported = np.mean(std, axis=0)
    free = reported > 0
    ratio = reported[free] / spread[free]
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), dict(zip(np.array(cal.param_names)[free], ratio))


@pytest.mark.slow
def test_rig_std_matches_the_spread_over_noise_seeds():
    """The 6x6 rig covariance, checked against 12 noise seeds (fewer than 20 to keep CI fast)."""
    ds = _data("equisolid", 185.0, n=8, seed=5, full=True)
    rig = _rig()
    est, std = [], []
    for s in range(12):
        rc = sf.calibrate_rig(_dets(ds, "left", 0.05, 200 + s), _dets(ds, "right", 0.05, 300 + s), TARGET)
        est.append(np.r_[rotation_vector(rc.rig.R @ rig.R.T), rc.rig.t])
        std.append(rc.rig_std)
    ratio = np.mean(std, axis=0) / np.std(est, axis=0, ddof=1)
    # with 12 samples the spread itself is uncertain by ~20 %: allow a factor 1.8
    assert np.all((ratio > 1 / 1.8) & (ratio < 1.8)), ratio


# -- stated vs formal covariance -------------------------------------------------------------------


def _warped(dets, amp=0.3, seed=7):
    """Each view's points displaced by its own smooth random field (affine + quadratic, px)."""
    rng = np.random.default_rng(seed)
    out = []
    for d in dets:
        c = (d.points - [639.5, 479.5]) / 640.0
        f = np.stack([c[:, 0] ** 2, c[:, 0] * c[:, 1], c[:, 1] ** 2], 1)
        dq = c @ rng.normal(0, amp, (2, 2)).T + rng.normal(0, amp, 2) + f @ rng.normal(0, amp, (2, 3)).T
        out.append(sf.Detection(d.points + dq, d.ids, d.image_size))
    return out


def _psd_excess(big, small):
    """Smallest eigenvalue of big - small, scaled by small's diagonal (over its free parameters)."""
    f = np.diag(small) > 0
    d = 1 / np.sqrt(np.diag(small)[f])
    return float(np.linalg.eigvalsh((big - small)[np.ix_(f, f)] * d[:, None] * d[None, :]).min())


def test_independent_noise_stated_covariance_is_the_formal_one_within_a_few_percent(tmp_path):
    cal = sf.calibrate_camera(_dets(_data(n=12)), TARGET)
    u = cal.info["uncertainty"]
    assert u["n_views"] == 12 and "view-clustered" in u["method"] and "note" not in u
    assert set(u["std_ratio"]) == set(cal.param_names) - {"mu"}
    assert all(1.0 - 1e-12 <= r < 1.25 for r in u["std_ratio"].values()), u  # 1 to rounding
    assert 1.0 <= u["max_variance_ratio"] < 2.0
    # the stated covariance is the camera's, never below the formal one
    assert cal.camera.covariance is not None and np.array_equal(cal.camera.covariance, cal.covariance)
    assert _psd_excess(cal.covariance, cal.covariance_formal) > -1e-9
    np.testing.assert_allclose(cal.param_std, np.sqrt(np.diag(cal.covariance)))
    assert np.all(cal.param_std_formal <= cal.param_std + 1e-15)
    meta = cal.camera.meta["calibration"]
    assert meta["uncertainty"] == u and set(meta["param_std_formal"]) == set(cal.param_names)
    sf.save_camera(cal.camera, tmp_path / "cam.json")
    back = sf.load_camera(tmp_path / "cam.json")
    assert back.meta["calibration"]["uncertainty"]["std_ratio"] == pytest.approx(u["std_ratio"])


def test_correlated_view_errors_enlarge_the_stated_covariance_and_it_covers_the_truth():
    dets = _warped(_dets(_data(n=12)))
    cal = sf.calibrate_camera(dets, TARGET)
    u = cal.info["uncertainty"]
    assert u["max_variance_ratio"] > 4 and min(u["std_ratio"].values()) > 1.5, u
    # the truth lies within the stated uncertainty over the image, not within the formal one
    from stereo_fisheye.calibrate.results import _with_covariance

    truth = _rig().left
    t0 = _with_covariance(truth, np.zeros((truth.params.size,) * 2))  # exact: only the calibration's counts
    ok = sf.compare_cameras(t0, cal.camera, fit_rotation=True, theta_max_deg=80)
    bad = sf.compare_cameras(t0, _with_covariance(cal.camera, cal.covariance_formal), fit_rotation=True,
                             theta_max_deg=80)
    assert ok.consistency["mean_chi2"] < 6 < bad.consistency["mean_chi2"], (ok.consistency, bad.consistency)


def test_fewer_than_six_views_state_the_formal_covariance_and_say_so():
    cal = sf.calibrate_camera(_dets(_data(n=12))[:5], TARGET)
    u = cal.info["uncertainty"]
    assert "too few" in u["note"] and u["max_variance_ratio"] == 1.0
    np.testing.assert_array_equal(cal.covariance, cal.covariance_formal)


def test_rig_states_formal_and_clustered_covariances_per_pair():
    ds = _data(n=12)
    L, R = _warped(_dets(ds, "left", seed=1), seed=3), _warped(_dets(ds, "right", seed=2), seed=4)
    rc = sf.calibrate_rig(L, R, TARGET)
    u = rc.info["uncertainty"]
    assert u["n_views"] == 12 and set(u["std_ratio"]) == {"rx", "ry", "rz", "tx", "ty", "tz"}
    assert u["max_variance_ratio"] > 2 and u["max_variance_ratio_joint"] >= u["max_variance_ratio"]
    assert rc.rig.meta["calibration"]["uncertainty"] == u
    assert np.array_equal(rc.rig.covariance, rc.covariance) and _psd_excess(rc.covariance, rc.covariance_formal) > -1e-9
    for cal in (rc.left, rc.right):
        assert cal.info["uncertainty"]["n_views"] == 12
        assert _psd_excess(cal.covariance, cal.covariance_formal) > -1e-9
    # the rig transform's error against the truth, within the stated covariance
    rig = _rig()
    err = np.r_[rotation_vector(rc.rig.R @ rig.R.T), rc.rig.t - rig.t]
    assert err @ np.linalg.solve(rc.covariance, err) < 22.5  # chi-square(6) 99.9 %


# -- the seed and the solver ------------------------------------------------------------------------


def test_seed_follows_the_paper():
    from stereo_fisheye.calibrate.seed import seed_kannala_brandt

    lens, p = seed_kannala_brandt((1280, 960), 180.0, 5)
    assert lens.param_names == ("k1", "k2", "k3", "k4", "k5", "mu", "mv", "u0", "v0")
    # k1, k2 fitted to r = f theta over 0-75 deg (f = 1): exactly 1 and 0
    assert p[0] == pytest.approx(1.0, abs=1e-12) and abs(p[1]) < 1e-12 and np.all(p[2:5] == 0)
    # eq 18 with the image circle inscribed in the shorter side; eq 17 principal point at the centre
    assert p[5] == pytest.approx(480 / (np.pi / 2)) and p[6] == p[5]
    assert (p[7], p[8]) == (639.5, 479.5)


def test_seed_pose_from_central_points_beyond_90_degrees():
    """A board seen 95 degrees off axis: the lifted rays are turned to a virtual axis first."""
    from stereo_fisheye.calibrate.seed import seed_pose

    cam = classic_camera("equidistant", 220.0)
    th = np.radians(95)
    d = np.array([np.sin(th), 0, np.cos(th)])
    R = _look_rotation(d, 0.3)
    t = 0.4 * d - R @ TARGET.center()
    q = cam.project(TARGET.points() @ R.T + t)
    est = seed_pose(q, TARGET.points(), cam.lens, cam.params)
    assert est is not None
    assert _rot_err_deg(est[0], R) < 1.0 and np.linalg.norm(est[1] - t) < 0.01


def test_a_view_with_a_wrong_dlt_seed_is_reseeded_not_rejected():
    """Board 52 deg off axis, tilted 50 deg: its 9-centre homography gives a pose ~100 deg wrong
    (the planar tilt ambiguity).  Other seeds are tried; nothing is rejected, no point is lost."""
    cam = classic_camera("equisolid", 140.0)
    ds = make_dataset(cam, TARGET, 12, render=False, seed=2, distance=(0.2, 0.55), full=False,
                                max_theta=0.97 * 70)
    cal = sf.calibrate_camera(_dets(ds), TARGET)
    assert cal.rejected == []
    assert _rot_err_deg(cal.poses[9][0], ds.poses[9][0]) < 0.1
    assert _projection_difference(cam, cal.camera, 85.0)["rms"] < 0.05


def _small_rig_problem(*warp):
    """(state, observations) of a 3-pair rig problem, 10 points per view, at the truth; ``warp``:
    the State's extra board-deflection arguments."""
    rig = _rig()
    ds = _data(n=3)
    lens = rig.left.lens
    obs = []
    for i in range(3):
        for c, side in enumerate(("left", "right")):
            q, vis = ds.true_points(i, side)
            ids = np.flatnonzero(vis)[:10]
            obs.append(Observations(np.full(ids.size, c), np.full(ids.size, i), TARGET.points()[ids],
                                               q[ids], np.full(ids.size, i), ids))
    obs = Observations.concat(obs)
    free = np.array([True, True, True, False, True])
    st = State([lens, lens], [rig.left.params.copy(), rig.right.params.copy()], [free, free],
                          np.array([p[0] for p in ds.poses]), np.array([p[1] for p in ds.poses]),
                          np.ones(3, bool), rig.R.copy(), rig.t.copy(), True, *warp)
    return st, obs


def _assert_jacobian_matches_finite_differences(st, obs, h=1e-6):
    """Every column of the solver's sparse Jacobian against central differences of the residuals."""
    J = jacobian_sparse(st, obs).toarray()
    layout = Layout(st)
    nc = layout.n_cam

    def res(d):
        s2 = apply_step(st, d[:nc], d[nc:].reshape(-1, 6), layout)
        return evaluate(s2, obs, False)[0].reshape(-1)

    for j in range(layout.n):
        dx = np.zeros(layout.n)
        dx[j] = h
        num = (res(dx) - res(-dx)) / (2 * h)
        assert np.allclose(J[:, j], num, rtol=1e-5, atol=1e-4 * max(1.0, np.abs(num).max())), j


def test_analytic_jacobian_matches_finite_differences():
    """The chained Jacobian (intrinsics, rig, poses) of the solver vs central differences."""
    _assert_jacobian_matches_finite_differences(*_small_rig_problem())


def test_solver_reaches_the_same_minimum_as_scipy_least_squares():
    """Our Schur-complement LM against scipy's trust-region solver with the same sparsity pattern."""
    from scipy.optimize import least_squares

    rig = _rig()
    ds = _data(n=4)
    dets = _dets(ds)
    obs = Observations.concat([
        Observations(np.zeros(len(d), int), np.full(len(d), i), TARGET.points()[d.ids], d.points,
                                np.full(len(d), i), d.ids) for i, d in enumerate(dets)])
    free = np.array([n != "mu" for n in rig.left.param_names])
    rng = np.random.default_rng(5)
    p0 = rig.left.params * (1 + np.where(free, rng.normal(0, 1e-3, free.size), 0.0))  # f, mu, mv, u0, v0
    R0 = np.array([rodrigues(rng.normal(0, 0.01, 3)) @ R for R, _ in ds.poses])
    t0 = np.array([t + rng.normal(0, 0.003, 3) for _, t in ds.poses])
    st0 = State([rig.left.lens], [p0], [free], R0, t0, np.ones(4, bool))
    ours, info = levenberg_marquardt(st0, obs, None, 100, 1e-15)
    layout = Layout(st0)
    nc = layout.n_cam

    def res(x):
        return evaluate(apply_step(st0, x[:nc], x[nc:].reshape(-1, 6), layout), obs, False)[0].ravel()

    pattern = jacobian_sparse(st0, obs) != 0
    sol = least_squares(res, np.zeros(layout.n), jac_sparsity=pattern, method="trf", x_scale="jac",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    theirs = apply_step(st0, sol.x[:nc], sol.x[nc:].reshape(-1, 6), layout)
    assert info.cost == pytest.approx(2 * sol.cost, rel=1e-7)
    cov, _, _ = covariance(ours, obs)
    std = np.sqrt(np.diag(cov))
    assert np.all(np.abs(ours.intr[0][free] - theirs.intr[0][free]) < 1e-3 * std)


def test_gauge_and_fixed_parameters():
    ds = _data()
    cal = sf.calibrate_camera(_dets(ds), TARGET, fix=("u0", "v0"))
    i_u0 = cal.param_names.index("u0")
    assert cal.camera.params[i_u0] == 639.5 and cal.param_std[i_u0] == 0.0
    with pytest.raises(sf.InputError, match="not parameters"):
        sf.calibrate_camera(_dets(ds), TARGET, fix=("cx",))


# -- inputs users give ------------------------------------------------------------------------------


def test_partial_boards_missing_views_and_user_names():
    ds = _data()
    dets = _dets(ds)
    dets[2] = None  # the detector found nothing
    dets[3] = dets[3].subset(np.arange(len(dets[3])) < 30)  # a partial board, matched by id
    names = [f"img{i:02d}.png" for i in range(len(dets))]
    cal = sf.calibrate_camera(dets, TARGET, names=names)
    assert cal.poses[2] is None and cal.poses[3] is not None
    assert [r["view"] for r in cal.rejected] == ["img02.png"]
    assert {v["view"] for v in cal.per_view} == set(names) - {"img02.png"}
    assert _projection_difference(_rig().left, cal.camera, 85.0)["rms"] < 0.06


def test_checkerboard_detections_work_the_same_way():
    board = sf.CheckerboardTarget(6, 9, 0.03)
    cam = _rig("equidistant", 200.0).left
    ds = make_dataset(cam, board, 10, render=False, seed=2, distance=(0.2, 0.5), full=False,
                                max_theta=95.0)
    cal = sf.calibrate_camera(_dets(ds), board)
    assert _projection_difference(cam, cal.camera, 85.0)["rms"] < 0.05
    assert cal.camera.meta["calibration"]["target"]["type"] == "checkerboard"


def test_pairs_seen_by_one_camera_only_still_help_it():
    ds = _data(n=14)
    L, R = _dets(ds, "left", seed=1), _dets(ds, "right", seed=2)
    for i in range(5):
        L[i] = None  # only the right camera saw the board in pairs 0-4
    rc = sf.calibrate_rig(L, R, TARGET)
    assert rc.per_view[0]["n_left"] == 0 and rc.per_view[0]["n_right"] > 0
    assert len(rc.right.per_view) == 14 and len(rc.left.per_view) == 9
    assert rc.poses[0] is not None  # its board pose in the left frame, through the rig
    assert _rot_err_deg(rc.rig.R, _rig().R) < 0.01


def test_pair_inconsistent_with_the_rig_keeps_its_views_apart():
    """Board moved between the two exposures of pair 3: the pair constraint is dropped, named."""
    ds = _data(n=12)
    rig = _rig()
    L, R = _dets(ds, "left", seed=1), _dets(ds, "right", seed=2)
    Rb, tb = ds.poses[3]
    dR = rodrigues(np.radians([2.0, -1.0, 3.0]))
    Rm, tm = rig.R @ (dR @ Rb), rig.R @ (tb + [0.02, 0.01, 0.0]) + rig.t
    q, vis = true_projections(rig.right, TARGET, Rm, tm)
    ids = np.flatnonzero(vis)
    R[3] = sf.Detection(q[ids] + np.random.default_rng(9).normal(0, NOISE, (ids.size, 2)), ids, (1280, 960))
    rc = sf.calibrate_rig(L, R, TARGET)
    hit = [r for r in rc.rejected if r["index"] == 3 and r["side"] == "pair"]
    assert hit and "pair constraint dropped" in hit[0]["reason"]
    assert rc.per_view[3]["n_right"] > 0  # still calibrates the right camera
    assert _rot_err_deg(rc.rig.R, rig.R) < 0.01 and np.linalg.norm(rc.rig.t - rig.t) < 1e-4


def test_right_labels_turned_by_the_grid_symmetry_are_matched_to_the_left():
    """A user's detector labelled the right image of pair 2 from the other corner (180 degrees)."""
    from stereo_fisheye.detect.labels import grid_symmetries

    ds = _data(n=10)
    L, R = _dets(ds, "left", seed=1), _dets(ds, "right", seed=2)
    perm = grid_symmetries(TARGET)[1]
    R[2] = sf.Detection(R[2].points, perm[R[2].ids], R[2].image_size)
    rc = sf.calibrate_rig(L, R, TARGET)
    assert list(rc.info["relabelled_right"]) == ["view 2"]
    assert not [r for r in rc.rejected if r["side"] == "pair"]
    assert rc.per_view[2]["rms_right"] < 0.1
    assert _rot_err_deg(rc.rig.R, _rig().R) < 0.01


# -- views that do not fit are rejected, named -------------------------------------------------------


def test_swapped_labels_and_outliers_are_rejected_with_the_view_named():
    ds = _data()
    dets = _dets(ds)
    d = dets[1]
    ids = d.ids.copy()
    ids[[0, 20]] = ids[[20, 0]]  # two labels swapped
    dets[1] = sf.Detection(d.points, ids, d.image_size)
    pts = dets[4].points.copy()
    pts[[5, 6, 7]] += [4.0, -3.0]  # three gross outliers
    dets[4] = sf.Detection(pts, dets[4].ids, (1280, 960))
    shuffled = dets[6].ids.copy()
    np.random.default_rng(0).shuffle(shuffled)  # a view whose labels are nonsense
    dets[6] = sf.Detection(dets[6].points, shuffled, (1280, 960))
    cal = sf.calibrate_camera(dets, TARGET)
    by_view = {}
    for r in cal.rejected:
        by_view.setdefault(r["view"], []).append(r)
    assert set(by_view) == {"view 1", "view 4", "view 6"}
    assert sorted(by_view["view 1"][0]["ids"]) == sorted(ids[[0, 20]].tolist())
    assert sorted(by_view["view 4"][0]["ids"]) == sorted(d4 for d4 in dets[4].ids[[5, 6, 7]])
    assert by_view["view 6"][0]["ids"] is None and "do not fit" in by_view["view 6"][0]["reason"]
    assert cal.poses[6] is None
    assert _projection_difference(_rig().left, cal.camera, 85.0)["rms"] < 0.05


def test_mirrored_ids_are_rejected():
    ds = _data()
    dets = _dets(ds)
    d = dets[2]
    r, c = TARGET.row_col(d.ids)
    mirrored = r * TARGET.cols + (TARGET.cols - 1 - c)  # columns counted from the other side
    dets[2] = sf.Detection(d.points, mirrored, d.image_size)
    cal = sf.calibrate_camera(dets, TARGET)
    assert [r["view"] for r in cal.rejected] == ["view 2"]
    assert "behind" in cal.rejected[0]["reason"]


# -- bad input: a clear error naming the view and the reason ------------------------------------------


def test_fewer_than_three_usable_views():
    dets = _dets(_data())[:2] + [None]
    with pytest.raises(sf.CalibrationError, match=r"only 2 usable view.*view 2: no target|view 2"):
        sf.calibrate_camera(dets, TARGET)


def test_views_with_too_few_points_are_named():
    dets = _dets(_data())[:4]
    dets[1] = dets[1].subset(np.arange(4))
    dets[3] = dets[3].subset(np.arange(5))
    with pytest.raises(sf.CalibrationError, match=r"view 1: only 4 points"):
        sf.calibrate_camera(dets, TARGET)


def test_all_views_fronto_parallel():
    cam = _rig().left
    dets = []
    rng = np.random.default_rng(3)
    for i in range(6):
        R = rodrigues([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.25 + 0.05 * i]) - R @ TARGET.center()
        q, vis = true_projections(cam, TARGET, R, t)
        ids = np.flatnonzero(vis)
        dets.append(sf.Detection(q[ids] + rng.normal(0, NOISE, (ids.size, 2)), ids, (1280, 960)))
    with pytest.raises(sf.CalibrationError, match="fronto-parallel|not determined"):
        sf.calibrate_camera(dets, TARGET)


def test_mismatched_image_sizes():
    dets = _dets(_data())
    dets[3] = sf.Detection(dets[3].points, dets[3].ids, (1920, 1080))
    with pytest.raises(sf.InputError, match=r"different image sizes: view 0 is \(1280, 960\), view 3 is \(1920, 1080\)"):
        sf.calibrate_camera(dets, TARGET)
    with pytest.raises(sf.InputError, match=r"view 0: image size \(1280, 960\) differs from image_size"):
        sf.calibrate_camera(_dets(_data()), TARGET, image_size=(640, 480))


def test_wrong_target():
    dets = _dets(_data())
    with pytest.raises(sf.InputError, match="wrong target"):
        sf.calibrate_camera(dets, sf.CircleGridTarget(5, 5, 0.04, 0.01))
    with pytest.raises(sf.InputError, match="CircleGridTarget or CheckerboardTarget"):
        sf.calibrate_camera(dets, {"rows": 7})
    # same number of features, other geometry (9 x 7 read as 7 x 9): nothing fits
    with pytest.raises(sf.CalibrationError):
        sf.calibrate_camera(dets, sf.CircleGridTarget(9, 7, 0.04, 0.01))


def test_bad_arguments():
    dets = _dets(_data())
    with pytest.raises(sf.InputError, match="sequence"):
        sf.calibrate_camera(dets[0], TARGET)
    with pytest.raises(sf.InputError, match="expected an image"):
        sf.calibrate_camera([1, 2, 3], TARGET)
    with pytest.raises(sf.InputError, match="loss"):
        sf.calibrate_camera(dets, TARGET, loss="l3")
    with pytest.raises(sf.ModelError, match="unknown lens model"):
        sf.calibrate_camera(dets, TARGET, model="fisheye")
    with pytest.raises(sf.InputError, match="has 12 views but right_views has 11"):
        sf.calibrate_rig(dets, dets[:11], TARGET)
    with pytest.raises(sf.InputError, match="fov_guess"):
        sf.calibrate_camera(dets, TARGET, fov_guess=-3)
    with pytest.raises(sf.InputError, match="names"):
        sf.calibrate_camera(dets, TARGET, names=["a"])
    with pytest.raises(sf.FileFormatError, match="no such image"):
        sf.calibrate_camera(["/nonexistent/a.png"] * 3, TARGET)


# -- models -----------------------------------------------------------------------------------------------


def test_classic_projection_fitted_shows_which_the_lens_is():
    ds = _data("stereographic", 160.0, n=10)
    dets = _dets(ds)
    rms = {m: sf.calibrate_camera(dets, TARGET, model=m, max_rms=None).rms
           for m in ("stereographic", "equidistant", "equisolid")}
    assert rms["stereographic"] == pytest.approx(NOISE * np.sqrt(2), rel=0.2)
    assert rms["equidistant"] > 10 * rms["stereographic"] and rms["equisolid"] > 10 * rms["stereographic"]
    with pytest.raises(sf.CalibrationError, match="do not fit the model"):
        sf.calibrate_camera(dets, TARGET, model="equisolid", max_rms=0.5)


def test_fit_projections_ranks_the_true_projection_first():
    from stereo_fisheye.calibrate.camera import fit_projections

    ds = _data("equisolid", 185.0, n=8)
    fits = fit_projections(_dets(ds), TARGET, models=("stereographic", "equisolid", "equidistant", "perspective"))
    assert [f["model"] for f in fits][0] == "equisolid"
    assert fits[0]["rms"] == pytest.approx(NOISE * np.sqrt(2), rel=0.2)
    assert fits[1]["rms"] > 10 * fits[0]["rms"]
    persp = next(f for f in fits if f["model"] == "perspective")
    assert persp["rms"] > 1.0 or "error" in persp


def test_pinhole_brown_fails_on_a_fisheye_lens():
    """The classic model (eq 3) cannot see 90 degrees and cannot bend enough: why it is not used."""
    ds = _data("equidistant", 200.0, n=10)
    dets = _dets(ds)
    cal = sf.calibrate_camera(dets, TARGET, model="pinhole_brown", max_rms=None)
    kb = sf.calibrate_camera(dets, TARGET)
    # the boards (up to 97 degrees off axis) are squeezed in front of a camera that ends below 90
    assert cal.camera.theta_max < np.radians(90) and cal.rms > 100 * kb.rms
    assert _projection_difference(_rig("equidistant", 200.0).left, cal.camera, 45.0)["rms"] > 5.0
    with pytest.raises(sf.CalibrationError, match="do not fit the model"):
        sf.calibrate_camera(dets, TARGET, model="pinhole_brown")


def test_decentering_chosen_by_cross_validation_only_when_present():
    cam = _rig("equidistant", 200.0).left
    dec = Decentering(p1=6e-4, p2=-4e-4)
    opts = RenderOptions(decentering=dec)
    ds = make_dataset(cam, TARGET, 10, render=False, seed=6, options=opts, distance=(0.2, 0.55),
                                full=False, max_theta=97.0)
    cal = sf.calibrate_camera(_dets(ds), TARGET, decentering="auto")
    assert cal.camera.model == "kannala_brandt_decentered"
    choice = cal.info["model_choice"]
    assert choice["kannala_brandt_decentered"] < choice["kannala_brandt"]
    truth = sf.CameraModel("kannala_brandt_decentered", [cam.params[0], dec.p1, dec.p2, *cam.params[1:]], cam.image_size)
    assert _projection_difference(truth, cal.camera, 85.0)["rms"] < 0.05
    # no decentring in the data: the plain model is kept
    plain = sf.calibrate_camera(_dets(_data("equidistant", 200.0, n=10)), TARGET, decentering="auto")
    assert plain.camera.model == "kannala_brandt" and plain.info["model_choice"]["chosen"] == "kannala_brandt"


def test_decentering_screen_does_not_hide_a_weak_decentring():
    """A decentring the in-sample rms shows by less than the 2 % cross-validation asks for, whose
    held-out gain is larger: the screen (0.5 %) still lets cross-validation run and choose it; a plain
    lens is screened out, the in-sample rms of both models recorded."""
    cam = _rig("equisolid", 185.0).left
    opts = RenderOptions(decentering=Decentering(p1=2e-4, p2=-1.4e-4))
    ds = make_dataset(cam, TARGET, 10, render=False, seed=2, options=opts, distance=(0.2, 0.55), full=False,
                      max_theta=0.97 * 185.0 / 2)
    cal = sf.calibrate_camera(_dets(ds, noise=0.05, seed=2), TARGET, decentering="auto")
    ch = cal.info["model_choice"]
    gain_in = ch["in_sample"]["kannala_brandt_decentered"] / ch["in_sample"]["kannala_brandt"]
    gain_out = ch["kannala_brandt_decentered"] / ch["kannala_brandt"]
    assert 0.98 < gain_in < 0.995 and gain_out < 0.98  # what a screen at the 2 % itself would have missed
    assert cal.camera.model == "kannala_brandt_decentered"
    plain = sf.calibrate_camera(_dets(_data("equisolid", 185.0, n=10), noise=0.05), TARGET, decentering="auto")
    ch = plain.info["model_choice"]
    assert plain.camera.model == "kannala_brandt" and "kannala_brandt" not in ch  # no cross-validation run
    assert ch["in_sample"]["kannala_brandt_decentered"] > 0.995 * ch["in_sample"]["kannala_brandt"]


def test_rig_decentering_auto():
    rig = _rig("equidistant", 200.0)
    opts = RenderOptions(decentering=Decentering(p1=6e-4, p2=-4e-4))
    ds = make_dataset(rig, TARGET, 10, render=False, seed=7, options=opts, distance=(0.2, 0.55),
                                full=False, max_theta=97.0)
    rc = sf.calibrate_rig(_dets(ds, "left", seed=1), _dets(ds, "right", seed=2), TARGET, decentering="auto")
    assert rc.rig.left.model == rc.rig.right.model == "kannala_brandt_decentered"
    assert rc.info["model_choice"]["left"]["chosen"] == "kannala_brandt_decentered"
    assert _rot_err_deg(rc.rig.R, rig.R) < 0.01 and np.linalg.norm(rc.rig.t - rig.t) < 1e-4
    with pytest.raises(sf.InputError, match="decentering"):
        sf.calibrate_rig(_dets(ds, "left"), _dets(ds, "right"), TARGET, decentering="maybe")


# -- provenance and files ---------------------------------------------------------------------------------


def test_results_carry_provenance_and_round_trip(tmp_path):
    ds = _data(n=10)
    rc = sf.calibrate_rig(_dets(ds, "left"), _dets(ds, "right", seed=3), TARGET)
    meta = rc.rig.left.meta["calibration"]
    assert meta["n_views"] == 10 and meta["rms_px"] == pytest.approx(rc.left.rms)
    assert meta["target"] == TARGET.to_dict() and "mu held fixed" in meta["gauge"]
    assert len(meta["per_view"]) == 10 and set(meta["param_std"]) == set(rc.left.param_names)
    assert "command" in rc.rig.meta and "tool" in rc.rig.meta
    sf.save_rig(rc.rig, tmp_path / "rig.json")
    back = sf.load_rig(tmp_path / "rig.json")
    assert np.allclose(back.R, rc.rig.R) and np.allclose(back.covariance, rc.rig.covariance)
    assert np.allclose(back.left.covariance, rc.rig.left.covariance)
    assert back.meta["calibration"]["rms_px"] == pytest.approx(rc.rms)
    # the joint covariance travels in the rig file, exactly, and still matches the cameras
    np.testing.assert_array_equal(back.joint_covariance, rc.joint_covariance)
    assert back.calibration_names == rc.joint_names
    pl = back.left.params.size
    np.testing.assert_array_equal(back.joint_covariance[:pl, :pl], back.left.covariance)
    np.testing.assert_array_equal(back.joint_covariance[-6:, -6:], back.covariance)


def test_split_halves_cross_validation():
    from stereo_fisheye.compare import split_halves

    out = split_halves(_dets(_data(n=12)), TARGET)
    d = out["difference"]
    assert d["rms"] < 0.1 and d["n"] > 1000
    # independent noise: the halves agree within both covariances, and the two are close
    assert d["within_uncertainty"] is True and d["mean_chi2"] < 4 and d["frac_within_95"] > 0.85
    assert d["mean_chi2_formal"] >= d["mean_chi2"] and d["expected_median_px_formal"] <= d["expected_median_px"]
    assert d["mean_chi2_formal"] < 1.6 * d["mean_chi2"]
    assert d["inflation"]["a"] == out["a"].info["uncertainty"]["max_variance_ratio"]
    assert out["a"].n_views == 6 and out["b"].n_views == 6
    with pytest.raises(sf.InputError, match="at least 6"):
        split_halves(_dets(_data())[:4], TARGET)


# -- end to end from rendered images ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def rendered_rig_dir(tmp_path_factory):
    """Six rendered stereo pairs, 400 x 300, written as left/NNNN.png and right/NNNN.png."""
    d = tmp_path_factory.mktemp("rigcal")
    rig = make_rig("equidistant", 200.0, image_size=(400, 300))
    target = sf.CircleGridTarget(5, 6, 0.05, 0.015)
    sf.save_target(target, d / "target.yaml")
    make_dataset(rig, target, 6, out_dir=d, seed=4, distance=(0.25, 0.5),
                           options=RenderOptions(supersample=2))
    return d, rig, target


@pytest.mark.slow
def test_calibrate_from_rendered_images_with_redetection(rendered_rig_dir):
    d, rig, target = rendered_rig_dir
    paths = sorted((d / "left").glob("*.png"))
    cal = sf.calibrate_camera(paths, target)
    once = sf.calibrate_camera(paths, target, redetect=False)
    assert cal.names[0] == "0000.png"
    # detection again with the calibrated camera is kept only when it lowers the error
    assert cal.info["redetect_rounds"] in (0, 1, 2) and cal.rms <= once.rms
    assert (cal.info["redetect_rounds"] == 0) == (cal.rms == once.rms)
    # six small views: a weak calibration, still well under a pixel over the whole field
    assert _projection_difference(rig.left, cal.camera, 85.0)["rms"] < 0.4
    # the model is chosen on the final (bias-corrected) detections, and the choice is kept with the result
    choice = cal.camera.meta["calibration"]["model_choice"]
    assert choice == cal.info["model_choice"] and choice["chosen"] == cal.camera.model
    assert cal.camera.meta["calibration"]["redetect_rounds"] == cal.info["redetect_rounds"]
    rc = sf.calibrate_rig(paths, sorted((d / "right").glob("*.png")), target)
    assert set(rc.rig.meta["calibration"]["model_choice"]) == {"left", "right"}
    assert rc.rig.meta["calibration"]["model_choice"] == rc.info["model_choice"]


# -- command line -------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_cli_calibrate_and_calibrate_rig(rendered_rig_dir, capsys):
    from stereo_fisheye.cli import main

    d, rig, _ = rendered_rig_dir
    out = d / "camera.json"
    rc = main(["calibrate", "--images", str(d / "left"), "--target", str(d / "target.yaml"), "-o", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and out.is_file()
    assert "rms" in text and "worst views" in text and "parameter" in text and "fixed (gauge)" in text
    cam = sf.load_camera(out)
    assert cam.covariance is not None and cam.meta["calibration"]["n_views"] == 6
    assert _projection_difference(rig.left, cam, 85.0)["rms"] < 0.4
    out_rig = d / "rig.json"
    rc = main(["calibrate-rig", "--left", str(d / "left"), "--right", str(d / "right"),
               "--target", str(d / "target.yaml"), "-o", str(out_rig)])
    text = capsys.readouterr().out
    assert rc == 0 and "X_right = R X_left + t" in text and "baseline" in text
    assert "rig uncertainty: stated std = formal std x" in text and "the 6 pairs scatter" in text and "std/formal" in text
    back = sf.load_rig(out_rig)
    # six small pairs: a weak rig, but its error is within what its covariance says
    err = np.r_[rotation_vector(back.R @ rig.R.T), back.t - rig.t]
    std = np.sqrt(np.diag(back.covariance))
    assert np.all(np.abs(err) < 4 * std), (err, std)
    assert _rot_err_deg(back.R, rig.R) < 0.2 and np.linalg.norm(back.t - rig.t) < 2e-3


def test_cli_refuses_to_write_over_an_input_and_bad_target(tmp_path, capsys):
    from stereo_fisheye.cli import main

    (tmp_path / "imgs").mkdir()
    img = tmp_path / "imgs" / "a.png"
    from stereo_fisheye.imaging.read import write_image

    write_image(img, np.zeros((20, 20), np.uint8))
    sf.save_target(TARGET, tmp_path / "t.yaml")
    rc = main(["calibrate", "--images", str(tmp_path / "imgs"), "--target", str(tmp_path / "t.yaml"), "-o", str(img)])
    assert rc == 2 and "refusing to overwrite an input" in capsys.readouterr().err
    (tmp_path / "bad.yaml").write_text("type: hexagons\n")
    rc = main(["calibrate", "--images", str(tmp_path / "imgs"), "--target", str(tmp_path / "bad.yaml"),
               "-o", str(tmp_path / "c.json")])
    assert rc == 2 and "unknown target type" in capsys.readouterr().err


def test_cli_calibrate_from_a_detections_file_with_split_halves(tmp_path, capsys):
    from stereo_fisheye.cli import main
    from stereo_fisheye.io.files import write_json

    dets = _dets(_data(n=12))
    write_json(tmp_path / "dets.json", {"format": "stereo-fisheye/detections", "version": 1,
                                           "images": [{"image": f"im{i}.png", "detection": d.to_dict()}
                                                      for i, d in enumerate(dets)]})
    sf.save_target(TARGET, tmp_path / "t.yaml")
    rc = main(["calibrate", "--detections", str(tmp_path / "dets.json"), "--target", str(tmp_path / "t.yaml"),
               "-o", str(tmp_path / "cam.json"), "--split-halves", "--compare-models"])
    text = capsys.readouterr().out
    assert rc == 0 and "split halves" in text and "pinhole_brown" in text and "im0.png" not in text.split("worst views")[0]
    # the stated uncertainty beside the formal one, for the camera and for the split halves
    assert "std/formal" in text and "uncertainty: stated std = formal std x" in text and "the 12 views scatter" in text
    assert "stated covariances: expected median" in text and "agree within their stated uncertainty" in text
    assert "formal covariances: expected median" in text
    cam = sf.load_camera(tmp_path / "cam.json")
    sh = cam.meta["calibration"]["split_halves"]
    assert sh["rms"] < 0.1 and sh["within_uncertainty"] is True and sh["mean_chi2_formal"] >= sh["mean_chi2"]
    # the data are an equisolid lens: it and the general polynomial fit best, pinhole + Brown worst
    ranked = [f["model"] for f in cam.meta["calibration"]["model_comparison"]]
    assert set(ranked[:2]) == {"kannala_brandt", "equisolid"}
    assert _projection_difference(_rig().left, cam, 85.0)["rms"] < 0.05


def test_board_warp_jacobian_matches_finite_differences():
    """The two shared deflection columns (and everything else, with a bent board) vs central differences."""
    from stereo_fisheye.calibrate.options import _warp_frame

    st, obs = _small_rig_problem(np.array([0.003, -0.002]), _warp_frame(TARGET), True)
    layout = Layout(st)
    assert layout.warp_col == layout.n_cam - 2
    _assert_jacobian_matches_finite_differences(st, obs)


def _bent_dets(c_m, noise=NOISE, seed=0, side="left", n=12):
    """Detections of a board bent by (c_x, c_y) = c_m metres (poses in the left frame)."""
    from stereo_fisheye.calibrate.options import _warp_frame

    ds, rig = _data(n=n), _rig()
    cam = rig.left if side == "left" else rig.right
    rng = np.random.default_rng(seed)
    out = []
    for i, (R, t) in enumerate(ds.poses):
        _, vis = ds.true_points(i, side)
        ids = np.flatnonzero(vis)
        X = TARGET.points()[ids].copy()
        X[:, 2] += warp_basis(_warp_frame(TARGET), X) @ np.asarray(c_m)
        p = X @ R.T + t
        q = cam.project(p if side == "left" else p @ rig.R.T + rig.t)
        out.append(sf.Detection(q + rng.normal(0, noise, q.shape), ids, (1280, 960)))
    return out


@pytest.mark.parametrize("c_mm", [(0.0, 0.0), (2.0, -1.0)])
def test_board_warp_recovers_the_true_deflection(c_mm):
    cal = sf.calibrate_camera(_bent_dets(np.array(c_mm) / 1000), TARGET, board_warp=True)
    d = cal.info["board_deflection"]
    assert np.all(np.abs(np.array(d["c_mm"]) - c_mm) < 4 * np.array(d["std_mm"])), d
    assert np.all(np.array(d["std_mm"]) < 0.02)  # mm
    assert cal.rms == pytest.approx(NOISE * np.sqrt(2), rel=0.15)
    assert _projection_difference(_rig().left, cal.camera, 85.0)["rms"] <= 0.05


def test_a_bent_board_fitted_flat_biases_the_lens():
    cal = sf.calibrate_camera(_bent_dets(np.array([0.002, -0.001])), TARGET)
    assert "board_deflection" not in cal.info
    assert cal.rms > 5 * NOISE * np.sqrt(2)
    assert _projection_difference(_rig().left, cal.camera, 85.0)["rms"] > 0.5


def test_board_warp_must_be_a_bool():
    with pytest.raises(sf.InputError, match="board_warp"):
        sf.calibrate_camera(_dets(_data()), TARGET, board_warp="yes")
    with pytest.raises(sf.InputError, match="board_warp"):
        sf.calibrate_rig(_dets(_data()), _dets(_data(), "right"), TARGET, board_warp=1)


def test_board_warp_needs_four_views():
    dets = _bent_dets([0.002, -0.001])
    with pytest.raises(sf.InputError, match="at least 4 views"):
        sf.calibrate_camera(dets[:3], TARGET, board_warp=True)
    with pytest.raises(sf.InputError, match="at least 4 views"):  # None entries do not count
        sf.calibrate_camera(dets[:3] + [None, None], TARGET, board_warp=True)
    with pytest.raises(sf.InputError, match="left board_warp=True needs at least 4 views"):
        sf.calibrate_rig(dets[:3], _bent_dets([0.002, -0.001], side="right")[:3], TARGET, board_warp=True)


def test_board_warp_rig_recovers_the_deflection_and_the_rig():
    c_mm = np.array([2.0, -1.0])
    rc = sf.calibrate_rig(_bent_dets(c_mm / 1000), _bent_dets(c_mm / 1000, side="right", seed=1), TARGET,
                          board_warp=True)
    d = rc.info["board_deflection"]
    assert np.all(np.abs(np.array(d["c_mm"]) - c_mm) < 4 * np.array(d["std_mm"])), d
    assert np.all(np.array(d["std_mm"]) < 0.02)
    assert rc.rig.meta["calibration"]["board_deflection"] == d
    assert rc.left.info["board_deflection"] == d == rc.right.info["board_deflection"]
    assert rc.rms == pytest.approx(NOISE * np.sqrt(2), rel=0.15)
    truth = _rig()
    assert np.linalg.norm(rc.rig.t - truth.t) < 1e-3  # m
    assert _projection_difference(truth.right, rc.rig.right, 85.0)["rms"] <= 0.05


def test_board_deflection_metadata_round_trip(tmp_path):
    """The fitted deflection is in the saved camera's metadata; the camera loads as an ordinary one."""
    from stereo_fisheye.camera import load_camera, save_camera

    cal = sf.calibrate_camera(_bent_dets([0.002, -0.001]), TARGET, board_warp=True)
    d = cal.info["board_deflection"]
    assert cal.camera.meta["calibration"]["board_deflection"] == d
    assert d["frame_m"] == pytest.approx([0.16, 0.12, 0.16, 0.12])  # the 9 x 7 grid at 0.04 m, id 0 at 0
    assert d["model"] == WARP_MODEL
    save_camera(cal.camera, tmp_path / "cam.json")
    cam = load_camera(tmp_path / "cam.json")
    back = cam.meta["calibration"]["board_deflection"]
    assert set(back) == set(d) and back["model"] == d["model"]
    for k in set(d) - {"model"}:  # lists of numbers (JSON round trip)
        assert back[k] == pytest.approx(d[k], rel=1e-12), k
    rays = np.array([[0.3, -0.2, 1.0], [1.0, 0.5, -0.1]])
    assert np.allclose(cam.project(rays)[0], cal.camera.project(rays)[0], equal_nan=True)
    assert TARGET.points()[:, 2].max() == 0.0  # the target is not bent by the fit


def test_cli_calibrate_board_warp_prints_the_deflection(tmp_path, capsys):
    from stereo_fisheye.cli import main
    from stereo_fisheye.io.files import write_json

    write_json(tmp_path / "dets.json", {"format": "stereo-fisheye/detections", "version": 1,
                                           "images": [{"image": f"im{i}.png", "detection": d.to_dict()}
                                                      for i, d in enumerate(_bent_dets([0.002, -0.001]))]})
    sf.save_target(TARGET, tmp_path / "t.yaml")
    args = ["calibrate", "--detections", str(tmp_path / "dets.json"), "--target", str(tmp_path / "t.yaml")]
    assert main([*args, "-o", str(tmp_path / "flat.json")]) == 0
    assert "board deflection" not in capsys.readouterr().out
    assert main([*args, "-o", str(tmp_path / "cam.json"), "--board-warp"]) == 0
    text = capsys.readouterr().out
    d = sf.load_camera(tmp_path / "cam.json").meta["calibration"]["board_deflection"]
    c, s = d["c_mm"], d["std_mm"]
    assert f"board deflection: c_x {c[0]:.3f} +- {s[0]:.3f} mm, c_y {c[1]:.3f} +- {s[1]:.3f} mm" in text
    assert c == pytest.approx([2.0, -1.0], abs=0.05)
    rms = [sf.load_camera(tmp_path / f).meta["calibration"]["rms_px"] for f in ("flat.json", "cam.json")]
    assert rms[1] < rms[0] / 5


@pytest.mark.parametrize("workers", ["1", "2"])
def test_rig_sides_in_processes_same_result_and_errors(monkeypatch, workers):
    """The two cameras' own fits run in forked processes where there are cores: the result is the
    one-process result, and a side that cannot be calibrated is reported by name from its process."""
    from stereo_fisheye.calibrate import views

    ds = _data(n=8)
    L, R = _dets(ds, "left"), _dets(ds, "right", seed=3)
    monkeypatch.setenv("STEREO_FISHEYE_WORKERS", "1")
    one = sf.calibrate_rig(L, R, TARGET)
    monkeypatch.setenv("STEREO_FISHEYE_WORKERS", workers)
    forked = []
    real = views._run_forked

    def spy(fns):
        forked.append(views._can_fork())
        return real(fns)

    monkeypatch.setattr("stereo_fisheye.calibrate.rig._run_forked", spy)
    rc = sf.calibrate_rig(L, R, TARGET)
    assert forked == [workers == "2"]
    np.testing.assert_allclose(rc.rig.right.params, one.rig.right.params, rtol=1e-9)
    np.testing.assert_allclose(rc.rig.t, one.rig.t, atol=1e-12)
    assert rc.info["model_choice"] == one.info["model_choice"]
    bad = [None] * 6 + list(R[6:])  # the right camera sees the board in 2 pairs only
    with pytest.raises(sf.CalibrationError, match=r"right camera: only 2 usable view"):
        sf.calibrate_rig(L, bad, TARGET)
