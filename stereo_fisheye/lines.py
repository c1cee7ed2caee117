"""Target-free correction of radial distortion from straight lines (Yang, Chen & Yin 2012).

Without a calibration target, an image of straight things (a building, a corridor, a grid) still
fixes the radial distortion: every straight line of the scene must be straight again after the
correction.  This module estimates the correction model of the paper (its eqs 1-3)::

    u - c = C(r_d) * (d - c),     C(r_d) = k0 + k2 r_d^2 + k4 r_d^4 (+ k6 r_d^6 ...)

about the distortion centre ``c`` (the image centre unless told otherwise), where ``d`` is a
distorted pixel, ``u`` its corrected position in the output image and ``r_d = ||d - c||`` in pixels.
Three estimators are offered, all with ``k0 = 1`` during the estimation (the *temporary*
coefficients ``tk`` of the paper) and a zoom factor ``Z`` applied afterwards (``k = Z * tk``):

``"slope"`` (the paper, section 2.2.1)
    On a distorted line, two points at the same distance from the centre are moved by the same
    factor ``C``, so the chord between them keeps the direction of the true straight line.  Many
    such *equidistant pairs* (radii differing by less than ``pair_tolerance`` = 0.3 px) are summed
    into one direction per line (eq 5: ``K = sum dy / sum dx``, written with vectors so that
    vertical lines work).  The corrected nearest and farthest points of each line must then lie on
    a line of that direction (eq 4), which is linear in ``(tk2, tk4)``: with two lines that is the
    paper's 2x2 system; with more lines the same equations are solved in the least-squares sense
    (their normal equations are still one 2x2 solve).  No iteration.
``"gradient"`` (Devernay & Faugeras 2001, the paper's iterative baseline)
    Levenberg-Marquardt minimisation of the perpendicular distances of the corrected points to
    their best-fitting (total least squares) line, over ``tk2, tk4, ...``.
``"algebraic"`` (Alvarez, Gomez & Sendra 2009, the paper's second baseline)
    The energy ``E(tk) = sum over lines of det(covariance of the corrected points)`` (the product of
    the two principal variances, zero exactly when the points are collinear) is a polynomial of
    total degree 4 in the coefficients.  Its critical points are found algebraically: one cubic
    for one coefficient; for two coefficients the resultant of the two cubic gradient equations,
    solved as a polynomial eigenvalue problem.  The critical point of least energy whose model is
    one-to-one on the image is kept.  One step, no iteration.

The zoom factor (section 2.2.2, after Alvarez et al.) is the ``Z`` that minimises the sum over
all pixels of the distance between each pixel and its corrected position,
``sum_p r_p |Z tC(r_p) - 1|``, a weighted median with a closed form.

The number of coefficients: ``n_terms = 1`` estimates ``k2`` (the paper's "2" rows: a
2nd-order correction polynomial), ``n_terms = 2`` estimates ``(k2, k4)`` (the paper's "4" rows:
the 4th-order polynomial of eq 2, the paper's own method), ``n_terms = 3, 4`` add ``k6, k8`` (slope
and gradient methods only).

Lines can be given as point lists or found in an image (:func:`extract_lines`): the samples are
the paper's *local grey minima* (darkest of their 8-neighbourhood and darker than ``threshold`` =
40 on an 8-bit scale), linked into pieces along their local direction (structure tensor), the
pieces joined across crossings and gaps where one smooth curve fits both, and anything that is
not one smooth curve dropped.

The paper's metrics D, EA and EM are computed against a known truth by
:func:`line_correction_metrics` (definitions in its docstring); ``apps/reproduce_yang2012.py``
reproduces the paper's Tables 2 and 3 with them.

Conventions: pixels ``(u, v)`` with the centre of the top-left pixel at (0, 0) (see
:mod:`stereo_fisheye`); radii and coefficients are in pixels of the input image.  This module does
no file I/O and prints nothing.
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple, Protocol, Sequence

import numpy as np

from .camera import check_image_size
from .errors import InputError, ModelError
from .models import as_pixels

__all__ = [
    "LineCorrection",
    "LineMetrics",
    "estimate_line_correction",
    "extract_lines",
    "line_correction_metrics",
    "METHODS",
]

METHODS = ("slope", "gradient", "algebraic")
GREY_THRESHOLD = 40.0  # paper: a sample is darker than 40 (8-bit grey levels)
PAIR_TOLERANCE = 0.3  # paper: radii of a pair differ by less than 0.3 pixel
MAX_TERMS = 4
_LUT_SIZE = 8193


# -- the correction model -------------------------------------------------------------------------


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


class LineCorrection:
    """A radial correction ``u - c = C(r_d) (d - c)``, ``C(r) = k0 + k2 r^2 + k4 r^4 + ...``.

    Parameters
    ----------
    k : sequence of float
        ``(k0, k2, k4, ...)``: the coefficients of the even powers of ``r_d`` (pixels), 1 to 5 of
        them.  ``k0 = Z`` is the zoom factor (``k0 > 0``).
    center : (2,) array_like, optional
        Distortion centre ``(u, v)`` in pixels; default the image centre ``((w-1)/2, (h-1)/2)``.
    image_size : (width, height)
        Size of the distorted image (pixels); the corrected image has the same size.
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
        The temporary coefficients ``k / k0`` (``tk0 = 1``) of the paper.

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
    ):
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
    def tk(self) -> np.ndarray:
        """Temporary coefficients ``k / k0`` (``tk0 = 1``), the paper's ``tk0, tk2, tk4``."""
        return self.k / self.k[0]

    def factor(self, r_d) -> np.ndarray:
        """``C(r_d)`` for distorted radii ``r_d`` (pixels), any shape."""
        r2 = np.square(np.asarray(r_d, dtype=np.float64))
        return _even_poly(self.k, r2)

    def radius(self, r_d) -> np.ndarray:
        """Corrected radius ``r_u = C(r_d) r_d`` (pixels)."""
        r = np.asarray(r_d, dtype=np.float64)
        return self.factor(r) * r

    @property
    def valid_radius(self) -> float:
        """Largest distorted radius (pixels) up to which ``r_u(r_d)`` is increasing (one-to-one).

        Capped at 20 half-diagonals of the image (``inf`` is never returned).
        """
        return _monotonic_limit(self.k, 20.0 * _half_diagonal(self.image_size))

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
            df = _even_poly_derivative_of_r(self.k, rd)
            rd = rd - f / np.where(df > 0, df, np.inf)
        rd = np.clip(rd, 0.0, rd_lut[-1])
        rd[~(ru <= g[-1])] = np.nan
        return rd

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
        return _bilinear(img, src[..., 0], src[..., 1], fill)

    # -- (de)serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready description (coefficients, centre, zoom, image size, provenance)."""
        return {
            "format": "stereo-fisheye/line-correction",
            "model": "C(r) = k0 + k2 r^2 + k4 r^4 + ..., u - c = C(|d - c|) (d - c), r in pixels",
            "k": [float(x) for x in self.k],
            "k_names": [f"k{2 * i}" for i in range(self.k.size)],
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
        return cls(
            d["k"], d.get("center"), tuple(d["image_size"]), method=str(d.get("method", "")),
            n_terms=d.get("n_terms"), info=d.get("info") or {},
        )

    def __repr__(self) -> str:
        ks = ", ".join(f"k{2 * i}={x:.6g}" for i, x in enumerate(self.k))
        return (
            f"LineCorrection({ks}, center=({self.center[0]:.2f}, {self.center[1]:.2f}), "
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


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, fill: float | None) -> np.ndarray:
    """Weighted bilinear sampling of ``img`` at float coordinates (x = u, y = v)."""
    h, w = img.shape[:2]
    ok = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    xs = np.where(ok, x, 0.0)
    ys = np.where(ok, y, 0.0)
    x0 = np.minimum(np.floor(xs).astype(np.intp), w - 2)
    y0 = np.minimum(np.floor(ys).astype(np.intp), h - 2)
    ax = xs - x0
    ay = ys - y0
    src = img.astype(np.float64, copy=False)
    if img.ndim == 3:
        ax = ax[..., None]
        ay = ay[..., None]
    out = (
        (1 - ay) * ((1 - ax) * src[y0, x0] + ax * src[y0, x0 + 1])
        + ay * ((1 - ax) * src[y0 + 1, x0] + ax * src[y0 + 1, x0 + 1])
    )
    if np.issubdtype(img.dtype, np.integer):
        info = np.iinfo(img.dtype)
        out = np.clip(np.rint(out), info.min, info.max)
        fv = 0.0 if fill is None else float(fill)
    else:
        fv = np.nan if fill is None else float(fill)
    out[~ok] = fv
    return out.astype(img.dtype)


# -- lines from an image ------------------------------------------------------------------------


def _grey_float(image) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype == object or not (np.issubdtype(img.dtype, np.number) or img.dtype == bool):
        raise InputError(f"image: expected a numeric array, got dtype {img.dtype}")
    if img.ndim == 3 and img.shape[2] in (1, 3, 4):
        from .io import to_grey

        if img.shape[2] == 1:
            img = img[..., 0]
        else:
            img = to_grey(img if img.dtype in (np.uint8, np.uint16, np.float32) else img.astype(np.float32))
    if img.ndim != 2:
        raise InputError(f"image: expected (H, W), (H, W, 3) or (H, W, 4), got shape {np.asarray(image).shape}")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise InputError(f"image: {img.shape[1]}x{img.shape[0]} is too small to hold lines")
    g = img.astype(np.float64)
    if not np.all(np.isfinite(g)):
        raise InputError("image: contains NaN or infinite values")
    if np.asarray(image).dtype == np.uint16:
        g = g / 257.0  # thresholds are on the 8-bit scale
    return g


def _structure_tensor(g: np.ndarray, sigma: float = 1.0, rho: float = 2.0):
    """Line direction (unit, along the line) and coherence in [0, 1] of every pixel."""
    from scipy import ndimage as ndi

    s = ndi.gaussian_filter(g, sigma, mode="nearest")
    gx = ndi.sobel(s, axis=1, mode="nearest") / 8.0
    gy = ndi.sobel(s, axis=0, mode="nearest") / 8.0
    jxx = ndi.gaussian_filter(gx * gx, rho, mode="nearest")
    jxy = ndi.gaussian_filter(gx * gy, rho, mode="nearest")
    jyy = ndi.gaussian_filter(gy * gy, rho, mode="nearest")
    tr = jxx + jyy
    dif = np.hypot(jxx - jyy, 2 * jxy)
    with np.errstate(invalid="ignore", divide="ignore"):
        coh = np.where(tr > 1e-12, dif / np.where(tr > 1e-12, tr, 1.0), 0.0)
    ang_normal = 0.5 * np.arctan2(2 * jxy, jxx - jyy)  # dominant gradient direction = line normal
    ang = ang_normal + np.pi / 2
    return np.stack([np.cos(ang), np.sin(ang)], -1), coh



def _walk_chain(links, seen, s0: int) -> list[int]:
    """Follow the links from sample ``s0`` to the end of its chain, marking what it visits."""
    chain = [s0]
    seen[s0] = True
    cur, prev = s0, -1
    while True:
        nxt = [x for x in links[cur] if x != prev and not seen[x]]
        if not nxt:
            return chain
        prev, cur = cur, nxt[0]
        seen[cur] = True
        chain.append(cur)

def _track_lines(
    P: np.ndarray,
    tdir: np.ndarray,
    good: np.ndarray,
    max_gap: float,
    min_points: int,
    min_length: float,
) -> list[np.ndarray]:
    """Group sample points into lines (index arrays ordered along each line).

    Each sample with a clear direction (``good``: not at a crossing) picks its best neighbour
    ahead and behind along its own line direction: within ``max_gap`` pixels, lateral offset
    below 1.1 px + 2 % of the distance, neighbour direction within 25 degrees; the score is the
    distance ahead plus 4 times the lateral offset.  Mutual choices are linked into chains
    (pieces of lines), which :func:`_join_pieces` then joins across crossings and long gaps.
    """
    from scipy.spatial import cKDTree

    gi = np.nonzero(good)[0]
    if gi.size < 2:
        return []
    Q = P[gi]
    T = tdir[gi]
    m = len(Q)
    k = min(16, m)
    dist, nb = cKDTree(Q).query(Q, k=k, distance_upper_bound=max_gap)
    dist, nb = dist[:, 1:], nb[:, 1:]  # drop self
    valid = nb < m
    nbc = np.where(valid, nb, 0)
    v = Q[nbc] - Q[:, None, :]  # (m, k-1, 2)
    f = np.einsum("ijk,ik->ij", v, T)
    lat = np.abs(v[..., 0] * T[:, None, 1] - v[..., 1] * T[:, None, 0])
    agree = np.abs(np.einsum("ijk,ik->ij", T[nbc], T)) >= np.cos(np.radians(25.0))
    base_ok = valid & agree
    choice = np.full((m, 2), -1, dtype=np.int64)  # best neighbour ahead (+t) and behind (-t)
    for side, sgn in ((0, 1.0), (1, -1.0)):
        ff = sgn * f
        ok = base_ok & (ff > 0.5) & (lat <= 1.1 + 0.02 * ff)
        score = np.where(ok, ff + 4.0 * lat, np.inf)
        j = np.argmin(score, axis=1)
        has = np.isfinite(score[np.arange(m), j])
        choice[has, side] = nbc[np.arange(m), j][has]
    # mutual links: i chose j on one side and j chose i on one of its sides
    links = [[] for _ in range(m)]
    for side in (0, 1):
        i = np.nonzero(choice[:, side] >= 0)[0]
        j = choice[i, side]
        back = (choice[j, 0] == i) | (choice[j, 1] == i)
        for a_, b_ in zip(i[back], j[back]):
            if b_ not in links[a_]:
                links[a_].append(int(b_))
            if a_ not in links[b_]:
                links[b_].append(int(a_))
    seen = np.zeros(m, dtype=bool)
    pieces = []
    order = sorted(range(m), key=lambda i: len(links[i]))  # start from chain ends
    for s0 in order:
        if seen[s0] or len(links[s0]) > 1:
            continue
        chain = _walk_chain(links, seen, s0)
        if len(chain) >= 2:
            pieces.append(gi[np.array(chain)])
    for s0 in range(m):  # closed loops (rare): cut anywhere
        if not seen[s0] and links[s0]:
            pieces.append(gi[np.array(_walk_chain(links, seen, s0))])
    lines = _merge_overlapping(P, _join_pieces(P, pieces))
    out = []
    for ln in lines:
        if ln.size < min_points or np.hypot(*(P[ln[-1]] - P[ln[0]])) < min_length:
            continue
        if _smooth_rms(P[ln]) > 0.5:  # not one smooth curve: two lines mixed up where they crowd
            continue
        out.append(ln)
    return out


def _merge_overlapping(P: np.ndarray, lines: list[np.ndarray], dist: float = 1.5) -> list[np.ndarray]:
    """Merge lines that run along the same curve (parallel staircases of one thick dark line).

    Two lines are merged when most (60 %) of the samples of the shorter lie within ``dist``
    pixels of the other; the merged samples are re-ordered along the line.
    """
    from scipy.spatial import cKDTree

    if len(lines) < 2:
        return lines
    lo = np.array([P[ln].min(axis=0) for ln in lines]) - dist
    hi = np.array([P[ln].max(axis=0) for ln in lines]) + dist
    trees = [cKDTree(P[ln]) for ln in lines]
    root = list(range(len(lines)))

    def find(i):
        while root[i] != i:
            root[i] = root[root[i]]
            i = root[i]
        return i

    for i in range(len(lines)):
        overlap = np.all((lo <= hi[i]) & (hi >= lo[i]), axis=1)
        for j in np.nonzero(overlap)[0]:
            if j <= i:
                continue
            a, b = (i, j) if len(lines[i]) <= len(lines[j]) else (j, i)
            d, _ = trees[b].query(P[lines[a]], distance_upper_bound=dist)
            if np.mean(np.isfinite(d)) >= 0.6:
                root[find(a)] = find(b)
    groups: dict[int, list[np.ndarray]] = {}
    for i, ln in enumerate(lines):
        groups.setdefault(find(i), []).append(ln)
    out = []
    for members in groups.values():
        if len(members) == 1:
            out.append(members[0])
            continue
        idx = np.unique(np.concatenate(members))
        pts = P[idx]
        m = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - m, full_matrices=False)
        out.append(idx[np.argsort((pts - m) @ vt[0], kind="stable")])
    return out


def _smooth_rms(pts: np.ndarray) -> float:
    """RMS residual (px) of a quartic fitted in the chord frame (a distorted line is smooth)."""
    d = pts[-1] - pts[0]
    nd = float(np.hypot(*d))
    if nd < 1e-9:
        return np.inf
    d = d / nd
    x = (pts - pts[0]) @ d
    y = (pts - pts[0]) @ np.array([-d[1], d[0]])
    deg = min(4, len(pts) - 1)
    xs = (x - x.mean()) / max(float(np.ptp(x)), 1e-9)
    res = y - np.polyval(np.polyfit(xs, y, deg), xs)
    return float(np.sqrt(np.mean(res**2)))


def _curve_fit_rms(pts: np.ndarray) -> tuple[float, float]:
    """RMS and max residual (px) of a parabola fitted to ``pts`` in the frame of its chord."""
    d = pts[-1] - pts[0]
    nd = float(np.hypot(*d))
    if nd < 1e-9:
        return np.inf, np.inf
    d = d / nd
    x = (pts - pts[0]) @ d
    y = (pts - pts[0]) @ np.array([-d[1], d[0]])
    deg = 2 if len(pts) >= 6 else 1
    res = y - np.polyval(np.polyfit(x, y, deg), x)
    return float(np.sqrt(np.mean(res**2))), float(np.abs(res).max())


def _join_pieces(P: np.ndarray, pieces: list[np.ndarray], max_join: float = 250.0, base: float = 80.0) -> list[np.ndarray]:
    """Join pieces of one line that the walk could not connect (crossings, sparse samples).

    Two ends are joined when they face each other within ``max_join`` pixels (end directions
    within 20 degrees) and one parabola fits the last ``base`` px of one piece together with the
    first ``base`` px of the other (RMS <= 0.5 px, max <= 1.3 px, and hardly worse than each piece
    alone).  Greedy by gap, each end used once, no cycles.
    """
    from scipy.spatial import cKDTree

    n = len(pieces)
    if n < 2:
        return pieces
    # end 2 i = start of piece i, 2 i + 1 = its end; ``part[e]`` runs from inside the piece to end e
    part, direc = [], []
    for p in pieces:
        pts = P[p]
        for q in (pts[::-1], pts):
            near = q[np.hypot(*(q - q[-1]).T) <= base]
            part.append(near)
            d = near[-1] - near[0] if len(near) >= 2 else np.zeros(2)
            nd = float(np.hypot(*d))
            direc.append(d / nd if nd > 1e-9 else np.zeros(2))
    ends = np.array([q[-1] for q in part])
    alone = [_curve_fit_rms(q) if len(q) >= 3 else (0.0, 0.0) for q in part]
    cos_face = np.cos(np.radians(20.0))
    direc = np.array(direc)
    pairs = cKDTree(ends).query_pairs(max_join, output_type="ndarray")
    cand = []
    if len(pairs):
        a, b = pairs[:, 0], pairs[:, 1]
        gap = ends[b] - ends[a]
        dist = np.hypot(gap[:, 0], gap[:, 1])
        unit = gap / np.maximum(dist, 1e-9)[:, None]
        sizes = np.array([len(q) for q in part])
        ok = (a // 2 != b // 2) & (sizes[a] >= 3) & (sizes[b] >= 3)
        ok &= np.einsum("ij,ij->i", direc[a], -direc[b]) >= cos_face
        ok &= (dist <= 1e-9) | (
            (np.einsum("ij,ij->i", direc[a], unit) >= cos_face) & (np.einsum("ij,ij->i", direc[b], -unit) >= cos_face)
        )
        for ea, eb, dd in zip(a[ok], b[ok], dist[ok]):
            rms, mx = _curve_fit_rms(np.concatenate([part[ea], part[eb][::-1]]))
            if rms <= 0.5 and mx <= 1.3 and rms <= max(alone[ea][0], alone[eb][0]) + 0.2:
                cand.append((float(dd), int(ea), int(eb)))
    link = -np.ones(2 * n, dtype=np.int64)  # end -> the end it is joined to
    root = list(range(n))

    def find(i):
        while root[i] != i:
            root[i] = root[root[i]]
            i = root[i]
        return i

    for _, a, b in sorted(cand):
        if link[a] >= 0 or link[b] >= 0:
            continue
        ra, rb = find(a // 2), find(b // 2)
        if ra == rb:
            continue
        root[rb] = ra
        link[a], link[b] = b, a
    out = []
    seen = np.zeros(n, dtype=bool)
    for i in range(n):
        if seen[i]:
            continue
        entry = 2 * i  # walk back to the chain's free end: we enter a piece at ``entry``
        while link[entry] >= 0:
            entry = link[entry] ^ 1
            if entry // 2 == i:
                break
        chain = []
        while True:
            pj = entry // 2
            seen[pj] = True
            chain.append(pieces[pj] if entry % 2 == 0 else pieces[pj][::-1])
            leave = entry ^ 1
            if link[leave] < 0 or seen[link[leave] // 2]:
                break
            entry = link[leave]
        out.append(np.concatenate(chain))
    return out


def extract_lines(
    image: np.ndarray,
    threshold: float = GREY_THRESHOLD,
    *,
    min_points: int = 8,
    min_length: float = 30.0,
    coherence: float = 0.5,
    max_gap: float = 30.0,
    subpixel: bool = False,
) -> list[np.ndarray]:
    """Sample points of the distorted straight lines of an image, grouped per line.

    A sample is a pixel that is the darkest of its 8-neighbourhood (ties allowed) and darker
    than ``threshold`` (8-bit grey levels; the paper's 40) -- the paper's threshold condition 1.
    Samples are grouped into lines by following each line from sample to sample (see
    :func:`_track_lines`): the next sample lies ahead within ``max_gap`` pixels, close to the path
    predicted from the line so far, with an agreeing local direction (structure tensor).  Where
    lines cross the direction is ambiguous (coherence below ``coherence``): such samples are
    stepped over, never kept.

    Parameters
    ----------
    image : (H, W) or (H, W, 3|4) ndarray
        Dark lines on a lighter background; uint8 (uint16 is scaled to 8 bit, float taken as is).
    threshold : float
        Grey level below which a pixel can be a line sample (8-bit scale).
    min_points, min_length : int, float
        Lines with fewer samples, or shorter (pixels end to end), are dropped.
    coherence : float
        Structure-tensor coherence below which a sample is treated as a crossing.
    max_gap : float
        Largest gap (pixels) between consecutive samples of one line.
    subpixel : bool
        Refine each sample across the line by a parabola through three grey values (not in the
        paper; off by default).

    Returns
    -------
    list of (N_i, 2) float ndarray
        Sample pixels ``(u, v)`` of each line, ordered along the line.  Empty when the image has
        no lines.

    Raises
    ------
    InputError
        For an image that is not a 2-D grey or colour array, or holds non-finite values.
    """
    from scipy import ndimage as ndi

    g = _grey_float(image)
    minima = (g <= ndi.minimum_filter(g, size=3, mode="nearest")) & (g < threshold)
    if not minima.any():
        return []
    tdir_img, coh = _structure_tensor(g)
    my, mx, P = _collapse_plateaus(g, minima, tdir_img)
    tdir = tdir_img[my, mx]
    good = coh[my, mx] >= coherence
    groups = _track_lines(P, tdir, good, max_gap, min_points, min_length)
    if subpixel:
        P = _refine_across(g, P, tdir)
    lines = [P[idx] for idx in groups]
    lines.sort(key=lambda p: (-len(p), float(p[0, 1]), float(p[0, 0])))
    return lines


def _collapse_plateaus(g: np.ndarray, minima: np.ndarray, tdir: np.ndarray, max_run: int = 5):
    """One sample per flat run of tied minima across a line (saturated or thick lines).

    A minimum whose neighbour across the line (one pixel along the normal) is a minimum of the
    same grey level belongs to a flat run; the run is replaced by its midpoint, kept at the run's
    first pixel.  Returns the kept pixels (rows, columns) and the sample positions (N, 2).
    """
    h, w = g.shape
    my, mx = np.nonzero(minima)
    n = np.stack([-tdir[my, mx, 1], tdir[my, mx, 0]], -1)
    # orient the normal to the positive half-plane, so that every run has one first pixel
    flip = (n[:, 1] < 0) | ((n[:, 1] == 0) & (n[:, 0] < 0))
    n[flip] = -n[flip]
    step = np.rint(n).astype(np.intp)
    val = g[my, mx]

    def tied(k: int) -> np.ndarray:
        yy, xx = my + k * step[:, 1], mx + k * step[:, 0]
        inside = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
        yy, xx = np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)
        return inside & minima[yy, xx] & (g[yy, xx] == val)

    first = ~tied(-1)  # no tied minimum behind: this pixel starts its run
    length = np.ones(my.size)
    going = np.ones(my.size, dtype=bool)
    for k in range(1, max_run):
        going &= tied(k)
        length += going
    P = np.stack([mx, my], -1).astype(np.float64) + (0.5 * (length - 1))[:, None] * step
    return my[first], mx[first], P[first]


def _order_along(p: np.ndarray) -> np.ndarray:
    m = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - m, full_matrices=False)
    return p[np.argsort((p - m) @ vt[0], kind="stable")]


def _refine_across(g: np.ndarray, pts: np.ndarray, tdir: np.ndarray) -> np.ndarray:
    """Parabola through the grey values at -1, 0, +1 pixel along the line normal."""
    n = np.stack([-tdir[:, 1], tdir[:, 0]], -1)
    gm = _bilinear(g, pts[:, 0] - n[:, 0], pts[:, 1] - n[:, 1], np.nan)
    g0 = g[pts[:, 1].astype(np.intp), pts[:, 0].astype(np.intp)]
    gp = _bilinear(g, pts[:, 0] + n[:, 0], pts[:, 1] + n[:, 1], np.nan)
    den = gm - 2 * g0 + gp
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(den > 1e-9, 0.5 * (gm - gp) / np.where(den > 1e-9, den, 1.0), 0.0)
    off = np.clip(np.nan_to_num(off), -0.5, 0.5)
    return pts + off[:, None] * n


# -- input checks shared by the estimators ---------------------------------------------------------


def _as_lines(lines) -> list[np.ndarray]:
    if isinstance(lines, np.ndarray) or not isinstance(lines, (list, tuple)):
        raise InputError(
            "lines must be a list of (N_i, 2) point arrays, one per line (an ndarray is taken as an image)"
        )
    out = []
    for i, ln in enumerate(lines):
        try:
            a = np.asarray(ln, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"line {i}: not numeric point coordinates") from None
        if a.ndim != 2 or a.shape[1] != 2:
            raise InputError(f"line {i}: expected an (N, 2) array of pixels (u, v), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"line {i}: contains NaN or infinite coordinates")
        if len(a) < 3:
            raise InputError(f"line {i}: {len(a)} points; a line needs at least 3 to show its curvature")
        out.append(a)
    return out


def _line_offset_from_center(p: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    """Distance (px) of the centre from the total-least-squares line of ``p``, and its extent."""
    m = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - m, full_matrices=False)
    n = vt[-1]
    return abs(float((c - m) @ n)), float(np.ptp((p - m) @ vt[0]))


def _select_samples(p: np.ndarray, count: int | None) -> np.ndarray:
    """``count`` points spread evenly along an ordered line (all when None)."""
    if count is None or len(p) <= count:
        return p
    idx = np.unique(np.rint(np.linspace(0, len(p) - 1, count)).astype(int))
    return p[idx]


# -- the slope method (the paper) ------------------------------------------------------------------


def _equidistant_pairs(x: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Pairs (a, b) on the two sides of the point nearest the centre with |r_a - r_b| < tol.

    ``x``: points relative to the centre, ordered along the line.  Returns the index arrays and
    the index of the nearest point.
    """
    r = np.hypot(x[:, 0], x[:, 1])
    n0 = int(np.argmin(r))
    A = np.arange(0, n0)
    B = np.arange(n0 + 1, len(x))
    if A.size == 0 or B.size == 0:
        return np.zeros(0, int), np.zeros(0, int), n0
    ob = B[np.argsort(r[B], kind="stable")]
    rb = r[ob]
    lo = np.searchsorted(rb, r[A] - tol, side="right")
    hi = np.searchsorted(rb, r[A] + tol, side="left")
    cnt = np.maximum(hi - lo, 0)
    ia = np.repeat(A, cnt)
    ib = ob[np.concatenate([np.arange(a, b) for a, b in zip(lo, hi) if b > a])] if cnt.sum() else np.zeros(0, int)
    return ia, ib.astype(int), n0


def _slope_rows(x: np.ndarray, tol: float, n_terms: int, pairs_per_line: int | None):
    """The paper's equations of one line: rows (n_eq, n_terms), right-hand sides, #pairs used.

    ``x``: normalised points relative to the centre, ordered along the line.
    """
    ia, ib, n0 = _equidistant_pairs(x, tol)
    if ia.size == 0:
        return None
    r = np.hypot(x[:, 0], x[:, 1])
    if pairs_per_line is not None and ia.size > pairs_per_line:
        # the paper's sample budget: pairs spread evenly over the radii they cover
        pr = 0.5 * (r[ia] + r[ib])
        o = np.argsort(pr, kind="stable")
        pick = o[np.unique(np.rint(np.linspace(0, o.size - 1, pairs_per_line)).astype(int))]
        ia, ib = ia[pick], ib[pick]
        used = np.concatenate([ia, ib])
        near = used[np.argmin(r[used])]
        fars = [ia[np.argmax(r[ia])], ib[np.argmax(r[ib])]]
    else:
        near = n0
        fars = [int(np.argmax(r[:n0])) if n0 > 0 else None, n0 + 1 + int(np.argmax(r[n0 + 1:])) if n0 + 1 < len(x) else None]
        fars = [f for f in fars if f is not None]
    chord = np.sum(x[ib] - x[ia], axis=0)  # eq 5 with vectors: direction = (sum dx, sum dy)
    nrm = float(np.hypot(*chord))
    if nrm <= 0:
        return None
    t = chord / nrm
    pn = x[near]
    rn2 = r[near] ** 2
    rows, rhs = [], []
    for fi in dict.fromkeys(fars):
        pf = x[fi]
        rf2 = r[fi] ** 2
        if abs(r[fi] - r[near]) < 1e-9:
            continue
        row = [_cross(t, pf * rf2**j - pn * rn2**j) for j in range(1, n_terms + 1)]
        rows.append(row)
        rhs.append(-_cross(t, pf - pn))
    if not rows:
        return None
    return np.array(rows), np.array(rhs), int(ia.size)


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _fit_slope(xs: list[np.ndarray], n_terms: int, tol: float, pairs_per_line: int | None, tol_px: float):
    rows, rhs, used, npairs = [], [], 0, 0
    for x in xs:
        out = _slope_rows(x, tol, n_terms, pairs_per_line)
        if out is None:
            continue
        rows.append(out[0])
        rhs.append(out[1])
        used += 1
        npairs += out[2]
    if used < 2:
        raise InputError(
            f"slope method: only {used} line(s) have point pairs at equal distance from the centre "
            f"(radii within {tol_px:.3g} px of each other on both sides of the point nearest the centre); "
            "at least 2 lines must extend on both sides of their closest approach to the centre"
        )
    A = np.concatenate(rows)
    b = np.concatenate(rhs)
    if np.linalg.matrix_rank(A) < n_terms:
        raise InputError(f"slope method: the lines do not determine {n_terms} coefficients (rank-deficient system)")
    # least squares via the normal equations: for n_terms = 2 the paper's single 2x2 solve
    kappa = np.linalg.solve(A.T @ A, A.T @ b)
    res = A @ kappa - b
    info = {"lines_used": used, "pairs": npairs, "equations": int(len(b)), "rms_equation": float(np.sqrt(np.mean(res**2)))}
    return kappa, info


# -- the gradient method (Devernay & Faugeras) ---------------------------------------------------


def _corrected(x: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    r2 = np.sum(x * x, axis=1)
    return x * _even_poly(np.concatenate([[1.0], kappa]), r2)[:, None]


def _tls_residuals(u: np.ndarray) -> np.ndarray:
    m = u.mean(axis=0)
    c = u - m
    sxx, syy, sxy = np.mean(c[:, 0] ** 2), np.mean(c[:, 1] ** 2), np.mean(c[:, 0] * c[:, 1])
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # major axis
    n = np.array([-np.sin(ang), np.cos(ang)])
    return c @ n


def _fit_gradient(xs: list[np.ndarray], n_terms: int):
    from scipy.optimize import least_squares

    def fun(kappa):
        return np.concatenate([_tls_residuals(_corrected(x, kappa)) for x in xs])

    sol = least_squares(fun, np.zeros(n_terms), method="lm", x_scale=1.0, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    kappa = sol.x
    info = {
        "function_evaluations": int(sol.nfev),
        "status": int(sol.status),
        "message": str(sol.message),
        "rms_residual": float(np.sqrt(np.mean(sol.fun**2))),
    }
    return kappa, info


# -- the algebraic method (Alvarez, Gomez & Sendra) --------------------------------------------


def _energy_poly(xs: list[np.ndarray], n_terms: int) -> np.ndarray:
    """Coefficients of E(kappa) = sum_lines det(cov(corrected points)), a quartic.

    One coefficient: a (5,) array, low order first.  Two: a (5, 5) array ``E[i, j]`` of
    ``kappa2^i kappa4^j``.
    """
    shape = (5,) if n_terms == 1 else (5, 5)
    E = np.zeros(shape)
    for x in xs:
        r2 = np.sum(x * x, axis=1)
        # corrected point = x + sum_j kappa_j r^(2j) x : columns 0 (constant), 1.. (per kappa_j)
        terms = [x] + [x * (r2**j)[:, None] for j in range(1, n_terms + 1)]
        terms = [t - t.mean(axis=0) for t in terms]

        sxx, syy, sxy = (_moment(terms, n_terms, a, b) for a, b in ((0, 0), (1, 1), (0, 1)))
        if n_terms == 1:
            E += np.convolve(sxx, syy) - np.convolve(sxy, sxy)
        else:
            E += _polymul2(sxx, syy) - _polymul2(sxy, sxy)
    return E


def _moment(terms: list[np.ndarray], n_terms: int, a: int, b: int) -> np.ndarray:
    """Mean over points of (sum_i kappa_i T_i[:, a]) (sum_j kappa_j T_j[:, b]), kappa_0 = 1, as a polynomial."""
    if n_terms == 1:
        out = np.zeros(3)
        for i in range(2):
            for j in range(2):
                out[i + j] += np.mean(terms[i][:, a] * terms[j][:, b])
        return out
    out = np.zeros((3, 3))
    expo = [(0, 0), (1, 0), (0, 1)]
    for i in range(3):
        for j in range(3):
            out[expo[i][0] + expo[j][0], expo[i][1] + expo[j][1]] += np.mean(terms[i][:, a] * terms[j][:, b])
    return out


def _polymul2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of two bivariate polynomials given as coefficient arrays ``a[i, j] x^i y^j``."""
    out = np.zeros((a.shape[0] + b.shape[0] - 1, a.shape[1] + b.shape[1] - 1))
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if a[i, j] != 0:
                out[i:i + b.shape[0], j:j + b.shape[1]] += a[i, j] * b
    return out


def _model_ok(kappa: np.ndarray, rho_max: float) -> bool:
    """The correction is one-to-one (r C(r) increasing) and positive on [0, rho_max]."""
    k = np.concatenate([[1.0], kappa])
    return _monotonic_limit(k, np.inf) > rho_max and bool(np.all(_even_poly(k, np.linspace(0, rho_max, 64) ** 2) > 0))


def _eval2(E: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.polynomial.polynomial.polyval2d(a, b, E)


def _fit_algebraic(xs: list[np.ndarray], n_terms: int, rho_max: float):
    P = np.polynomial.polynomial
    E = _energy_poly(xs, n_terms)
    if n_terms == 1:
        roots = np.roots(P.polyder(E)[::-1])
        cands = [np.array([z.real]) for z in roots if abs(z.imag) <= 1e-8 * max(1.0, abs(z))]
        energies = [float(P.polyval(c[0], E)) for c in cands]
        n_crit = len(cands)
    else:
        cands, n_crit = _critical_points_2d(E)
        energies = [float(_eval2(E, c[0], c[1])) for c in cands]
    best, best_e = None, np.inf
    for c, e in zip(cands, energies):
        if e < best_e and _model_ok(c, rho_max):
            best, best_e = c, e
    if best is None:
        raise InputError(
            "algebraic method: no critical point of the energy gives a one-to-one correction on the image; "
            "the lines do not constrain the distortion"
        )
    info = {"critical_points": int(n_crit), "energy": float(best_e), "polynomial_degree": 4}
    return best, info


def _critical_points_2d(E: np.ndarray) -> tuple[list[np.ndarray], int]:
    """Real solutions of grad E = 0 for a bivariate quartic ``E[i, j] a^i b^j``.

    The two cubic gradient equations are written as polynomials in ``b`` with coefficients in
    ``a``; their resultant vanishes where they share a root, i.e. where the 6x6 Sylvester matrix
    ``S(a) = S0 + a S1 + a^2 S2 + a^3 S3`` is singular: a polynomial eigenvalue problem, solved by
    linearisation (an 18 x 18 generalised eigenproblem).  For every real eigenvalue ``a`` the
    common root ``b`` follows from the cubics; two Newton steps polish each solution.
    """
    from scipy.linalg import eig

    Ea = np.zeros((5, 5))
    Eb = np.zeros((5, 5))
    for i in range(5):
        for j in range(5):
            if i > 0:
                Ea[i - 1, j] += i * E[i, j]
            if j > 0:
                Eb[i, j - 1] += j * E[i, j]
    Ea, Eb = Ea[:4, :4], Eb[:4, :4]
    # coefficient of b^j in each equation, as a polynomial in a (cubic): C[eq][j] = Ea[:, j]
    n = 3  # degree in b of each equation
    S = np.zeros((4, 2 * n, 2 * n))  # S[d] multiplies a^d
    for row in range(n):  # rows of the first equation, shifted
        for j in range(n + 1):
            S[:, row, row + (n - j)] = Ea[:, j]
    for row in range(n):
        for j in range(n + 1):
            S[:, n + row, row + (n - j)] = Eb[:, j]
    m = 2 * n
    # companion linearisation of S0 + a S1 + a^2 S2 + a^3 S3
    A = np.zeros((3 * m, 3 * m))
    B = np.eye(3 * m)
    A[:m, m:2 * m] = np.eye(m)
    A[m:2 * m, 2 * m:] = np.eye(m)
    A[2 * m:, :m] = -S[0]
    A[2 * m:, m:2 * m] = -S[1]
    A[2 * m:, 2 * m:] = -S[2]
    B[2 * m:, 2 * m:] = S[3]
    w = eig(A, B, right=False)
    PP = np.polynomial.polynomial
    sols = []
    for z in w:
        if not np.isfinite(z) or abs(z.imag) > 1e-6 * max(1.0, abs(z)):
            continue
        a = float(z.real)
        pa = [float(PP.polyval(a, Ea[:, j])) for j in range(4)]
        pb = [float(PP.polyval(a, Eb[:, j])) for j in range(4)]
        rb = np.concatenate([np.roots(pa[::-1]) if np.any(pa) else [], np.roots(pb[::-1]) if np.any(pb) else []])
        for zb in rb:
            if abs(zb.imag) > 1e-6 * max(1.0, abs(zb)):
                continue
            x = np.array([a, float(zb.real)])
            for _ in range(3):  # Newton on grad E = 0
                g = np.array([_eval2(Ea, *x), _eval2(Eb, *x)])
                H = np.array([
                    [_eval2(_pd(Ea, 0), *x), _eval2(_pd(Ea, 1), *x)],
                    [_eval2(_pd(Eb, 0), *x), _eval2(_pd(Eb, 1), *x)],
                ])
                try:
                    x = x - np.linalg.solve(H, g)
                except np.linalg.LinAlgError:
                    break
            g = np.array([_eval2(Ea, *x), _eval2(Eb, *x)])
            scale = np.abs(E).max() * (1 + np.abs(x).max()) ** 3
            if np.all(np.isfinite(x)) and np.abs(g).max() <= 1e-6 * scale:
                sols.append(x)
    uniq: list[np.ndarray] = []
    for x in sols:
        if not any(np.allclose(x, y, rtol=1e-7, atol=1e-10) for y in uniq):
            uniq.append(x)
    return uniq, len(uniq)


def _pd(C: np.ndarray, axis: int) -> np.ndarray:
    """Partial derivative of a 2-D coefficient array (a^i b^j) along ``axis`` (0: a, 1: b)."""
    out = np.zeros_like(C)
    if axis == 0:
        for i in range(1, C.shape[0]):
            out[i - 1] = i * C[i]
    else:
        for j in range(1, C.shape[1]):
            out[:, j - 1] = j * C[:, j]
    return out


# -- zoom factor ------------------------------------------------------------------------------


def _zoom_factor(tk: np.ndarray, center: np.ndarray, image_size: tuple[int, int]) -> float:
    """Z minimising sum over pixels of |Z tC(r) r - r| (weighted median of 1 / tC, weights r tC)."""
    w, h = image_size
    xs = np.arange(w) - center[0]
    ys = np.arange(h) - center[1]
    r = np.hypot(xs[None, :], ys[:, None]).ravel()
    r = r[r > 0]
    c = _even_poly(tk, r * r)
    ok = c > 0
    r, c = r[ok], c[ok]
    ratio = 1.0 / c
    wts = r * c
    o = np.argsort(ratio, kind="stable")
    cw = np.cumsum(wts[o])
    i = int(np.searchsorted(cw, 0.5 * cw[-1]))
    return float(ratio[o][min(i, len(o) - 1)])


# -- the estimator --------------------------------------------------------------------------------


def estimate_line_correction(
    image_or_lines,
    method: str = "slope",
    center=None,
    n_terms: int = 2,
    *,
    image_size: tuple[int, int] | None = None,
    threshold: float = GREY_THRESHOLD,
    pair_tolerance: float = PAIR_TOLERANCE,
    samples_per_line: int | None = None,
    subpixel: bool = False,
    center_tolerance: float = 2.0,
    reject_outliers: bool = False,
) -> LineCorrection:
    """Estimate the radial correction ``C(r) = k0 + k2 r^2 + k4 r^4 ...`` from straight lines.

    Parameters
    ----------
    image_or_lines : ndarray or list of (N_i, 2) array_like
        An image (``(H, W)`` or ``(H, W, 3|4)``, dark lines on a lighter background; lines are
        found with :func:`extract_lines`) or a list of point lists, one per distorted straight
        line, in pixels ``(u, v)``.
    method : {"slope", "gradient", "algebraic"}
        The paper's method, the iterative line-fit baseline (Devernay & Faugeras) or the
        algebraic baseline (Alvarez et al.); see the module docstring.
    center : (2,) array_like, optional
        Distortion centre (pixels); default the image centre ``((w-1)/2, (h-1)/2)``.
    n_terms : int
        Number of estimated coefficients after ``k0``: 1 = ``k2`` (the paper's 2nd-order rows),
        2 = ``(k2, k4)`` (the paper's 4th-order model, default), up to 4 for "slope" and
        "gradient"; "algebraic" takes 1 or 2.
    image_size : (width, height), optional
        Required with point lists (the centre default, its check and the zoom factor use it).
    threshold : float
        Grey level of a line sample (8-bit scale; the paper's 40).  Images only.
    pair_tolerance : float
        Largest difference of the radii of an equidistant pair (pixels; the paper's 0.3).
    samples_per_line : int, optional
        Use only this many samples per line (the paper used 8): evenly spread along the line for
        "gradient" and "algebraic", ``samples_per_line // 2`` equidistant pairs spread over their
        radii for "slope".  Default: all.
    subpixel : bool
        Refine image samples across the line (not in the paper).
    center_tolerance : float
        A line whose straight-line fit passes within this many pixels of the centre carries no
        information about radial distortion and is left out.
    reject_outliers : bool
        After the fit, lines whose corrected samples stay farther than max(1 px, 3 x the median)
        (RMS) from a straight line are taken for curves that are not straight in the scene, left
        out and the fit repeated (up to 3 rounds).  Off by default: not in the paper, whose images
        hold only lines, and wrong for a model too short for the lens (n_terms = 1 on a strong
        fisheye), whose outer lines stay bent for lack of terms, not because they are curves.

    Returns
    -------
    LineCorrection
        ``k = Z * tk`` with ``tk0 = 1``; ``info`` records the lines used and rejected, the
        pairs/iterations, the median straightness of the lines before and after the correction
        (``line_rms_before_px``, ``line_rms_after_px``; RMS over length ``line_bow_before``,
        ``line_bow_after``) and a ``warning`` when the correction is not one-to-one over the image
        or does not make the lines straighter.

    Raises
    ------
    InputError
        Unknown method or n_terms; an image without lines; fewer than two lines; lines that all
        pass through the centre; a centre outside the image; point lists without ``image_size``;
        malformed points; lines that do not determine the coefficients.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> from stereo_fisheye.lines_synth import render_line_grid
    >>> img, truth = render_line_grid("polynomial", "medium", (320, 240), spacing=24)
    >>> corr = sf.estimate_line_correction(img, method="slope")
    >>> m = sf.line_correction_metrics(corr, truth)
    >>> bool(m.EA < 0.005 and m.D < 0.5)
    True
    """
    if method not in METHODS:
        raise InputError(f"method must be one of {METHODS}, got {method!r}")
    if isinstance(n_terms, bool) or not isinstance(n_terms, (int, np.integer)) or not (1 <= n_terms <= MAX_TERMS):
        raise InputError(f"n_terms must be an integer 1..{MAX_TERMS}, got {n_terms!r}")
    n_terms = int(n_terms)
    if method == "algebraic" and n_terms > 2:
        raise InputError("the algebraic method estimates 1 or 2 coefficients (n_terms=1 or 2)")
    if samples_per_line is not None and (int(samples_per_line) != samples_per_line or samples_per_line < 3):
        raise InputError(f"samples_per_line must be an integer >= 3 or None, got {samples_per_line!r}")
    if not (pair_tolerance > 0 and np.isfinite(pair_tolerance)):
        raise InputError(f"pair_tolerance must be a positive number of pixels, got {pair_tolerance!r}")
    source = "lines"
    if isinstance(image_or_lines, np.ndarray):
        g = _grey_float(image_or_lines)
        size = (g.shape[1], g.shape[0])
        if image_size is not None and _image_size(image_size) != size:
            raise InputError(f"image_size {image_size} does not match the image ({size[0]}x{size[1]})")
        c = _check_center(center, size)
        lines = extract_lines(g, threshold, subpixel=subpixel)
        source = "image"
        if not lines:
            raise InputError(
                f"no lines found in the image: no chain of pixels that are local grey minima darker than "
                f"threshold={threshold:g} (8-bit scale); the method needs dark straight lines on a light background"
            )
    else:
        lines = _as_lines(image_or_lines)
        if image_size is None:
            raise InputError("image_size=(width, height) is required when lines are given as point lists")
        size = _image_size(image_size)
        c = _check_center(center, size)
        if not lines:
            raise InputError("no lines given: the correction needs at least 2 distorted straight lines")
    if len(lines) < 2:
        raise InputError(
            f"only 1 line {'found' if source == 'image' else 'given'}: one line leaves the radial distortion "
            "underdetermined; at least 2 lines are needed"
        )
    R = _half_diagonal(size)
    informative, through = [], 0
    for p in lines:
        off, _ = _line_offset_from_center(p, c)
        if off < center_tolerance:
            through += 1
        else:
            informative.append(p)
    if len(informative) < 2:
        raise InputError(
            f"{through} of the {len(lines)} lines pass within {center_tolerance:g} px of the distortion centre; "
            "lines through the centre stay straight under radial distortion and carry no information - "
            f"{len(informative)} line(s) remain, at least 2 are needed"
        )
    xs = [(p - c) / R for p in informative]
    rho_max = float(np.hypot(max(c[0] + 0.5, size[0] - 0.5 - c[0]), max(c[1] + 0.5, size[1] - 0.5 - c[1]))) / R
    def fit(xs_fit: list[np.ndarray]):
        if method == "slope":
            ppl = None if samples_per_line is None else int(samples_per_line) // 2
            return _fit_slope(xs_fit, n_terms, pair_tolerance / R, ppl, pair_tolerance)
        xs_s = [_select_samples(x, samples_per_line) for x in xs_fit]
        if method == "gradient":
            return _fit_gradient(xs_s, n_terms)
        return _fit_algebraic(xs_s, n_terms, rho_max)

    def line_rms(kappa: np.ndarray) -> np.ndarray:  # px, after the temporary correction
        return np.array([np.sqrt(np.mean(_tls_residuals(_corrected(x, kappa)) ** 2)) * R for x in xs])

    def bow(kappa: np.ndarray) -> float:  # median RMS / length: straightness free of the scale
        out = []
        for x in xs:
            u = _corrected(x, kappa)
            length = float(np.hypot(*(u.max(axis=0) - u.min(axis=0))))
            out.append(np.sqrt(np.mean(_tls_residuals(u) ** 2)) / max(length, 1e-12))
        return float(np.median(out))

    rms_before = line_rms(np.zeros(n_terms))
    keep = np.ones(len(xs), dtype=bool)
    kappa, info = fit(xs)
    rejected = 0
    if reject_outliers:
        # lines that stay far from straight after the correction are not straight in the scene
        # (edges of curved things in a real image): drop them and fit again
        for _ in range(3):
            rms = line_rms(kappa)
            bad = keep & (rms > max(1.0, 3.0 * float(np.median(rms[keep]))))
            if not bad.any() or (keep & ~bad).sum() < 2:
                break
            keep &= ~bad
            kappa, info = fit([x for x, k in zip(xs, keep) if k])
        rejected = int((~keep).sum())
    rms_after = line_rms(kappa)
    tk = np.concatenate([[1.0], kappa / R ** (2.0 * np.arange(1, n_terms + 1))])
    warnings = []
    if not _model_ok(kappa, rho_max):
        warnings.append("the estimated correction is not one-to-one over the whole image")
    bow_before, bow_after = bow(np.zeros(n_terms)), bow(kappa)
    if bow_after > 0.98 * bow_before:
        warnings.append(
            "the correction does not make the lines straighter (median RMS / length "
            f"{bow_before:.3g} before, {bow_after:.3g} after): the image may hold no straight lines, "
            "or the distortion centre is wrong"
        )
    if warnings:
        info["warning"] = "; ".join(warnings)
    zoom = _zoom_factor(tk, c, size)
    info.update(
        {
            "source": source,
            "lines": len(lines),
            "lines_through_center": through,
            "lines_rejected": rejected,
            "line_rms_before_px": float(np.median(rms_before[keep])),
            "line_rms_after_px": float(np.median(rms_after[keep])),
            "line_bow_before": bow_before,
            "line_bow_after": bow_after,
            "samples": int(sum(len(p) for p in informative)),
            "normalised_k": [float(x) for x in kappa],
            "normalising_radius_px": R,
        }
    )
    return LineCorrection(zoom * tk, c, size, method=method, n_terms=n_terms, info=info)


# -- evaluation against the truth ------------------------------------------------------------------


class LineTruth(Protocol):
    """What :func:`line_correction_metrics` needs to know about the true undistortion."""

    center: np.ndarray
    image_size: tuple[int, int]
    lines: list

    def correction_factor(self, r_d) -> np.ndarray: ...  # pragma: no cover - protocol


class LineMetrics(NamedTuple):
    """Accuracy of a line correction against the truth (see :func:`line_correction_metrics`)."""

    D: float
    EA: float
    EM: float


def line_correction_metrics(
    correction: LineCorrection, truth: LineTruth, *, stride: int = 1, scale: str = "center"
) -> LineMetrics:
    """Straightness ``D`` and correction errors ``EA``, ``EM`` of a line correction.

    Definitions (ours; the paper names the metrics without formulas):

    ``D`` (pixels of the corrected image)
        Each true distorted line of ``truth.lines`` (dense points) is corrected with
        ``correction.undistort_points`` (zoom included) and fitted with a total-least-squares
        straight line; ``D`` is the mean over lines of the RMS perpendicular distance of the
        corrected points to their line.  0 for a perfect correction.
    ``EA``, ``EM`` (dimensionless)
        The relative correction error of every pixel ``p`` of the distorted image (pixel
        centres, every ``stride``-th row and column, pixels within 1 px of the centre excluded),
        ``e(p) = |s tC(r) - C_true(r)| / C_true(r)``, where ``tC = C / k0`` is the estimated
        correction with the zoom removed and ``C_true = r_u / r_d`` the true one: the relative
        error of the corrected radius ``r_u``.  ``EA`` is the mean and ``EM`` the maximum of ``e``
        over the pixels where the truth is defined.  With ``scale="center"`` (default) ``s = 1``:
        both models are normalised to 1 at the centre (``tC(0) = C_true(0) = 1``), the gauge every
        estimator here fixes (``k0 = 1``); this reproduces the ratio EM / EA of the paper's
        2nd-order rows.  With ``scale="best"``, ``s`` minimises the mean error (a line-based
        estimate is only defined up to scale), so the numbers measure the shape of the correction
        alone.  When the correction's centre differs from the truth's, ``e`` is the distance
        between the two corrected positions over the true corrected radius.

    Parameters
    ----------
    correction : LineCorrection
    truth : object with ``center``, ``image_size``, ``lines`` and ``correction_factor(r_d)``
        For example :class:`stereo_fisheye.lines_synth.LineGridTruth`.
    stride : int
        Pixel subsampling for EA/EM (1 = every pixel).
    scale : {"center", "best"}
        The scale gauge of EA/EM (above).

    Returns
    -------
    LineMetrics
        ``(D, EA, EM)``.

    Raises
    ------
    InputError
        If the truth has no lines, no valid pixel, another image size, or the arguments are bad.
    """
    if not isinstance(correction, LineCorrection):
        raise InputError(f"correction must be a LineCorrection, got {type(correction).__name__}")
    size = tuple(int(x) for x in truth.image_size)
    if size != correction.image_size:
        raise InputError(f"truth is for a {size} image, the correction for {correction.image_size}")
    if int(stride) != stride or stride < 1:
        raise InputError(f"stride must be a positive integer, got {stride!r}")
    if scale not in ("best", "center"):
        raise InputError(f"scale must be 'best' or 'center', got {scale!r}")
    lines = list(truth.lines)
    if not lines:
        raise InputError("truth has no lines to measure straightness on")
    rms = []
    for p in lines:
        u = correction.undistort_points(np.asarray(p, dtype=np.float64))
        u = u[np.all(np.isfinite(u), axis=1)]
        if len(u) < 3:
            continue
        rms.append(float(np.sqrt(np.mean(_tls_residuals(u) ** 2))))
    if not rms:
        raise InputError("no truth line survives the correction (all points beyond its valid radius)")
    w, h = size
    uu, vv = np.meshgrid(np.arange(0, w, stride, dtype=np.float64), np.arange(0, h, stride, dtype=np.float64))
    pix = np.stack([uu.ravel(), vv.ravel()], -1)
    ct = np.asarray(truth.center, dtype=np.float64)
    xt = pix - ct
    rt = np.hypot(xt[:, 0], xt[:, 1])
    keep = rt >= 1.0
    pix, xt, rt = pix[keep], xt[keep], rt[keep]
    c_true = np.asarray(truth.correction_factor(rt), dtype=np.float64)
    xe = pix - correction.center
    re = np.hypot(xe[:, 0], xe[:, 1])
    c_est = correction.factor(re) / correction.k[0]
    ok = np.isfinite(c_true) & (c_true > 0) & np.isfinite(c_est)
    if not ok.any():
        raise InputError("the truth is defined at no pixel of the image")
    ue = correction.center + c_est[ok, None] * xe[ok]
    ut = c_true[ok, None] * xt[ok]  # true corrected position relative to the true centre
    if scale == "best":
        # the scale s minimising sum |s ue' - ut| / |ut| is a weighted median (for a common centre)
        q = np.hypot(*(ue - ct).T) / np.hypot(*ut.T)
        o = np.argsort(1.0 / q, kind="stable")
        cw = np.cumsum(q[o])
        s_best = float((1.0 / q)[o][min(int(np.searchsorted(cw, 0.5 * cw[-1])), len(o) - 1)])
    else:
        s_best = 1.0
    e = np.hypot(*(s_best * (ue - ct) - ut).T) / np.hypot(*ut.T)
    return LineMetrics(float(np.mean(rms)), float(np.mean(e)), float(np.max(e)))
