"""Radially symmetric lens models: the five classic projections and the Kannala-Brandt polynomial.

Pure, vectorised projection functions with analytic Jacobians.  All radially symmetric models here
share the same geometry (Zhao 2019, eqs 15-16)::

    theta = atan2(||(x, y)||, z)            incidence angle, works beyond 90 degrees
    phi   = atan2(y, x)                     azimuth
    u = r(theta) * cos(phi) * mu + u0
    v = r(theta) * sin(phi) * mv + v0

and differ only in the radial function ``r(theta)`` (eqs 4-9):

=================  ======================  =====================================
name               r(theta)                radial parameters
=================  ======================  =====================================
perspective        f tan(theta)            f
stereographic      2 f tan(theta / 2)      f
equidistant        f theta                 f
equisolid          2 f sin(theta / 2)      f
orthographic       f sin(theta)            f
kannala_brandt     k1 t + k2 t^3 + ... +   k1 ... kn   (n = 1 ... 5)
                   k5 t^9
=================  ======================  =====================================

The full parameter vector is ``radial parameters + [mu, mv, u0, v0]``.  ``r`` is in the units of
the focal length (the paper uses mm) and ``mu, mv`` in pixels per that unit, so only the products
``k_i * mu`` and ``k_i * mv`` are observable: calibration holds ``mu`` fixed (the scale gauge).

Functions never return sentinels: a point outside a model's valid range projects to NaN and
``valid`` is False; a pixel outside the image of the valid range unprojects to a NaN ray.

Unprojection needs ``sin(theta) / r`` and ``cos(theta)`` of a radius.  The perspective,
stereographic, equisolid and orthographic models give them by half-angle identities, with no
trigonometric call (``_Radial.ray``); the others solve ``r(theta) = r`` (a safeguarded Newton solve)
and, for arrays of at least ``TABLE_MIN_POINTS`` pixels, read both from a table of Hermite cubics
against ``r`` checked against that solve (:func:`~stereo_fisheye.models.base.ray_table`).

Adding a model is registering one :class:`~stereo_fisheye.models.base.LensModel` instance
(:func:`~stereo_fisheye.models.registry.register_model`); the conformance test
(``tests/test_conformance.py``) runs every public path over every entry.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import ModelError
from .base import COMMON_PARAMS, LensModel, _bracketed_newton, inverse_table, ray_table, tabulated_newton, tabulated_ray
from .registry import REGISTRY, register_model

KB_MAX_TERMS = 5


@dataclass(frozen=True)
class _Radial:
    """r(theta) of a radially symmetric model and what the generic code needs of it."""

    r: Callable[[np.ndarray, np.ndarray], np.ndarray]  # (theta, radial params) -> r
    dr_dtheta: Callable[[np.ndarray, np.ndarray], np.ndarray]
    dr_dparams: Callable[[np.ndarray, np.ndarray], np.ndarray]  # -> (..., n_radial)
    inverse: Callable[[np.ndarray, np.ndarray, float], np.ndarray] | None  # (r, params, theta_max)
    limit: Callable[[np.ndarray], float]
    r_and_dr: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None  # both at once
    # (r, params) -> (sin(theta) / r, cos(theta)) without theta (no inverse trigonometry), NaN where
    # r has no theta; only where that is cheaper than the inverse and two trigonometric calls
    ray: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None


class RadialModel(LensModel):
    """A radially symmetric model: a radial function plus the common pixel mapping."""

    def __init__(self, name: str, radial_names: tuple[str, ...], radial: _Radial, doc: str = ""):
        self.name = name
        self.radial_names = radial_names
        self.param_names = radial_names + COMMON_PARAMS
        self._radial = radial
        self.doc = doc

    # -- parameters ------------------------------------------------------------------------
    def example_params(self) -> np.ndarray:
        radial = [1.0, -0.02, 0.002, -0.0002, 0.00001][: len(self.radial_names)]
        return np.array(radial + [300.0, 303.0, 641.2, 479.6])

    def split(self, params: np.ndarray) -> tuple[np.ndarray, float, float, float, float]:
        n = len(self.radial_names)
        mu, mv, u0, v0 = params[n : n + 4]
        return params[:n], mu, mv, u0, v0

    @property
    def n_terms(self) -> int | None:
        """Polynomial terms of kannala_brandt (its variants' key); None for the one-parameter classics."""
        return len(self.radial_names) if self.name.startswith("kannala_brandt") else None

    def param_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = super().param_bounds()
        lo[0] = 0.0  # r'(0) = k1 (or f) > 0: r(theta) increases from the axis
        return lo, hi

    def _check_specific(self, params: np.ndarray) -> None:
        _, mu, mv, _, _ = self.split(params)
        if mu <= 0 or mv <= 0:
            raise ModelError(f"model {self.name!r}: pixel scales mu, mv must be > 0 (got {mu}, {mv})")
        if self.theta_limit(params) <= 0:
            raise ModelError(
                f"model {self.name!r}: r(theta) is not increasing at theta = 0 "
                f"(first radial parameter {params[0]} must be > 0); the polynomial has no "
                "monotonic range and cannot be inverted"
            )

    def theta_limit(self, params: np.ndarray) -> float:
        return float(self._radial.limit(params[: len(self.radial_names)]))

    def radius(self, theta: np.ndarray, params: np.ndarray) -> np.ndarray:
        """r(theta) in focal-length units (before the pixel scales)."""
        return self._radial.r(np.asarray(theta, float), params[: len(self.radial_names)])

    def radius_derivative(self, theta: np.ndarray, params: np.ndarray) -> np.ndarray:
        return self._radial.dr_dtheta(np.asarray(theta, float), params[: len(self.radial_names)])

    # -- projection --------------------------------------------------------------------------
    def _geometry(self, p: np.ndarray, params: np.ndarray, derivative: bool = False):
        """The shared part of projection: incidence angle, r(theta), s = r / rho, validity (and with
        ``derivative`` r'(theta) too, in the same pass where the model has one).

        The common case (every point valid, none on the axis) costs no masking at all.
        """
        kr, mu, mv, u0, v0 = self.split(params)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        rho = np.sqrt(x * x + y * y)  # (faster than np.hypot; coordinates are far from overflow)
        n2 = rho * rho + z * z
        theta = np.arctan2(rho, z)
        tmax = self.theta_limit(params)
        valid = (theta <= tmax) & (n2 > 0)  # NaN theta compares False: invalid
        all_valid = bool(valid.all())
        th = theta if all_valid else np.where(valid, theta, 0.0)
        both = self._radial.r_and_dr
        if derivative and both is not None:
            r, drdt = both(th, kr)
        else:
            r = self._radial.r(th, kr)
            drdt = self._radial.dr_dtheta(th, kr) if derivative else None
        on_axis = rho <= 0
        axis = bool(on_axis.any())
        with np.errstate(divide="ignore", invalid="ignore"):
            if axis:  # s = r(theta) / rho; on the axis the limit r'(0) / z
                rho_s = np.where(on_axis, 1.0, rho)
                s = np.where(on_axis, self._radial.dr_dtheta(np.zeros_like(th), kr) / np.where(z > 0, z, np.nan),
                             r / rho_s)
            else:
                rho_s = rho
                s = r / rho
        if not (all_valid and np.isfinite(s).all()):
            valid = valid & np.isfinite(s)
            all_valid = False
        return kr, mu, mv, u0, v0, x, y, z, rho, rho_s, n2, th, r, drdt, s, on_axis, axis, valid, all_valid

    def project(self, p: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kr, mu, mv, u0, v0, x, y, z, rho, rho_s, n2, th, r, _, s, _, _, valid, all_valid = self._geometry(p, params)
        q = np.empty(p.shape[:-1] + (2,))
        q[..., 0] = mu * s * x + u0
        q[..., 1] = mv * s * y + v0
        if not all_valid:
            q[~valid] = np.nan
        return q, valid

    def project_jacobians(self, p: np.ndarray, params: np.ndarray, with_params: bool = True):
        """Pixels, d q / d p (..., 2, 3), d q / d params (..., 2, P) and the validity mask.

        ``with_params=False`` skips the parameter Jacobian (returned as None), e.g. for
        triangulation, which moves only the point.
        """
        (kr, mu, mv, u0, v0, x, y, z, rho, rho_s, n2, th, r, drdt, s, on_axis, axis, valid,
         all_valid) = self._geometry(p, params, derivative=True)
        n2s = n2 if all_valid else np.where(n2 > 0, n2, 1.0)
        # s(rho, z) = r(theta(rho, z)) / rho
        ds_drho_over_rho = (drdt * z * rho / n2s - r) / (rho_s * rho_s * rho_s)
        if axis:
            ds_drho_over_rho = np.where(on_axis, 0.0, ds_drho_over_rho)
        ds_dz = -drdt / n2s
        mx, my = mu * x, mv * y
        ds_dx = ds_drho_over_rho * x
        ds_dy = ds_drho_over_rho * y
        shape = p.shape[:-1]
        J_p = np.empty(shape + (2, 3))
        J_p[..., 0, 0] = mu * s + mx * ds_dx
        J_p[..., 0, 1] = mx * ds_dy
        J_p[..., 0, 2] = mx * ds_dz
        J_p[..., 1, 0] = my * ds_dx
        J_p[..., 1, 1] = mv * s + my * ds_dy
        J_p[..., 1, 2] = my * ds_dz
        q = np.empty(shape + (2,))
        q[..., 0] = mx * s + u0
        q[..., 1] = my * s + v0
        if not with_params:
            if not all_valid:
                for a in (q, J_p):
                    a[~valid] = np.nan
            return q, J_p, None, valid
        nr = len(self.radial_names)
        J_k = np.zeros(shape + (2, self.n_params))
        # d s / d k = (d r / d k) / rho  (on the axis: d r'(0) / d k / z)
        dr_dk = self._radial.dr_dparams(th, kr)
        with np.errstate(divide="ignore", invalid="ignore"):
            ds_dk = dr_dk / rho_s[..., None]
            if axis:  # every radial function here has r'(0) = its first parameter (k1 or f)
                e0 = np.zeros(nr)
                e0[0] = 1.0
                ds_dk = np.where(on_axis[..., None], e0 / z[..., None], ds_dk)
        J_k[..., 0, :nr] = mx[..., None] * ds_dk
        J_k[..., 1, :nr] = my[..., None] * ds_dk
        J_k[..., 0, nr] = s * x
        J_k[..., 1, nr + 1] = s * y
        J_k[..., 0, nr + 2] = 1.0
        J_k[..., 1, nr + 3] = 1.0
        if not all_valid:
            for a in (q, J_p, J_k):
                a[~valid] = np.nan
        return q, J_p, J_k, valid

    # -- unprojection ------------------------------------------------------------------------
    def unproject(self, q: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kr, mu, mv, u0, v0 = self.split(params)
        xd = (q[..., 0] - u0) / mu
        yd = (q[..., 1] - v0) / mv
        rd = np.sqrt(xd * xd + yd * yd)
        if self._radial.ray is not None:  # the ray in closed form (sin(theta) / r stays finite on the axis)
            s, cz = self._radial.ray(rd, kr)
            valid = np.isfinite(s) & np.isfinite(rd)  # (an infinite radius gives s = 0)
            v = np.empty(q.shape[:-1] + (3,))
            np.multiply(s, xd, out=v[..., 0])
            np.multiply(s, yd, out=v[..., 1])
            v[..., 2] = cz
            if not valid.all():
                v[~valid] = np.nan
            return v, valid
        if self._radial.inverse is None and rd.size >= TABLE_MIN_POINTS:
            # many pixels: sin and cos of theta straight from a table of r (no solve, no trigonometry)
            sn, cz, served = tabulated_ray(rd, self._ray_table(kr, params))
            if not served.all():  # beyond the range, or near a flat end of r(theta)
                theta = self.inverse_radius(rd[~served], params)
                sn[~served], cz[~served] = np.sin(theta), np.cos(theta)
        else:
            theta = self.inverse_radius(rd, params)  # NaN outside the valid range
            sn, cz = np.sin(theta), np.cos(theta)
        valid = np.isfinite(cz)
        v = np.empty(q.shape[:-1] + (3,))
        with np.errstate(invalid="ignore", divide="ignore"):
            s = sn / rd  # sin(theta) * (cos phi, sin phi) = s * (xd, yd)
        np.multiply(s, xd, out=v[..., 0])
        np.multiply(s, yd, out=v[..., 1])
        v[..., 2] = cz
        centre = rd == 0
        if centre.any():  # the principal point: the optical axis
            v[centre] = (0.0, 0.0, 1.0)
        if not valid.all():
            v[~valid] = np.nan
        return v, valid

    def inverse_radius(self, rd: np.ndarray, params: np.ndarray) -> np.ndarray:
        """theta with r(theta) = rd on [0, theta_limit]; NaN where there is none."""
        kr = params[: len(self.radial_names)]
        tmax = self.theta_limit(params)
        rd = np.asarray(rd, float)
        if self._radial.inverse is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                th = self._radial.inverse(rd, kr, tmax)
        else:
            f = functools.partial(self._radial.r, k=kr)
            df = functools.partial(self._radial.dr_dtheta, k=kr)
            if rd.size >= TABLE_MIN_POINTS:  # many points: a tabulated start and two Newton steps
                both = self._radial.r_and_dr
                fdf = functools.partial(both, k=kr) if both is not None else (lambda t: (f(t), df(t)))
                th = tabulated_newton(f, df, rd, tmax, self._table(kr, tmax, f, df), fdf=fdf)
            else:
                th = _bracketed_newton(f, df, rd, tmax)
        with np.errstate(invalid="ignore"):
            bad = ~(th <= tmax + 1e-12) | ~(rd >= 0)  # NaN compares False: NaN rd or theta is bad
        th = np.minimum(th, tmax)
        th[bad] = np.nan
        return th

    def _ray_table(self, kr: np.ndarray, params: np.ndarray):
        key = ("ray", self.name, kr.tobytes())
        table = _TABLES.get(key)
        if table is None:
            if len(_TABLES) >= 32:
                _TABLES.clear()
            f = functools.partial(self._radial.r, k=kr)
            df = functools.partial(self._radial.dr_dtheta, k=kr)
            table = _TABLES[key] = ray_table(f, df, self.theta_limit(params))
        return table

    def _table(self, kr: np.ndarray, tmax: float, f, df) -> tuple[float, np.ndarray]:
        key = (self.name, kr.tobytes(), tmax)
        table = _TABLES.get(key)
        if table is None:
            if len(_TABLES) >= 32:
                _TABLES.clear()
            table = _TABLES[key] = inverse_table(f, df, tmax)
        return table


# inverse tables of r(theta), per (model, radial parameters, theta limit): one is built the first
# time an unprojection has at least TABLE_MIN_POINTS pixels (a map, a triangulation), then reused
TABLE_MIN_POINTS = 4096
_TABLES: dict[tuple, tuple] = {}  # (and ray tables: base.ray_table)


def _const(v: float) -> Callable[[np.ndarray], float]:
    return lambda k: v if k[0] > 0 else 0.0


def _classic(name: str, r, drdt, inv, limit: float, doc: str, ray=None) -> RadialModel:
    """A one-parameter model r = f g(theta): ``r``, ``drdt``, ``inv`` are g, g' and g^-1 (NaN beyond
    the range); ``ray(x)``, where given, is ``(sin(theta) / x, cos(theta))`` at x = g(theta), NaN
    beyond the range (the ray by half-angle identities: no trigonometric call at all)."""
    return RadialModel(
        name,
        ("f",),
        _Radial(
            r=lambda t, k: k[0] * r(t),
            dr_dtheta=lambda t, k: k[0] * drdt(t),
            dr_dparams=lambda t, k: r(t)[..., None],
            inverse=lambda rd, k, tmax: inv(rd / k[0]),
            limit=_const(limit),
            ray=None if ray is None else (lambda rd, k: _scaled_ray(ray, rd, k[0])),
        ),
        doc,
    )


def _scaled_ray(ray, rd: np.ndarray, f: float) -> tuple[np.ndarray, np.ndarray]:
    s, c = ray(rd / f)
    return s / f, c


def _root_or_nan(a: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.where(a >= 0, a, np.nan))


def _perspective_ray(x):  # tan(theta) = x
    s = 1.0 / np.sqrt(1.0 + x * x)
    return s, s


def _stereographic_ray(x):  # tan(theta / 2) = x / 2
    t2 = 0.25 * x * x
    s = 1.0 / (1.0 + t2)
    return s, (1.0 - t2) * s


_EQUISOLID_RIM = np.cos(np.pi / 2) ** 2  # cos^2(theta / 2) at theta = pi in floating point (3.7e-33)


def _equisolid_ray(x):  # sin(theta / 2) = x / 2: sin(theta) = x cos(theta / 2), cos(theta) = 1 - x^2 / 2
    c2 = 1.0 - 0.25 * x * x  # cos^2(theta / 2), < 0 beyond theta = pi
    # at the rim (x rounds to 2) the ray keeps its azimuth, as sin(pi) > 0 keeps it in floating point
    return _root_or_nan(np.where(c2 >= 0, np.maximum(c2, _EQUISOLID_RIM), c2)), 2.0 * c2 - 1.0


def _orthographic_ray(x):  # sin(theta) = x
    c = _root_or_nan(1.0 - x * x)
    return np.where(np.isfinite(c), 1.0, np.nan), c


_HALF_PI = np.pi / 2


PERSPECTIVE = _classic(
    "perspective", np.tan, lambda t: 1.0 / np.cos(t) ** 2, np.arctan,
    np.nextafter(_HALF_PI, 0), "central projection r = f tan(theta) (eq 4), valid below 90 degrees",
    ray=_perspective_ray,
)


STEREOGRAPHIC = _classic(
    "stereographic", lambda t: 2 * np.tan(t / 2), lambda t: 1.0 / np.cos(t / 2) ** 2,
    lambda x: 2 * np.arctan(x / 2), np.nextafter(np.pi, 0), "r = 2 f tan(theta / 2) (eq 5)",
    ray=_stereographic_ray,
)


EQUIDISTANT = _classic(
    "equidistant", lambda t: t, np.ones_like, lambda x: x, np.pi, "r = f theta (eq 6)",
)


EQUISOLID = _classic(
    "equisolid", lambda t: 2 * np.sin(t / 2), lambda t: np.cos(t / 2),
    lambda x: 2 * np.arcsin(np.where(x <= 2, x / 2, np.nan)), np.pi, "r = 2 f sin(theta / 2) (eq 7)",
    ray=_equisolid_ray,
)


ORTHOGRAPHIC = _classic(
    "orthographic", np.sin, np.cos, lambda x: np.arcsin(np.where(x <= 1, x, np.nan)), _HALF_PI,
    "r = f sin(theta) (eq 8)", ray=_orthographic_ray,
)


def kb_monotonic_limit(k: np.ndarray) -> float:
    """First theta in (0, pi] where r'(theta) = sum (2i-1) k_i theta^(2i-2) stops being > 0.

    Returns 0 when r'(0) = k1 <= 0 (no monotonic range), pi when r' > 0 on all of (0, pi].
    Memoised on the coefficients (it is asked for on every projection).
    """
    return _kb_monotonic_limit(tuple(float(x) for x in np.asarray(k, float).reshape(-1)))


@functools.lru_cache(maxsize=4096)
def _kb_monotonic_limit(k_tuple: tuple[float, ...]) -> float:
    k = np.array(k_tuple)
    if k[0] <= 0:
        return 0.0
    # r'(theta) as a polynomial in s = theta^2: sum (2i-1) k_i s^(i-1)
    c = np.array([(2 * i + 1) * k[i] for i in range(len(k))])
    if len(c) == 1:
        return float(np.pi)
    roots = np.roots(c[::-1])
    real = roots[np.abs(roots.imag) <= 1e-12 * np.maximum(1.0, np.abs(roots))].real
    real = real[real > 0]
    lim = np.pi
    if real.size:
        lim = min(lim, float(np.sqrt(real.min())))
    # guard against round-off of np.roots: step back until r' > 0 strictly
    t = lim
    for _ in range(60):
        if np.polyval(c[::-1], t * t) > 0:
            break
        t *= 1 - 1e-9
    return float(t)


def _kb_model(n: int) -> RadialModel:
    powers = np.arange(n) * 2 + 1  # 1, 3, 5, 7, 9

    def r(t, k):
        t = np.asarray(t, float)
        out = np.zeros_like(t)
        for ki in k[::-1]:  # Horner in t^2
            out = out * t * t + ki
        return out * t

    def drdt(t, k):
        t = np.asarray(t, float)
        out = np.zeros_like(t)
        for ki, pw in zip(k[::-1], powers[::-1]):
            out = out * t * t + pw * ki
        return out

    def r_and_dr(t, k):  # one Horner pass in t^2 for r and dr/dtheta (the Newton step's pair)
        t2 = t * t
        r_ = np.full_like(t, k[-1])
        d_ = np.full_like(t, powers[len(k) - 1] * k[-1])
        for j in range(len(k) - 2, -1, -1):
            r_ *= t2
            r_ += k[j]
            d_ *= t2
            d_ += powers[j] * k[j]
        r_ *= t
        return r_, d_

    def drdk(t, k):  # theta, theta^3, ..., by repeated products (no pow)
        t = np.asarray(t, float)
        out = np.empty(t.shape + (n,))
        out[..., 0] = t
        if n > 1:
            t2 = t * t
            for j in range(1, n):
                np.multiply(out[..., j - 1], t2, out=out[..., j])
        return out

    return RadialModel(
        "kannala_brandt",
        tuple(f"k{i + 1}" for i in range(n)),
        _Radial(r=r, dr_dtheta=drdt, dr_dparams=drdk, inverse=None, limit=kb_monotonic_limit, r_and_dr=r_and_dr),
        f"r = k1 theta + ... + k{n} theta^{2 * n - 1} (eq 9), valid on its monotonic range",
    )


KANNALA_BRANDT = {n: _kb_model(n) for n in range(1, KB_MAX_TERMS + 1)}

for _m in (PERSPECTIVE, STEREOGRAPHIC, EQUIDISTANT, EQUISOLID, ORTHOGRAPHIC):
    register_model(_m)
register_model(KANNALA_BRANDT[KB_MAX_TERMS], variants={m.n_params: m for m in KANNALA_BRANDT.values()})


CLASSIC_MODELS = ("perspective", "stereographic", "equidistant", "equisolid", "orthographic")


def classic_unit_radius(name: str, theta) -> np.ndarray:
    """r(theta) / f of one of the five classic projections (eqs 4-8); NaN beyond its valid range."""
    if name not in CLASSIC_MODELS:
        raise ModelError(f"{name!r} is not a classic projection; one of {CLASSIC_MODELS}")
    m = REGISTRY[name]
    p = np.array([1.0, 1.0, 1.0, 0.0, 0.0])
    th = np.asarray(theta, float)
    inside = th <= m.theta_limit(p)
    return np.where(inside, m.radius(np.where(inside, th, 0.0), p), np.nan)
