"""Further registry entries: decentring variant of kannala_brandt, pinhole + Brown comparison model.

Imported at the end of models.py so that its entries are registered with the built-in ones.

``kannala_brandt_decentered`` (Zhao §3.2, last paragraph: decentring distortion "can be corrected
by adding suitable parameters")::

    (xd, yd) = r(theta) (cos phi, sin phi)                 r = k1 t + ... + kn t^(2n-1)
    xt = xd + 2 p1 xd yd + p2 (rd^2 + 2 xd^2)               Brown's tangential terms, applied
    yt = yd + p1 (rd^2 + 2 yd^2) + 2 p2 xd yd               in the distorted (focal-unit) plane
    u = mu xt + u0,  v = mv yt + v0

Parameters ``k1..kn, p1, p2, mu, mv, u0, v0`` (n = 1..5).  With p1 = p2 = 0 it is kannala_brandt.
The valid range is the polynomial's monotonic range, shortened to where the tangential map stays
safely one-to-one (``8 |p| rd < 1``).

``pinhole_brown`` — the classic photogrammetric model (paper eq 1-3), for comparison: central
projection onto the z = 1 plane plus Brown's radial (k1..k3) and decentring (p1, p2) terms,
applied forward to the ideal normalised coordinates (a, b) = (x / z, y / z)::

    r2 = a^2 + b^2,   g = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    xd = a g + p1 (r2 + 2 a^2) + 2 p2 a b                   eq 3, the paper's p1 / p2 roles
    yd = b g + p2 (r2 + 2 b^2) + 2 p1 a b                   (OpenCV swaps p1 and p2)
    u = mu f xd + u0,  v = mv f yd + v0

Parameters ``f, k1, k2, k3, p1, p2, mu, mv, u0, v0``.  It cannot see a ray at or beyond 90
degrees (z <= 0), and its radial function must stay increasing: that is why it fails on fisheye
lenses, and why it is here.
"""

from __future__ import annotations

import numpy as np

from .base import COMMON_PARAMS, OnePassModel, _bracketed_newton
from .radial import KANNALA_BRANDT, KB_MAX_TERMS, RadialModel
from .registry import register_model

_TANGENTIAL_SAFETY = 8.0  # |dt / d(xd, yd)| <= 8 |p| rd: keep it below 1


def _tangential(xd, yd, p1, p2):
    """Brown decentring map on (xd, yd) and its 2x2 Jacobian (eq 3 form, forward)."""
    r2 = xd * xd + yd * yd
    xt = xd + 2 * p1 * xd * yd + p2 * (r2 + 2 * xd * xd)
    yt = yd + p1 * (r2 + 2 * yd * yd) + 2 * p2 * xd * yd
    a = 1 + 2 * p1 * yd + 6 * p2 * xd
    b = 2 * p1 * xd + 2 * p2 * yd
    d = 1 + 6 * p1 * yd + 2 * p2 * xd
    return xt, yt, a, b, b, d


def _invert_tangential(xt, yt, p1, p2, iters: int = 30):
    """Solve the decentring map for (xd, yd) by Newton steps; NaN where it does not converge."""
    xd, yd = xt.copy(), yt.copy()
    for _ in range(iters):
        fx, fy, a, b, c, d = _tangential(xd, yd, p1, p2)
        rx, ry = fx - xt, fy - yt
        det = a * d - b * c
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (d * rx - b * ry) / det
            dy = (-c * rx + a * ry) / det
        xd, yd = xd - dx, yd - dy
        if np.all(np.abs(dx) + np.abs(dy) <= 1e-16 * (1 + np.abs(xd) + np.abs(yd))):
            break
    fx, fy, *_ = _tangential(xd, yd, p1, p2)
    err = np.hypot(fx - xt, fy - yt)
    bad = ~np.isfinite(err) | (err > 1e-12 * (1 + np.hypot(xt, yt)))
    return np.where(bad, np.nan, xd), np.where(bad, np.nan, yd)


class DecenteredKB(OnePassModel, RadialModel):
    """kannala_brandt with Brown decentring terms ``p1, p2`` (see the module docstring)."""

    def __init__(self, base: RadialModel):
        super().__init__("kannala_brandt_decentered", base.radial_names, base._radial,
                         base.doc + ", plus decentring p1, p2")
        self.param_names = base.radial_names + ("p1", "p2") + COMMON_PARAMS
        self._base = base

    def example_params(self) -> np.ndarray:
        radial = [1.0, -0.02, 0.002, -0.0002, 0.00001][: len(self.radial_names)]
        return np.array(radial + [2e-4, -1.5e-4, 300.0, 303.0, 641.2, 479.6])

    def split(self, params: np.ndarray):
        n = len(self.radial_names)
        mu, mv, u0, v0 = params[n + 2 : n + 6]
        return params[:n], mu, mv, u0, v0

    def decentring(self, params: np.ndarray) -> tuple[float, float]:
        n = len(self.radial_names)
        return float(params[n]), float(params[n + 1])

    def _base_params(self, params: np.ndarray) -> np.ndarray:
        n = len(self.radial_names)
        return np.concatenate([params[:n], [1.0, 1.0, 0.0, 0.0]])

    def theta_limit(self, params: np.ndarray) -> float:
        n = len(self.radial_names)
        tl = float(self._radial.limit(params[:n]))
        p = float(np.hypot(params[n], params[n + 1]))
        if tl <= 0 or p == 0:
            return tl
        r_safe = 1.0 / (_TANGENTIAL_SAFETY * p)
        r_tl = float(self._radial.r(np.array(tl), params[:n]))
        if r_tl <= r_safe:
            return tl
        return float(_bracketed_newton(lambda t: self._radial.r(t, params[:n]),
                                       lambda t: self._radial.dr_dtheta(t, params[:n]),
                                       np.array([r_safe]), tl)[0])

    def _limit_base(self, params):
        """The base model's parameters with the valid range of this model."""
        return self._base_params(params)

    def _project(self, p: np.ndarray, params: np.ndarray, with_params: bool | None):
        """Pixels, and the Jacobians unless ``with_params`` is None (projection only)."""
        n = len(self.radial_names)
        p1, p2 = self.decentring(params)
        _, mu, mv, u0, v0 = self.split(params)
        bp = self._base_params(params)
        jacobians = with_params is not None
        if jacobians:
            qd, Jp_d, Jk_d, valid = self._base.project_jacobians(p, bp, with_params=bool(with_params))
        else:
            qd, valid = self._base.project(p, bp)
        theta = np.arctan2(np.hypot(p[..., 0], p[..., 1]), p[..., 2])
        valid = valid & (theta <= self.theta_limit(params))
        xd, yd = qd[..., 0], qd[..., 1]
        xt, yt, a, b, c, d = _tangential(xd, yd, p1, p2)
        q = np.stack([mu * xt + u0, mv * yt + v0], axis=-1)
        q[~valid] = np.nan
        if not jacobians:
            return q, None, None, valid
        T = np.stack([np.stack([mu * a, mu * b], -1), np.stack([mv * c, mv * d], -1)], -2)  # (..., 2, 2)
        J_p = T @ Jp_d
        J_p[~valid] = np.nan
        if not with_params:
            return q, J_p, None, valid
        J_k = np.zeros(p.shape[:-1] + (2, self.n_params))
        J_k[..., :, :n] = T @ Jk_d[..., :, :n]
        r2 = xd * xd + yd * yd
        J_k[..., 0, n] = mu * 2 * xd * yd
        J_k[..., 1, n] = mv * (r2 + 2 * yd * yd)
        J_k[..., 0, n + 1] = mu * (r2 + 2 * xd * xd)
        J_k[..., 1, n + 1] = mv * 2 * xd * yd
        J_k[..., 0, n + 2] = xt
        J_k[..., 1, n + 3] = yt
        J_k[..., 0, n + 4] = 1.0
        J_k[..., 1, n + 5] = 1.0
        for arr in (J_p, J_k):
            arr[~valid] = np.nan
        return q, J_p, J_k, valid

    def unproject(self, q: np.ndarray, params: np.ndarray):
        p1, p2 = self.decentring(params)
        _, mu, mv, u0, v0 = self.split(params)
        xt = (q[..., 0] - u0) / mu
        yt = (q[..., 1] - v0) / mv
        tl = self.theta_limit(params)
        r_max = float(self._radial.r(np.array(tl), params[: len(self.radial_names)]))
        with np.errstate(invalid="ignore", over="ignore"):
            far = np.hypot(xt, yt) > 2 * r_max + 1  # far outside the image of the valid range
            xd, yd = _invert_tangential(np.where(far, 0.0, xt), np.where(far, 0.0, yt), p1, p2)
        xd = np.where(far, np.nan, xd)
        ok = np.isfinite(xd) & np.isfinite(yd)
        v, valid = self._base.unproject(np.stack([np.where(ok, xd, 0.0), np.where(ok, yd, 0.0)], -1),
                                        self._base_params(params))
        with np.errstate(invalid="ignore"):
            theta = np.arccos(np.clip(v[..., 2], -1, 1))
        valid = valid & ok & (theta <= tl)
        v[~valid] = np.nan
        return v, valid


DECENTERED_KB = {n: DecenteredKB(KANNALA_BRANDT[n]) for n in range(1, KB_MAX_TERMS + 1)}


register_model(DECENTERED_KB[KB_MAX_TERMS], variants={m.n_params: m for m in DECENTERED_KB.values()})
