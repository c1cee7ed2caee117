"""Resampling maps between a source camera and an output camera, and the two ways to use them.

* :func:`build_map` -- the inverse map of indirect correction (Zhao §4.5.2): for every output pixel
  the source pixel that sees the same ray.  Rays come from the output camera's ``unproject`` and go
  through the source camera's ``project`` (:class:`~stereo_fisheye.CameraModel`), so no projection
  formula is written here.
* :func:`remap` -- resample an image through a map (OpenCV ``cv2.remap``, bicubic by default).
* :func:`splat` -- direct correction (Zhao §4.5.1): every source pixel is carried forward to the
  output image and splatted there; the holes this leaves are filled by push-pull interpolation.

Fast map building
-----------------
The map is smooth wherever it is valid, so :func:`build_map` evaluates it exactly on a node grid
every ``step`` pixels (and one node beyond each edge) and fills the pixels in between by
separable 4-point (cubic Lagrange) interpolation, whose error is O(step^4).  The result is then
*checked*: the map is evaluated exactly at the centre pixel of every cell (where the interpolation
error of a cell is largest) and every cell whose error there exceeds ``tol`` (default 1e-3 px) is
evaluated exactly, as is every pixel whose 4x4 node support touches an invalid node (the edge of
the field of view, the edge of the source image).  ``exact=True`` evaluates every pixel.  The
checked error bound is reported in ``MapInfo.max_check_error``.  (For scale: ``cv2.remap`` itself
rounds every coordinate to 1/32 px.)

Invalid output pixels -- whose ray is outside the source camera's valid range or whose source pixel
lies outside the source image -- are NaN in the maps, with a boolean mask beside them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ..camera import CameraModel
from ..errors import InputError

INTERPOLATIONS = ("nearest", "bilinear", "bicubic", "lanczos")


DEFAULT_STEP = 16


DEFAULT_TOL = 1e-3  # px


_CHUNK = 65536


MAX_EXACT_FRACTION = 0.05  # refine the node grid while more pixels than this need exact evaluation


_OUTSIDE = -16.0  # where cv2.remap is sent for invalid pixels (then masked); never returned


@dataclass
class MapInfo:
    """How a map was built."""

    step: int  # node spacing (px); 1 = every pixel exact
    tol: float  # error tolerance of the interpolated pixels (px)
    max_check_error: float  # largest error found at the check pixels before their cells were made exact (px)
    exact_fraction: float  # fraction of output pixels evaluated exactly
    valid_fraction: float  # fraction of output pixels with a valid source pixel


def check_interpolation(interpolation: str) -> int:
    """The OpenCV flag of an interpolation name; :class:`InputError` for an unknown name."""
    import cv2

    flags = {"nearest": cv2.INTER_NEAREST, "bilinear": cv2.INTER_LINEAR, "bicubic": cv2.INTER_CUBIC,
             "lanczos": cv2.INTER_LANCZOS4}
    if interpolation not in flags:
        raise InputError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    return flags[interpolation]


def _exact(pix: np.ndarray, out_cam: CameraModel, R_src_out: np.ndarray, src_cam: CameraModel) -> np.ndarray:
    """Source pixels (N, 2) of output pixels (N, 2), exactly; NaN where there is none."""
    out = np.empty_like(pix)
    for i in range(0, len(pix), _CHUNK):
        rays = out_cam.unproject(pix[i : i + _CHUNK], nan_ok=True)
        out[i : i + _CHUNK] = src_cam.project(rays @ R_src_out.T, nan_ok=True)
    return out


def _lagrange_weights(t: np.ndarray) -> np.ndarray:
    """(len(t), 4) weights of the nodes at -1, 0, 1, 2 for positions t in [0, 1) (cubic Lagrange)."""
    t = np.asarray(t, float)
    return np.stack([
        -t * (t - 1) * (t - 2) / 6, (t + 1) * (t - 1) * (t - 2) / 2,
        -(t + 1) * t * (t - 2) / 2, (t + 1) * t * (t - 1) / 6,
    ], axis=-1)


def _upsample(T: np.ndarray, s: int, w: int, h: int) -> np.ndarray:
    """Pixels (h, w) from nodes T (Nv, Nu) at ((j - 1) s) by separable 4-point interpolation.

    A NaN node makes NaN exactly the pixels whose 4x4 support holds it.
    """
    W = _lagrange_weights(np.arange(s) / s)  # (s, 4)
    nu = T.shape[1]
    # along v on the small node grid, then along u on the full rows (no large transposes)
    tmp = sliding_window_view(T, 4, axis=0) @ W.T  # (Ncv, Nu, s)
    tmp = np.ascontiguousarray(tmp.transpose(0, 2, 1)).reshape(-1, nu)[:h]  # (h, Nu)
    out = (sliding_window_view(tmp, 4, axis=1) @ W.T).reshape(h, -1)  # (h, Ncu * s)
    return out[:, :w]


def _in_image(mx: np.ndarray, my: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    with np.errstate(invalid="ignore"):
        return (mx >= -0.5) & (mx <= w - 0.5) & (my >= -0.5) & (my <= h - 0.5)


def _interpolated(out_cam, src_cam, R, s: int, tol: float):
    """Map interpolated from nodes every s px, the pixels to evaluate exactly, the check error."""
    w, h = out_cam.image_size
    ncu, ncv = -(-w // s), -(-h // s)
    nu_pos = (np.arange(ncu + 3) - 1) * float(s)
    nv_pos = (np.arange(ncv + 3) - 1) * float(s)
    NU, NV = np.meshgrid(nu_pos, nv_pos)
    nodes = _exact(np.stack([NU.ravel(), NV.ravel()], -1), out_cam, R, src_cam)
    mx = _upsample(nodes[:, 0].reshape(NU.shape), s, w, h)
    my = _upsample(nodes[:, 1].reshape(NU.shape), s, w, h)
    # check: the centre pixel of every cell (clipped into the image for the last partial cells)
    cu = np.minimum(np.arange(ncu) * s + s // 2, w - 1)
    cv = np.minimum(np.arange(ncv) * s + s // 2, h - 1)
    CU, CV = np.meshgrid(cu, cv)
    qc = _exact(np.stack([CU.ravel(), CV.ravel()], -1).astype(float), out_cam, R, src_cam)
    ix, iy = mx[CV, CU].ravel(), my[CV, CU].ravel()
    with np.errstate(invalid="ignore"):
        err = np.maximum(np.abs(ix - qc[:, 0]), np.abs(iy - qc[:, 1]))
    both = np.isfinite(err)
    max_err = float(err[both].max()) if both.any() else 0.0
    # cells to evaluate exactly: error above tol / 2, or an interpolated value where the exact map is
    # invalid (pixels interpolated to NaN are evaluated exactly anyway)
    bad_cell = (both & (err > tol / 2)) | (np.isfinite(ix) & ~np.isfinite(qc[:, 0]))
    # cells whose whole 4x4 node support is invalid are invalid (no valid island fits between nodes)
    nan_nodes = ~np.isfinite(nodes[:, 0].reshape(NU.shape))
    dead_cell = sliding_window_view(nan_nodes, (4, 4)).all(axis=(-1, -2)) & ~bad_cell.reshape(ncv, ncu)
    err_fraction = float(bad_cell.sum()) * s * s / (w * h)  # (edge cells counted whole)
    redo = np.isnan(mx)  # x and y are NaN together (one node holds both)
    if dead_cell.any():
        dead = np.zeros((ncv * s, ncu * s), dtype=bool)
        dead.reshape(ncv, s, ncu, s)[...] |= dead_cell.reshape(ncv, 1, ncu, 1)
        redo &= ~dead[:h, :w]
    if bad_cell.any():
        cells = np.zeros((ncv * s, ncu * s), dtype=bool)
        cells.reshape(ncv, s, ncu, s)[...] |= bad_cell.reshape(ncv, 1, ncu, 1)
        redo |= cells[:h, :w]
    return mx, my, redo, max_err, err_fraction


def build_map(
    out_cam: CameraModel,
    src_cam: CameraModel,
    R_src_out: np.ndarray | None = None,
    *,
    step: int = DEFAULT_STEP,
    tol: float = DEFAULT_TOL,
    exact: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, MapInfo]:
    """The inverse map from ``out_cam``'s pixels to ``src_cam``'s pixels.

    Parameters
    ----------
    out_cam : CameraModel
        The output (corrected / rectified) camera; its ``image_size`` is the map's size.
    src_cam : CameraModel
        The source (fisheye) camera.
    R_src_out : (3, 3), optional
        Rotation taking output-frame rays to the source camera frame (identity by default).
    step : int
        Node spacing in pixels of the interpolated map (even, >= 2); ignored with ``exact``.
    tol : float
        Largest accepted interpolation error in pixels; cells above it are evaluated exactly.
    exact : bool
        Evaluate every pixel exactly.

    Returns
    -------
    map_x, map_y : (H, W) float32
        Source pixel coordinates (the pixel-centre convention); NaN where invalid.
    valid : (H, W) bool
    info : MapInfo
    """
    R = np.eye(3) if R_src_out is None else np.asarray(R_src_out, float)
    w, h = out_cam.image_size
    if exact or step <= 1 or min(w, h) < 4 * step:
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
        q = _exact(np.stack([uu.ravel(), vv.ravel()], -1), out_cam, R, src_cam)
        mx, my = q[:, 0].reshape(h, w), q[:, 1].reshape(h, w)
        valid = np.isfinite(mx) & np.isfinite(my) & _in_image(mx, my, src_cam.image_size)
        mx[~valid] = np.nan
        my[~valid] = np.nan
        info = MapInfo(1, 0.0, 0.0, 1.0, float(valid.mean()))
        return mx.astype(np.float32), my.astype(np.float32), valid, info
    s = int(step)
    if s % 2:
        raise InputError(f"step must be even, got {step}")
    # finer node grids while more than MAX_EXACT_FRACTION of the pixels would need exact evaluation
    while True:
        mx, my, redo, max_err, err_fraction = _interpolated(out_cam, src_cam, R, s, tol)
        if s <= 4 or err_fraction <= MAX_EXACT_FRACTION:
            break
        s //= 2
    n_redo = int(redo.sum())
    if n_redo:
        rv, ru = np.nonzero(redo)
        q = _exact(np.stack([ru, rv], -1).astype(float), out_cam, R, src_cam)
        mx[rv, ru] = q[:, 0]
        my[rv, ru] = q[:, 1]
    mx = mx.astype(np.float32)
    my = my.astype(np.float32)
    valid = _in_image(mx, my, src_cam.image_size)  # False for NaN
    n_valid = int(np.count_nonzero(valid))
    if n_valid < valid.size:
        mx[~valid] = np.nan
        my[~valid] = np.nan
    info = MapInfo(s, float(tol), max_err, n_redo / (w * h), n_valid / valid.size)
    return mx, my, valid, info


def opencv_maps(map_x: np.ndarray, map_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Finite float32 maps for ``cv2.remap``: invalid (NaN) pixels are sent outside the image.

    (OpenCV's handling of NaN coordinates is platform dependent, so they never reach it.)
    """
    ok = np.isfinite(map_x) & np.isfinite(map_y)
    cx = np.where(ok, map_x, _OUTSIDE).astype(np.float32)
    cy = np.where(ok, map_y, _OUTSIDE).astype(np.float32)
    return cx, cy


def check_image(image, size: tuple[int, int], what: str = "image") -> np.ndarray:
    """Validate an image for resampling: (H, W) or (H, W, C<=4) numeric, matching ``size``."""
    if not isinstance(image, np.ndarray):
        raise InputError(f"{what}: expected a NumPy image array, got {type(image).__name__}")
    if image.ndim not in (2, 3) or (image.ndim == 3 and not 1 <= image.shape[2] <= 4):
        raise InputError(f"{what}: expected shape (H, W) or (H, W, C) with C <= 4, got {image.shape}")
    if image.dtype == bool or not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
        raise InputError(f"{what}: expected an integer or float image, got dtype {image.dtype}")
    if image.dtype not in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
        raise InputError(f"{what}: dtype {image.dtype} is not supported (uint8, uint16, int16, float32, float64)")
    w, h = size
    if image.shape[:2] != (h, w):
        raise InputError(
            f"{what}: image is {image.shape[1]}x{image.shape[0]} but its camera's image_size is {w}x{h}; "
            "use the camera (rig) calibrated for these images"
        )
    return image


def remap(image: np.ndarray, cv_map_x: np.ndarray, cv_map_y: np.ndarray, valid: np.ndarray,
          interpolation: str = "bicubic") -> np.ndarray:
    """Resample ``image`` through prepared maps (:func:`opencv_maps`) with ``cv2.remap``.

    The source image's edge is extended by replication (so a valid pixel next to the edge does not
    fade to black); invalid output pixels are then set to 0 for integer images, NaN for float images.
    """
    import cv2

    flag = check_interpolation(interpolation)
    out = cv2.remap(image, cv_map_x, cv_map_y, flag, borderMode=cv2.BORDER_REPLICATE)
    if out.ndim == 2 and image.ndim == 3:
        out = out[..., None]
    if not valid.all():
        fill = np.nan if np.issubdtype(out.dtype, np.floating) else 0
        np.copyto(out, out.dtype.type(fill), where=~valid if out.ndim == 2 else ~valid[..., None])
    return out


def splat(
    image: np.ndarray,
    src_cam: CameraModel,
    out_cam: CameraModel,
    R_out_src: np.ndarray | None = None,
    domain: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Direct correction: carry every source pixel forward and splat it (bilinear weights).

    Each source pixel is unprojected by ``src_cam``, rotated by ``R_out_src`` and projected by
    ``out_cam``; its value is spread over the four output pixels around where it lands.  Output
    pixels of ``domain`` (default: every pixel) that no source pixel reached are holes; they are
    filled by push-pull interpolation (averages over ever coarser blocks, pulled back down).

    Returns
    -------
    out : (H, W[, C]) float64
        NaN outside ``domain``.
    filled : (H, W) bool
        The holes that were filled.
    hole_fraction : float
        Holes as a fraction of the domain.
    """
    R = np.eye(3) if R_out_src is None else np.asarray(R_out_src, float)
    hs, ws = image.shape[:2]
    w, h = out_cam.image_size
    img = image.reshape(hs, ws, -1).astype(np.float64)
    nc = img.shape[2]
    vv, uu = np.mgrid[0:hs, 0:ws].astype(np.float64)
    pix = np.stack([uu.ravel(), vv.ravel()], -1)
    acc = np.zeros((nc, h * w))
    wsum = np.zeros(h * w)
    for i in range(0, len(pix), _CHUNK):
        rays = src_cam.unproject(pix[i : i + _CHUNK], nan_ok=True)
        q = out_cam.project(rays @ R.T, nan_ok=True)
        vals = img.reshape(-1, nc)[i : i + _CHUNK]
        ok = np.all(np.isfinite(q), axis=1)
        q, vals = q[ok], vals[ok]
        u0 = np.floor(q[:, 0])
        v0 = np.floor(q[:, 1])
        fu, fv = q[:, 0] - u0, q[:, 1] - v0
        u0 = u0.astype(np.int64)
        v0 = v0.astype(np.int64)
        for du, dv, wt in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
            uu_, vv_ = u0 + du, v0 + dv
            inside = (uu_ >= 0) & (uu_ < w) & (vv_ >= 0) & (vv_ < h)
            idx = vv_[inside] * w + uu_[inside]
            wi = wt[inside]
            wsum += np.bincount(idx, wi, minlength=h * w)
            for c in range(nc):
                acc[c] += np.bincount(idx, wi * vals[inside, c], minlength=h * w)
    wsum = wsum.reshape(h, w)
    acc = acc.reshape(nc, h, w)
    dom = np.ones((h, w), bool) if domain is None else np.asarray(domain, bool)
    holes = dom & (wsum <= 1e-9)
    out = _push_pull(acc, wsum)
    out = np.moveaxis(out, 0, -1)
    out[~dom] = np.nan
    n_dom = max(int(dom.sum()), 1)
    if image.ndim == 2:
        out = out[..., 0]
    return out, holes, float(holes.sum()) / n_dom


def _push_pull(acc: np.ndarray, wsum: np.ndarray, min_size: int = 2) -> np.ndarray:
    """Fill where ``wsum == 0`` from weighted block averages of coarser levels (acc: (C, H, W))."""
    nc, h, w = acc.shape
    levels = [(acc, wsum)]
    a, ws = acc, wsum
    while min(a.shape[1:]) > min_size and (ws <= 1e-9).any():
        hh, ww = a.shape[1] + a.shape[1] % 2, a.shape[2] + a.shape[2] % 2
        a2 = np.zeros((nc, hh, ww))
        w2 = np.zeros((hh, ww))
        a2[:, : a.shape[1], : a.shape[2]] = a
        w2[: ws.shape[0], : ws.shape[1]] = ws
        a = a2.reshape(nc, hh // 2, 2, ww // 2, 2).sum(axis=(2, 4))
        ws = w2.reshape(hh // 2, 2, ww // 2, 2).sum(axis=(1, 3))
        levels.append((a, ws))
    # pull: from the coarsest level down, holes take the (nearest) value of the level above
    a, ws = levels[-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        val = np.where(ws > 1e-9, a / np.where(ws > 1e-9, ws, 1.0), np.nan)
    if np.isnan(val).any():  # nothing at all reached some coarse block: fill with the mean
        mean = np.nansum(a, axis=(1, 2)) / max(float(ws.sum()), 1e-300)
        val = np.where(np.isnan(val), mean[:, None, None], val)
    for a, ws in reversed(levels[:-1]):
        up = _upsample2(val, ws.shape)
        # blend by the fine weight (saturating at 1): holes take the coarse value
        alpha = np.minimum(ws, 1.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            fine = a / np.where(ws > 1e-9, ws, 1.0)
        val = alpha * fine + (1 - alpha) * up
    return val


def _upsample2(val: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear 2x upsampling of block averages (C, h, w) to (C, *shape) (block centres respected)."""
    import cv2

    hh, ww = 2 * val.shape[1], 2 * val.shape[2]
    up = np.stack([cv2.resize(c, (ww, hh), interpolation=cv2.INTER_LINEAR) for c in val])
    return up[:, : shape[0], : shape[1]]
