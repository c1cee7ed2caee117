"""The line-based correction model of Yang, Chen and Yin (2012), §3.1 eq 3: an even polynomial in the
distorted radius about a centre, its inverse and the image correction it defines."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from ..camera import check_image_size
from ..errors import InputError, ModelError
from ..imaging.sample import sample
from ..models.base import as_pixels

METHODS = ("refined", "slope", "gradient", "algebraic")


# the families, in the order that breaks ties at equal size in the model choice: the paper's
# polynomial, then the fisheye family (the projection this project's lenses follow; it extrapolates
# past the last line as the lens does), then the division model (an approximation of it)
MODELS = ("polynomial", "fisheye", "division")


GREY_THRESHOLD = 40.0  # paper: a sample is darker than 40 (8-bit grey levels)


PAIR_TOLERANCE = 0.3  # paper: radii of a pair differ by less than 0.3 pixel


MAX_TERMS = 4


_LUT_SIZE = 8193


def _image_size(image_size) -> tuple[int, int]:
    return check_image_size(image_size, minimum=2)


def _default_center(image_size: tuple[int, int]) -> np.ndarray:
    w, h = image_size
    return np.array([(w - 1) / 2.0, (h - 1) / 2.0])


def _check_center(center, image_size: tuple[int, int]) -> np.ndarray:
    if center is None:
        return _default_center(image_size)
    try:
        c = np.asarray(center, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"center must be two numbers (u, v), got {center!r}") from None
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise InputError(f"center must be two finite numbers (u, v), got {center!r}")
    w, h = image_size
    if not (-0.5 <= c[0] <= w - 0.5 and -0.5 <= c[1] <= h - 0.5):
        raise InputError(
            f"center {tuple(float(x) for x in c)} lies outside the {w}x{h} image "
            f"(u in [-0.5, {w - 0.5}], v in [-0.5, {h - 0.5}]); the distortion centre must be inside it"
        )
    return c


def _half_diagonal(image_size: tuple[int, int]) -> float:
    w, h = image_size
    return 0.5 * float(np.hypot(w, h))


def tan_ratio(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``T(z) = tan(sqrt z) / sqrt z`` (``tanh(sqrt -z) / sqrt -z`` for ``z < 0``; 1 at 0) and ``T'(z)``,
    elementwise; NaN where ``sqrt z >= pi / 2`` (beyond the perspective plane)."""
    z = np.asarray(z, dtype=np.float64)
    T = np.empty_like(z)
    dT = np.empty_like(z)
    small = np.abs(z) < 1e-4
    zs = z[small]
    T[small] = 1 + zs / 3 + 2 * zs**2 / 15 + 17 * zs**3 / 315
    dT[small] = 1 / 3 + 4 * zs / 15 + 17 * zs**2 / 105
    pos = ~small & (z > 0)
    w = np.sqrt(z[pos])
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        t = np.where(w < np.pi / 2, np.tan(w), np.nan)
        T[pos] = t / w
        dT[pos] = (1 + t * t - T[pos]) / (2 * z[pos])
    neg = ~small & (z < 0)
    w = np.sqrt(-z[neg])
    t = np.tanh(w)
    T[neg] = t / w
    dT[neg] = (1 - t * t - T[neg]) / (2 * z[neg])
    return T, dT


def fisheye_factor(coef: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The fisheye family's ``tC(s)`` and ``d tC / d s`` at ``s = r^2`` for ``coef = (q, b2, b4, ...)``:
    ``tC = T(q s B^2) B`` with ``B = 1 + b2 s + b4 s^2 + ...`` and ``T`` of :func:`tan_ratio` — the
    perspective view ``tan(theta)`` of a lens whose angle is ``theta = sqrt(q) r B(r^2)``.  One term is
    the equidistant lens exactly; the equisolid's ``theta = 2 asin(r / 2f)`` is the series ``B``.
    Units follow ``s``: normalised radii in the fit, pixels in :class:`LineCorrection`."""
    P = np.polynomial.polynomial
    coef = np.asarray(coef, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    b = np.concatenate([[1.0], coef[1:]])
    B = P.polyval(s, b)
    dB = P.polyval(s, P.polyder(b)) if b.size > 1 else np.zeros_like(s)
    q = coef[0]
    z = q * s * B * B
    T, dT = tan_ratio(z)
    return T * B, dT * q * (B * B + 2 * s * B * dB) * B + T * dB


class LineCorrection:
    """A radial correction ``u - c = C(r_d) (d - c)`` about a centre ``c``.

    Two model families (``model``):

    ``"polynomial"`` (the paper's eq 3, the default)
        ``C(r) = k0 + k2 r^2 + k4 r^4 + ...``; ``k0 = Z`` is the zoom factor.
    ``"division"``
        ``C(r) = k0 / (1 + k2 r^2 + k4 r^4 + ...)``; ``k0 = Z`` again, ``k2, k4, ...`` the
        coefficients of the denominator (a barrel correction has ``k2 < 0``).  It follows the
        ``tan(theta) / theta`` of a fisheye with fewer terms than the polynomial.
    ``"fisheye"``
        ``C(r) = k0 T(q r^2 B^2) B``, ``B = 1 + b2 r^2 + b4 r^4 + ...``, ``T(z) = tan(sqrt z) / sqrt z``
        (:func:`fisheye_factor`): the perspective view of a lens whose angle grows as
        ``sqrt(q) r B``; ``k = (k0, q, b2, b4, ...)``.  Exact for an equidistant lens with ``q`` alone.

    Parameters
    ----------
    k : sequence of float
        ``(k0, k2, k4, ...)``, 1 to 5 of them, radii in pixels; ``k0 = Z > 0``.
    center : (2,) array_like, optional
        Distortion centre ``(u, v)`` in pixels; default the image centre ``((w-1)/2, (h-1)/2)``.
    image_size : (width, height)
        Size of the distorted image (pixels); the corrected image has the same size.
    model : {"polynomial", "division"}
        The family (default "polynomial": files written before the division model load as before).
    method, n_terms, info
        How it was made (the estimator, the number of estimated coefficients and its diagnostics).

    Attributes
    ----------
    k : (n_terms + 1,) ndarray
        ``(k0, k2, k4, ...)`` with ``k0 = zoom``.
    center : (2,) ndarray
    zoom : float
        The zoom factor ``Z = k0``.
    tk : (n_terms + 1,) ndarray
        The coefficients of ``C / Z`` (``tk0 = 1``): the paper's temporary coefficients ``k / k0``
        for the polynomial, ``(1, k2, k4, ...)`` for the division model.

    Examples
    --------
    >>> import numpy as np
    >>> from stereo_fisheye.lines import LineCorrection
    >>> c = LineCorrection([1.0, 1e-6], image_size=(640, 480))
    >>> c.undistort_points([[419.5, 239.5]])  # r_d = 100 px -> r_u = 101 px
    array([[420.5, 239.5]])
    """

    def __init__(
        self,
        k: Sequence[float] | np.ndarray,
        center: Sequence[float] | np.ndarray | None = None,
        image_size: tuple[int, int] = (0, 0),
        *,
        method: str = "",
        n_terms: int | None = None,
        info: Mapping[str, Any] | None = None,
        model: str = "polynomial",
    ):
        if model not in MODELS:
            raise ModelError(f"model must be one of {MODELS}, got {model!r}")
        try:
            kk = np.asarray(k, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ModelError(f"k must be numbers (k0, k2, k4, ...), got {k!r}") from None
        if not (1 <= kk.size <= MAX_TERMS + 1) or not np.all(np.isfinite(kk)):
            raise ModelError(f"k must be 1 to {MAX_TERMS + 1} finite numbers (k0, k2, k4, ...), got {k!r}")
        if kk[0] <= 0:
            raise ModelError(f"k0 (the zoom factor) must be > 0, got {kk[0]}")
        if tuple(image_size) == (0, 0):
            raise InputError("image_size=(width, height) of the distorted image is required")
        self.image_size = _image_size(image_size)
        self.center = _check_center(center, self.image_size)
        kk.setflags(write=False)
        self.k = kk
        self.model = str(model)
        if model == "division" and not _division_ok(kk, 0.0):
            raise ModelError(f"division model: 1 + k2 r^2 + ... must be positive at r = 0, got k={k!r}")
        self.method = str(method)
        self.n_terms = int(n_terms) if n_terms is not None else kk.size - 1
        self.info: dict[str, Any] = dict(info or {})
        self.center.setflags(write=False)
        self._lut: tuple[np.ndarray, np.ndarray] | None = None

    # -- the model ---------------------------------------------------------------------------------
    @property
    def zoom(self) -> float:
        """The zoom factor ``Z = k0``."""
        return float(self.k[0])

    @property
    def held_out_rms_px(self) -> float | None:
        """RMS distance (px of the distorted image) of held-out lines' samples from their straight
        lines after the correction, when the model was chosen by held-out lines (else None)."""
        v = self.info.get("held_out_rms_px")
        return None if v is None else float(v)

    @property
    def tk(self) -> np.ndarray:
        """Coefficients of ``C / Z`` (``tk0 = 1``): the paper's ``tk0, tk2, tk4`` for the polynomial."""
        if self.model in ("division", "fisheye"):
            return np.concatenate([[1.0], self.k[1:]])
        return self.k / self.k[0]

    def factor(self, r_d) -> np.ndarray:
        """``C(r_d)`` for distorted radii ``r_d`` (pixels), any shape."""
        r2 = np.square(np.asarray(r_d, dtype=np.float64))
        return self.k[0] * factor_px(self.model, self.tk, r2)

    def radius(self, r_d) -> np.ndarray:
        """Corrected radius ``r_u = C(r_d) r_d`` (pixels)."""
        r = np.asarray(r_d, dtype=np.float64)
        return self.factor(r) * r

    @property
    def valid_radius(self) -> float:
        """Largest distorted radius (pixels) up to which ``r_u(r_d)`` is increasing (one-to-one).

        Capped at 20 half-diagonals of the image (``inf`` is never returned).
        """
        cap = 20.0 * _half_diagonal(self.image_size)
        if self.model == "division":
            return _division_limit(self.tk, cap)
        if self.model == "fisheye":
            return _fisheye_limit(self.k[1:], cap)
        return _monotonic_limit(self.k, cap)

    def undistort_points(self, pixels) -> np.ndarray:
        """Corrected pixels ``c + C(r)(d - c)`` of distorted pixels ``d`` (N, 2).

        NaN rows stay NaN; points beyond :attr:`valid_radius` (where the model folds back) are NaN.
        """
        d = as_pixels(pixels, nan_ok=True).astype(np.float64)
        x = d - self.center
        r = np.hypot(x[..., 0], x[..., 1])
        out = self.center + self.factor(r)[..., None] * x
        out[r > self.valid_radius] = np.nan
        return out

    def distort_points(self, pixels) -> np.ndarray:
        """Inverse of :meth:`undistort_points`: distorted pixels of corrected pixels (N, 2).

        Corrected points beyond the image of :attr:`valid_radius` give NaN rows.
        """
        u = as_pixels(pixels, nan_ok=True).astype(np.float64)
        x = u - self.center
        ru = np.hypot(x[..., 0], x[..., 1])
        rd = self._inverse_radius(ru)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(ru > 0, rd / np.where(ru > 0, ru, 1.0), 1.0 / self.k[0])
        return self.center + s[..., None] * x

    def _inverse_radius(self, ru: np.ndarray) -> np.ndarray:
        if self._lut is None:
            rmax = self.valid_radius
            rd = np.linspace(0.0, rmax, _LUT_SIZE)
            self._lut = (self.radius(rd), rd)
        g, rd_lut = self._lut
        ru = np.asarray(ru, dtype=np.float64)
        rd = np.interp(ru, g, rd_lut)
        for _ in range(3):  # Newton polish of the interpolated start
            f = self.radius(rd) - ru
            df = self._radius_derivative(rd)
            rd = rd - f / np.where(df > 0, df, np.inf)
        rd = np.clip(rd, 0.0, rd_lut[-1])
        rd[~(ru <= g[-1])] = np.nan
        return rd

    def _radius_derivative(self, rd: np.ndarray) -> np.ndarray:
        """``d r_u / d r_d``."""
        if self.model == "fisheye":
            s = np.square(rd)
            tc, dtc = fisheye_factor(self.k[1:], s)
            return self.k[0] * (tc + 2 * s * dtc)
        if self.model == "division":
            t = self.tk
            den = _even_poly(t, np.square(rd))
            num = _even_poly(t * (1 - 2 * np.arange(t.size)), np.square(rd))
            with np.errstate(divide="ignore", invalid="ignore"):
                return self.k[0] * num / den**2
        return _even_poly_derivative_of_r(self.k, rd)

    # -- images ------------------------------------------------------------------------------------
    def correction_map(self, image_size: tuple[int, int] | None = None) -> np.ndarray:
        """Source coordinates (H, W, 2) in the distorted image of every corrected pixel.

        ``image_size`` of the corrected image defaults to the distorted image's; the distortion
        centre keeps its pixel position.  Pixels with no source are NaN.
        """
        w, h = self.image_size if image_size is None else _image_size(image_size)
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        grid = np.stack([uu, vv], -1)
        return self.distort_points(grid.reshape(-1, 2)).reshape(h, w, 2)

    def apply(self, image: np.ndarray, fill: float | None = None) -> np.ndarray:
        """The corrected image, by weighted bilinear interpolation (paper, section 2.2).

        Parameters
        ----------
        image : (H, W) or (H, W, C) ndarray
            The distorted image, of :attr:`image_size`; any numeric dtype.
        fill : float, optional
            Value of output pixels whose source lies outside the input; default 0 for integer
            images and NaN for float images.

        Returns
        -------
        (H, W) or (H, W, C) ndarray of the input's dtype.
        """
        img = np.asarray(image)
        if img.ndim not in (2, 3) or img.dtype == object or not np.issubdtype(img.dtype, np.number):
            raise InputError(f"image: expected a numeric (H, W) or (H, W, C) array, got {img.shape} {img.dtype}")
        h, w = img.shape[:2]
        if (w, h) != self.image_size:
            raise InputError(
                f"image is {w}x{h} but this correction was made for {self.image_size[0]}x{self.image_size[1]}"
            )
        src = self.correction_map()
        return sample(img, src[..., :2], "bilinear", fill=fill)

    # -- (de)serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready description (coefficients, centre, zoom, image size, provenance)."""
        formula = {
            "polynomial": "C(r) = k0 + k2 r^2 + k4 r^4 + ..., u - c = C(|d - c|) (d - c), r in pixels",
            "division": "C(r) = k0 / (1 + k2 r^2 + k4 r^4 + ...), u - c = C(|d - c|) (d - c), r in pixels",
            "fisheye": "C(r) = k0 T(q r^2 B^2) B, B = 1 + b2 r^2 + b4 r^4 + ..., T(z) = tan(sqrt z) / sqrt z "
                       "(tanh(sqrt -z) / sqrt -z for z < 0), u - c = C(|d - c|) (d - c), r in pixels",
        }[self.model]
        if self.model == "fisheye":
            names = ["k0", "q"] + [f"b{2 * i}" for i in range(1, self.k.size - 1)]
        else:
            names = [f"k{2 * i}" for i in range(self.k.size)]
        return {
            "format": "stereo-fisheye/line-correction",
            "model": formula,
            "family": self.model,
            "k": [float(x) for x in self.k],
            "k_names": names[: self.k.size],  # (k0 alone: no q)
            "center": [float(x) for x in self.center],
            "zoom": self.zoom,
            "image_size": list(self.image_size),
            "method": self.method,
            "n_terms": self.n_terms,
            "info": _jsonable(self.info),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "LineCorrection":
        """Inverse of :meth:`to_dict`; malformed input raises :class:`ModelError`/:class:`InputError`."""
        if not isinstance(d, Mapping):
            raise InputError(f"a line correction is a mapping, got {type(d).__name__}")
        missing = [key for key in ("k", "image_size") if key not in d]
        if missing:
            raise InputError(f"line correction: missing {missing}")
        # "family" came with the division model; older files are polynomial and have none
        return cls(
            d["k"], d.get("center"), tuple(d["image_size"]), method=str(d.get("method", "")),
            n_terms=d.get("n_terms"), info=d.get("info") or {}, model=str(d.get("family", "polynomial")),
        )

    def __repr__(self) -> str:
        ks = ", ".join(f"k{2 * i}={x:.6g}" for i, x in enumerate(self.k))
        fam = "" if self.model == "polynomial" else f"model={self.model!r}, "
        return (
            f"LineCorrection({fam}{ks}, center=({self.center[0]:.2f}, {self.center[1]:.2f}), "
            f"image_size={self.image_size}, method={self.method!r})"
        )


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return o


def _even_poly(k: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """``sum_i k[i] r^(2i)`` by Horner's rule in ``r2 = r^2``."""
    out = np.full_like(r2, k[-1], dtype=np.float64)
    for c in k[-2::-1]:
        out = out * r2 + c
    return out


def _even_poly_derivative_of_r(k: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``d/dr (r C(r)) = sum_i (2i + 1) k[i] r^(2i)``."""
    kk = k * (2 * np.arange(k.size) + 1)
    return _even_poly(kk, np.square(r))


def _monotonic_limit(k: np.ndarray, cap: float) -> float:
    """First r > 0 where ``d(r C(r))/dr`` stops being positive, or ``cap``."""
    kk = k * (2 * np.arange(k.size) + 1)  # polynomial in s = r^2, low order first
    if kk.size == 1:
        return cap
    roots = np.roots(kk[::-1])
    s = roots[(np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))) & (roots.real > 0)].real
    if s.size == 0:
        return cap
    return float(min(cap, np.sqrt(s.min())))


def factor_px(model: str, tk: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """``C / Z`` of a family at squared radii ``r2`` for its coefficients ``tk`` (``tk0 = 1``, the
    units of ``r2``); NaN or inf where the division model's denominator vanishes."""
    if model == "fisheye":
        return fisheye_factor(tk[1:], r2)[0]
    p = _even_poly(tk, r2)
    if model == "division":
        with np.errstate(divide="ignore", invalid="ignore"):
            return 1.0 / p
    return p


def radius_powers(model: str, n_terms: int) -> np.ndarray:
    """The power of the radius each fitted coefficient (after the constant) multiplies in ``r^2``
    units: ``1, 2, 3, ...`` for the polynomial and division models (``k2 r^2, k4 r^4, ...``);
    ``1, 1, 2, ...`` for the fisheye family (``q r^2``, then ``b2 r^2, b4 r^4, ...``).  A coefficient
    fitted in radii normalised by ``R`` is ``coef / R^(2 power)`` in pixels."""
    if model == "fisheye":
        return np.r_[1.0, np.arange(1, n_terms)][:n_terms]
    return np.arange(1, n_terms + 1, dtype=float)


def one_to_one_at(tc: np.ndarray, dtc: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Where a correction factor ``tC`` (with ``d tC / d s`` at ``s = r^2``) is one-to-one: ``tC`` finite
    and positive, and ``r tC`` increasing (``d (r tC) / dr = tC + 2 s tC' > 0``)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(tc) & (tc > 0) & np.isfinite(dtc) & (tc + 2 * s * dtc > 0)


def _fisheye_limit(coef: np.ndarray, cap: float) -> float:
    """First r > 0 where the fisheye family's ``r tC`` stops increasing or ``tC`` leaves (0, inf), or ``cap``
    (a scan of 4097 radii, then bisection)."""
    def ok(r):
        s = np.square(np.atleast_1d(r))
        return one_to_one_at(*fisheye_factor(coef, s), s)

    r = np.linspace(0.0, cap, 4097)
    good = ok(r)
    if good.all():
        return float(cap)
    i = int(np.argmin(good))  # the first bad radius; r[i - 1] is good
    lo, hi = float(r[max(i - 1, 0)]), float(r[i])
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid)[0] else (lo, mid)
    return lo


def _division_ok(k: np.ndarray, r: float) -> bool:
    return bool(_even_poly(np.concatenate([[1.0], k[1:]]), np.array([r * r]))[0] > 0)


def _division_limit(t: np.ndarray, cap: float) -> float:
    """First r > 0 where ``r / D(r)`` (``D = sum t_i r^2i``, ``t0 = 1``) stops increasing or D vanishes."""
    if t.size == 1:
        return cap
    out = cap
    for coeffs in (t, t * (1 - 2 * np.arange(t.size))):  # D, and the numerator of d(r / D)/dr
        roots = np.roots(coeffs[::-1])
        s = roots[(np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))) & (roots.real > 0)].real
        if s.size:
            out = min(out, float(np.sqrt(s.min())))
    return out
