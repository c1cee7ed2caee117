"""Calibration covariance: the formal one, and the view-clustered estimate (CR2 leverage correction,
Ledoit-Wolf shrinkage) that enlarges it where views disagree more than pixel noise predicts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .problem import Blocks, Layout, Observations, State, evaluate
from .solver import Normal, add_prior, normal_equations


def covariance(st: State, obs: Observations, weights: np.ndarray | None = None) -> tuple[np.ndarray, Layout, float]:
    """``(cov, layout, s2)``: the formal covariance of the camera block (intrinsics, rig), ``s2 * S^-1``.

    ``S`` is the Schur complement of the pose blocks in ``J^T W J``: its inverse is exactly the
    camera block of the inverse normal matrix, i.e. the covariance with the poses marginalised.
    ``s2`` is the weighted residual variance ``sum w |e|^2 / (2 N - n_free)`` (1 when the
    weights are inverse variances and the model fits).  ``inf`` when ``S`` is singular.  What
    users are given is :func:`uncertainty`'s ``stated`` covariance.
    """
    u = uncertainty(st, obs, weights, clustered=False)
    return u.formal, u.layout, u.s2


def _residual_variance(Ne: Normal, w: np.ndarray, layout: Layout) -> float:
    """``sum w |e|^2 / (2 N - n_free)`` over the observations that count (the priors left out)."""
    return (Ne.cost - Ne.prior) / max(2 * int((w > 0).sum()) - layout.n, 1)


def _schur(Ne: Normal) -> np.ndarray:
    """``S = U - sum_p W_p V_p^-1 W_p^T``: the normal matrix of the camera block, poses eliminated
    (raises LinAlgError when a pose block is singular)."""
    nc = Ne.U.shape[0]
    Vinv = np.linalg.inv(Ne.V) if Ne.V.shape[0] else Ne.V
    WV = np.swapaxes(Ne.W @ Vinv, 0, 1).reshape(nc, -1)
    S = Ne.U - WV @ np.swapaxes(Ne.W, 0, 1).reshape(nc, -1).T
    return 0.5 * (S + S.T)


def view_clusters(obs: Observations, weights: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """``(cluster (N,), n_clusters)``: the independent units of a calibration's errors.

    A cluster is one input view (for a rig: one pair, both images), merged with every other view
    it shares a board pose with, so that each free board pose lies inside one cluster (which the
    marginalisation in :func:`uncertainty` needs).  Observations with zero weight get -1.
    """
    from scipy.sparse.csgraph import connected_components

    use = np.ones(obs.n, dtype=bool) if weights is None else np.asarray(weights, float) > 0
    if not use.any():
        return np.full(obs.n, -1, dtype=np.int64), 0
    views, vi = np.unique(obs.view[use], return_inverse=True)
    poses, pi = np.unique(obs.pose[use], return_inverse=True)
    nv = views.size
    g = sp.coo_matrix((np.ones(vi.size), (vi, nv + pi)), shape=(nv + poses.size, nv + poses.size))
    n, lab = connected_components(g, directed=False)
    out = np.full(obs.n, -1, dtype=np.int64)
    # number the clusters by their first view
    first = np.full(n, np.iinfo(np.int64).max)
    np.minimum.at(first, lab[:nv], np.arange(nv))
    order = np.argsort(np.argsort(first))
    out[use] = order[lab[vi]]
    return out, int(n)


@dataclass
class Uncertainty:
    """Covariances of the camera block (free intrinsics, then the rig transform), poses marginalised.

    Units are those of the parameters (pixels for ``mv, u0, v0``, radians and metres for the rig
    transform); rows and columns in :class:`Layout` order (``layout.intr_cols``, ``layout.rig_col``).

    Attributes
    ----------
    formal : (n_cam, n_cam)
        ``s2 S^-1``: right when every residual is independent with variance ``s2 / w``.
    clustered : (n_cam, n_cam) or None
        The view-clustered sandwich ``S^-1 (sum_v g~_v g~_v^T) S^-1`` with leverage-corrected
        scores (:func:`uncertainty`), before shrinkage; None with too few clusters.
    stated : (n_cam, n_cam)
        What a user is given: the formal covariance, enlarged along the directions where the
        (shrunk) clustered estimate is larger.  Never smaller than ``formal`` (``stated - formal``
        is positive semi-definite); ``formal`` itself with too few clusters.
    ratios : (n_cam,)
        Eigenvalues of the shrunk clustered covariance relative to the formal one, descending
        (variance ratios along the principal directions; ``stated`` uses ``max(ratio, 1)``);
        empty without a clustered estimate.
    n_clusters : int
        Independent units (views, or pairs for a rig; see :func:`view_clusters`).
    s2 : float
        Weighted residual variance ``sum w |e|^2 / (2 N - n_free)``.
    layout : Layout
    note : str or None
        Why no clustered estimate was made.
    shrinkage : float
        Ledoit-Wolf weight of the scaled identity (0: the clustered estimate as it is, 1: a single
        scale factor on the formal covariance).
    scores : (n_clusters, n_cam) or None
        Leverage-corrected cluster scores whitened by the formal covariance (``sum x x^T`` is the
        unshrunk ratio matrix; ``I`` on average when the formal covariance is right).
    """

    formal: np.ndarray
    clustered: np.ndarray | None
    stated: np.ndarray
    ratios: np.ndarray
    n_clusters: int
    s2: float
    layout: Layout
    note: str | None = None
    shrinkage: float = 0.0
    scores: np.ndarray | None = None


def _cluster_sums(B: Blocks, e: np.ndarray, w: np.ndarray, Ne: Normal, layout: Layout, cl: np.ndarray, n_cl: int):
    """Per cluster: the camera-block score with the poses marginalised, ``g_v`` (C, nc), and the
    cluster's share of the Schur complement, ``S_v`` (C, nc, nc).

    ``g_v = sum_v J_c^T W e - sum_{p in v} W_p V_p^-1 g_p`` and ``S_v = U_v - sum_{p in v}
    W_p V_p^-1 W_p^T`` (``U_v``: the cluster's rows of ``J_c^T W J_c``); ``sum_v S_v = S``.
    """
    nc = layout.n_cam
    G = np.zeros((n_cl, nc))
    Sv = np.zeros((n_cl, nc, nc))
    ew = np.where((w > 0)[:, None], e, 0.0) * w[:, None]
    for sel, cols, J in B.cam_groups:
        c = cl[sel]
        m = c >= 0
        if not m.any() or cols.size == 0:
            continue
        Js, cs = J[m], c[m]
        ws = w[sel][m]
        order = np.argsort(cs, kind="stable")
        Js, cs, ws = Js[order], cs[order], ws[order]
        k = cols.size
        J2 = Js.reshape(-1, k)  # rows (2 n, k), each cluster's rows contiguous
        Jw2 = (Js * ws[:, None, None]).reshape(-1, k)
        e2 = ew[sel][m][order].reshape(-1)
        starts = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
        ends = np.r_[starts[1:], cs.size]
        for v, a, b in zip(cs[starts].tolist(), (2 * starts).tolist(), (2 * ends).tolist()):
            G[v, cols] += J2[a:b].T @ e2[a:b]
            Sv[v, cols[:, None], cols[None, :]] += Jw2[a:b].T @ J2[a:b]
    P = layout.n_pose
    if P:
        pose_cl = np.full(P, -1, dtype=np.int64)
        m = (B.pose_idx >= 0) & (cl >= 0)
        pose_cl[B.pose_idx[m]] = cl[m]
        ok = pose_cl >= 0
        Vinv = np.linalg.inv(Ne.V[ok])
        WV = Ne.W[ok] @ Vinv  # (p, nc, 6)
        np.add.at(G, pose_cl[ok], -(WV @ Ne.gp[ok][:, :, None])[:, :, 0])
        np.add.at(Sv, pose_cl[ok], -(WV @ np.swapaxes(Ne.W[ok], 1, 2)))
    return G, 0.5 * (Sv + np.swapaxes(Sv, 1, 2))


def uncertainty(st: State, obs: Observations, weights: np.ndarray | None = None, *,
                min_clusters: int | None = None, leverage_max: float = 0.99, shrink: bool = True,
                clustered: bool = True) -> Uncertainty:
    """Formal, view-clustered and stated covariance of the camera block at a least-squares optimum.

    One evaluation of the Jacobian at the solution and small dense algebra: no refit.

    * Formal: ``s2 S^-1`` (``S``: Schur complement of the pose blocks in ``J^T W J``), right when
      every residual is independent.  Real residuals are correlated within a view (a board that
      is not flat, blur, lens-model misfit where the view lies), so the views scatter more than
      independent pixel noise predicts and the formal covariance is too small.
    * Clustered ("sandwich"): the per-cluster score of the camera block with the poses
      marginalised, ``g_v = J_cv^T W e_v - sum_{p in v} W_p V_p^-1 g_p`` (the second term
      vanishes at the optimum, where every pose gradient does), gives ``S^-1 (sum_v g_v g_v^T)
      S^-1``.  The fitted residuals understate the errors (the scores sum to zero, and each
      cluster pulls the fit towards itself), so each score is corrected with its cluster's
      leverage ``T_v = S^-1/2 S_v S^-1/2`` (``S_v``: the cluster's share of ``S``) as
      ``g~_v = S^1/2 (I - T_v)^-1/2 S^-1/2 g_v`` (Bell and McCaffrey's CR2, here in the
      marginalised parameter space; eigenvalues of ``T_v`` capped at ``leverage_max``).  For
      independent noise this makes the estimate unbiased for the formal covariance.
    * Shrinkage: the clustered estimate has at most ``n_clusters`` degrees of freedom, and with
      as few views as calibrations use its eigenvalues relative to the formal one spread far
      from the truth (with 12 views and 8 parameters, from ~0.02 to ~3.4 for independent noise).
      Whitened by the formal covariance (``x_v``; ``M = sum x_v x_v^T``), ``M`` is shrunk towards
      ``mean(eig(M)) I`` with the Ledoit-Wolf weight (:func:`_shrink`): noise is shrunk away, a
      real excess along some directions survives.
    * Stated: with the shrunk ``M = Q L Q^T``, ``C = C_f^1/2 Q max(L, 1) Q^T C_f^1/2``: the
      formal covariance, enlarged along each direction where the views disagree more than it
      predicts, never smaller.

    Parameters
    ----------
    st, obs : State, Observations
        At the least-squares solution of ``sum w |e|^2``.
    weights : (N,) array, optional
        The fit's weights (zero: left out); default 1.
    min_clusters : int, optional
        Fewest clusters for the clustered estimate (default 6); with fewer, ``stated`` is the
        formal covariance and ``note`` says why.
    leverage_max : float
        Cap on the leverage eigenvalues (a cluster that alone fixes a direction).
    shrink : bool
        Apply the shrinkage (False: ``max(L, 1)`` of the raw clustered estimate).
    clustered : bool
        False: the formal covariance only (``stated`` is it; for fits whose covariance nobody
        is given, e.g. the single-camera fits inside a rig calibration).

    Returns
    -------
    Uncertainty
        All covariances ``inf`` when the normal matrix is singular.
    """
    layout = Layout(st)
    e, valid, B = evaluate(st, obs, True, layout)
    w = np.ones(obs.n) if weights is None else np.asarray(weights, float)
    w = np.where(valid, w, 0.0)
    # a lens's prior (a regularised model) is part of the normal matrix: the covariance includes it
    Ne = add_prior(normal_equations(e, B, w, layout), st, layout)
    s2 = _residual_variance(Ne, w, layout)
    nc = layout.n_cam
    empty = np.zeros(0)
    if nc == 0:
        z = np.zeros((0, 0))
        return Uncertainty(z, None, z, empty, 0, s2, layout, "no free camera parameter")
    try:
        S = _schur(Ne)
        d = 1.0 / np.sqrt(np.maximum(np.diag(S), 1e-300))  # scaled: parameters of very different units
        L = np.linalg.cholesky(S * d[:, None] * d[None, :])
    except np.linalg.LinAlgError:
        inf = np.full((nc, nc), np.inf)
        return Uncertainty(inf, None, inf, empty, 0, s2, layout, "singular normal matrix")
    Linv = np.linalg.inv(L)
    R = d[:, None] * Linv.T  # R R^T = S^-1
    formal = s2 * (R @ R.T)
    if not clustered:
        return Uncertainty(formal, None, formal.copy(), empty, 0, s2, layout, "formal covariance only (not asked for)")
    cl, n_cl = view_clusters(obs, w)
    need = 6 if min_clusters is None else int(min_clusters)
    if n_cl < need:
        return Uncertainty(formal, None, formal.copy(), empty, n_cl, s2, layout,
                           f"{n_cl} views: too few for the view-clustered estimate (at least {need})")
    G, Sv = _cluster_sums(B, e, w, Ne, layout, cl, n_cl)
    H = (G * d) @ Linv.T  # h_v = R^T g_v  (rows)
    T = Linv @ (Sv * d[:, None] * d[None, :]) @ Linv.T  # T_v = R^T S_v R
    lam, U = np.linalg.eigh(0.5 * (T + np.swapaxes(T, 1, 2)))
    f = 1.0 / np.sqrt(1.0 - np.clip(lam, 0.0, leverage_max))
    Ht = (U @ (f * (np.swapaxes(U, 1, 2) @ H[:, :, None])[:, :, 0])[:, :, None])[:, :, 0]  # (I - T_v)^-1/2 h_v
    Bt = Ht.T @ Ht
    clustered = R @ Bt @ R.T
    X = Ht / np.sqrt(max(s2, 1e-300))  # whitened by the formal covariance: sum x x^T = I if it is right
    M = X.T @ X
    alpha = 0.0
    if shrink:
        M, alpha = _shrink(X, M)
    ratios, Q = np.linalg.eigh(M)
    Rq = R @ Q
    stated = s2 * (Rq * np.maximum(ratios, 1.0)) @ Rq.T
    return Uncertainty(formal, 0.5 * (clustered + clustered.T), 0.5 * (stated + stated.T), ratios[::-1].copy(),
                       n_cl, s2, layout, shrinkage=alpha, scores=X)


def _shrink(X: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, float]:
    """Ledoit-Wolf shrinkage of ``M = sum_v x_v x_v^T`` towards ``mean(eig(M)) * I``.

    ``(M_shrunk, alpha)``.  The weight ``alpha = min(1, b^2 / d^2)`` compares the sampling variance
    of ``M`` (``b^2 = sum_v |x_v x_v^T - M / V|^2``) with its spread about the scaled identity
    (``d^2 = |M - m I|^2``): noise alone (independent residuals, few views) spreads the eigenvalues
    of a sample covariance far from their true values, and is shrunk away; a real excess along a
    few directions survives.
    """
    V, p = X.shape
    m = float(np.trace(M)) / p
    D = M - m * np.eye(p)
    d2 = float(np.sum(D * D))
    outer = X[:, :, None] * X[:, None, :] - M / V
    b2 = float(np.sum(outer * outer))
    alpha = 1.0 if d2 <= 0 else min(1.0, b2 / d2)
    return alpha * m * np.eye(p) + (1 - alpha) * M, alpha
