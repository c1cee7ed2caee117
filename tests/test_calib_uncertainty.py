"""Honest calibration uncertainty: the view-clustered covariance against brute force and Monte Carlo.

Synthetic views (projected points, no images) of a checkerboard through a Kannala-Brandt camera
like the real GMSL lens.  The truth is known, so the spread of the estimates over noise seeds is
the covariance to be stated; with independent pixel noise the formal covariance is right, with
per-view correlated errors (a smooth warp of each view's points) it is far too small.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
from scipy.stats import chi2

import stereo_fisheye as sf
from stereo_fisheye.calibrate.problem import Layout, Observations, State, evaluate, jacobian_sparse
from stereo_fisheye.calibrate.solver import apply_step, levenberg_marquardt
from stereo_fisheye.calibrate.uncertainty import covariance, uncertainty, view_clusters
from stereo_fisheye.synthetic.render import make_dataset, make_rig

CAM = sf.CameraModel("kannala_brandt", [1.006, -0.055, 0.014, -0.0149, 0.0044, 288.2, 288.7, 399.4, 271.8],
                     (800, 503))
TARGET = sf.CheckerboardTarget(6, 8, 0.039)
FREE = np.array([n != "mu" for n in CAM.param_names])
CENTRE = np.array([399.5, 251.0])


@lru_cache(maxsize=None)
def _views(n: int, seed: int = 3):
    ds = make_dataset(CAM, TARGET, n, render=False, seed=seed, distance=(0.25, 0.8), full=False)
    out = []
    for i in range(n):
        q, vis = ds.true_points(i)
        ids = np.flatnonzero(vis)
        out.append((ids, q[ids]))
    return out, [p[0] for p in ds.poses], [p[1] for p in ds.poses]


def _warp(q: np.ndarray, rng, amp: float) -> np.ndarray:
    """A smooth per-view error field: random affine + quadratic in normalised image coordinates (px)."""
    c = (q - CENTRE) / 400.0
    feats = np.stack([c[:, 0] ** 2, c[:, 0] * c[:, 1], c[:, 1] ** 2], 1)
    return c @ rng.normal(0, amp, (2, 2)).T + rng.normal(0, amp, 2) + feats @ rng.normal(0, amp, (2, 3)).T


def _observations(n: int, rng, noise: float = 0.1, warp: float = 0.0, per_view: int | None = None,
                  pose_seed: int = 3):
    views, _, _ = _views(n, pose_seed)
    parts = []
    for i, (ids, q) in enumerate(views):
        if per_view is not None:
            keep = np.linspace(0, ids.size - 1, per_view).round().astype(int)
            ids, q = ids[keep], q[keep]
        qq = q + rng.normal(0, noise, q.shape)
        if warp:
            qq = qq + _warp(q, rng, warp)
        parts.append(Observations(np.zeros(ids.size, int), np.full(ids.size, i), TARGET.points()[ids], qq,
                                       np.full(ids.size, i), ids))
    return Observations.concat(parts)


def _fit(n: int, obs: Observations, pose_seed: int = 3) -> State:
    _, R, t = _views(n, pose_seed)
    st = State([CAM.lens], [CAM.params.copy()], [FREE.copy()], np.array(R), np.array(t), np.ones(n, bool))
    st, info = levenberg_marquardt(st, obs, None, 50, 1e-14)
    assert info.converged
    return st


def _monte_carlo(n_views: int, n_seeds: int, warp: float, seed: int = 0, **kw) -> dict:
    """Calibrations of ``n_seeds`` data sets, each with its own board poses and errors.

    Coverage is judged per data set (is the truth inside its stated 95 % region?), and the
    normalised errors ``err / std`` have unit spread when a covariance is right, whatever the poses.
    """
    rng = np.random.default_rng(seed)
    err, formal, stated, clustered = [], [], [], []
    for s in range(n_seeds):
        ps = 1000 * seed + s
        obs = _observations(n_views, rng, warp=warp, pose_seed=ps)
        st = _fit(n_views, obs, ps)
        u = uncertainty(st, obs, **kw)
        err.append((st.intr[0] - CAM.params)[FREE])
        formal.append(u.formal)
        stated.append(u.stated)
        clustered.append(u.clustered)
    err, formal, stated, clustered = map(np.array, (err, formal, stated, clustered))
    p = err.shape[1]
    q95 = chi2.ppf(0.95, p)

    def cover(C):
        m = np.einsum("si,si->s", err, np.linalg.solve(C, err[:, :, None])[:, :, 0])
        return float(np.mean(m <= q95)), np.mean(np.abs(err) / np.sqrt(np.diagonal(C, axis1=1, axis2=2)) <= 1.96, 0)

    cf, cf1 = cover(formal)
    cs, cs1 = cover(stated)
    std_ratio = np.sqrt(np.diagonal(stated, axis1=1, axis2=2) / np.diagonal(formal, axis1=1, axis2=2))
    # the clustered estimate relative to the formal one: tr(C_f^-1 C_cl) / p, averaged over the seeds
    trace_ratio = float(np.mean([np.trace(np.linalg.solve(f, c)) / p for f, c in zip(formal, clustered)]))

    def zspread(C):  # spread of err / std: 1 when the covariance is right
        return np.sqrt(np.mean(err**2 / np.diagonal(C, axis1=1, axis2=2), axis=0))

    return {"cover_formal": cf, "cover_stated": cs, "cover1_formal": cf1, "cover1_stated": cs1,
            "std_ratio": std_ratio.mean(0), "trace_ratio": trace_ratio,
            "z_formal": zspread(formal), "z_stated": zspread(stated)}


# -- the estimator against brute force -------------------------------------------------------------


def _dense(st, obs, w):
    """Whitened dense Jacobian, residuals and the full normal matrix (columns as Layout)."""
    J = jacobian_sparse(st, obs).toarray()
    e, _, _ = evaluate(st, obs, False)
    sw = np.repeat(np.sqrt(w), 2)
    return J * sw[:, None], e.reshape(-1) * sw


def _fd_cluster_gradients(st, obs, w, cl, n_cl, h=1e-6):
    """Gradient of each cluster's cost 0.5 sum w |e|^2 over every parameter, by central differences."""
    layout = Layout(st)
    nc = layout.n_cam

    def costs(dx):
        s = apply_step(st, dx[:nc], dx[nc:].reshape(-1, 6), layout)
        e, _, _ = evaluate(s, obs, False)
        c = 0.5 * w * np.sum(e * e, axis=1)
        return np.bincount(cl, weights=c, minlength=n_cl)

    G = np.zeros((n_cl, layout.n))
    for j in range(layout.n):
        dx = np.zeros(layout.n)
        dx[j] = h
        G[:, j] = (costs(dx) - costs(-dx)) / (2 * h)
    return G


def test_cluster_scores_are_the_pose_marginalised_gradients():
    """At the optimum each view's pose gradient vanishes, so its marginalised score is its camera-block
    gradient; the plain sandwich (no leverage correction) equals the dense one built from
    finite-difference gradients of each view's cost."""
    n = 6
    obs = _observations(n, np.random.default_rng(11), warp=0.4, per_view=14)
    st = _fit(n, obs)
    w = np.ones(obs.n)
    cl, n_cl = view_clusters(obs)
    assert n_cl == n and np.array_equal(cl, obs.view)
    G = _fd_cluster_gradients(st, obs, w, cl, n_cl)
    layout = Layout(st)
    nc = layout.n_cam
    # the pose part of every view's gradient is zero at the optimum (relative to the camera part)
    assert np.abs(G[:, nc:]).max() < 1e-6 * np.abs(G[:, :nc]).max()
    Jw, _ = _dense(st, obs, w)
    Ainv = np.linalg.inv(Jw.T @ Jw)
    brute = (Ainv @ (G.T @ G) @ Ainv)[:nc, :nc]
    u = uncertainty(st, obs, min_clusters=2, leverage_max=0.0)
    np.testing.assert_allclose(u.clustered, brute, rtol=2e-4, atol=1e-9 * np.abs(brute).max())
    # and the formal one is the camera block of s2 A^-1
    np.testing.assert_allclose(u.formal, u.s2 * Ainv[:nc, :nc], rtol=1e-6)


def _dense_cr2(st, obs, w, cl, n_cl):
    """CR2 in observation space: each cluster's whitened residual times (I - H_vv)^-1/2, H the full
    hat matrix; the camera block of A^-1 (sum_v J_v^T r~_v r~_v^T J_v) A^-1."""
    Jw, ew = _dense(st, obs, w)
    A = Jw.T @ Jw
    Ainv = np.linalg.inv(A)
    H = Jw @ Ainv @ Jw.T
    rows = np.repeat(cl, 2)
    B = np.zeros_like(A)
    for v in range(n_cl):
        r = rows == v
        lam, U = np.linalg.eigh(np.eye(r.sum()) - H[np.ix_(r, r)])
        rt = U @ ((U.T @ ew[r]) / np.sqrt(np.clip(lam, 1e-12, None)))
        s = Jw[r].T @ rt
        B += np.outer(s, s)
    nc = Layout(st).n_cam
    return (Ainv @ B @ Ainv)[:nc, :nc]


def test_leverage_correction_is_cr2_in_observation_space():
    n = 6
    obs = _observations(n, np.random.default_rng(12), warp=0.4, per_view=14)
    st = _fit(n, obs)
    cl, n_cl = view_clusters(obs)
    brute = _dense_cr2(st, obs, np.ones(obs.n), cl, n_cl)
    u = uncertainty(st, obs, min_clusters=2, leverage_max=1.0 - 1e-9)
    np.testing.assert_allclose(u.clustered, brute, rtol=1e-4, atol=1e-9 * np.abs(brute).max())


def _rig_problem(rng, n_pairs: int = 5, split: int = 2, per_view: int = 10):
    """A small weighted two-camera problem: pairs share a pose, pair ``split`` has one per side."""
    rig = make_rig("equidistant", 190.0, image_size=(640, 480))
    tgt = sf.CircleGridTarget(5, 6, 0.04, 0.01)
    ds = make_dataset(rig, tgt, n_pairs, render=False, seed=7, distance=(0.25, 0.6), full=True)
    parts, Rs, ts = [], [], []
    for i, (R, t) in enumerate(ds.poses):
        Rs.append(R)
        ts.append(t)
        pose_r = i
        if i == split:  # its right view gets a pose of its own
            pose_r = n_pairs + 0
        for c, side in enumerate(("left", "right")):
            q, vis = ds.true_points(i, side)
            ids = np.flatnonzero(vis)[:per_view]
            qq = q[ids] + rng.normal(0, 0.1 * (1 + c), (ids.size, 2)) + rng.normal(0, 0.3, 2)
            parts.append(Observations(np.full(ids.size, c), np.full(ids.size, i if c == 0 else pose_r),
                                           tgt.points()[ids], qq, np.full(ids.size, i), ids))
    Rs.append(ds.poses[split][0])
    ts.append(ds.poses[split][1])
    obs = Observations.concat(parts)
    free = np.array([n != "mu" for n in rig.left.param_names])
    st = State([rig.left.lens, rig.right.lens], [rig.left.params.copy(), rig.right.params.copy()],
                    [free, free.copy()], np.array(Rs), np.array(ts), np.ones(n_pairs + 1, bool), rig.R.copy(),
                    rig.t.copy(), True)
    w = np.where(obs.cam == 0, 1 / 0.1**2, 1 / 0.2**2)
    st, info = levenberg_marquardt(st, obs, w, 100, 1e-15)
    assert info.converged
    return st, obs, w


def test_rig_clusters_are_pairs_and_the_sandwich_matches_brute_force():
    st, obs, w = _rig_problem(np.random.default_rng(3))
    cl, n_cl = view_clusters(obs, w)
    # one cluster per pair: both images of a pair, also the pair whose right view has its own pose
    assert n_cl == 5 and np.array_equal(cl, obs.view)
    G = _fd_cluster_gradients(st, obs, w, cl, n_cl)
    Jw, _ = _dense(st, obs, w)
    Ainv = np.linalg.inv(Jw.T @ Jw)
    nc = Layout(st).n_cam
    assert nc == 4 + 4 + 6
    brute = (Ainv @ (G.T @ G) @ Ainv)[:nc, :nc]
    u = uncertainty(st, obs, w, min_clusters=2, leverage_max=0.0)
    np.testing.assert_allclose(u.clustered, brute, rtol=2e-4, atol=1e-9 * np.abs(brute).max())
    cr2 = uncertainty(st, obs, w, min_clusters=2, leverage_max=1.0 - 1e-9)
    np.testing.assert_allclose(cr2.clustered, _dense_cr2(st, obs, w, cl, n_cl), rtol=1e-4,
                               atol=1e-9 * np.abs(brute).max())


def test_view_clusters_merge_views_that_share_a_pose():
    z = np.zeros(7, dtype=np.int64)
    obs = Observations(z, np.array([0, 0, 1, 1, 2, 3, 3]), np.zeros((7, 3)), np.zeros((7, 2)),
                            np.array([5, 5, 6, 7, 8, 9, 9]), z)
    cl, n = view_clusters(obs)
    # views 6 and 7 share pose 1: one cluster; numbered by first appearance
    assert n == 4 and cl.tolist() == [0, 0, 1, 1, 2, 3, 3]
    cl, n = view_clusters(obs, np.array([1, 1, 1, 1, 0, 1, 1.0]))
    assert n == 3 and cl.tolist() == [0, 0, 1, 1, -1, 2, 2]
    cl, n = view_clusters(obs, np.zeros(7))
    assert n == 0 and (cl == -1).all()


def test_stated_is_never_smaller_than_formal():
    obs = _observations(8, np.random.default_rng(5), warp=0.3)
    st = _fit(8, obs)
    u = uncertainty(st, obs)
    assert u.clustered is not None and u.n_clusters == 8 and 0 <= u.shrinkage <= 1
    d = 1 / np.sqrt(np.diag(u.formal))
    assert np.linalg.eigvalsh((u.stated - u.formal) * d[:, None] * d[None, :]).min() > -1e-9
    assert u.ratios[0] > 2 and np.all(np.diff(u.ratios) <= 0)  # warped views: the excess is found
    raw = uncertainty(st, obs, shrink=False)
    assert raw.shrinkage == 0 and np.allclose(raw.clustered, u.clustered)
    assert np.linalg.eigvalsh((raw.stated - raw.formal) * d[:, None] * d[None, :]).min() > -1e-9


def test_too_few_views_fall_back_to_the_formal_covariance():
    obs = _observations(5, np.random.default_rng(6))
    st = _fit(5, obs)
    u = uncertainty(st, obs)
    assert u.clustered is None and u.ratios.size == 0 and "too few" in u.note
    np.testing.assert_array_equal(u.stated, u.formal)
    cov, _, s2 = covariance(st, obs)
    np.testing.assert_allclose(u.formal, cov, rtol=1e-9)
    assert u.s2 == pytest.approx(s2)


# -- Monte Carlo against the truth ------------------------------------------------------------------


def test_independent_noise_stated_is_close_to_formal_and_covers_at_the_nominal_rate():
    mc = _monte_carlo(12, 80, warp=0.0, seed=1)
    # the formal covariance is right here: normalised errors have unit spread (measured 1.03-1.15)
    assert np.all((mc["z_formal"] > 0.85) & (mc["z_formal"] < 1.2)), mc
    # the leverage-corrected clustered estimate is unbiased for it (measured 0.98) ...
    assert mc["trace_ratio"] == pytest.approx(1.0, abs=0.08), mc
    # ... and the stated one stays within a few percent of it (measured std x 1.07)
    assert np.all(mc["std_ratio"] < 1.12), mc
    # 95 % ellipsoids over the 8 free parameters (measured 0.91 / 0.95), each parameter's 95 % interval
    assert 0.88 <= mc["cover_formal"] <= 1.0 and 0.9 <= mc["cover_stated"] <= 1.0, mc
    assert np.all(mc["cover1_stated"] >= 0.88) and np.mean(mc["cover1_stated"]) <= 0.995, mc


def test_without_the_leverage_correction_the_clustered_estimate_is_too_small():
    mc = _monte_carlo(12, 30, warp=0.0, seed=1, leverage_max=0.0)
    assert mc["trace_ratio"] < 0.75, mc  # measured 0.58: the fit hides part of every view's error


def test_per_view_correlated_errors_formal_under_covers_stated_covers():
    mc = _monte_carlo(12, 80, warp=0.3, seed=2)
    # the truth: estimates scatter 1.7-3.3 times further than the formal covariance says
    assert np.all(mc["z_formal"] > 1.5), mc
    assert mc["cover_formal"] < 0.2 and np.mean(mc["cover1_formal"]) < 0.75, mc  # measured 0.01, 0.61
    # the stated covariance sees it: std x 2.3, normalised spread 0.89-1.51 (mean 1.12)
    assert np.all(mc["std_ratio"] > 1.6), mc
    assert np.all((mc["z_stated"] > 0.7) & (mc["z_stated"] < 1.75)) and np.mean(mc["z_stated"]) < 1.3, mc
    # coverage (measured 0.69 for the ellipsoid, 0.92 per parameter)
    assert mc["cover_stated"] > 0.55 and np.mean(mc["cover1_stated"]) > 0.88, mc


def test_degenerate_problems_say_why():
    obs = _observations(6, np.random.default_rng(8))
    st = _fit(6, obs)
    # a free board pose that no point sees: the normal matrix is singular
    bad = st.copy()
    bad.R_pose = np.concatenate([bad.R_pose, bad.R_pose[:1]])
    bad.t_pose = np.concatenate([bad.t_pose, bad.t_pose[:1]])
    bad.free_pose = np.ones(7, bool)
    u = uncertainty(bad, obs)
    assert u.note == "singular normal matrix" and np.isinf(u.stated).all() and u.clustered is None
    # nothing free in the camera block
    fixed = st.copy()
    fixed.free_intr = [np.zeros(CAM.params.size, bool)]
    u = uncertainty(fixed, obs)
    assert u.stated.shape == (0, 0) and u.note == "no free camera parameter"
    # formal only, when asked
    u = uncertainty(st, obs, clustered=False)
    assert u.clustered is None and "formal covariance only" in u.note and np.array_equal(u.stated, u.formal)
