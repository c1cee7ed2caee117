"""The one image sampler of the package.

Pixel positions ``q = (u, v)`` follow the package convention (the centre of the top-left pixel is
(0, 0), see :mod:`stereo_fisheye`), so the sample at integer ``q`` is that pixel's value.
``bicubic`` is OpenCV's (``cv2.remap``, Keys' kernel with a = -0.75); ``bilinear`` uses exact
float weights (no fixed-point rounding), for sub-pixel work on smooth images.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

METHODS = ("bilinear", "bicubic")
_MAP_ROWS = 30000  # cv2.remap maps must be below 32767 on a side
_MAP_COLS = 4096


def _remap_points(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """``cv2.remap`` (bicubic, border replicated) of float32 maps of any number of rows."""
    import cv2

    if mx.shape[0] <= _MAP_ROWS:
        return cv2.remap(img, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    return np.concatenate([cv2.remap(img, mx[i:i + _MAP_ROWS], my[i:i + _MAP_ROWS], cv2.INTER_CUBIC,
                                     borderMode=cv2.BORDER_REPLICATE) for i in range(0, mx.shape[0], _MAP_ROWS)])


def remap_bicubic(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bicubic samples at the positions of two float32 maps (border replicated): profiles, patches."""
    return _remap_points(img, np.ascontiguousarray(mx, np.float32), np.ascontiguousarray(my, np.float32))


def sample(img: np.ndarray, q: np.ndarray, method: str = "bicubic", *, replicate: bool = False,
           margin: float = 0.0, fill: float | None = None) -> np.ndarray:
    """Values of ``img`` (H, W) or (H, W, C) at float pixel positions ``q`` (..., 2).

    Parameters
    ----------
    method : "bicubic" or "bilinear"
    replicate : bool
        Replicate the border for positions outside the image (no masking).  Otherwise positions
        outside ``[margin, w - 1 - margin] x [margin, h - 1 - margin]`` (and non-finite ones) get
        ``fill``: NaN by default for float results, 0 for integer images.
    Returns
    -------
    (..., [C]) array: bicubic in the image's float type (float32 for integer images), bilinear in
    the image's dtype (integers rounded and clipped).
    """
    if method not in METHODS:
        raise InputError(f"interpolation must be one of {METHODS}, got {method!r}")
    q = np.asarray(q, dtype=np.float64)
    h, w = img.shape[:2]
    x, y = q[..., 0], q[..., 1]
    fx, fy = np.isfinite(x), np.isfinite(y)
    with np.errstate(invalid="ignore"):
        inside = fx & fy & (x >= margin) & (x <= w - 1 - margin) & (y >= margin) & (y <= h - 1 - margin)
    if method == "bilinear":
        return _bilinear(img, x, y, inside | replicate, fill, replicate)
    shp = q.shape[:-1]
    n = x.size
    rows = max(-(-n // _MAP_COLS), 1)
    # the positions as two float32 maps of _MAP_COLS columns (non-finite ones far outside)
    mx = np.zeros(rows * _MAP_COLS, np.float32)
    my = np.zeros(rows * _MAP_COLS, np.float32)
    mx[:n] = np.where(fx, x, -100.0).ravel()
    my[:n] = np.where(fy, y, -100.0).ravel()
    src = img if img.dtype in (np.float32, np.float64) else img.astype(np.float32)
    out = _remap_points(src, mx.reshape(rows, _MAP_COLS), my.reshape(rows, _MAP_COLS))
    out = out.reshape((-1,) + img.shape[2:])[:n].reshape(shp + img.shape[2:])
    if not replicate:
        out[~inside] = np.nan if fill is None else fill
    return out


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, ok: np.ndarray, fill: float | None,
              replicate: bool) -> np.ndarray:
    h, w = img.shape[:2]
    xs = np.clip(np.where(np.isfinite(x), x, 0.0), 0, w - 1) if replicate else np.where(ok, x, 0.0)
    ys = np.clip(np.where(np.isfinite(y), y, 0.0), 0, h - 1) if replicate else np.where(ok, y, 0.0)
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
