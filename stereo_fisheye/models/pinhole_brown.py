"""``pinhole_brown``: the classic photogrammetric model of Zhao (2019), eqs 1-3, for comparison
(central projection onto z = 1 plus Brown's radial and decentring terms; nothing at or beyond 90
degrees)."""

from __future__ import annotations

import numpy as np

from ..errors import ModelError
from .base import COMMON_PARAMS, LensModel, OnePassModel, _bracketed_newton
from .decentered import _TANGENTIAL_SAFETY
from .registry import register_model


class PinholeBrown(OnePassModel, LensModel):
    """The classic pinhole + Brown radial/tangential model (paper eq 1-3), for comparison."""

    name = "pinhole_brown"
    param_names = ("f", "k1", "k2", "k3", "p1", "p2") + COMMON_PARAMS
    doc = "central projection + Brown radial (k1..k3) and decentring (p1, p2) terms (eq 3), theta < 90 deg"

    def example_params(self) -> np.ndarray:
        return np.array([1.0, -0.05, 0.004, -0.0001, 3e-4, -2e-4, 300.0, 303.0, 641.2, 479.6])

    def _check_specific(self, params: np.ndarray) -> None:
        if params[6] <= 0 or params[7] <= 0:
            raise ModelError(f"model {self.name!r}: pixel scales mu, mv must be > 0 (got {params[6]}, {params[7]})")
        if params[0] <= 0:
            raise ModelError(f"model {self.name!r}: the focal length f must be > 0 (got {params[0]}); r(theta) "
                             "is not increasing at theta = 0, so the model has no monotonic range")

    # radial part, in focal units: r(theta) = f tan(theta) g(tan^2 theta)
    @staticmethod
    def _g(s, k):
        return 1 + s * (k[0] + s * (k[1] + s * k[2]))

    @staticmethod
    def _dg(s, k):
        return k[0] + s * (2 * k[1] + s * 3 * k[2])

    def radius(self, theta, params):
        t = np.tan(np.asarray(theta, float))
        return params[0] * t * self._g(t * t, params[1:4])

    def radius_derivative(self, theta, params):
        theta = np.asarray(theta, float)
        t = np.tan(theta)
        s = t * t
        k = params[1:4]
        return params[0] * (self._g(s, k) + 2 * s * self._dg(s, k)) / np.cos(theta) ** 2

    def inverse_radius(self, rd, params):
        tl = self.theta_limit(params)
        return _bracketed_newton(lambda t: self.radius(t, params), lambda t: self.radius_derivative(t, params),
                                 np.asarray(rd, float), tl)

    def theta_limit(self, params: np.ndarray) -> float:
        """Below 90 degrees, where r(theta) increases and the decentring stays one-to-one."""
        if params[0] <= 0:
            return 0.0
        k = params[1:4]
        p = float(np.hypot(params[4], params[5]))
        th = np.linspace(0.0, np.pi / 2, 4097)[1:-1]
        t = np.tan(th)
        s = t * t
        g = self._g(s, k)
        dr = g + 2 * s * self._dg(s, k)  # d(t g) / dt
        ok = (g > _TANGENTIAL_SAFETY * p * t) & (dr > _TANGENTIAL_SAFETY * p * t)
        if ok.all():
            return float(np.nextafter(np.pi / 2, 0))
        first = int(np.argmin(ok))
        return float(th[first - 1]) if first > 0 else 0.0

    def _distort(self, a, b, params):
        f, k1, k2, k3, p1, p2 = params[:6]
        r2 = a * a + b * b
        g = self._g(r2, (k1, k2, k3))
        xd = a * g + p1 * (r2 + 2 * a * a) + 2 * p2 * a * b
        yd = b * g + p2 * (r2 + 2 * b * b) + 2 * p1 * a * b
        return xd, yd, r2, g

    def _distort_jac(self, a, b, params, r2, g):
        _, k1, k2, k3, p1, p2 = params[:6]
        dg = self._dg(r2, (k1, k2, k3))
        xa = g + 2 * a * a * dg + 6 * p1 * a + 2 * p2 * b
        xb = 2 * a * b * dg + 2 * p1 * b + 2 * p2 * a
        ya = 2 * a * b * dg + 2 * p2 * a + 2 * p1 * b
        yb = g + 2 * b * b * dg + 6 * p2 * b + 2 * p1 * a
        return xa, xb, ya, yb

    def _project(self, p: np.ndarray, params: np.ndarray, with_params: bool | None):
        """Pixels, and the Jacobians unless ``with_params`` is None (projection only)."""
        jacobians = with_params is not None
        f = params[0]
        mu, mv, u0, v0 = params[6:10]
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        theta = np.arctan2(np.hypot(x, y), z)
        valid = (z > 0) & np.isfinite(theta) & (theta <= self.theta_limit(params))
        zs = np.where(valid, z, 1.0)
        a = np.where(valid, x, 0.0) / zs
        b = np.where(valid, y, 0.0) / zs
        xd, yd, r2, g = self._distort(a, b, params)
        q = np.stack([mu * f * xd + u0, mv * f * yd + v0], axis=-1)
        q[~valid] = np.nan
        if not jacobians:
            return q, None, None, valid
        xa, xb, ya, yb = self._distort_jac(a, b, params, r2, g)
        shape = p.shape[:-1]
        # d(a, b) / d(x, y, z)
        J_p = np.zeros(shape + (2, 3))
        J_p[..., 0, 0] = mu * f * xa / zs
        J_p[..., 0, 1] = mu * f * xb / zs
        J_p[..., 0, 2] = -mu * f * (xa * a + xb * b) / zs
        J_p[..., 1, 0] = mv * f * ya / zs
        J_p[..., 1, 1] = mv * f * yb / zs
        J_p[..., 1, 2] = -mv * f * (ya * a + yb * b) / zs
        if not with_params:
            J_p[~valid] = np.nan
            return q, J_p, None, valid
        J_k = np.zeros(shape + (2, self.n_params))
        J_k[..., 0, 0] = mu * xd
        J_k[..., 1, 0] = mv * yd
        for j, pw in ((1, 1), (2, 2), (3, 3)):
            J_k[..., 0, j] = mu * f * a * r2**pw
            J_k[..., 1, j] = mv * f * b * r2**pw
        J_k[..., 0, 4] = mu * f * (r2 + 2 * a * a)
        J_k[..., 1, 4] = mv * f * 2 * a * b
        J_k[..., 0, 5] = mu * f * 2 * a * b
        J_k[..., 1, 5] = mv * f * (r2 + 2 * b * b)
        J_k[..., 0, 6] = f * xd
        J_k[..., 1, 7] = f * yd
        J_k[..., 0, 8] = 1.0
        J_k[..., 1, 9] = 1.0
        for arr in (J_p, J_k):
            arr[~valid] = np.nan
        return q, J_p, J_k, valid

    def unproject(self, q: np.ndarray, params: np.ndarray):
        f = params[0]
        mu, mv, u0, v0 = params[6:10]
        xd = (q[..., 0] - u0) / (mu * f)
        yd = (q[..., 1] - v0) / (mv * f)
        tl = self.theta_limit(params)
        t_max = np.tan(tl)
        k = params[1:4]
        # radial-only inverse on the monotonic range as the start, then 2-D Newton with the decentring
        rd = np.hypot(xd, yd)
        with np.errstate(invalid="ignore", over="ignore"):
            th = _bracketed_newton(lambda th_: np.tan(th_) * self._g(np.tan(th_) ** 2, k),
                                   lambda th_: (self._g(np.tan(th_) ** 2, k) + 2 * np.tan(th_) ** 2
                                                * self._dg(np.tan(th_) ** 2, k)) / np.cos(th_) ** 2,
                                   rd, tl)
        # (the decentring moves the image radius: beyond the radial range start at its edge)
        start = np.where(np.isfinite(th), np.tan(np.where(np.isfinite(th), th, 0.0)), t_max)
        rs = np.where(rd > 0, rd, 1.0)
        a = np.where(rd > 0, xd / rs, 0.0) * start
        b = np.where(rd > 0, yd / rs, 0.0) * start
        for _ in range(40):
            fx, fy, r2, g = self._distort(a, b, params)
            xa, xb, ya, yb = self._distort_jac(a, b, params, r2, g)
            det = xa * yb - xb * ya
            rx, ry = fx - xd, fy - yd
            with np.errstate(divide="ignore", invalid="ignore"):
                da = (yb * rx - xb * ry) / det
                db = (-ya * rx + xa * ry) / det
            a, b = a - da, b - db
            if np.all(~np.isfinite(da) | (np.abs(da) + np.abs(db) <= 1e-16 * (1 + np.abs(a) + np.abs(b)))):
                break
        fx, fy, _, _ = self._distort(a, b, params)
        with np.errstate(invalid="ignore"):
            err = np.hypot(fx - xd, fy - yd)
            valid = np.isfinite(err) & (err <= 1e-11 * (1 + rd)) & (np.hypot(a, b) <= t_max * (1 + 1e-12))
        n = np.sqrt(a * a + b * b + 1)
        v = np.stack([a / n, b / n, 1 / n], axis=-1)
        v[~valid] = np.nan
        return v, valid


PINHOLE_BROWN = PinholeBrown()


register_model(PINHOLE_BROWN)
