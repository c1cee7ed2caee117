"""``kannala_brandt_spline``: Kannala-Brandt plus a smooth correction field (a tensor-product cubic B-spline).

Real lenses leave structure that no radial polynomial represents (a swirl: a tangential
displacement that changes with the radius; decentring is one special case).  This model adds a
smooth 2-D field to the Kannala-Brandt image, over the equidistant plane of the ray (as mrcal's
splined models put theirs over a stereographic plane)::

    theta = atan2(||(x, y)||, z),  (a, b) = theta (x, y) / ||(x, y)||      radians, the ray's plane
    (xd, yd) = r(theta) (x, y) / ||(x, y)||                                 r = k1 t + ... + k5 t^9
    xt = xd + Dx(a, b),  yt = yd + Dy(a, b)                                 the correction
    u = mu xt + u0,      v = mv yt + v0

``Dx``, ``Dy``: uniform cubic B-splines on an ``n x n`` grid of control values over the square
``|a|, |b| <= T`` (``T = spline_extent``, radians); the control values ``sx<i>_<j>``, ``sy<i>_<j>``
(row i along b, column j along a) are in focal-length units like ``xd`` (so ``mu * sx`` is
pixels).  The field lives on the rays, not on the intrinsics: a change of k_i or u0 does not move it.

Parameters ``k1..k5, mu, mv, u0, v0, spline_extent, sx.., sy..``; with every control value zero it
is kannala_brandt.  ``spline_extent`` is the domain, never fitted (calibration holds it fixed, as
it holds the gauge ``mu``; see :attr:`SplineKB.fixed_params`): the seed sets it just beyond the
largest incidence angle the image holds.  The valid range is ``theta <= min(T, KB's monotonic
range)``, and the parameters must keep the map one-to-one: the field's slope bound (from the
control values' differences) stays below half the radial map's smallest stretch.

Regularisation (:meth:`SplineKB.prior`): the control values of rays no view saw, and the
directions the field shares with the Kannala-Brandt terms (a constant field is a principal-point
shift), are fixed by a quadratic prior, in the units of the pixel residuals of calibration::

    prior = sum (mu s / RIDGE_PX)^2 + sum (mu d2(s) / SMOOTH_PX)^2

(``d2``: second differences of the control values along each grid axis; ``RIDGE_PX`` = 10 px,
``SMOOTH_PX`` = 5 px): a control value 10 px from zero costs as much as one 1 px residual, so a field
the data see is shrunk by well under 1 %, and an unseen one is extrapolated smoothly to zero.
The solver adds it to the normal equations and the covariance includes it.
"""

from __future__ import annotations

import functools

import numpy as np

from ..errors import ModelError
from .base import COMMON_PARAMS, OnePassModel
from .radial import EQUIDISTANT, KANNALA_BRANDT, KB_MAX_TERMS, RadialModel
from .registry import register_model

SPLINE = "kannala_brandt_spline"
RIDGE_PX = 10.0  # prior scale of a control value, pixels
SMOOTH_PX = 5.0  # prior scale of a second difference of control values, pixels
SPLINE_GRIDS = (10, 16)  # control values per axis of the variants
DEFAULT_GRID = 16
_STRETCH_SHARE = 0.5  # the field's slope bound must stay below this share of the radial map's least stretch
_AXIS_EQ = np.array([1.0, 1.0, 1.0, 0.0, 0.0])  # equidistant, f = 1, mu = mv = 1, centre 0: (a, b)


def _basis(g: np.ndarray, n_seg: int):
    """Uniform cubic B-spline weights at grid coordinate g in [0, n_seg]: (first index, w (..., 4), dw/dg)."""
    i = np.clip(np.floor(g), 0, n_seg - 1).astype(np.intp)
    t = g - i
    t2, t3, s = t * t, t * t * t, 1.0 - t
    w = np.stack([s * s * s, 3 * t3 - 6 * t2 + 4, -3 * t3 + 3 * t2 + 3 * t + 1, t3], -1) / 6.0
    dw = np.stack([-s * s, 3 * t2 - 4 * t, -3 * t2 + 2 * t + 1, t2], -1) / 2.0
    return i, w, dw


class SplineKB(OnePassModel, RadialModel):
    """kannala_brandt (5 terms) plus an ``n x n`` B-spline correction field (see the module docstring)."""

    fixed_params = ("spline_extent",)

    def __init__(self, n: int):
        base = KANNALA_BRANDT[KB_MAX_TERMS]
        super().__init__(SPLINE, base.radial_names, base._radial,
                         base.doc + f", plus a {n}x{n} cubic B-spline correction field")
        self.grid = int(n)
        self.n_seg = self.grid - 3
        self._base = base
        nk = len(self.radial_names)
        coef = [f"s{c}{i}_{j}" for c in "xy" for i in range(n) for j in range(n)]
        self.param_names = self.radial_names + COMMON_PARAMS + ("spline_extent",) + tuple(coef)
        self._i_ext = nk + 4
        self._i_coef = nk + 5
        self.n_coef = n * n

    # -- parameters --------------------------------------------------------------------------
    def example_params(self) -> np.ndarray:
        p = np.zeros(self.n_params)
        p[: self._i_ext] = [1.0, -0.02, 0.002, -0.0002, 0.00001, 300.0, 303.0, 641.2, 479.6]
        p[self._i_ext] = np.radians(100.0)
        # a smooth swirl of ~0.5 px: a tangential field growing with the radius
        g = np.linspace(-1, 1, self.grid)
        bb, aa = np.meshgrid(g, g, indexing="ij")
        amp = 0.5 / 300.0
        p[self._i_coef: self._i_coef + self.n_coef] = (-amp * bb * (aa * aa + bb * bb)).ravel()
        p[self._i_coef + self.n_coef:] = (amp * aa * (aa * aa + bb * bb)).ravel()
        return p

    def split(self, params: np.ndarray):
        n = len(self.radial_names)
        mu, mv, u0, v0 = params[n: n + 4]
        return params[:n], mu, mv, u0, v0

    def coefficients(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Control values ``(sx (n, n), sy (n, n))`` (rows along b, columns along a), focal units."""
        c = params[self._i_coef:]
        return c[: self.n_coef].reshape(self.grid, self.grid), c[self.n_coef:].reshape(self.grid, self.grid)

    def extent(self, params: np.ndarray) -> float:
        return float(params[self._i_ext])

    def param_bounds(self):
        lo, hi = super().param_bounds()
        lo[self._i_ext], hi[self._i_ext] = 0.0, np.pi
        return lo, hi

    def _base_params(self, params: np.ndarray) -> np.ndarray:
        return np.concatenate([params[: len(self.radial_names)], [1.0, 1.0, 0.0, 0.0]])

    def _check_specific(self, params: np.ndarray) -> None:
        super()._check_specific(params)
        T = self.extent(params)
        if not 0 < T < np.pi:
            raise ModelError(f"model {self.name!r}: spline_extent = {T:g} rad must be in (0, pi)")
        slope, stretch = self._slope_and_stretch(params)
        if not slope < _STRETCH_SHARE * stretch:
            raise ModelError(
                f"model {self.name!r}: the correction field is too steep to keep the projection one-to-one "
                f"(slope bound {slope:.3g} vs {_STRETCH_SHARE:g} x the radial stretch {stretch:.3g}); its control "
                "values change too fast between neighbours")

    def _slope_and_stretch(self, params: np.ndarray) -> tuple[float, float]:
        return _slope_and_stretch(tuple(params[: self._i_ext + 1]), params[self._i_coef:].tobytes(), self.grid)

    def theta_limit(self, params: np.ndarray) -> float:
        return float(min(self._radial.limit(params[: len(self.radial_names)]), self.extent(params)))

    def complete_seed(self, params: np.ndarray, image_size: tuple[int, int], theta_max: float | None = None) -> np.ndarray:
        """A seed from Kannala-Brandt values (control values zero) with the domain set: 5 % beyond
        ``theta_max`` (rad; the largest incidence angle the calibration data reach) or, without it, the
        largest incidence angle of the image (its corners), within KB's valid range."""
        p = np.asarray(params, float).copy()
        p[self._i_coef:] = 0.0
        tl = float(self._radial.limit(p[: len(self.radial_names)]))
        if theta_max is not None and np.isfinite(theta_max) and theta_max > 0:
            t = min(tl, 1.05 * float(theta_max))
        else:
            w, h = image_size
            corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
            v, ok = self._base.unproject(corners, p[: self._i_ext])  # the Kannala-Brandt camera itself
            th = np.arccos(np.clip(v[ok, 2], -1, 1))
            t = tl if th.size < 4 else min(tl, float(th.max()) * 1.02)
        p[self._i_ext] = min(t, np.pi * (1 - 1e-9))
        return p

    # -- the field ---------------------------------------------------------------------------
    def _field(self, ab: np.ndarray, params: np.ndarray, derivs: bool = True, weights: bool = True):
        """Dx, Dy (...), their derivatives (..., 2, 2) w.r.t. (a, b), the flat control indices (..., 16),
        the weights (..., 16) and the derivative with respect to the extent (..., 2); without
        ``weights`` (unprojection: no parameter Jacobian) the indices and weights are None."""
        T = self.extent(params)
        S = self.n_seg
        n = self.grid
        sx, sy = self.coefficients(params)
        gu = np.clip((ab[..., 0] / T + 1.0) * (S / 2.0), 0.0, S)
        gv = np.clip((ab[..., 1] / T + 1.0) * (S / 2.0), 0.0, S)
        iu, wu, dwu = _basis(gu, S)
        iv, wv, dwv = _basis(gv, S)
        shape = ab.shape[:-1]
        k = np.arange(4)
        # the 4 x 4 control values in reach, as flat (N, 4, 4) per component
        lin = ((iv.reshape(-1, 1) + k)[:, :, None] * n + (iu.reshape(-1, 1) + k)[:, None, :])
        Cx, Cy = sx.ravel()[lin], sy.ravel()[lin]
        wu2, wv2 = wu.reshape(-1, 4), wv.reshape(-1, 4)

        def comb(w_rows, w_cols):  # (..., 2): sum_ij w_rows_i w_cols_j C_ij per component (separable)
            return np.stack([np.einsum("ni,ni->n", w_rows, np.einsum("nij,nj->ni", C, w_cols)) for C in (Cx, Cy)],
                            -1).reshape(shape + (2,))

        D = comb(wv2, wu2)
        idx = w = None
        if weights:
            idx = lin.reshape(shape + (16,))
            w = (wv[..., :, None] * wu[..., None, :]).reshape(shape + (16,))
        if not derivs:
            return D, None, idx, w, None
        scale = S / (2.0 * T)
        dD = np.stack([comb(wv2, dwu.reshape(-1, 4)), comb(dwv.reshape(-1, 4), wu2)], -1) * scale
        dT = -(dD @ ab[..., :, None])[..., 0] / T
        return D, dD, idx, w, dT

    def field_pixels(self, rays: np.ndarray, params: np.ndarray) -> np.ndarray:
        """The correction in pixels ``(mu Dx, mv Dy)`` (..., 2) at unit rays (NaN outside the valid range)."""
        ab, ok = EQUIDISTANT.project(np.asarray(rays, float), _AXIS_EQ)
        ok &= np.arctan2(np.hypot(rays[..., 0], rays[..., 1]), rays[..., 2]) <= self.theta_limit(params)
        D, *_ = self._field(np.where(ok[..., None], ab, 0.0), params, derivs=False, weights=False)
        D = D * np.array([params[len(self.radial_names)], params[len(self.radial_names) + 1]])
        D[~ok] = np.nan
        return D

    # -- projection --------------------------------------------------------------------------
    def _project(self, p: np.ndarray, params: np.ndarray, with_params: bool | None):
        nk = len(self.radial_names)
        _, mu, mv, u0, v0 = self.split(params)
        bp = self._base_params(params)
        jac = with_params is not None
        if jac:
            qd, Jp_d, Jk_d, valid = self._base.project_jacobians(p, bp, with_params=bool(with_params))
            ab, J_ab, _, ok_ab = EQUIDISTANT.project_jacobians(p, _AXIS_EQ, with_params=False)
        else:
            qd, valid = self._base.project(p, bp)
            ab, ok_ab = EQUIDISTANT.project(p, _AXIS_EQ)
        theta = np.arctan2(np.hypot(p[..., 0], p[..., 1]), p[..., 2])
        valid = valid & ok_ab & (theta <= self.theta_limit(params))
        ab = np.where(valid[..., None], ab, 0.0)
        D, dD, idx, w, dT = self._field(ab, params, derivs=jac)
        xt = qd[..., 0] + D[..., 0]
        yt = qd[..., 1] + D[..., 1]
        q = np.stack([mu * xt + u0, mv * yt + v0], -1)
        q[~valid] = np.nan
        if not jac:
            return q, None, None, valid
        scale = np.array([mu, mv])[:, None]
        J_p = scale * (Jp_d + dD @ np.where(valid[..., None, None], J_ab, 0.0))
        J_p[~valid] = np.nan
        if not with_params:
            return q, J_p, None, valid
        shape = p.shape[:-1]
        J_k = np.zeros(shape + (2, self.n_params))
        J_k[..., :, :nk] = scale * Jk_d[..., :, :nk]
        J_k[..., 0, nk] = xt
        J_k[..., 1, nk + 1] = yt
        J_k[..., 0, nk + 2] = 1.0
        J_k[..., 1, nk + 3] = 1.0
        J_k[..., 0, self._i_ext] = mu * dT[..., 0]
        J_k[..., 1, self._i_ext] = mv * dT[..., 1]
        flat = J_k.reshape(-1, 2, self.n_params)
        rows = np.arange(flat.shape[0])[:, None]
        i2 = idx.reshape(-1, 16)
        w2 = w.reshape(-1, 16)
        flat[rows, 0, self._i_coef + i2] = mu * w2
        flat[rows, 1, self._i_coef + self.n_coef + i2] = mv * w2
        J_k[~valid] = np.nan
        return q, J_p, J_k, valid

    # -- unprojection ------------------------------------------------------------------------
    def unproject(self, q: np.ndarray, params: np.ndarray, iters: int = 12):
        kr, mu, mv, u0, v0 = self.split(params)
        xt = (q[..., 0] - u0) / mu
        yt = (q[..., 1] - v0) / mv
        target = np.stack([xt, yt], -1)
        tl = self.theta_limit(params)
        bp = self._base_params(params)
        r_max = float(self._radial.r(np.array(tl), kr))
        with np.errstate(invalid="ignore"):
            far = ~(np.hypot(xt, yt) <= 1.5 * r_max + 1e-9)
        start = np.where(far[..., None], 0.0, target)
        # the start: the ray of the same pixel without the correction, clipped into the valid range
        v, ok = self._base.unproject(start, bp)
        th0 = np.arccos(np.clip(np.where(ok, v[..., 2], 1.0), -1, 1))
        sin0 = np.sin(th0)
        with np.errstate(invalid="ignore", divide="ignore"):
            fac = np.where(sin0 > 0, np.minimum(th0, tl) / np.where(sin0 > 0, sin0, 1.0), 1.0)
        ab = np.where(ok[..., None], v[..., :2] * fac[..., None], 0.0)
        if not ok.all():  # beyond KB's range: start from the direction at the edge of the valid range
            rd = np.hypot(start[..., 0], start[..., 1])
            with np.errstate(invalid="ignore", divide="ignore"):
                edge = start * (tl / np.where(rd > 0, rd, 1.0))[..., None]
            ab = np.where(ok[..., None], ab, edge)
        ab = self._newton(ab, np.where(far[..., None], np.nan, target), params, kr, tl, iters)
        F = self._forward_ab(ab, params, kr, derivs=False)
        err = np.hypot(*np.moveaxis(F - target, -1, 0))
        th = np.hypot(ab[..., 0], ab[..., 1])
        with np.errstate(invalid="ignore"):
            valid = ~far & np.isfinite(err) & (err <= 1e-11 * (1.0 + np.hypot(xt, yt))) & (th <= tl)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(th > 0, np.sin(th) / np.where(th > 0, th, 1.0), 1.0)
        out = np.stack([ab[..., 0] * s, ab[..., 1] * s, np.cos(th)], -1)
        out[~valid] = np.nan
        return out, valid

    def _newton(self, ab, target, params, kr, tl, iters):
        """Newton steps on (a, b) for the points not yet converged (flattened), kept inside the domain."""
        shape = ab.shape
        ab = ab.reshape(-1, 2).copy()
        target = target.reshape(-1, 2)
        idx = np.flatnonzero(np.all(np.isfinite(target), -1))
        edge = np.zeros(ab.shape[0], dtype=bool)
        for _ in range(iters):
            if idx.size == 0:
                break
            x = ab[idx]
            F, JF = self._forward_ab(x, params, kr)
            res = F - target[idx]
            det = JF[:, 0, 0] * JF[:, 1, 1] - JF[:, 0, 1] * JF[:, 1, 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                step = np.stack([(JF[:, 1, 1] * res[:, 0] - JF[:, 0, 1] * res[:, 1]) / det,
                                 (-JF[:, 1, 0] * res[:, 0] + JF[:, 0, 0] * res[:, 1]) / det], -1)
            bad = ~np.all(np.isfinite(step), -1)
            x = x - np.where(bad[:, None], 0.0, step)
            th = np.hypot(x[:, 0], x[:, 1])
            over = th > tl  # keep the iterate inside the domain (a pixel beyond it fails the final check)
            x[over] *= (tl / th[over])[:, None]
            ab[idx] = x
            # a pixel pushed onto the edge twice lies beyond it: done (the final check rejects it)
            stuck = over & edge[idx]
            edge[idx] = over
            idx = idx[~bad & ~stuck & (np.abs(step).max(-1) > 1e-12)]
        return ab.reshape(shape)

    def _forward_ab(self, ab: np.ndarray, params: np.ndarray, kr: np.ndarray, derivs: bool = True):
        """(xt, yt) of the equidistant-plane point (a, b) and (with ``derivs``) its 2x2 Jacobian."""
        th = np.hypot(ab[..., 0], ab[..., 1])
        r, dr = self._radial.r_and_dr(th, kr)
        small = th < 1e-8
        ths = np.where(small, 1.0, th)
        g = np.where(small, kr[0], r / ths)
        D, dD, *_ = self._field(ab, params, derivs=derivs, weights=False)
        F = g[..., None] * ab + D
        if not derivs:
            return F
        h = np.where(small, 0.0, (dr - g) / (ths * ths))  # d g / d theta / theta
        J = g[..., None, None] * np.eye(2) + h[..., None, None] * ab[..., :, None] * ab[..., None, :] + dD
        return F, J

    # -- regularisation ----------------------------------------------------------------------
    def prior(self, params: np.ndarray):
        """The quadratic prior on the control values: ``(H (P, P), g = H x (P,), cost = x^T H x)``.

        ``H`` depends only on ``mu`` (the gauge, fixed in calibration), so it is a fixed quadratic
        form over the parameters; rows and columns of the other parameters are zero.
        """
        mu = float(params[len(self.radial_names)])
        Hc = _prior_block(self.grid) * mu * mu
        H = np.zeros((self.n_params, self.n_params))
        a = self._i_coef
        m = self.n_coef
        H[a: a + m, a: a + m] = Hc
        H[a + m:, a + m:] = Hc
        x = np.where(np.arange(self.n_params) >= a, params, 0.0)
        g = H @ x
        return H, g, float(x @ g)


@functools.lru_cache(maxsize=16)
def _prior_block(n: int) -> np.ndarray:
    """``I / RIDGE^2 + (D2a^T D2a + D2b^T D2b) / SMOOTH^2`` on the n x n control values of one component."""
    d2 = np.zeros((n - 2, n))
    for i in range(n - 2):
        d2[i, i: i + 3] = (1.0, -2.0, 1.0)
    eye = np.eye(n)
    Da = np.kron(eye, d2)  # along a (within a row)
    Db = np.kron(d2, eye)  # along b (within a column)
    H = np.eye(n * n) / RIDGE_PX**2 + (Da.T @ Da + Db.T @ Db) / SMOOTH_PX**2
    H.setflags(write=False)
    return H


@functools.lru_cache(maxsize=256)
def _slope_and_stretch(head: tuple, coef: bytes, n: int) -> tuple[float, float]:
    """(bound on the field's slope |dD/d(a, b)|, least stretch of the radial map on [0, theta_limit])."""
    k = np.array(head[:KB_MAX_TERMS])
    T = head[-1]
    c = np.frombuffer(coef).reshape(2, n, n)
    S = n - 3
    da = np.abs(np.diff(c, axis=2)).max() if n > 1 else 0.0
    db = np.abs(np.diff(c, axis=1)).max() if n > 1 else 0.0
    slope = 2.0 * max(da, db) * S / (2.0 * T)  # the B-spline's slope is at most that of its control polygon
    radial = KANNALA_BRANDT[KB_MAX_TERMS]._radial
    tl = min(radial.limit(k), T)
    t = np.linspace(0.0, tl, 129)
    r, dr = radial.r_and_dr(t, k)
    g = np.where(t > 0, r / np.where(t > 0, t, 1.0), k[0])
    return float(slope), float(max(min(dr.min(), g.min()), 0.0))


SPLINE_KB = {n: SplineKB(n) for n in SPLINE_GRIDS}
register_model(SPLINE_KB[DEFAULT_GRID], variants={m.n_params: m for m in SPLINE_KB.values()})
