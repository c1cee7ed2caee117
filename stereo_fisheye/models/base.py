"""The lens-model interface every registry entry implements, and the array checks at its boundary."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..errors import InputError, ModelError

COMMON_PARAMS = ("mu", "mv", "u0", "v0")


class LensModel:
    """The complete interface of a registry entry; every lens model implements all of it.

    A model is a set of pure, vectorised functions of raw arrays (no validation beyond
    :meth:`check_params`: that is :class:`stereo_fisheye.CameraModel`'s job):

    ``project(p (..., 3), params) -> (q (..., 2), valid (...))``
        pixels of points or rays in the camera frame; NaN rows where ``valid`` is False.
    ``project_jacobians(p, params, with_params=True) -> (q, dq/dp (..., 2, 3), dq/dparams (..., 2, P) | None, valid)``
        analytic; ``with_params=False`` skips (returns None for) the parameter Jacobian.
    ``unproject(q (..., 2), params) -> (v (..., 3) unit rays, valid)``
    ``theta_limit(params)``
        the largest incidence angle (rad) at which the model is valid and one-to-one.
    ``focal_pixels(params) -> (fx, fy)``
        pixels per radian at the optical axis.
    ``image_circle_radius(params, theta_max) -> float``
        pixels from the optical axis to the image of ``theta_max`` (along u).
    ``param_names``, ``param_bounds()``, ``check_params(params)``, ``example_params()``,
    ``to_dict(params)`` / ``from_dict(mapping)``.
    ``prior(params) -> (H (P, P), g (P,), cost) | None``
        a quadratic regularisation of the parameters in the units of the pixel residuals of
        calibration (``cost = x^T H x``, ``g = H x``): the solver adds it to the normal equations
        and the covariance includes it.  Default None (no prior).
    ``fixed_params``
        names calibration never fits (besides the gauge ``mu``), e.g. a spline's domain.

    Subclasses implement ``project_jacobians``, ``unproject``, ``theta_limit`` and
    ``example_params``; the rest has generic definitions here (in terms of those), which a model may
    replace by a closed form.  The conformance test (``tests/test_conformance.py``) runs every public
    path over every registered model and variant.
    """

    name: str
    param_names: tuple[str, ...]
    doc: str = ""
    fixed_params: tuple[str, ...] = ()

    @property
    def n_params(self) -> int:
        return len(self.param_names)

    # -- copies: a shallow copy shares the functions (pickling: see registry.register_model) ---------
    def __copy__(self):
        new = type(self).__new__(type(self))
        new.__dict__.update(self.__dict__)
        return new

    @property
    def n_terms(self) -> int | None:
        """Number of polynomial terms of a variable-size model (the variant's key), else None."""
        return None

    # -- parameters ------------------------------------------------------------------------------
    def param_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` open bounds of each parameter (pixel scales are positive)."""
        lo = np.full(self.n_params, -np.inf)
        hi = np.full(self.n_params, np.inf)
        for i, n in enumerate(self.param_names):
            if n in ("mu", "mv", "f"):
                lo[i] = 0.0
        return lo, hi

    def check_params(self, params: np.ndarray) -> None:
        """Raise :class:`ModelError` unless ``params`` is a finite vector of this model within its bounds."""
        if params.shape != (self.n_params,):
            raise ModelError(
                f"model {self.name!r} takes {self.n_params} parameters {self.param_names}, "
                f"got {params.shape[0] if params.ndim == 1 else params.shape}"
            )
        if not np.all(np.isfinite(params)):
            bad = [n for n, x in zip(self.param_names, params) if not np.isfinite(x)]
            raise ModelError(f"model {self.name!r}: parameters {bad} are not finite")
        self._check_specific(params)
        lo, hi = self.param_bounds()
        out = [n for n, x, a, b in zip(self.param_names, params, lo, hi) if not (a < x < b)]
        if out:
            which = ", ".join(f"{n} = {params[self.param_names.index(n)]:g}" for n in out)
            raise ModelError(f"model {self.name!r}: {which} outside the valid range "
                             "(pixel scales mu, mv and focal lengths must be > 0)")

    def _check_specific(self, params: np.ndarray) -> None:
        """Model-specific checks (before the bounds; default: none)."""

    def prior(self, params: np.ndarray):
        """``(H, g, cost)`` of the model's quadratic prior on its parameters, or None (the default)."""
        return None

    def example_params(self) -> np.ndarray:  # pragma: no cover - interface
        """A typical parameter vector (for a 1280x960 image), used by the generic registry tests."""
        raise NotImplementedError

    def to_dict(self, params: np.ndarray) -> dict[str, float]:
        """``{name: value}`` in the order of :attr:`param_names`."""
        return {n: float(v) for n, v in zip(self.param_names, np.asarray(params, float))}

    def from_dict(self, d: Mapping[str, float]) -> np.ndarray:
        """The parameter vector of a ``{name: value}`` mapping; missing or unknown names raise ModelError."""
        missing = [n for n in self.param_names if n not in d]
        extra = [n for n in d if n not in self.param_names]
        if missing or extra:
            raise ModelError(f"model {self.name!r} needs parameters {self.param_names}; missing {missing}, "
                             f"unknown {extra}")
        try:
            return np.array([float(d[n]) for n in self.param_names])
        except (TypeError, ValueError) as exc:
            raise ModelError(f"parameters of {self.name!r} are not numbers ({exc})") from None

    # -- geometry --------------------------------------------------------------------------------
    def theta_limit(self, params: np.ndarray) -> float:  # pragma: no cover - interface
        """Largest incidence angle (rad) at which the model is valid and one-to-one."""
        raise NotImplementedError

    def project(self, p: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q, _, _, valid = self.project_jacobians(p, params, with_params=False)
        return q, valid

    def project_jacobians(self, p: np.ndarray, params: np.ndarray, with_params: bool = True):
        raise NotImplementedError  # pragma: no cover - interface

    def unproject(self, q: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError  # pragma: no cover - interface

    def focal_pixels(self, params: np.ndarray) -> tuple[float, float]:
        """``(fx, fy)``: pixels per radian at the optical axis (d q / d p of the ray (0, 0, 1))."""
        _, J, _, ok = self.project_jacobians(np.array([[0.0, 0.0, 1.0]]), params, with_params=False)
        if not ok[0]:
            raise ModelError(f"model {self.name!r}: the optical axis has no image with these parameters")
        return float(J[0, 0, 0]), float(J[0, 1, 1])

    def image_circle_radius(self, params: np.ndarray, theta_max: float) -> float:
        """Pixels (along u) from the image of the optical axis to the image of ``theta_max``."""
        t = min(float(theta_max), self.theta_limit(params)) * (1 - 1e-12)
        q, ok = self.project(np.array([[0.0, 0.0, 1.0], [np.sin(t), 0.0, np.cos(t)]]), params)
        if not ok.all():
            raise ModelError(f"model {self.name!r}: no image of the incidence angle {np.degrees(t):.3g} deg")
        return float(abs(q[1, 0] - q[0, 0]))

    def __repr__(self) -> str:
        return f"<LensModel {self.name} {self.param_names}>"


def _bracketed_newton(f, df, target: np.ndarray, tmax: float, iters: int = 60, tol: float = 1e-14) -> np.ndarray:
    """Solve f(t) = target for t in [0, tmax], f increasing there; NaN where target > f(tmax).

    Newton steps safeguarded by a bisection bracket, so it always converges on the monotonic range;
    only the points not yet converged (step above ``tol`` rad) are iterated further.
    """
    target = np.asarray(target, float)
    fmax = f(np.array(tmax))
    out = np.full(target.shape, np.nan)
    ok = np.isfinite(target) & (target >= 0) & (target <= fmax * (1 + 1e-15) + 1e-300)
    y = target[ok]
    lo = np.zeros_like(y)
    hi = np.full_like(y, tmax)
    d0 = df(np.zeros(1))[0]
    t = np.clip(y / d0, 0.0, tmax)
    idx = np.arange(y.size)  # the points still iterating
    for _ in range(iters):
        if idx.size == 0:
            break
        ti, yi = t[idx], y[idx]
        fv = f(ti) - yi
        lo_i = np.where(fv <= 0, ti, lo[idx])
        hi_i = np.where(fv > 0, ti, hi[idx])
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = ti - fv / df(ti)
        bad = ~np.isfinite(tn) | (tn < lo_i) | (tn > hi_i)
        tn = np.where(bad, 0.5 * (lo_i + hi_i), tn)
        t[idx], lo[idx], hi[idx] = tn, lo_i, hi_i
        idx = idx[np.abs(tn - ti) > tol]
    out[ok] = t
    return out


class OnePassModel:
    """Mixin for a model whose pixels and Jacobians come from one ``_project(p, params, with_params)``
    (``with_params=None``: the pixels only, no Jacobian work); put it before the model's base class."""

    def project(self, p: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q, _, _, valid = self._project(p, params, None)  # type: ignore[attr-defined]
        return q, valid

    def project_jacobians(self, p: np.ndarray, params: np.ndarray, with_params: bool = True):
        return self._project(p, params, with_params)  # type: ignore[attr-defined]


def inverse_table(f, df, tmax: float, nodes: int = 4096) -> tuple[float, np.ndarray]:
    """``(f(tmax), theta)``: the inverse of an increasing ``f`` on [0, tmax] at ``nodes`` equally
    spaced values of f -- a start for :func:`tabulated_newton` (built once per parameter vector)."""
    fmax = float(f(np.array(tmax)))
    return fmax, _bracketed_newton(f, df, np.linspace(0.0, fmax, nodes), tmax)


RAY_TABLE_TOL = 1e-13  # a ray table's cell serves where its cubics are this close to the solve


def ray_table(f, df, tmax: float, nodes: int = 4096) -> tuple[float, float, np.ndarray, np.ndarray]:
    """``(f(tmax), h, coef, good)``: sin(theta) and cos(theta) as functions of ``r = f(theta)`` on
    [0, f(tmax)], one cubic per cell of width ``h`` (``nodes - 1`` cells): ``coef`` (cells, 8) holds
    the Hermite cubics in the cell's own coordinate (powers 0-3 of sin, then of cos), from the
    values and the derivatives d/dr = (cos, -sin) theta'(r), theta'(r) = 1 / f'(theta), at the
    nodes.  ``good`` (cells,) marks the cells whose cubics agree with the safeguarded solve to
    ``RAY_TABLE_TOL`` at a quarter, half and three quarters of the cell (not those near a flat end
    of f, where theta(r) has a square-root singularity): :func:`tabulated_ray`.  Built once per
    parameter vector."""
    fmax, th = inverse_table(f, df, tmax, nodes)
    h = fmax / (nodes - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        dth = h / df(th)  # d theta per cell width
    sn, cs = np.sin(th), np.cos(th)
    coef = np.concatenate([_hermite(sn, cs * dth), _hermite(cs, -sn * dth)], 1)
    good = np.all(np.isfinite(coef), 1)
    t = np.array([0.25, 0.5, 0.75])
    theta = _bracketed_newton(f, df, ((np.arange(nodes - 1)[:, None] + t) * h).ravel(), tmax).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        err = np.maximum(np.abs(_cubic(coef[:, None, :4], t) - np.sin(theta)),
                         np.abs(_cubic(coef[:, None, 4:], t) - np.cos(theta)))
        good &= np.all(err <= RAY_TABLE_TOL, 1)
    return fmax, h, coef, good


def _hermite(v: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Per cell, the cubic's coefficients (powers 0-3 of t in [0, 1]) through the values ``v`` and
    the derivatives per cell ``d`` at both ends."""
    v0, v1, d0, d1 = v[:-1], v[1:], d[:-1], d[1:]
    return np.stack([v0, d0, 3 * (v1 - v0) - 2 * d0 - d1, 2 * (v0 - v1) + d0 + d1], 1)


def _cubic(c: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``c[..., 0] + c[..., 1] t + c[..., 2] t^2 + c[..., 3] t^3`` (Horner, in place: one array)."""
    out = c[..., 3] * t
    for k in (2, 1, 0):
        out += c[..., k]
        if k:
            out *= t
    return out


def tabulated_ray(r: np.ndarray, table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(sin(theta), cos(theta), served)`` at ``r`` from a :func:`ray_table`: one row look-up and
    two cubics a point, no trigonometric call; ``served`` False where the table cannot answer (NaN
    or negative r, r beyond f(tmax), a cell near a flat end): there the values are not to be used."""
    fmax, h, coef, good = table
    cells = coef.shape[0]
    with np.errstate(invalid="ignore"):
        x = r * (1.0 / h)
        served = (x >= 0) & (x <= cells)
    x = np.where(served, x, 0.0)
    i = np.minimum(x.astype(np.intp), cells - 1)
    t = x - i
    c = np.take(coef, i, axis=0)  # (take: 4 x faster than fancy indexing here)
    served &= np.take(good, i)
    return _cubic(c[..., :4], t), _cubic(c[..., 4:], t), served


def tabulated_newton(f, df, target: np.ndarray, tmax: float, table: tuple[float, np.ndarray],
                     steps: int = 2, tol: float = 1e-12, fdf=None) -> np.ndarray:
    """Solve f(t) = target on [0, tmax] as :func:`_bracketed_newton` does, for many points at once.

    Start from linear interpolation in ``table`` (:func:`inverse_table`: uniform in f, so the cell
    is found by arithmetic, no search), then ``steps`` Newton steps on the whole array; points whose
    last step is still above ``tol`` rad (near a flat end of the range), or that left [0, tmax],
    are solved again by the safeguarded :func:`_bracketed_newton`.  NaN where target > f(tmax).
    ``fdf(t) -> (f(t), df(t))``: both at once, where that is cheaper than two calls.
    """
    fmax, th = table
    target = np.asarray(target, float)
    nodes = th.size
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(target) & (target >= 0) & (target <= fmax * (1 + 1e-15) + 1e-300)
    x = np.where(ok, target, 0.0) * ((nodes - 1) / fmax)
    i = np.minimum(x.astype(np.intp), nodes - 2)
    t = th[i]
    t += (x - i) * (th[i + 1] - t)
    step = np.zeros_like(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(steps):
            fv, dv = fdf(t) if fdf is not None else (f(t), df(t))
            fv -= target
            fv /= dv
            step = fv
            t -= step
    redo = ok & ~((np.abs(step) <= tol) & (t >= 0) & (t <= tmax))
    if redo.any():
        t[redo] = _bracketed_newton(f, df, target[redo], tmax)
    t[~ok] = np.nan
    return t


def as_points(p, what: str = "points", nan_ok: bool = False) -> np.ndarray:
    """Validate an (N, 3) or (..., 3) float array of points or rays."""
    return _as_array(p, 3, what, nan_ok)


def as_pixels(q, what: str = "pixels", nan_ok: bool = False) -> np.ndarray:
    """Validate an (N, 2) or (..., 2) float array of pixel coordinates."""
    return _as_array(q, 2, what, nan_ok)


def _as_array(a, last: int, what: str, nan_ok: bool) -> np.ndarray:
    try:
        arr = np.asarray(a)
    except Exception as exc:  # pragma: no cover - exotic objects
        raise InputError(f"{what}: cannot be read as an array ({exc})") from exc
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise InputError(f"{what}: expected a numeric array, got dtype {arr.dtype}")
    if np.iscomplexobj(arr):
        raise InputError(f"{what}: complex values are not coordinates")
    if arr.ndim < 1 or arr.shape[-1] != last:
        raise InputError(f"{what}: expected shape (N, {last}), got {arr.shape}")
    arr = arr.astype(np.float64, copy=False)
    if not nan_ok and not np.all(np.isfinite(arr)):
        n = int(np.sum(~np.all(np.isfinite(arr), axis=-1)))
        raise InputError(f"{what}: {n} rows are not finite (NaN or inf)")
    return arr
