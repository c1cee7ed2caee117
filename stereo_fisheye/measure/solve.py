"""The vectorised two-view solvers behind :func:`stereo_fisheye.triangulate`: the midpoint, Gauss-
Newton on both images' reprojection errors, and the covariance sandwich."""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from ..geometry.so3 import skew
from ..rig import StereoRig


class TriangulationStatus(IntEnum):
    """Why a point is (or is not) valid; :attr:`Triangulation.status` holds these codes."""

    OK = 0
    #: a pixel is not finite or does not unproject (outside the image of the valid range)
    INVALID_PIXEL = 1
    #: the two rays are parallel to within ``min_parallax``
    PARALLEL = 2
    #: the rays meet behind the left or the right camera
    BEHIND = 3
    #: the optimal solution left a camera's valid field of view, or its normal equations are singular
    OUT_OF_VIEW = 4
    #: Gauss-Newton did not converge within ``max_iter`` iterations
    NOT_CONVERGED = 5


def _components(J: np.ndarray, w: np.ndarray | None):
    """Rows of J (n, 2, 3) as 6 contiguous (n,) arrays, and the same times the weights."""
    c = np.ascontiguousarray(J.reshape(-1, 6).T)
    return c, (c if w is None else c * w)


def _normal_h(cl, wcl, cr, wcr):
    """The 6 unique entries (h00, h01, h02, h11, h12, h22) of ``H = J^T W J`` of both cameras."""
    out = []
    for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
        out.append(wcl[i] * cl[j] + wcl[i + 3] * cl[j + 3] + wcr[i] * cr[j] + wcr[i + 3] * cr[j + 3])
    return out


def _normal_g(wcl, wcr, rl, rr):
    """The 3 entries of ``g = J^T W r`` of both cameras."""
    lu, lv, ru, rv = rl[:, 0], rl[:, 1], rr[:, 0], rr[:, 1]
    return [wcl[i] * lu + wcl[i + 3] * lv + wcr[i] * ru + wcr[i + 3] * rv for i in range(3)]


def _normal_eq(Jl, Jr, rl, rr, wl, wr):
    """Weighted normal equations ``(h, g)`` of both cameras (see :func:`_normal_h`, :func:`_normal_g`).

    ``Jl, Jr`` (n, 2, 3) d(residual)/dX, ``rl, rr`` (n, 2) residuals, ``wl, wr`` (n,) weights or None.
    """
    cl, wcl = _components(Jl, wl)
    cr, wcr = _components(Jr, wr)
    return _normal_h(cl, wcl, cr, wcr), _normal_g(wcl, wcr, rl, rr)


def _cofactors(h):
    """Adjugate entries (A, B, C, D, E, F) and determinant of symmetric 3x3 matrices."""
    a, b, c, d, e, f = h
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    det = a * A + b * B + c * C
    return (A, B, C, D, E, F), det


def _solve(adj, det, g):
    """``H^-1 g`` from the adjugate (n,) entries; NaN where ``det`` is not positive."""
    A, B, C, D, E, F = adj
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(det > 0, 1.0 / det, np.nan)
    g0, g1, g2 = g
    return np.stack([(A * g0 + B * g1 + C * g2) * s, (B * g0 + D * g1 + E * g2) * s,
                     (C * g0 + E * g1 + F * g2) * s], axis=-1)


def _inverse(adj, det) -> np.ndarray:
    """(n, 3, 3) inverses from the adjugate; NaN where ``det`` is not positive."""
    A, B, C, D, E, F = adj
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(det > 0, 1.0 / det, np.nan)
    inv = np.empty(det.shape + (3, 3))
    inv[:, 0, 0] = A * s
    inv[:, 0, 1] = inv[:, 1, 0] = B * s
    inv[:, 0, 2] = inv[:, 2, 0] = C * s
    inv[:, 1, 1] = D * s
    inv[:, 1, 2] = inv[:, 2, 1] = E * s
    inv[:, 2, 2] = F * s
    return inv


class _View:
    """One camera as the estimators use it: the camera's own projection functions, called without
    re-validating arrays the estimator made itself (``nan_ok``)."""

    def __init__(self, cam):
        self.cam = cam
        self.lens = cam.lens
        self.params = cam.params

    def unproject(self, q):
        return self.cam.unproject_valid(q, nan_ok=True)

    def project(self, p):
        return self.cam.project_valid(p, nan_ok=True)

    def project_jacobians(self, p, with_params: bool = True):
        return self.cam.project_jacobians(p, nan_ok=True, with_params=with_params)


class _Pair:
    """The rig as the estimators use it (both views, ``R``, ``t``, the right centre)."""

    def __init__(self, rig: StereoRig):
        self.left = _View(rig.left)
        self.right = _View(rig.right)
        self.R = rig.R
        self.RT = np.ascontiguousarray(rig.R.T)
        self.t = rig.t
        self.c = -(rig.R.T @ rig.t)  # right centre in the left frame
        self.scale = min(_min_scale(rig.left), _min_scale(rig.right))


def _min_scale(cam) -> float:
    """Smallest pixels per radian of a ray's image over the field (radially and tangentially, at four
    azimuths), from the lens model's Jacobians: any registered model; 0 if it cannot be found (then
    :func:`_gn` never skips its checks)."""
    th = np.linspace(1e-4, cam.theta_max * (1 - 1e-9), 128)
    scales = []
    for phi in (0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi):
        c, s_ = np.cos(phi), np.sin(phi)
        st, ct = np.sin(th), np.cos(th)
        v = np.stack([st * c, st * s_, ct], -1)
        dv_radial = np.stack([ct * c, ct * s_, -st], -1)  # d v / d theta
        dv_tangential = np.stack([-s_ * np.ones_like(th), c * np.ones_like(th), np.zeros_like(th)], -1)  # (d v / d phi) / sin theta
        _, J, _, ok = cam.project_jacobians(v, nan_ok=True, with_params=False)
        with np.errstate(invalid="ignore"):
            for dv in (dv_radial, dv_tangential):
                sp = np.linalg.norm(np.einsum("nij,nj->ni", J, dv), axis=-1)
                scales.append(np.where(ok, sp, np.nan))
    allv = np.stack(scales)
    with np.errstate(all="ignore"):
        m = float(np.nanmin(allv)) if np.isfinite(allv).any() else float("nan")
    return m if np.isfinite(m) and m > 0 else 0.0


def _midpoint(rig: _Pair, ql: np.ndarray, qr: np.ndarray, min_parallax: float):
    """Midpoint of the common perpendicular of the two rays.

    Returns (X, status, sin^2 parallax, cos parallax, left rays, right rays in the left frame,
    right centre in the left frame).
    """
    vl, okl = rig.left.unproject(ql)
    vr, okr = rig.right.unproject(qr)
    w = vr @ rig.R  # right rays in the left frame (R^T v)
    c = rig.c
    b = vl[:, 0] * w[:, 0] + vl[:, 1] * w[:, 1] + vl[:, 2] * w[:, 2]
    d = vl @ c
    e = w @ c
    denom = 1.0 - b * b  # sin^2 of the parallax
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = 1.0 / denom
        lam = (d - b * e) * inv
        mu = (b * d - e) * inv
        s2min = np.sin(min(min_parallax, np.pi / 2)) ** 2
        good = (denom >= s2min) & (lam > 0) & (mu > 0) & okl & okr
    status = np.zeros(ql.shape[0], np.int8)
    if not good.all():
        with np.errstate(invalid="ignore"):
            status[~((lam > 0) & (mu > 0))] = TriangulationStatus.BEHIND
            status[~(denom >= s2min)] = TriangulationStatus.PARALLEL
        status[~(okl & okr)] = TriangulationStatus.INVALID_PIXEL
    with np.errstate(invalid="ignore", over="ignore"):
        X = lam[:, None] * vl
        X += mu[:, None] * w
        X += c
        X *= 0.5
    if not good.all():
        X[~good] = np.nan
    return X, status, denom, b, vl, w, c


def _residuals(rig: _Pair, X, ql, qr, jacobians: bool, with_params: bool = True):
    """Residuals pi(X) - q of both cameras (with ``jacobians``: (Jl, Jr, Jpr, Kl, Kr, Xr); Kl, Kr
    (the parameter Jacobians) None unless ``with_params``)."""
    Xr = X @ rig.RT + rig.t
    if jacobians:
        pl, Jl, Kl, okl = rig.left.project_jacobians(X, with_params)
        pr, Jpr, Kr, okr = rig.right.project_jacobians(Xr, with_params)
        Jr = (Jpr.reshape(-1, 3) @ rig.R).reshape(Jpr.shape)  # one GEMM, not n tiny products
        return pl - ql, pr - qr, okl & okr, (Jl, Jr, Jpr, Kl, Kr, Xr)
    pl, okl = rig.left.project(X)
    pr, okr = rig.right.project(Xr)
    return pl - ql, pr - qr, okl & okr, None


def _gn(rig: _Pair, X, ql, qr, wl, wr, max_iter, tol, sin2):
    """Gauss-Newton for a block of points started at their midpoints X (n, 3).

    1. One step with the Jacobians at X.
    2. Where the second-order bound on what is left after that step (see :func:`_left_after_step`)
       is below ``tol`` px, the point has converged (no further evaluation).
    3. The others iterate with fresh Jacobians (only the points still moving) until a step moves
       the reprojection by less than ``tol`` px, at most ``max_iter`` iterations in all.  (A chord
       step -- new residuals, old Jacobians -- would be cheaper but converges to another point
       when the residuals are not zero.)

    Returns (X, status, rl, rr, iterations): ``rl, rr`` the residuals at X (px; linearised for
    the points that stopped at 2., from the last evaluation otherwise).
    """
    n = X.shape[0]
    status = np.zeros(n, np.int8)
    rl, rr, ok, jac = _residuals(rig, X, ql, qr, True, with_params=False)
    Jl, Jr = jac[0], jac[1]
    cl, wcl = _components(Jl, wl)
    cr, wcr = _components(Jr, wr)
    adj, det = _cofactors(_normal_h(cl, wcl, cr, wcr))
    g = _normal_g(wcl, wcr, rl, rr)
    step = -_solve(adj, det, g)
    X = X + step
    ok &= det > 0
    status[~ok] = TriangulationStatus.OUT_OF_VIEW
    wmin = None if wl is None else np.minimum(wl, wr)
    with np.errstate(invalid="ignore"):
        gs = step[:, 0] * g[0] + step[:, 1] * g[1] + step[:, 2] * g[2]  # -step^T H step
        r2 = _sq(rl, wl) + _sq(rr, wr)
        s0 = np.sqrt(np.maximum(-gs, 0.0))
        rho = np.sqrt(np.maximum(r2 + gs, 0.0))  # residual norm of the linear model after the step
        if wmin is not None:
            s0 = s0 / np.sqrt(wmin)
            rho = rho / np.sqrt(wmin)
        left = _left_after_step(s0, rho, rig.scale * np.sqrt(np.clip(sin2, 0.0, 1.0)))
    done = ok & (left <= tol)
    # residuals after the step, linearised (exact to within ``left`` px)
    s_0, s_1, s_2 = step[:, 0], step[:, 1], step[:, 2]
    rl = np.stack([rl[:, 0] + cl[0] * s_0 + cl[1] * s_1 + cl[2] * s_2,
                   rl[:, 1] + cl[3] * s_0 + cl[4] * s_1 + cl[5] * s_2], axis=1)
    rr = np.stack([rr[:, 0] + cr[0] * s_0 + cr[1] * s_1 + cr[2] * s_2,
                   rr[:, 1] + cr[3] * s_0 + cr[4] * s_1 + cr[5] * s_2], axis=1)
    iters = 1
    todo = np.flatnonzero(ok & ~done)
    it = 1
    while todo.size and it < max_iter:
        # full Gauss-Newton iterations on the points still moving (the active set shrinks)
        it += 1
        iters = it
        wls, wrs = (None, None) if wl is None else (wl[todo], wr[todo])
        rls, rrs, oks, js = _residuals(rig, X[todo], ql[todo], qr[todo], True, with_params=False)
        hs, gs_ = _normal_eq(js[0], js[1], rls, rrs, wls, wrs)
        adjs, dets = _cofactors(hs)
        st = -_solve(adjs, dets, gs_)
        alive = oks & (dets > 0)
        status[todo[~alive]] = TriangulationStatus.OUT_OF_VIEW
        with np.errstate(invalid="ignore"):
            spx2 = -(st[:, 0] * gs_[0] + st[:, 1] * gs_[1] + st[:, 2] * gs_[2])
            if wls is not None:
                spx2 /= np.minimum(wls, wrs)
        upd = todo[alive]
        X[upd] += st[alive]
        rl[upd] = rls[alive]
        rr[upd] = rrs[alive]
        todo = todo[alive & ~(spx2 <= tol * tol)]
    status[todo] = TriangulationStatus.NOT_CONVERGED
    return X, status, rl, rr, iters


def _sq(r, w):
    """Weighted squared norm of (n, 2) residuals."""
    q = r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1]
    return q if w is None else w * q


def _left_after_step(s0, rho, disparity_scale):
    """Bound (px) on how far a point still is from the optimum after one Gauss-Newton step.

    ``s0`` is the step's length and ``rho`` the remaining residual, both in pixels; the projection's
    relative non-linearity over such a step is at most ``s0 / D``, where ``D = f_min * parallax``
    (px) is the disparity scale: ``f_min`` the smallest radial or tangential pixels-per-radian of
    either lens over its field (``_Pair.scale``).  Newton's quadratic term and Gauss-Newton's
    residual term then leave ``(s0^2 + s0 rho) / D``.  Measured against the fully converged optimum
    on 160-200 degree rigs (stereographic, equidistant, equisolid) with 0.01-3 px noise and points
    at 0.2-30 m, what was left was never more than 0.43 of this bound (``tests/test_triangulate.py``
    checks the end result); where the bound is not small, Gauss-Newton iterates.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        b = s0 * (s0 + rho) / disparity_scale
    return np.where(np.isfinite(b), b, np.inf)


def _linearise(rig, X, ql, qr, wl, wr, want_cal: bool):
    """At the solution: pixel covariance ``(J^T W J)^-1`` (n, 3, 3), the linearised optimal
    residuals (n, 2, 2) and, with ``want_cal``, ``dX / d(calibration)`` (n, 3, P)."""
    rl, rr, ok, jac = _residuals(rig, X, ql, qr, True, with_params=want_cal)
    Jl, Jr, Jpr, Kl, Kr, Xr = jac
    h, g = _normal_eq(Jl, Jr, rl, rr, wl, wr)
    adj, det = _cofactors(h)
    Hinv = _inverse(adj, det)
    step = -_solve(adj, det, g)  # ~0 for the optimal estimate; the midpoint's distance to it otherwise
    rl = rl + np.einsum("nij,nj->ni", Jl, step)
    rr = rr + np.einsum("nij,nj->ni", Jr, step)
    G = None
    if want_cal:
        JlT = (Jl if wl is None else Jl * wl[:, None, None]).transpose(0, 2, 1)
        JrT = (Jr if wr is None else Jr * wr[:, None, None]).transpose(0, 2, 1)
        # d residual / d (left params, right params, rig rotation w, rig translation):
        # p_right = exp([w]x) R X + t + dt, so d p_right / d w = -[R X]x
        B = np.concatenate([JlT @ Kl, JrT @ Kr, JrT @ (Jpr @ -skew(Xr - rig.t)), JrT @ Jpr], axis=2)
        G = -(Hinv @ B)
    return Hinv, rl, rr, ok & (det > 0), G, (Jl, Jr)


def _sandwich(Hinv, Jl, Jr, wl, wr, C):
    """Pixel covariance (n, 3, 3) of the weighted estimate ``X = H^-1 J^T W q`` under pixel errors
    of covariance ``C`` (n, 2, 2, 2) (left, right), and the expected squared residual (n,).

    ``Cov X = H^-1 (sum_s w_s^2 J_s^T C_s J_s) H^-1``; the residuals ``r = (I - J H^-1 J^T W) e``
    have ``E |r|^2 = tr(M C M^T)``.
    """
    n = Hinv.shape[0]
    wl = np.ones(n) if wl is None else wl
    wr = np.ones(n) if wr is None else wr
    J = np.concatenate([Jl, Jr], axis=1)  # (n, 4, 3)
    w = np.concatenate([np.repeat(wl[:, None], 2, 1), np.repeat(wr[:, None], 2, 1)], axis=1)  # (n, 4)
    Cf = np.zeros((n, 4, 4))
    Cf[:, :2, :2], Cf[:, 2:, 2:] = C[:, 0], C[:, 1]
    A = Hinv @ (J.transpose(0, 2, 1) * w[:, None, :])  # (n, 3, 4): dX / dq
    cov = A @ Cf @ A.transpose(0, 2, 1)
    M = np.eye(4) - J @ A
    r2 = np.einsum("nij,njk,nik->n", M, Cf, M)
    return cov, r2
