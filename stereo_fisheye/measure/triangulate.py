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

import numpy as np

from ..errors import InputError
from ..models.base import as_pixels
from ..rig import StereoRig
from .solve import TriangulationStatus, _gn, _linearise, _midpoint, _Pair, _sandwich

METHODS = ("midpoint", "optimal")


CHUNK = 32768  # points per vectorised block (keeps the temporaries in cache)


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
