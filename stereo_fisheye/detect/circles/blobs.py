"""Dark-blob candidates and sub-pixel ellipse fits for the circle-grid detector.

The helpers of :mod:`stereo_fisheye.detect`: image normalisation, blob candidates from a local
(adaptive) threshold, and sub-pixel edge points on rays across each blob's boundary, fitted by a
conic.  Pure maths on arrays; no file I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import InputError
from ...imaging.read import to_grey
from ...imaging.sample import remap_bicubic, sample

MAX_CANDIDATES = 4000  # blobs kept for grid search; more is clutter (bounded work per image)


CONTOUR_PIXELS = 30_000  # mask boundary pixels above which blobs are found by component labelling


MIN_AREA = 6  # pixels; smaller blobs cannot give a trustworthy centre


N_RAYS = 64  # edge samples per circle


AREA_HALF_WIDTH = 1.0  # pixels either side of an edge integrated to place it (see edge_points)


def _percentiles(s: np.ndarray, q) -> np.ndarray:
    """``np.percentile(s, q)`` (linear interpolation, bit for bit) of sorted float values ``s``.

    numpy's percentile selects the ranks by partitioning, several times slower than a sort of a
    float32 image sample; the interpolation between the two order statistics about each virtual
    rank ``(n - 1) q / 100`` is numpy's: ``a + (b - a) g``, or ``b - (b - a)(1 - g)`` from ``g = 0.5`` on.
    """
    n = s.size
    v = (n - 1) * (np.asarray(q, np.float64) / 100)
    k = np.floor(v).astype(np.intp)
    a, b = s[k], s[np.minimum(k + 1, n - 1)]
    g = v - k
    d = b - a
    return np.where(g >= 0.5, b - d * (1 - g), a + d * g)


def _levels(image):
    """``(grey, lo, hi, info)``: the checked grey image and its robust dark / bright levels (``lo``
    None for an image without usable contrast); see :func:`normalise_image`."""
    if image is None:
        raise InputError("image is None (was the file read?)")
    try:
        img = np.asarray(image)
    except Exception:
        raise InputError(f"image must be an array, got {type(image).__name__}") from None
    if img.dtype == object or img.size == 0:
        raise InputError(f"image is empty or not numeric (shape {img.shape}, dtype {img.dtype})")
    if img.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        raise InputError(
            f"image dtype {img.dtype} is not supported; give uint8, uint16 or float32/float64 (grey or colour)"
        )
    if img.ndim == 3 and img.shape[2] in (1, 3, 4):
        img = to_grey(img)
    elif img.ndim != 2:
        raise InputError(f"image must have shape (H, W), (H, W, 3) or (H, W, 4); got {img.shape}")
    if img.dtype == np.float64:
        img = img.astype(np.float32)
    h, w = img.shape
    if h < 16 or w < 16:
        raise InputError(f"image of {w} x {h} pixels is too small to hold a circle grid (at least 16 x 16)")
    if img.dtype.kind == "f" and not np.all(np.isfinite(img)):
        raise InputError("image has non-finite (NaN or inf) pixel values")
    step = max(1, int(np.sqrt(h * w / 40_000)))
    lo, hi = _percentiles(np.sort(img[::step, ::step].astype(np.float32), axis=None), (0.5, 99.5))
    full = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(img.dtype, max(abs(hi), abs(lo), 1e-12))
    info = {"level_low": float(lo), "level_high": float(hi), "dtype": str(img.dtype)}
    # a grid needs contrast: at least ~3 % of the full scale (8 grey levels of an 8-bit image)
    if not np.isfinite(hi - lo) or (hi - lo) < 0.03 * full:
        return img, None, None, info
    return np.ascontiguousarray(img), lo, hi, info


def _to_unit(grey: np.ndarray, lo, hi) -> np.ndarray:
    """float32 copy of (part of) a grey image scaled so that the levels ``lo, hi`` become 0 and 1."""
    g = grey.astype(np.float32)
    g -= np.float32(lo)
    g *= np.float32(1.0 / (hi - lo))
    return g


def normalise_image(image) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """``(grey, g, info)``: the grey image (input dtype) and a float32 copy scaled so that the
    robust dark/bright levels (0.5 and 99.5 percentiles, in ``info``) are 0 and 1.

    Accepts (H, W), (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA arrays of uint8, uint16, float32 or
    float64 (finite; float64 becomes float32).  ``g`` is None for an image without usable contrast
    (all black, all white, constant).

    Raises
    ------
    InputError
        Not an array, empty, wrong number of dimensions or channels, unsupported dtype, non-finite
        float values, or smaller than 16 x 16 pixels.
    """
    grey, lo, hi, info = _levels(image)
    return grey, None if lo is None else _to_unit(grey, lo, hi), info


def unit_image(image) -> tuple[np.ndarray, "UnitImage | None", dict]:
    """As :func:`normalise_image`, with ``g`` a :class:`UnitImage` (converted where it is sampled)."""
    grey, lo, hi, info = _levels(image)
    return grey, None if lo is None else UnitImage(grey, lo, hi), info


class UnitImage:
    """:func:`normalise_image`'s ``g`` -- the grey image scaled so that its robust levels are 0 and 1
    (float32) -- converted only where it is sampled.

    A full-size float copy costs more than the conversion itself (page faults of fresh memory)
    and a detection samples only about its circles.  :meth:`remap` and :meth:`sample` give, bit for
    bit, what :func:`remap_bicubic` and :func:`sample` (bicubic, border replicated) give on the
    full copy: each converts the window that holds the 4 x 4 supports of its points (two pixels
    more each side, so OpenCV takes the same interior path; clipped to the image, so the border
    replicated is the image's; from the origin when a point is not finite) and samples it at the
    float32 positions shifted by whole pixels, which is exact.  (Points more than ~20 pixels
    outside the image, where OpenCV clamps coordinates, get the replicated border value to within
    a float32 rounding; the detector uses no samples from outside the image.)  The first window is
    kept and serves the calls whose windows it holds (the edge samples of one refinement).
    """

    def __init__(self, grey: np.ndarray, lo, hi):
        self.grey, self.lo, self.hi = grey, lo, hi
        self.shape = grey.shape
        self._kept = None  # (x0, y0, x1, y1, window)

    def window(self, x: np.ndarray, y: np.ndarray, bounds=None) -> tuple[int, int, np.ndarray]:
        """``(x0, y0, window)``: the converted pixels ``[y0:y1 + 1, x0:x1 + 1]`` that float32
        positions ``x, y`` need; ``bounds`` ``(x_min, y_min, x_max, y_max)``, when given, must hold
        every position (a window that holds more gives the same samples) and saves finding them."""
        h, w = self.shape
        if bounds is not None:
            ends = tuple(float(v) for v in bounds)
        elif x.size == 0:
            ends = (0.0, 0.0, 0.0, 0.0)
        else:
            ends = (float(np.min(x)), float(np.min(y)), float(np.max(x)), float(np.max(y)))
        if not all(math.isfinite(v) for v in ends):
            x0, y0, x1, y1 = 0, 0, w - 1, h - 1
        else:
            x0, y0 = (min(max(math.floor(v) - 2, 0), n - 1) for v, n in zip(ends[:2], (w, h)))
            x1, y1 = (min(max(math.floor(v) + 4, 0), n - 1) for v, n in zip(ends[2:], (w, h)))
        k = self._kept
        if k is not None and k[0] <= x0 and k[1] <= y0 and x1 <= k[2] and y1 <= k[3]:
            return k[0], k[1], k[4]
        win = _to_unit(self.grey[y0:y1 + 1, x0:x1 + 1], self.lo, self.hi)
        if k is None:
            self._kept = (x0, y0, x1, y1, win)
        return x0, y0, win

    def remap(self, px: np.ndarray, py: np.ndarray, bounds=None, *, shift_maps: bool = False) -> np.ndarray:
        """As :func:`remap_bicubic` on the full float image (maps of any shape, float32).

        ``bounds``: see :meth:`window`.  ``shift_maps``: the maps (float32 temporaries of the
        caller) may be moved to the window's origin in place instead of copied.
        """
        px, py = np.asarray(px, np.float32), np.asarray(py, np.float32)
        x0, y0, win = self.window(px, py, bounds)
        if shift_maps:
            px -= np.float32(x0)
            py -= np.float32(y0)
            return remap_bicubic(win, px, py)
        return remap_bicubic(win, px - np.float32(x0), py - np.float32(y0))

    def sample(self, q: np.ndarray) -> np.ndarray:
        """As :func:`sample` (bicubic, ``replicate=True``) on the full float image."""
        q32 = np.asarray(q, np.float64).astype(np.float32)  # what sample() samples at
        x0, y0, win = self.window(q32[..., 0], q32[..., 1])
        return sample(win, q32 - np.array([x0, y0], np.float32), replicate=True)


@dataclass
class Blobs:
    """Dark-blob candidates: centres (n, 2), second moments (n, 2, 2) and areas (n,), pixels."""

    centres: np.ndarray
    cov: np.ndarray
    area: np.ndarray

    def __len__(self) -> int:
        return int(self.area.size)

    def subset(self, idx) -> "Blobs":
        return Blobs(self.centres[idx], self.cov[idx], self.area[idx])


def _shelves(ww: np.ndarray, hh: np.ndarray, width: int):
    """Top-left corners (n, 2) of rectangles ``ww x hh`` packed on shelves of ``width`` (tallest
    first, left to right, one pixel apart), the shelves ``[(top, height, items)]`` and the height."""
    n = ww.size
    order = np.argsort(-hh, kind="stable")
    ends = np.cumsum(ww[order] + 1)  # one past each right end, were they all in one row
    pos = np.zeros((n, 2), np.int64)
    shelves = []
    r0 = top = base = 0
    while r0 < n:  # a shelf takes the items whose right end stays within the width (at least one)
        r1 = max(r0 + 1, int(np.searchsorted(ends, base + width + 1, side="right")))
        idx = order[r0:r1]
        pos[idx, 0] = ends[r0:r1] - (ww[idx] + 1) - base
        pos[idx, 1] = top
        sh = int(hh[order[r0]])
        shelves.append((top, sh, idx))
        top += sh
        base = int(ends[r1 - 1])
        r0 = r1
    return pos, shelves, top


def _filled_moments(pts: np.ndarray, starts: np.ndarray, sizes: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Raw pixel moments ``(m00, m10, m01, m20, m11, m02)`` (n, 6) of filled contours, each in the
    frame of its bounding rectangle ``rects`` (n, 4: x, y, w, h); contour ``i`` is
    ``pts[starts[i]:starts[i] + sizes[i]]`` (int32 points (N, 2)).

    All contours are drawn in one call, side by side on shelves of one canvas (one pixel apart, so
    no two fills touch), and the moments are summed from the canvas' column sums: integer sums,
    exact in float64 (so the layout does not matter), the same numbers as
    ``cv2.moments(..., binaryImage=True)`` of each contour drawn alone.
    """
    import cv2

    n = rects.shape[0]
    ww, hh = rects[:, 2], rects[:, 3]
    width = max(1024, int(ww.max()) + 1)
    pos, shelves, height = _shelves(ww, hh, width)
    canvas = np.zeros((height, width), np.uint8)
    # every contour moved to its place (one addition over all points), drawn as views of one array
    sel = np.repeat(starts, sizes) + (np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes))
    moved = pts[sel] + np.repeat((pos - rects[:, :2]).astype(np.int32), sizes, axis=0)
    cuts = np.cumsum(sizes).tolist()
    cv2.drawContours(canvas, [moved[a:b] for a, b in zip([0] + cuts[:-1], cuts)], -1, 1, -1)
    out = np.zeros((n, 6))
    x_all = np.arange(width, dtype=np.float64)
    for top, sh, idx in shelves:  # idx: the shelf's contours, left to right
        band = canvas[top:top + sh].astype(np.float64)
        y = np.arange(sh, dtype=np.float64)
        c0, c1, c2 = band.sum(0), y @ band, (y * y) @ band  # per column: count, sum y, sum y^2
        left = pos[idx, 0]
        xl = x_all - np.repeat(left, np.diff(np.append(left, width)))
        sums = np.add.reduceat(np.stack([c0, xl * c0, c1, xl * xl * c0, xl * c1, c2], 0), left, axis=1)
        out[idx] = sums.T
    return out


def _contour_moments(mask: np.ndarray, max_area: float):
    """Pixel moments of the filled outer contours of a mask (holes filled)."""
    import cv2

    h, w = mask.shape
    contours, hier = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hier is None or len(contours) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.zeros((0, 4), np.int64)
    # every contour's points in one array; bounding rectangles of the outer ones at once (as
    # cv2.boundingRect of integer points)
    sizes = np.fromiter(map(len, contours), np.int64, len(contours))
    starts = np.cumsum(sizes) - sizes
    pts = np.concatenate(contours).reshape(-1, 2)
    outer = np.flatnonzero(hier[0][:, 3] < 0)
    lo = np.minimum.reduceat(pts, starts, axis=0)[outer].astype(np.int64)
    hi = np.maximum.reduceat(pts, starts, axis=0)[outer].astype(np.int64)
    rects = np.concatenate([lo, hi - lo + 1], axis=1)
    x, y, bw, bh = rects.T
    ok = (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h) & (bw * bh >= MIN_AREA) & (bw * bh <= 2 * max_area)
    keep = outer[ok]
    rects = rects[ok]
    if keep.size > 3 * MAX_CANDIDATES:  # clutter: keep the largest, bounded work
        sel = np.argsort(-(rects[:, 2] * rects[:, 3]), kind="stable")[: 3 * MAX_CANDIDATES]
        keep, rects = keep[sel], rects[sel]
    if keep.size == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), rects
    m00, m10, m01, m20, m11, m02 = _filled_moments(pts, starts[keep], sizes[keep], rects).T
    # central moments as cv2.moments forms them, then per pixel (+ 1/12: a pixel's own spread)
    area = m00
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(m00 > 0, 1.0 / m00, 0.0)
        cx, cy = m10 * inv, m01 * inv
        mu20, mu11, mu02 = m20 - m10 * cx, m11 - m10 * cy, m02 - m01 * cy
        m00s = np.where(m00 > 0, m00, 1.0)
        cen = rects[:, :2] + np.stack([m10, m01], -1) / m00s[:, None]
        cov = np.empty((keep.size, 2, 2))
        cov[:, 0, 0] = mu20 / m00s + 1.0 / 12
        cov[:, 1, 1] = mu02 / m00s + 1.0 / 12
        cov[:, 0, 1] = cov[:, 1, 0] = mu11 / m00s
    empty = m00 <= 0
    cen[empty], cov[empty] = 0.0, 0.0
    return cen, cov, area, rects


def _component_moments(mask: np.ndarray, max_area: float):
    """Pixel moments of the 8-connected components of a mask (vectorised; holes not filled)."""
    import cv2

    h, w = mask.shape
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    x, y, bw, bh, ar = (stats[:, i].astype(np.int64) for i in range(5))
    ok = (ar >= MIN_AREA) & (ar <= max_area) & (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h)
    ok[0] = False
    keep = np.flatnonzero(ok)
    if keep.size > 3 * MAX_CANDIDATES:
        keep = keep[np.argsort(-ar[keep], kind="stable")[: 3 * MAX_CANDIDATES]]
    m = keep.size
    lut = np.full(n, -1, np.int64)
    lut[keep] = np.arange(m)
    ys, xs = np.nonzero(mask)
    k = lut[labels[ys, xs]]
    sel = k >= 0
    k, xs, ys = k[sel], xs[sel].astype(np.float64), ys[sel].astype(np.float64)
    s0 = np.bincount(k, minlength=m).astype(np.float64)
    s0s = np.maximum(s0, 1)
    cx, cy = np.bincount(k, xs, m) / s0s, np.bincount(k, ys, m) / s0s
    dx, dy = xs - cx[k], ys - cy[k]
    cov = np.zeros((m, 2, 2))
    cov[:, 0, 0] = np.bincount(k, dx * dx, m) / s0s + 1.0 / 12
    cov[:, 1, 1] = np.bincount(k, dy * dy, m) / s0s + 1.0 / 12
    cov[:, 0, 1] = cov[:, 1, 0] = np.bincount(k, dx * dy, m) / s0s
    return np.stack([cx, cy], -1), cov, s0, np.stack([x[keep], y[keep], bw[keep], bh[keep]], -1)


def find_blobs(grey: np.ndarray, lo: float, hi: float, window: int, max_area: float, offset: float = 0.06) -> Blobs:
    """Dark, filled, roughly elliptical blobs of a grey image whose robust levels are ``lo, hi``.

    A pixel is dark where the 3 x 3 smoothed image is below the local mean over a ``window``
    square less ``offset * (hi - lo)``.  Outer boundaries of the dark regions (any nesting
    level) are traced; regions that touch the image border (cut circles), are too small or too
    large, or do not fill their moment ellipse are dropped.  Holes are filled (a noise speck inside
    a circle does not matter).
    """
    import cv2

    h, w = grey.shape
    gs = cv2.blur(grey, (3, 3))
    win = int(window) | 1
    mean = cv2.boxFilter(gs, -1, (win, win), borderType=cv2.BORDER_REFLECT)
    off = offset * (hi - lo)
    # the threshold overwrites the mean (full-image temporaries cost page faults, not only time)
    if grey.dtype == np.float32:
        np.subtract(mean, np.float32(off), out=mean)
    else:
        cv2.subtract(mean, max(1, int(round(off))), dst=mean)  # saturating, as the image type
    mask = cv2.compare(gs, mean, cv2.CMP_LT, dst=gs if gs.dtype == np.uint8 else None)  # 8-bit: in place
    empty = Blobs(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0))
    # tracing contours costs time in proportion to their length: for noise or clutter (a long
    # total boundary) label connected components instead, whose cost is bounded by the pixels;
    # boundary pixels = mask pixels less those of its erosion (which lies inside the mask)
    # (the erosion goes into the mean's buffer, no longer needed, where it is 8-bit too)
    eroded = cv2.erode(mask, np.ones((3, 3), np.uint8), dst=mean if mean.dtype == np.uint8 else None)
    boundary = cv2.countNonZero(mask) - cv2.countNonZero(eroded)
    if boundary > CONTOUR_PIXELS:
        cen, cov, area, rects = _component_moments(mask, max_area)
    else:
        cen, cov, area, rects = _contour_moments(mask, max_area)
    if area.size == 0:
        return empty
    bw, bh = rects[:, 2], rects[:, 3]
    # a filled ellipse's bounding box is at most ~ 4/pi ... (1/ratio) times its area: drop rags
    ok = (area >= MIN_AREA) & (area <= max_area) & ((bw * bh) < 6.0 * area + 20)
    cen, cov, area = cen[ok], cov[ok], area[ok]
    s0 = area
    cxx, cyy, cxy = cov[:, 0, 0], cov[:, 1, 1], cov[:, 0, 1]
    det = cxx * cyy - cxy * cxy
    with np.errstate(invalid="ignore", divide="ignore"):
        fill = s0 / (4 * np.pi * np.sqrt(np.maximum(det, 1e-12)))
        tr = cxx + cyy
        disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0))
        ratio = np.sqrt(np.maximum(tr / 2 - disc, 0) / np.maximum(tr / 2 + disc, 1e-12))
    good = (fill > 0.72) & (fill < 1.25) & (ratio > 0.1)
    blobs = Blobs(cen[good], cov[good], s0[good])
    if len(blobs) > MAX_CANDIDATES:
        order = np.argsort(np.abs(np.log(fill[good])))[:MAX_CANDIDATES]
        blobs = blobs.subset(np.sort(order))
    return blobs


def merge_blobs(sets: list[Blobs]) -> Blobs:
    """Union of blob sets, dropping blobs that overlap a blob of an earlier set."""
    from scipy.spatial import cKDTree

    out = sets[0]
    for b in sets[1:]:
        if len(b) == 0:
            continue
        if len(out) == 0:
            out = b
            continue
        d, j = cKDTree(out.centres).query(b.centres)
        reach = 0.9 * (np.sqrt(b.area / np.pi) + np.sqrt(out.area[j] / np.pi))
        new = d > np.maximum(reach, 1.5)
        out = Blobs(np.concatenate([out.centres, b.centres[new]]), np.concatenate([out.cov, b.cov[new]]),
                    np.concatenate([out.area, b.area[new]]))
    if len(out) > MAX_CANDIDATES:
        out = out.subset(np.arange(MAX_CANDIDATES))
    return out


def sqrtm_2x2(M: np.ndarray) -> np.ndarray:
    """Symmetric square roots of symmetric positive 2 x 2 matrices (..., 2, 2)."""
    a, b, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 1]
    s = np.sqrt(np.maximum(a * d - b * b, 0))
    t = np.sqrt(np.maximum(a + d + 2 * s, 1e-300))
    out = np.empty_like(M)
    out[..., 0, 0] = (a + s) / t
    out[..., 1, 1] = (d + s) / t
    out[..., 0, 1] = out[..., 1, 0] = b / t
    return out


def inv_2x2(M: np.ndarray) -> np.ndarray:
    a, b, c, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]
    det = a * d - b * c
    out = np.empty_like(M)
    out[..., 0, 0] = d / det
    out[..., 0, 1] = -b / det
    out[..., 1, 0] = -c / det
    out[..., 1, 1] = a / det
    return out


def _ray_samples(g: UnitImage, c: np.ndarray, u: np.ndarray, dist: np.ndarray, bounds=None) -> np.ndarray:
    """Bicubic samples of ``g`` at ``c + u * dist`` (float32 positions): ``c``, ``u`` (2, m) a start
    and a unit direction per ray (x and y rows, each contiguous), ``dist`` (S, m) distances along
    each; (S, m) float32.  ``bounds``: a box that holds every position, or None
    (:meth:`UnitImage.window`).

    Samples lie along the first axis, rays along the second: every elementwise step then runs
    over long rows (m rays) rather than short ones (S samples), several times faster in numpy.
    """
    maps = []
    step = np.empty(dist.shape)
    for i in (0, 1):  # in float64, rounded once to float32
        np.multiply(u[i], dist, out=step)
        step += c[i]
        maps.append(step.astype(np.float32))
    return g.remap(maps[0], maps[1], bounds, shift_maps=True)


def _median_rows(x: np.ndarray) -> np.ndarray:
    """``np.median(x, axis=-1)`` of rows (..., k), k >= 1, bit for bit, from one sort: the middle
    value, or the two middle ones added and halved in the array's type, as numpy's median does (its
    partition costs more than a sort on rows this short); NaN where a row holds a NaN."""
    k = x.shape[-1]
    s = np.sort(x, axis=-1)  # NaNs last
    med = s[..., k // 2] if k % 2 else (s[..., k // 2 - 1] + s[..., k // 2]) / 2
    return np.where(np.isnan(s[..., -1]), s[..., -1], med)


def _nan_to_num(x: np.ndarray, nan: float) -> np.ndarray:
    """``np.nan_to_num(x, nan=nan)`` of a float array (infinities to the largest finite values),
    the same numbers in three array operations instead of numpy's general ones."""
    big = np.finfo(x.dtype).max
    return np.clip(np.where(np.isnan(x), nan, x), -big, big)


def edge_points(g: UnitImage, centres: np.ndarray, A: np.ndarray, n_rays: int = N_RAYS,
                half_width: float = 2.5, step: float = 0.25, area_half_width: float | None = AREA_HALF_WIDTH):
    """Sub-pixel edge points of dark ellipses on rays through their centres.

    Parameters
    ----------
    g : UnitImage, the normalised grey image
    centres : (n, 2) approximate centres (pixels)
    A : (n, 2, 2) maps the unit circle onto the approximate ellipse: ``x = c + A @ (cos t, sin t)``
    half_width : pixels searched either side of the approximate edge along each ray
    area_half_width : pixels, or None
        With a value, each edge point is then moved to where a sharp step with the same dark area
        would be: the integral of the normalised profile over +- ``area_half_width`` about the
        level crossing (bicubic samples every 1/8 pixel).  It uses every sample across the
        blurred edge, not the two beside the crossing, so it averages the pixel noise: centre
        errors 0.0078 px RMS instead of 0.0085 on ``bench_measure``'s images (1.5 px: 0.0070, but
        more sensitive to light that changes across a circle -- 0.0108 instead of 0.0104 on
        ``bench_detect``'s vignetted, unevenly lit views, where 1.0 px gives 0.0103).

    Returns
    -------
    pts : (n, K, 2) edge points (pixels), where the profile crosses the mid level between the
        circle's dark level and the board's bright level (linear interpolation between bicubic
        samples ``step`` pixels apart), refined by area (``area_half_width``)
    ok : (n, K) bool, whether the ray gave an edge point
    levels : (n, 2) dark and bright levels
    """
    n = centres.shape[0]
    m = n * n_rays
    t = np.arange(n_rays) * (2 * np.pi / n_rays)
    unit = np.stack([np.cos(t), np.sin(t)], 0)  # (2, K)
    dirs = np.matmul(A, unit).transpose(0, 2, 1)  # (n, K, 2) centre -> approximate edge
    rad = np.hypot(dirs[..., 0], dirs[..., 1])  # (n, K) pixels
    u = np.ascontiguousarray((dirs / rad[..., None]).reshape(m, 2).T)  # (2, n K): x and y of each ray
    c = np.repeat(centres.T, n_rays, axis=1)  # (2, n K)
    rad = rad.reshape(m)
    offs = np.arange(-half_width, half_width + 1e-9, step)  # (S,)
    S = offs.size
    dist = np.maximum(rad + offs[:, None], 0.15 * rad)  # (S, n K) distance from centre
    # every sample of the refinement lies within the longest ray's reach of a centre: its edge
    # search, then +- area_half_width about a point of it (+ 1 px: float32 rounding of positions)
    bounds = None
    if m:
        reach = float(np.max(rad)) + half_width + (area_half_width or 0.0) + 1.0
        bounds = (*(centres.min(axis=0) - reach), *(centres.max(axis=0) + reach))
    prof = _ray_samples(g, c, u, dist, bounds)  # (S, n K)
    inner = g.remap(centres[:, None, 0] + 0.35 * dirs[..., 0], centres[:, None, 1] + 0.35 * dirs[..., 1], bounds,
                    shift_maps=True)  # (n, K)
    dark = _median_rows(inner)
    bright = _median_rows(prof.max(axis=0).reshape(n, n_rays))
    level = (0.5 * (dark + bright)).astype(np.float32)
    lev = np.repeat(level, n_rays)
    above = prof >= lev
    first = np.argmax(above, axis=0)  # first sample at or above the level
    ray = np.arange(m)
    ok = above[first, ray] & (first > 0) & (first < S - 1)
    ok &= np.repeat((bright - dark) > 0.15, n_rays)
    i1 = np.clip(first, 1, S - 1)
    p0 = prof[i1 - 1, ray].astype(np.float64)
    p1 = prof[i1, ray].astype(np.float64)
    d0, d1 = dist[i1 - 1, ray], dist[i1, ray]
    with np.errstate(invalid="ignore", divide="ignore"):
        f = (lev - p0) / (p1 - p0)
    f = np.clip(_nan_to_num(f, 0.5), 0, 1)
    de = d0 + f * (d1 - d0)
    if area_half_width is not None:
        de = _area_edges(g, c, u, de, np.repeat(dark, n_rays), np.repeat(bright, n_rays), float(area_half_width),
                         bounds)
    # (n, K, 2), stored as (n, 2, K): the layout whose sums fit_conics has always been given
    edge = np.stack([(c[i] + u[i] * de).reshape(n, n_rays) for i in (0, 1)], 1).transpose(0, 2, 1)
    return edge, ok.reshape(n, n_rays), np.stack([dark, bright], -1).astype(np.float64)


def _column_sums(p: np.ndarray) -> np.ndarray:
    """Sums over the first axis of ``p`` (n, m) float64, added in the order numpy's ``sum`` adds a
    contiguous row of n values (pairwise: eight running sums combined as a tree, then the rest),
    so each ray's sum is what summing its samples alone gives, bit for bit, without a transposed copy.
    """
    n = p.shape[0]
    if n < 8 or n > 128:  # numpy sums these as one plain loop or in blocks of 128: its own sum, row by row
        return np.sum(np.ascontiguousarray(p.T), axis=-1)
    k = n - n % 8
    r = p[:8].copy()
    for i in range(8, k, 8):
        r += p[i:i + 8]
    r = r[0::2] + r[1::2]  # ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    r = r[0::2] + r[1::2]
    out = r[0] + r[1]
    for i in range(k, n):
        out += p[i]
    return out


def _area_edges(g: UnitImage, c: np.ndarray, u: np.ndarray, de: np.ndarray, dark: np.ndarray,
                bright: np.ndarray, w: float, bounds=None) -> np.ndarray:
    """Edge distances (m,) along rays from ``c`` in directions ``u`` (2, m): where a sharp
    dark-to-bright step would leave the same dark area in ``de +- w`` as the profile normalised by
    the ray's ``dark`` and ``bright`` levels (m,).  ``bounds``: as :func:`_ray_samples`."""
    offs = np.linspace(-w, w, int(round(16 * w)) + 1)  # 1/8 pixel
    dist = np.maximum(de + offs[:, None], 0.0)  # (S, m); clamped only where de <= w (not used)
    prof = _ray_samples(g, c, u, dist, bounds).astype(np.float64)
    prof -= dark
    prof /= np.maximum(bright - dark, 1e-6)
    p = np.clip(prof, 0.0, 1.0, out=prof)
    h = offs[1] - offs[0]
    ends = 2.0 - p[0] - p[-1]
    np.subtract(1.0, p, out=p)  # dark fraction
    dark_len = h * (_column_sums(p) - 0.5 * ends)  # trapezoid rule
    return np.where(de > w, de - w + dark_len, de)  # tiny circles: the window would cross the centre


def fit_conics(pts: np.ndarray, w: np.ndarray):
    """Weighted algebraic conic fits, one per row: ``pts`` (n, K, 2), weights ``w`` (n, K).

    Returns ``(centre (n, 2), A (n, 2, 2), conic (n, 6), ok (n,))`` where the ellipse is
    ``centre + A @ (cos t, sin t)``; ``ok`` is False where the fit is not an ellipse.
    """
    wsum = np.maximum(w.sum(1), 1e-12)
    m = (pts * w[..., None]).sum(1) / wsum[:, None]
    d = pts - m[:, None, :]
    s = np.sqrt(np.maximum(((d**2).sum(-1) * w).sum(1) / wsum, 1e-12))
    x = d[..., 0] / s[:, None]
    y = d[..., 1] / s[:, None]
    D = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], -1)  # (n, K, 6)
    S = np.matmul((D * w[..., None]).transpose(0, 2, 1), D)
    evals, evecs = np.linalg.eigh(S)
    c = evecs[..., :, 0]  # smallest eigenvalue
    a, b, cc, dd, e, f = (c[:, i] for i in range(6))
    det = 4 * a * cc - b * b
    ok = det > 1e-12 * (a * a + cc * cc + b * b)
    det_s = np.where(ok, det, 1.0)
    x0 = (b * e - 2 * cc * dd) / det_s
    y0 = (b * dd - 2 * a * e) / det_s
    # value of the conic at the centre; ellipse: Q(p - p0) = -F0 with Q = [[a, b/2], [b/2, c]]
    F0 = a * x0 * x0 + b * x0 * y0 + cc * y0 * y0 + dd * x0 + e * y0 + f
    Q = np.stack([np.stack([a, b / 2], -1), np.stack([b / 2, cc], -1)], -2)
    with np.errstate(invalid="ignore", divide="ignore"):
        Qn = Q / (-F0)[:, None, None]
    # positive definite?
    tr = Qn[:, 0, 0] + Qn[:, 1, 1]
    dt = Qn[:, 0, 0] * Qn[:, 1, 1] - Qn[:, 0, 1] ** 2
    ok &= np.isfinite(tr) & (tr > 0) & (dt > 0)
    Qn = np.where(ok[:, None, None], Qn, np.eye(2))
    # x^T Qn x = 1  ->  x = Qn^(-1/2) u
    A = sqrtm_2x2(inv_2x2(Qn)) * s[:, None, None]
    centre = m + np.stack([x0, y0], -1) * s[:, None]
    conic = c
    return centre, A, conic, ok


def ellipse_residuals(pts: np.ndarray, centre: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Approximate geometric distance (pixels) of points (n, K, 2) from ellipses ``centre + A u``."""
    Ai = inv_2x2(A)
    d = pts - centre[:, None, :]
    zx = Ai[:, None, 0, 0] * d[..., 0] + Ai[:, None, 0, 1] * d[..., 1]
    zy = Ai[:, None, 1, 0] * d[..., 0] + Ai[:, None, 1, 1] * d[..., 1]
    rz = np.hypot(zx, zy)
    ux, uy = zx / np.maximum(rz, 1e-12), zy / np.maximum(rz, 1e-12)
    # radial distance in the normalised frame, scaled back by the local radius
    back = np.hypot(A[:, None, 0, 0] * ux + A[:, None, 0, 1] * uy, A[:, None, 1, 0] * ux + A[:, None, 1, 1] * uy)
    return (rz - 1.0) * back


def ellipse_params(centre: np.ndarray, A: np.ndarray) -> np.ndarray:
    """(n, 5) ellipses (cx, cy, a, b, angle_deg) from ``centre`` and ``A`` (major axis angle)."""
    M = np.einsum("nij,nkj->nik", A, A)
    a_, b_, d_ = M[:, 0, 0], M[:, 0, 1], M[:, 1, 1]
    tr, det = a_ + d_, a_ * d_ - b_ * b_
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0))
    l1, l2 = tr / 2 + disc, np.maximum(tr / 2 - disc, 0)
    ang = 0.5 * np.degrees(np.arctan2(2 * b_, a_ - d_))
    return np.stack([centre[:, 0], centre[:, 1], np.sqrt(l1), np.sqrt(l2), ang], -1)


def _inliers(ok: np.ndarray, res: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weights (n, K) of the rays kept: valid and within 5 mean absolute residuals (under weights
    ``w``, at least 0.15 px) of their ellipse."""
    r_abs = np.abs(_nan_to_num(res, 0.0))
    mad = (r_abs * w).sum(1) / np.maximum(w.sum(1), 1)  # mean absolute residual
    thr = np.maximum(5.0 * mad, 0.15)
    return (ok & (np.abs(_nan_to_num(res, 1e9)) < thr[:, None])).astype(np.float64)


def refine_ellipses(g: UnitImage, centres: np.ndarray, A: np.ndarray, iterations: int = 1):
    """Sub-pixel ellipses fitted to edge points, with outlier rays dropped.

    Each iteration samples edge points about the current ellipses, fits conics, then twice drops
    the outlier rays (:func:`_inliers`) and fits again.  Fits are per circle, so after a
    reweighting only the circles whose weights changed are fitted again (most keep all rays).

    Returns ``(centre (n, 2), A (n, 2, 2), edge points (n, K, 2), weights (n, K), rms (n,),
    levels (n, 2), ok (n,))``; ``levels`` are the dark and bright grey levels of each circle.
    """
    c, Ac = centres.astype(np.float64), A.astype(np.float64)
    ok_all = np.ones(c.shape[0], bool)
    pts = w = levels = res = None
    for it in range(iterations):
        pts, ok, levels = edge_points(g, c, Ac, half_width=2.5 if it == 0 else 2.0)
        w = ok.astype(np.float64)
        cn, An, _, okf = fit_conics(pts, w)
        res = ellipse_residuals(pts, cn, An)
        for _ in range(2):
            w_new = _inliers(ok, res, w)
            ch = np.flatnonzero(np.any(w_new != w, axis=1))
            w = w_new
            if ch.size:
                cn[ch], An[ch], _, okf[ch] = fit_conics(pts[ch], w[ch])
                res[ch] = ellipse_residuals(pts[ch], cn[ch], An[ch])
        good = okf & (w.sum(1) >= 0.6 * w.shape[1])
        ok_all &= good
        bad = np.flatnonzero(~good)
        if bad.size:  # these keep the ellipse they came with
            res[bad] = ellipse_residuals(pts[bad], c[bad], Ac[bad])
        c = np.where(good[:, None], cn, c)
        Ac = np.where(good[:, None, None], An, Ac)
    rms = np.sqrt((res**2 * w).sum(1) / np.maximum(w.sum(1), 1))
    return c, Ac, pts, w, rms, levels, ok_all
