"""Triangulation of matched pixels of a stereo rig, with uncertainty.

Frames and units: the rig's ``X_right = R @ X_left + t`` (metres); points come back in the left
camera frame.  Pixels follow the package convention (centre of the top-left pixel at (0, 0)).

Two estimators:

``midpoint``
    Unproject both pixels to unit rays (through each camera's lens model), and take the midpoint
    of the shortest segment between the two rays.  Closed form, fastest; not optimal when the two
    rays see the point at very different pixel scales.
``optimal``
    Minimise the (weighted) reprojection error in both images, ``|q_l - pi_l(X)|^2 / s_l^2 +
    |q_r - pi_r(R X + t)|^2 / s_r^2``, over ``X`` by Gauss-Newton on the analytic Jacobians of
    :meth:`CameraModel.project_jacobians`, started at the midpoint and vectorised over the points.
    Under Gaussian pixel noise this is the maximum-likelihood point.

Both work on rays, so points beyond 90 degrees off either optical axis are fine.  A point whose
two rays are (nearly) parallel, whose intersection lies behind either camera, whose pixel does not
unproject (outside the image of the lens's valid range) or whose solution leaves a camera's field of
view comes back as a NaN row; ``full_output=True`` says which of these happened
(:class:`Triangulation.status`, codes in :class:`TriangulationStatus`).

Uncertainty (``return_covariance=True``) is first-order propagation at the solution:

* pixel noise: ``Cov = (J^T W J)^-1`` with ``W = diag(1 / sigma^2)`` for a given ``pixel_sigma``;
  without one, ``sigma`` is estimated from the reprojection residuals of the points themselves
  (each point leaves 4 - 3 = 1 degree of freedom), i.e. ``Cov = sigma_hat^2 (J^T J)^-1``;
* calibration: when the rig carries a ``joint_covariance`` (all calibrated quantities with their
  cross-terms, from :func:`calibrate_rig`), or else the cameras carry ``.covariance`` (over their
  parameters) and/or the rig carries ``.covariance`` (6x6 over a left-multiplied small rotation
  vector ``w`` with ``R_true = exp([w]x) R`` and ``t_true = t + dt``; the calibration's LM updates
  the rig rotation the same way), the sensitivity ``dX / d(params)`` (implicit function theorem on
  the normal equations) propagates it.  Calibration errors are shared by every
  point of a pair, so they correlate the points: :meth:`Triangulation.joint_covariance` gives the
  full covariance of any set of points, which distances and fits need.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

from .errors import InputError
from .models import as_pixels
from .rig import StereoRig, skew

METHODS = ("midpoint", "optimal")
CHUNK = 32768  # points per vectorised block (keeps the temporaries in cache)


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


@dataclass
class Triangulation:
    """Full result of :func:`triangulate` (``full_output=True``).

    Attributes
    ----------
    points : (N, 3) float
        Points in the left camera frame (metres); NaN rows where ``valid`` is False.
    valid : (N,) bool
    status : (N,) int8
        :class:`TriangulationStatus` codes.
    method : str
    reprojection_error : (N, 2) float
        Pixel distance between the observed and the reprojected point, left and right (px).
    parallax : (N,) float
        Angle between the two rays (rad).
    pixel_sigma : (N, 2) float
        The pixel noise (px, per coordinate, left and right) the covariance assumes.
    sigma_estimated : bool
        True when ``pixel_sigma`` was estimated from the residuals (then ``sigma_dof`` says from
        how many degrees of freedom).
    covariance : (N, 3, 3) float or None
        Total covariance (pixel noise + calibration) of each point (m^2).
    covariance_pixel, covariance_calibration : (N, 3, 3) float or None
        The two parts.
    calibration_jacobian : (N, 3, P) float or None
        ``dX / d(calibration parameters)``, the parameters named in ``calibration_names``.
    calibration_param_covariance : (P, P) float or None
    iterations : int
    residual_variance : (N,) float or None
        With ``pixel_covariance``: each point's expected squared reprojection residual (px^2, both
        images) under those pixel errors; ``sum |r|^2 / sum residual_variance`` estimates a common
        scale of the given covariances.
    """

    points: np.ndarray
    valid: np.ndarray
    status: np.ndarray
    method: str
    reprojection_error: np.ndarray
    parallax: np.ndarray
    pixel_sigma: np.ndarray
    sigma_estimated: bool = False
    sigma_dof: int = 0
    covariance: np.ndarray | None = None
    covariance_pixel: np.ndarray | None = None
    covariance_calibration: np.ndarray | None = None
    calibration_jacobian: np.ndarray | None = None
    calibration_param_covariance: np.ndarray | None = None
    calibration_names: list[str] = field(default_factory=list)
    iterations: int = 0
    residual_variance: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def status_counts(self) -> dict[str, int]:
        """How many points ended with each status (names of :class:`TriangulationStatus`)."""
        return {s.name: int(np.sum(self.status == s)) for s in TriangulationStatus if np.any(self.status == s)}

    def joint_covariance(self, index=None) -> np.ndarray:
        """Full (3k, 3k) covariance of the points ``index`` (all when None), stacked x, y, z per point.

        Pixel noise is independent between points (block diagonal); the calibration part
        ``S_i Sigma S_j^T`` correlates every pair.  Requires ``return_covariance=True``.
        """
        if self.covariance_pixel is None:
            raise InputError("joint_covariance needs triangulate(..., return_covariance=True)")
        idx = np.arange(len(self)) if index is None else np.asarray(index)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        k = idx.size
        C = np.zeros((3 * k, 3 * k))
        for a, i in enumerate(idx):
            C[3 * a : 3 * a + 3, 3 * a : 3 * a + 3] = self.covariance_pixel[i]
        if self.calibration_jacobian is not None:
            S = self.calibration_jacobian[idx].reshape(3 * k, -1)
            C += S @ self.calibration_param_covariance @ S.T
        return C

    def residual_scale(self, index=None) -> float:
        """Variance factor of the given ``pixel_covariance`` that the residuals of the points
        ``index`` (valid ones; all when None) support: ``sum |r|^2 / sum residual_variance``
        (1 when the covariances are right; each residual has 1 degree of freedom)."""
        if self.residual_variance is None:
            raise InputError("residual_scale needs triangulate(..., pixel_covariance=..., return_covariance=True)")
        m = self.valid
        if index is not None:
            m = np.zeros(len(self), bool)
            m[np.asarray(index)] = True
            m &= self.valid
        r2 = np.sum(self.reprojection_error[m] ** 2, axis=1)
        den = float(np.sum(self.residual_variance[m]))
        return float(np.sum(r2) / den) if den > 0 else float("nan")

    def with_pixel_scale(self, s2: float) -> "Triangulation":
        """A copy whose pixel-noise part is scaled by the variance factor ``s2`` (covariances
        known up to a common scale, e.g. ``s2 = residual_scale()``); ``sigma_estimated`` is set."""
        s2 = float(s2)
        if not (np.isfinite(s2) and s2 > 0):
            raise InputError(f"the variance factor must be finite and > 0, got {s2}")
        out = replace(self, pixel_sigma=self.pixel_sigma * np.sqrt(s2), sigma_estimated=True)
        if self.residual_variance is not None:
            out.residual_variance = self.residual_variance * s2
        if self.covariance_pixel is not None:
            out.covariance_pixel = self.covariance_pixel * s2
            out.covariance = out.covariance_pixel + (0.0 if self.covariance_calibration is None
                                                     else self.covariance_calibration)
        return out

    def std(self) -> np.ndarray:
        """(N, 3) standard deviations of x, y, z (m); requires covariances."""
        if self.covariance is None:
            raise InputError("std needs triangulate(..., return_covariance=True)")
        return np.sqrt(np.clip(np.diagonal(self.covariance, axis1=1, axis2=2), 0, None))


# -- small vectorised linear algebra ------------------------------------------------------------
# Elementwise formulas on component arrays: far faster than einsum on (n, 2, 3) stacks.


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


# -- the estimators -------------------------------------------------------------------------------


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
    """Smallest radial (dr/dtheta) or tangential (r / sin theta) pixels per radian over the field;
    0 for models without a radial function (then :func:`_gn` never skips its checks)."""
    if not hasattr(cam.lens, "radius_derivative"):
        return 0.0
    th = np.linspace(1e-4, cam.theta_max, 256)
    p = cam.params
    with np.errstate(all="ignore"):
        d = cam.lens.radius_derivative(th, p)
        t = cam.lens.radius(th, p) / np.sin(th)
    m = float(np.nanmin(np.minimum(d, t))) * min(cam.param("mu"), cam.param("mv"))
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


def _pixel_covariance(pixel_covariance, n: int) -> np.ndarray | None:
    if pixel_covariance is None:
        return None
    try:
        C = np.asarray(pixel_covariance, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("pixel_covariance must be an (N, 2, 2, 2) array of numbers (px^2)") from None
    if C.shape != (n, 2, 2, 2):
        raise InputError(f"pixel_covariance must have shape (N, 2, 2, 2) with N = {n} (left, right 2 x 2 per point); "
                         f"got {C.shape}")
    a, b, d = C[..., 0, 0], C[..., 0, 1], C[..., 1, 1]
    if not np.all(np.isfinite(C)) or not np.allclose(C[..., 0, 1], C[..., 1, 0]) or np.any(a <= 0) or np.any(a * d - b * b <= 0):
        raise InputError("pixel_covariance must be finite, symmetric and positive definite (px^2)")
    return C


def _pixel_sigma(pixel_sigma, n: int) -> np.ndarray | None:
    if pixel_sigma is None:
        return None
    try:
        s = np.asarray(pixel_sigma, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("pixel_sigma must be a number or an array of numbers (pixels)") from None
    if s.ndim == 1 and s.shape[0] == n and n != 2:
        s = s[:, None]
    try:
        s = np.broadcast_to(s, (n, 2)).copy()
    except ValueError:
        raise InputError(
            f"pixel_sigma must be a scalar, (2,) for (left, right), (N,) or (N, 2) with N = {n}; got shape {s.shape}"
        ) from None
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise InputError("pixel_sigma must be finite and > 0 (pixels)")
    return s


def _calibration_blocks(rig: StereoRig, calibration_covariance):
    """Names and (P, P) covariance of (left params, right params, rig rotation, rig translation).

    In order of precedence: an explicit ``calibration_covariance``; the rig's
    :attr:`~stereo_fisheye.StereoRig.joint_covariance` (with the cross-terms of the joint
    calibration); the block-diagonal assembly of ``rig.left.covariance``, ``rig.right.covariance``
    and ``rig.covariance`` (missing parts zero); None when there is none of these.
    """
    names = rig.calibration_names
    P = len(names)
    if calibration_covariance is not None:
        C = np.asarray(calibration_covariance, dtype=np.float64)
        if C.shape != (P, P) or not np.all(np.isfinite(C)):
            raise InputError(f"calibration_covariance must be a finite ({P}, {P}) array over {names}; got {C.shape}")
        return names, C
    joint = rig.joint_covariance
    if joint is not None:
        return names, joint
    return names, block_diagonal_covariance(rig)


def block_diagonal_covariance(rig: StereoRig) -> np.ndarray | None:
    """(P, P) calibration covariance over ``rig.calibration_names`` from the parts alone.

    ``rig.left.covariance``, ``rig.right.covariance`` and ``rig.covariance`` on the diagonal, the
    cross-terms zero (what triangulation uses for a rig without a joint covariance); None when the
    rig carries none of them.
    """
    if rig.left.covariance is None and rig.right.covariance is None and rig.covariance is None:
        return None
    pl, pr = len(rig.left.param_names), len(rig.right.param_names)
    C = np.zeros((pl + pr + 6, pl + pr + 6))
    if rig.left.covariance is not None:
        C[:pl, :pl] = rig.left.covariance
    if rig.right.covariance is not None:
        C[pl : pl + pr, pl : pl + pr] = rig.right.covariance
    if rig.covariance is not None:
        C[pl + pr :, pl + pr :] = rig.covariance
    return C


def triangulate(
    rig: StereoRig,
    px_left,
    px_right,
    method: str = "optimal",
    return_covariance: bool = False,
    *,
    pixel_sigma=None,
    calibration_covariance=None,
    full_output: bool = False,
    pixel_covariance=None,
    min_parallax: float = 1e-5,
    max_iter: int = 20,
    tol: float = 1e-3,
):
    """3-D points (left camera frame, metres) from matched pixels of a stereo rig.

    Parameters
    ----------
    rig : StereoRig
        ``X_right = R @ X_left + t``.
    px_left, px_right : (N, 2) float
        Matched pixels (u, v) in the left and right image.  NaN rows are allowed (they give NaN
        points with status ``INVALID_PIXEL``).
    method : {"optimal", "midpoint"}
        ``optimal`` minimises the reprojection error in both images (Gauss-Newton through the lens
        models); ``midpoint`` is the closed-form midpoint of the common perpendicular of the rays.
    return_covariance : bool
        Also return the (N, 3, 3) covariance of each point (m^2): pixel noise plus, when the rig or
        its cameras carry covariances, the calibration.  For ``midpoint`` the covariance is the
        first-order covariance of the optimal estimate at the returned point.
    pixel_sigma : float or array, optional
        Pixel noise (px, standard deviation per coordinate): a scalar, ``(2,)`` for (left, right),
        ``(N,)`` or ``(N, 2)``.  It also weights the optimal estimate.  Default: estimated from the
        reprojection residuals (one value for all points; 1 degree of freedom per point).
    pixel_covariance : (N, 2, 2, 2) array, optional
        Instead of ``pixel_sigma``: the 2 x 2 covariance (px^2) of each point's left
        (``[:, 0]``) and right (``[:, 1]``) pixel errors, e.g. anisotropic circle centres
        (:meth:`Detection.centre_covariance` times an edge-noise variance).  The optimal estimate
        weights each image by its mean variance; the pixel part of the covariance is the exact
        first-order one of that estimate under these errors (a sandwich), and
        ``Triangulation.residual_variance`` gives each point's expected squared residual under
        them (so a common scale of the covariances can be estimated from the residuals).
    calibration_covariance : (P, P) array, optional
        Full covariance over ``rig.calibration_names`` (left params, right params, rig rotation
        vector, rig translation); it wins over what the rig carries.  Default: the rig's
        ``joint_covariance`` (set by :func:`calibrate_rig`, with the cross-terms between the
        cameras and the rig transform), else block-diagonal from ``rig.left.covariance``,
        ``rig.right.covariance`` and ``rig.covariance``.
    full_output : bool
        Return a :class:`Triangulation` (points, validity and status, residuals, parallax,
        covariances, calibration sensitivities) instead.
    min_parallax : float
        Rays closer to parallel than this angle (rad) give NaN with status ``PARALLEL``.
    max_iter, tol : int, float
        Gauss-Newton limits: a point has converged when what is left to its optimum moves the
        reprojection by less than ``tol`` px (i.e. less than ``tol / sigma`` standard deviations);
        points still moving after ``max_iter`` iterations are NaN with status ``NOT_CONVERGED``.

    Returns
    -------
    points : (N, 3) float
        NaN rows for points that cannot be triangulated (``full_output`` says why).
    covariance : (N, 3, 3) float
        Only with ``return_covariance=True``: ``(points, covariance)`` is returned.
    Triangulation
        Only with ``full_output=True`` (covariances filled in when ``return_covariance``).

    Raises
    ------
    InputError
        Shapes that differ or are not (N, 2), an unknown method, a bad ``pixel_sigma``.

    Examples
    --------
    >>> import numpy as np, stereo_fisheye as sf
    >>> rig = sf.synthetic.make_rig("equisolid", 185, perturb=False)
    >>> X = np.array([[0.1, -0.05, 0.6], [1.0, 0.0, -0.02]])   # the second beyond 90 degrees
    >>> ql, qr = rig.left.project(X), rig.right.project(rig.to_right(X))
    >>> np.allclose(sf.triangulate(rig, ql, qr), X)
    True
    """
    if not isinstance(rig, StereoRig):
        raise InputError(f"triangulate needs a StereoRig, got {type(rig).__name__}")
    if method not in METHODS:
        raise InputError(f"unknown triangulation method {method!r}; one of {METHODS}")
    ql = as_pixels(px_left, "px_left", nan_ok=True)
    qr = as_pixels(px_right, "px_right", nan_ok=True)
    if ql.shape != qr.shape:
        raise InputError(f"px_left and px_right must have the same shape, got {ql.shape} and {qr.shape}")
    lead = ql.shape[:-1]
    ql = ql.reshape(-1, 2)
    qr = qr.reshape(-1, 2)
    n = ql.shape[0]
    if not (np.isfinite(min_parallax) and min_parallax >= 0):
        raise InputError(f"min_parallax must be >= 0 (rad), got {min_parallax}")
    if int(max_iter) < 2 or not (tol > 0):
        raise InputError("max_iter must be >= 2 and tol > 0")
    pcov = _pixel_covariance(pixel_covariance, n)
    if pcov is not None:
        if pixel_sigma is not None:
            raise InputError("give pixel_sigma or pixel_covariance, not both")
        # the estimator's weights: each image's mean variance
        sig = np.sqrt(0.5 * np.trace(pcov, axis1=2, axis2=3))  # (n, 2)
    else:
        sig = _pixel_sigma(pixel_sigma, n)
    cov_names, cov_theta = _calibration_blocks(rig, calibration_covariance) if return_covariance else ([], None)
    want_cal = return_covariance and cov_theta is not None
    optimal = method == "optimal"
    pair = _Pair(rig)

    X = np.empty((n, 3))
    status = np.zeros(n, np.int8)
    sin2 = np.empty(n)
    cosp = np.empty(n)
    need_res = full_output or return_covariance
    res = np.full((n, 2), np.nan) if need_res else None
    # equal sigmas weight nothing: the estimate is the unweighted one, the covariance scales by sigma^2
    uniform = pcov is None and (sig is None or bool(np.all(sig == sig[0, 0])))
    wl_all = None if uniform else 1.0 / sig[:, 0] ** 2  # type: ignore[index]
    wr_all = None if uniform else 1.0 / sig[:, 1] ** 2  # type: ignore[index]
    iters = 0
    for s0 in range(0, n, CHUNK):
        sl = slice(s0, min(n, s0 + CHUNK))
        Xc, st, sin2[sl], cosp[sl], vl, vw, cr = _midpoint(pair, ql[sl], qr[sl], min_parallax)
        if optimal:
            ok = st == 0
            all_ok = bool(ok.all())
            idx = slice(None) if all_ok else np.flatnonzero(ok)
            if all_ok or np.any(ok):
                wl = None if wl_all is None else wl_all[sl][idx]
                wr = None if wr_all is None else wr_all[sl][idx]
                Xo, sto, rl, rr, it = _gn(pair, Xc[idx], ql[sl][idx], qr[sl][idx], wl, wr, int(max_iter), tol,
                                          sin2[sl][idx])
                iters = max(iters, it)
                # the optimised point must stay in front of both cameras
                a, b = vl[idx], vw[idx]
                d = Xo - cr
                with np.errstate(invalid="ignore"):
                    front = (Xo[:, 0] * a[:, 0] + Xo[:, 1] * a[:, 1] + Xo[:, 2] * a[:, 2] > 0) & \
                        (d[:, 0] * b[:, 0] + d[:, 1] * b[:, 1] + d[:, 2] * b[:, 2] > 0)
                if not front.all():
                    sto[(sto == 0) & ~front] = TriangulationStatus.BEHIND
                st[idx] = sto
                Xc[idx] = Xo
                if need_res:
                    rc = res[sl]  # type: ignore[index]
                    rc[idx, 0] = np.sqrt(rl[:, 0] ** 2 + rl[:, 1] ** 2)
                    rc[idx, 1] = np.sqrt(rr[:, 0] ** 2 + rr[:, 1] ** 2)
        X[sl] = Xc
        status[sl] = st

    cov_pix = G = None
    if return_covariance or (full_output and not optimal):
        good = np.flatnonzero(status == 0)
        if return_covariance:
            cov_pix = np.full((n, 3, 3), np.nan)
            r2_exp = None if pcov is None else np.full(n, np.nan)
            if want_cal:
                G = np.full((n, 3, cov_theta.shape[0]), np.nan)  # type: ignore[union-attr]
        for s0 in range(0, good.size, CHUNK):
            gi = good[s0 : s0 + CHUNK]
            wl = None if wl_all is None else wl_all[gi]
            wr = None if wr_all is None else wr_all[gi]
            Hinv, rl, rr, okc, Gc, Jlr = _linearise(pair, X[gi], ql[gi], qr[gi], wl, wr, want_cal)
            status[gi[~okc]] = TriangulationStatus.OUT_OF_VIEW
            if not optimal:
                res[gi, 0] = np.sqrt(rl[:, 0] ** 2 + rl[:, 1] ** 2)
                res[gi, 1] = np.sqrt(rr[:, 0] ** 2 + rr[:, 1] ** 2)
            if cov_pix is not None:
                if pcov is None:
                    cov_pix[gi] = Hinv
                else:
                    cov_pix[gi], r2_exp[gi] = _sandwich(Hinv, *Jlr, wl, wr, pcov[gi])  # type: ignore[index]
            if G is not None:
                G[gi] = Gc
    valid = status == 0
    if not valid.all():
        X[~valid] = np.nan
    if not need_res:
        return X.reshape(lead + (3,))
    res[~valid] = np.nan  # type: ignore[index]

    sigma_est = sig is None
    nres = int(valid.sum())
    if sig is None:
        s_hat = float(np.sqrt(np.sum(res[valid] ** 2) / nres)) if nres else np.nan  # type: ignore[index]
        sig = np.full((n, 2), s_hat)
    with np.errstate(invalid="ignore"):
        par = np.arcsin(np.sqrt(np.clip(sin2, 0.0, 1.0)))
    par = np.where(cosp < 0, np.pi - par, par)
    out = Triangulation(
        points=X, valid=valid, status=status, method=method, reprojection_error=res, parallax=par,
        pixel_sigma=sig, sigma_estimated=sigma_est, sigma_dof=nres, iterations=iters,
    )
    if return_covariance:
        cp = cov_pix
        if pcov is not None:
            r2_exp[~valid] = np.nan  # type: ignore[index]
            out.residual_variance = r2_exp
        if uniform:
            cp = cp * sig[:, :1, None] ** 2  # type: ignore[operator]
        cp[~valid] = np.nan  # type: ignore[index]
        out.covariance_pixel = cp
        total = cp.copy()  # type: ignore[union-attr]
        if want_cal:
            G[~valid] = np.nan  # type: ignore[index]
            out.calibration_jacobian = G
            out.calibration_param_covariance = cov_theta
            out.calibration_names = cov_names
            Gz = np.nan_to_num(G)  # type: ignore[arg-type]
            Cc = np.einsum("nip,pq,njq->nij", Gz, cov_theta, Gz, optimize=True)  # type: ignore[arg-type]
            Cc[~valid] = np.nan
            out.covariance_calibration = Cc
            total = total + Cc
        out.covariance = total
    if full_output:
        return out
    return X.reshape(lead + (3,)), out.covariance.reshape(lead + (3, 3))  # type: ignore[union-attr]
