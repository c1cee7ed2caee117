"""Image correction and stereo rectification (Zhao §4.5; METHODS.md §4).

Three public operations:

* :func:`correct_image` -- resample one fisheye image to a perspective (central-projection) or a
  latitude-longitude view, by the indirect method (inverse map + interpolation, §4.5.2, default)
  or the direct method (forward splatting + hole filling, §4.5.1).
* :func:`rectify_rig` -- rotate both cameras of a rig to a common frame whose x axis is the
  baseline and resample both images to one output camera, so that matching points lie on the same
  image row: a perspective view (rows are epipolar lines; under 180 degrees) or a lat-lon view
  (every row an epipolar plane; the whole field of both lenses, beyond 90 degrees too).
* :func:`collinearity` -- the paper's accuracy check: the straightness of grid rows (and columns)
  after correction to the central projection.

Frames and conventions
----------------------
``R_rect[side]`` takes camera coordinates to that side's rectified frame:
``X_rect_left = R_rect['left'] @ X_left``, ``X_rect_right = R_rect['right'] @ X_right``.  The two
rectified frames have the same orientation and ``X_rect_right = X_rect_left - (B, 0, 0)`` with
``B`` the baseline (m).  Rectified frame: x along the baseline (left to right), z the mean of the
two optical axes made perpendicular to the baseline, y = z cross x (down).  Both sides share one
output camera, so the same 3-D point has the same row in both rectified images and the disparity
is ``u_left - u_right`` (px, positive in front of the rig).

How the output camera is chosen
-------------------------------
*Perspective* (``CameraModel('perspective', [1, f, f, u0, v0])``): ``fov`` is the horizontal field
between the outer pixel edges, ``f = (w / 2) / tan(fov / 2)``, square pixels, principal point at the
image centre.  ``size`` defaults to the size at which the image centre keeps the source's
resolution (``f`` = the source's pixels per radian at its centre; at most 4x the source size).
Every output pixel is then checked: its ray must be inside the valid range of each source camera
and land inside its image.  If the requested ``fov`` cannot be covered that way the call raises
:class:`~stereo_fisheye.InputError` naming the largest ``fov`` that can; the default ``fov``
(100 degrees) is reduced to that largest one instead.  So a perspective output never has an
empty (black or NaN) pixel.  ``fov >= 180`` cannot be represented and raises.

*Lat-lon* (:mod:`stereo_fisheye.rectify_latlon`, a registered lens model, ``(mu, mv, u0, v0)`` in
pixels per radian): latitude (columns) spans the whole field of both lenses -- up to +-90 degrees
when a lens sees the baseline direction; longitude (rows) spans the extent of both fields within
+-60 degrees of latitude, so only thin slivers of a >180-degree field next to the baseline
direction (where stereo has no depth resolution) lie outside the image; rays up to the lens's
edge (92.5 degrees for a 185-degree lens) perpendicular to the baseline are inside.  The field of
a lens is the rays within ``fov / 2`` of its axis (default: its whole valid range) that land inside
its image.  ``size`` defaults to the resolution of the sharper source at its centre.  Pixels
outside a lens's field are invalid in that side's map (``valid[side]``): 0 in integer images,
NaN in float images.

Maps are built by :func:`stereo_fisheye.rectify_maps.build_map` (exact nodes, checked cubic
interpolation between them, error <= 1e-3 px) and applied with ``cv2.remap`` (bicubic by
default) or, batched, with torch/kornia (:mod:`stereo_fisheye.rectify_torch`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from . import rectify_latlon as _latlon
from .camera import CameraModel
from .errors import InputError, ModelError
from .models import as_pixels, as_points
from .rectify_maps import (
    DEFAULT_STEP,
    DEFAULT_TOL,
    MapInfo,
    build_map,
    check_image,
    check_interpolation,
    opencv_maps,
    remap,
    splat,
)
from .rig import StereoRig

KINDS = ("perspective", "latlon")
METHODS = ("indirect", "direct")
SIDES = ("left", "right")
DEFAULT_PERSPECTIVE_FOV = 100.0  # degrees, horizontal
MAX_PERSPECTIVE_FOV = 180.0  # exclusive
LATLON_LON_BAND_DEG = 60.0  # longitude extent is taken from the field within this latitude
MAX_OUTPUT_SCALE = 4  # default output sizes are at most this many times the source size
MAX_OUTPUT_PIXELS = 20000

__all__ = [
    "correct_image", "correction_map", "CorrectionMap", "rectify_rig", "RectifiedRig", "collinearity",
    "Collinearity", "remap_image", "KINDS", "METHODS",
]


# -- validation ------------------------------------------------------------------------------------


def _check_kind(kind) -> str:
    if kind not in KINDS:
        raise InputError(f"kind must be one of {KINDS}, got {kind!r}")
    return kind


def _check_fov(fov, kind: str) -> float | None:
    if fov is None:
        return None
    try:
        f = float(fov)
    except (TypeError, ValueError):
        raise InputError(f"fov must be a number of degrees, got {fov!r}") from None
    if not np.isfinite(f) or f <= 0:
        raise InputError(f"fov must be a positive number of degrees, got {fov!r}")
    if kind == "perspective" and f >= MAX_PERSPECTIVE_FOV:
        raise InputError(
            f"a perspective view cannot hold a {f:g} degree field of view (it must be < 180 degrees); "
            "use kind='latlon' for the full field"
        )
    if f > 360:
        raise InputError(f"fov must be at most 360 degrees, got {f:g}")
    return f


def _check_size(size) -> tuple[int, int] | None:
    if size is None:
        return None
    try:
        w, h = size
        wi, hi = int(w), int(h)
    except (TypeError, ValueError):
        raise InputError(f"size must be (width, height) in pixels, got {size!r}") from None
    if wi != w or hi != h or not (2 <= wi <= MAX_OUTPUT_PIXELS and 2 <= hi <= MAX_OUTPUT_PIXELS):
        raise InputError(f"size must be two integers in 2..{MAX_OUTPUT_PIXELS} (width, height), got {size!r}")
    return wi, hi


def _check_camera(camera, what: str = "camera") -> CameraModel:
    if not isinstance(camera, CameraModel):
        raise InputError(f"{what} must be a CameraModel, got {type(camera).__name__}")
    return camera


# -- the source camera's centre ---------------------------------------------------------------------


def _centre_focal(camera: CameraModel) -> tuple[float, float]:
    """(fx, fy): pixels per radian at the image centre, through the camera's own projection."""
    try:
        fx, fy = camera.focal_pixels()
        if np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0:
            return float(fx), float(fy)
    except (AttributeError, ModelError):
        pass
    h = 1e-6
    q = camera.project(np.array([[0.0, 0.0, 1.0], [h, 0.0, 1.0], [0.0, h, 1.0]]), nan_ok=True)
    fx, fy = (q[1, 0] - q[0, 0]) / h, (q[2, 1] - q[0, 1]) / h
    if not (np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0):
        raise ModelError(f"cannot find the focal length at the centre of {camera!r}")
    return float(fx), float(fy)


def _centre_pixel(camera: CameraModel) -> np.ndarray:
    q = camera.project(np.array([[0.0, 0.0, 1.0]]), nan_ok=True)[0]
    if not np.all(np.isfinite(q)):
        raise ModelError(f"the optical axis of {camera!r} has no image")
    return q


def _field_camera(camera: CameraModel, fov: float | None) -> CameraModel:
    """The camera limited to rays within fov / 2 of its axis (unchanged when fov is None or wider)."""
    if fov is None or (camera.fov is not None and fov >= camera.fov):
        return camera
    return CameraModel(camera.model, camera.params, camera.image_size, fov=min(fov, 360.0), meta=camera.meta)


# -- perspective output camera ----------------------------------------------------------------------


def _perspective_camera(fov: float, size: tuple[int, int]) -> CameraModel:
    w, h = size
    f = (w / 2) / np.tan(np.radians(fov) / 2)
    return CameraModel("perspective", [1.0, f, f, (w - 1) / 2, (h - 1) / 2], (w, h),
                       meta={"made_by": "stereo_fisheye.rectify", "kind": "perspective", "hfov_deg": fov})


def _border_pixels(size: tuple[int, int]) -> np.ndarray:
    w, h = size
    u = np.arange(w, dtype=float)
    v = np.arange(h, dtype=float)
    return np.concatenate([
        np.stack([u, np.zeros(w)], -1), np.stack([u, np.full(w, h - 1.0)], -1),
        np.stack([np.zeros(h), v], -1), np.stack([np.full(h, w - 1.0), v], -1),
    ])


def _covers(out_cam: CameraModel, sources: Sequence[tuple[CameraModel, np.ndarray]]) -> bool:
    """Do the border pixels of ``out_cam`` land inside every source image? (R: rect -> source)"""
    rays = out_cam.unproject(_border_pixels(out_cam.image_size), nan_ok=True)
    for cam, R_src_out in sources:
        q = cam.project(rays @ R_src_out.T, nan_ok=True)
        w, h = cam.image_size
        with np.errstate(invalid="ignore"):
            ok = np.all(np.isfinite(q), axis=1) & (q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) \
                & (q[:, 1] <= h - 0.5)
        if not ok.all():
            return False
    return True


def _perspective_size(fov: float, focal: float, src_size: tuple[int, int]) -> tuple[int, int]:
    W, H = src_size
    w = int(np.clip(round(2 * focal * np.tan(np.radians(fov) / 2)), 2, MAX_OUTPUT_SCALE * W))
    h = int(np.clip(round(w * H / W), 2, MAX_OUTPUT_SCALE * H))
    return w, h


def _choose_perspective(fov, size, sources, focal: float, src_size) -> tuple[CameraModel, dict]:
    """The perspective output camera covering ``fov`` with no empty pixel (see the module docstring)."""

    def camera_for(fv: float) -> CameraModel:
        return _perspective_camera(fv, size or _perspective_size(fv, focal, src_size))

    requested = fov
    fv = DEFAULT_PERSPECTIVE_FOV if fov is None else fov
    cam = camera_for(fv)
    if _covers(cam, sources):
        return cam, {"fov_deg": fv, "fov_rule": "requested" if requested is not None else "default"}
    lo, hi = 0.0, fv
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if mid > 0 and _covers(camera_for(mid), sources):
            lo = mid
        else:
            hi = mid
    if lo <= 0.5:
        raise InputError("no perspective view of the cameras' common field exists (they do not overlap)")
    best = np.floor(lo * 100) / 100
    if requested is not None:
        raise InputError(
            f"a {requested:g} degree perspective view is not covered by the camera field(s) and images "
            f"(its edge pixels would be empty); the largest that is covered is {best:.2f} degrees: "
            "ask for that, or use kind='latlon'"
        )
    return camera_for(best), {"fov_deg": best, "fov_rule": f"default {DEFAULT_PERSPECTIVE_FOV:g} reduced to the largest covered"}


# -- lat-lon output camera ----------------------------------------------------------------------------


def _latlon_angles(rays_out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lat, lon) of rays in the output frame, through the lat-lon model itself."""
    unit = CameraModel(_latlon.LATLON, [1.0, 1.0, 0.0, 0.0], (2, 2))
    q = unit.project(rays_out, nan_ok=True)
    return q[:, 0], q[:, 1]


def _field_boundary_angles(cam: CameraModel, R_out_src: np.ndarray, n: int = 2048):
    """(lat, lon) of points on the boundary of a camera's field, plus band-edge and pole points."""
    w, h = cam.image_size
    cands = []
    # the rim: rays at theta_max, where they land inside the image
    tm = cam.theta_max
    if tm < np.pi - 1e-9:
        ph = np.linspace(-np.pi, np.pi, n, endpoint=False)
        rim = np.stack([np.sin(tm) * np.cos(ph), np.sin(tm) * np.sin(ph), np.full(n, np.cos(tm))], -1)
        q = cam.project(rim, nan_ok=True)
        with np.errstate(invalid="ignore"):
            ok = np.all(np.isfinite(q), 1) & (q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= h - 0.5)
        cands.append(rim[ok])
    # the image border, where it is inside the valid range
    border = _border_pixels((w, h))
    border = border + np.where(border == 0, -0.5, 0.0) + np.where(border == np.array([w - 1.0, h - 1.0]), 0.5, 0.0)
    rays = cam.unproject(border, nan_ok=True)
    cands.append(rays[np.all(np.isfinite(rays), 1)])
    # band edges and poles (in the output frame), where they are in the field
    lon = np.linspace(-np.pi, np.pi, 4 * n, endpoint=False)
    band = np.radians(LATLON_LON_BAND_DEG)
    extra = []
    for lat in (-band, band):
        extra.append(np.stack([np.full_like(lon, np.sin(lat)), np.cos(lat) * np.sin(lon), np.cos(lat) * np.cos(lon)], -1))
    extra.append(np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]))
    extra_src = np.concatenate(extra) @ R_out_src  # output frame -> camera frame (rows: x @ R_src_out^T)
    q = cam.project(extra_src, nan_ok=True)
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(q), 1) & (q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= h - 0.5)
    cands.append(extra_src[ok])
    pts = np.concatenate(cands) @ R_out_src.T  # camera frame -> output frame
    return _latlon_angles(pts)


def _choose_latlon(size, sources, focal: float) -> tuple[CameraModel, dict]:
    lats, lons, lats_band = [], [], []
    band = np.radians(LATLON_LON_BAND_DEG) + 1e-9
    for cam, R_src_out in sources:
        lat, lon = _field_boundary_angles(cam, R_src_out.T)
        ok = np.isfinite(lat) & np.isfinite(lon)
        lats.append(lat[ok])
        inb = ok & (np.abs(lat) <= band)
        lons.append(lon[inb])
        lats_band.append(lat[inb])
    lat = np.concatenate(lats)
    lon = np.concatenate(lons)
    if lat.size == 0 or lon.size == 0:
        raise InputError("the camera field is empty (no ray lands inside its image)")
    lat0, lat1 = max(lat.min(), -np.pi / 2), min(lat.max(), np.pi / 2)
    lon0, lon1 = max(lon.min(), -np.pi), min(lon.max(), np.pi)
    if size is None:
        mu = mv = focal
        w = int(np.ceil(mu * (lat1 - lat0))) + 1
        h = int(np.ceil(mv * (lon1 - lon0))) + 1
        if w > MAX_OUTPUT_PIXELS or h > MAX_OUTPUT_PIXELS:
            raise InputError(f"the lat-lon view would be {w}x{h} pixels; pass a smaller size")
    else:
        w, h = size
        mu = (w - 1) / max(lat1 - lat0, 1e-9)
        mv = (h - 1) / max(lon1 - lon0, 1e-9)
    cam = CameraModel(_latlon.LATLON, [mu, mv, -mu * lat0, -mv * lon0], (w, h),
                      meta={"made_by": "stereo_fisheye.rectify", "kind": "latlon"})
    info = {
        "lat_range_deg": [float(np.degrees(lat0)), float(np.degrees(lat1))],
        "lon_range_deg": [float(np.degrees(lon0)), float(np.degrees(lon1))],
        "lon_band_deg": LATLON_LON_BAND_DEG,
    }
    return cam, info


# -- single-camera correction ----------------------------------------------------------------------------


@dataclass
class CorrectionMap:
    """The inverse map of one camera's correction: output pixel -> source pixel.

    Attributes
    ----------
    output_camera : CameraModel
        The corrected view (``perspective`` or ``latlon``).
    source_camera : CameraModel
    R_out_src : (3, 3)
        Rotation from the source camera frame to the output frame (identity for a plain correction).
    map_x, map_y : (H, W) float32
        Source pixel of every output pixel; NaN where invalid.
    valid : (H, W) bool
    info : MapInfo and the output-camera choice
    """

    output_camera: CameraModel
    source_camera: CameraModel
    R_out_src: np.ndarray
    map_x: np.ndarray
    map_y: np.ndarray
    valid: np.ndarray
    map_info: MapInfo
    info: dict = field(default_factory=dict)
    _cv: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def cv_maps(self) -> tuple[np.ndarray, np.ndarray]:
        if self._cv is None:
            self._cv = opencv_maps(self.map_x, self.map_y)
        return self._cv

    def remap(self, image: np.ndarray, interpolation: str = "bicubic") -> np.ndarray:
        """The corrected image (invalid pixels: 0 for integer images, NaN for float images)."""
        check_image(image, self.source_camera.image_size)
        cx, cy = self.cv_maps()
        return remap(image, cx, cy, self.valid, interpolation)


def correction_map(
    camera: CameraModel,
    kind: str = "perspective",
    fov: float | None = None,
    size: tuple[int, int] | None = None,
    *,
    exact: bool = False,
    step: int = DEFAULT_STEP,
    tol: float = DEFAULT_TOL,
) -> CorrectionMap:
    """The inverse map of :func:`correct_image` (build once, apply to many images).

    Parameters are those of :func:`correct_image`; ``exact``, ``step`` and ``tol`` control the map
    building (:func:`stereo_fisheye.rectify_maps.build_map`).

    Raises
    ------
    InputError
        Unknown kind, bad size, an unrepresentable fov (>= 180 degrees for perspective) or a
        perspective fov that the camera's field and image do not cover.
    """
    camera = _check_camera(camera)
    kind = _check_kind(kind)
    fov = _check_fov(fov, kind)
    size = _check_size(size)
    fx, fy = _centre_focal(camera)
    eye = np.eye(3)
    if kind == "perspective":
        out, choice = _choose_perspective(fov, size, [(camera, eye)], max(fx, fy), camera.image_size)
        src = camera
    else:
        src = _field_camera(camera, fov)
        out, choice = _choose_latlon(size, [(src, eye)], max(fx, fy))
    mx, my, valid, info = build_map(out, src, eye, step=step, tol=tol, exact=exact)
    if kind == "perspective" and not valid.all():
        raise InputError(
            f"the perspective correction map has {int((~valid).sum())} pixels outside the camera's field; "
            "choose a smaller fov"
        )
    return CorrectionMap(out, src, eye, mx, my, valid, info, choice)


def correct_image(
    image: np.ndarray,
    camera: CameraModel,
    kind: str = "perspective",
    fov: float | None = None,
    size: tuple[int, int] | None = None,
    method: str = "indirect",
    interpolation: str = "bicubic",
) -> tuple[np.ndarray, CameraModel]:
    """Correct a fisheye image to a perspective (central projection) or a lat-lon view.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array, uint8 / uint16 / int16 / float32 / float64
        Taken by ``camera``; its size must be ``camera.image_size``.
    camera : CameraModel
        The (calibrated) source camera.
    kind : {'perspective', 'latlon'}
    fov : float, optional
        Degrees.  Perspective: the horizontal field of the output (< 180; default 100, reduced to
        what the camera covers).  Lat-lon: the part of the lens's field to keep (rays within fov / 2
        of the axis; default the whole field, which may exceed 180).
    size : (width, height), optional
        Output size in pixels; default: the source's centre resolution kept (module docstring).
    method : {'indirect', 'direct'}
        ``indirect`` (Zhao §4.5.2): every output pixel is mapped back through the model and the
        source is interpolated.  ``direct`` (§4.5.1): every source pixel is mapped forward and
        splatted (bilinear weights); output pixels no source pixel reached are filled by push-pull
        interpolation.  Both use the same output camera and give the same field.
    interpolation : {'bicubic', 'bilinear', 'nearest', 'lanczos'}
        Of the indirect method (``direct`` always splats).

    Returns
    -------
    corrected : array
        ``size[::-1]`` (+ channels), dtype of ``image``.  Pixels outside the field (lat-lon only)
        are 0 in integer images and NaN in float images.
    output_camera : CameraModel
        The camera of the corrected image (project / unproject / save like any camera).

    Raises
    ------
    InputError
        Image and camera disagree in size, unknown kind / method / interpolation, fov >= 180 for
        perspective, a perspective fov the camera does not cover (the message gives the largest
        that it does).

    Examples
    --------
    >>> import numpy as np, stereo_fisheye as sf
    >>> cam = sf.synthetic.classic_camera("equisolid", 185, (320, 240))
    >>> img = np.zeros((240, 320), np.uint8)
    >>> out, pcam = sf.correct_image(img, cam, fov=90)
    >>> pcam.model, out.shape[1] == pcam.image_size[0]
    ('perspective', True)
    """
    camera = _check_camera(camera)
    if method not in METHODS:
        raise InputError(f"method must be one of {METHODS}, got {method!r}")
    check_interpolation(interpolation)
    check_image(image, camera.image_size)
    cmap = correction_map(camera, kind, fov, size)
    if method == "indirect":
        return cmap.remap(image, interpolation), cmap.output_camera
    out, _, _ = splat(image, cmap.source_camera, cmap.output_camera, cmap.R_out_src, domain=cmap.valid)
    return _to_dtype(out, image.dtype), cmap.output_camera


def _to_dtype(out: np.ndarray, dtype) -> np.ndarray:
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return np.clip(np.round(np.nan_to_num(out, nan=0.0)), info.min, info.max).astype(dtype)
    return out.astype(dtype)


def remap_image(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, interpolation: str = "bicubic",
                allow_invalid: bool = False) -> np.ndarray:
    """Resample ``image`` through user maps (float, the pixel-centre convention).

    Non-finite map entries raise :class:`InputError` unless ``allow_invalid`` (then those pixels
    are 0 / NaN).  The maps' shapes must agree.
    """
    mx = np.asarray(map_x, dtype=np.float32)
    my = np.asarray(map_y, dtype=np.float32)
    if mx.ndim != 2 or mx.shape != my.shape:
        raise InputError(f"map_x and map_y must be two (H, W) arrays of one shape, got {mx.shape}, {my.shape}")
    ok = np.isfinite(mx) & np.isfinite(my)
    if not allow_invalid and not ok.all():
        raise InputError(
            f"the maps have {int((~ok).sum())} non-finite entries (of {ok.size}); a map with holes would give "
            "empty pixels -- fix the map or pass allow_invalid=True"
        )
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
        raise InputError("image must be an (H, W) or (H, W, C) array")
    check_image(image, (image.shape[1], image.shape[0]))
    cx, cy = opencv_maps(mx, my)
    return remap(image, cx, cy, ok, interpolation)


# -- stereo rectification ----------------------------------------------------------------------------------


def rectifying_rotation(rig: StereoRig) -> tuple[np.ndarray, np.ndarray]:
    """``(R_rect_left, R_rect_right)``: camera frame -> common rectified frame (module docstring).

    Raises
    ------
    InputError
        When the cameras look along the baseline (no plane through the baseline holds the view).
    """
    c = rig.right_center_in_left
    e1 = c / np.linalg.norm(c)
    z = np.array([0.0, 0.0, 1.0]) + rig.R[2]  # mean optical axis in the left frame (R^T z = 3rd row)
    e2 = np.cross(z, e1)
    n2 = np.linalg.norm(e2)
    if n2 < 1e-6 * max(np.linalg.norm(z), 1e-12):
        raise InputError("the cameras look along the baseline: no rectified frame exists for this rig")
    e2 /= n2
    e3 = np.cross(e1, e2)
    R_left = np.stack([e1, e2, e3])
    return R_left, R_left @ rig.R.T


@dataclass
class RectifiedRig:
    """A rectified stereo rig: rotations, one output camera, maps per side, and 3-D from disparity.

    Attributes
    ----------
    rig : StereoRig
    kind : 'perspective' or 'latlon'
    R_rect : {'left', 'right'} -> (3, 3)
        Camera frame -> rectified frame (``X_rect = R_rect[side] @ X_side``).
    output_camera : CameraModel
        The camera of both rectified images (``cameras[side]`` is the same object).
    baseline : float
        ``B`` (m): ``X_rect_right = X_rect_left - (B, 0, 0)``.
    maps : {'left', 'right'} -> (map_x, map_y), (H, W) float32
        Fisheye pixel of every rectified pixel; NaN where invalid.
    valid : {'left', 'right'} -> (H, W) bool
    info : dict
        How the output camera was chosen and how the maps were built.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> rig = sf.synthetic.make_rig("equisolid", 185, (320, 240))
    >>> rect = sf.rectify_rig(rig, "latlon")
    >>> q = rect.rectify_points("left", [[160.0, 120.0]])
    >>> rect.output_camera.model
    'latlon'
    """

    rig: StereoRig
    kind: str
    R_rect: dict
    output_camera: CameraModel
    baseline: float
    maps: dict
    valid: dict
    info: dict = field(default_factory=dict)
    _cv: dict = field(default_factory=dict, repr=False)
    _torch_cache: dict = field(default_factory=dict, repr=False)

    # -- cameras and rotations ----------------------------------------------------------------
    @property
    def cameras(self) -> dict:
        return {"left": self.output_camera, "right": self.output_camera}

    @property
    def R_rect_left(self) -> np.ndarray:
        return self.R_rect["left"]

    @property
    def R_rect_right(self) -> np.ndarray:
        return self.R_rect["right"]

    def source_camera(self, side: str) -> CameraModel:
        return getattr(self.rig, _check_side(side))

    @property
    def Q(self) -> np.ndarray:
        """OpenCV-style 4x4 reprojection matrix (perspective only): ``[X Y Z W] = Q [u v d 1]``,
        in the rectified-left frame (m)."""
        if self.kind != "perspective":
            raise InputError("Q exists only for perspective rectification; use points_from_disparity")
        _, fx, fy, u0, v0 = self.output_camera.params
        B = self.baseline
        return np.array([[1.0, 0, 0, -u0], [0, fx / fy, 0, -v0 * fx / fy], [0, 0, 0, fx], [0, 0, 1.0 / B, 0]])

    # -- images ----------------------------------------------------------------------------------
    def cv_maps(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        side = _check_side(side)
        if side not in self._cv:
            self._cv[side] = opencv_maps(*self.maps[side])
        return self._cv[side]

    def remap(self, left, right, interpolation: str = "bicubic", backend: str = "opencv", device: Any = None):
        """The rectified pair.

        Parameters
        ----------
        left, right : image arrays
            ``opencv``: (H, W) or (H, W, C) NumPy images, or batches (N, H, W[, C]) (looped).
            ``torch``: the same NumPy layouts, or torch tensors (N, C, H, W) / (N, H, W); the
            whole batch is resampled at once (torch + kornia, on ``device`` or the tensor's).
            The size must be the rig cameras' ``image_size``.
        interpolation : {'bicubic', 'bilinear', 'nearest'} (+ 'lanczos' with opencv)
        backend : {'opencv', 'torch'}

        Returns
        -------
        (left_rect, right_rect) : same kind (array / tensor), layout and dtype as the input.
            Pixels outside a lens's field (lat-lon) are 0 (integer) or NaN (float).

        Raises
        ------
        InputError
            Images that disagree with the rig's image sizes, an unknown backend or interpolation.
        """
        if backend == "torch":
            from .rectify_torch import remap_pair

            return remap_pair(self, left, right, interpolation, device)
        if backend != "opencv":
            raise InputError(f"backend must be 'opencv' or 'torch', got {backend!r}")
        check_interpolation(interpolation)
        out = []
        for side, img in (("left", left), ("right", right)):
            cam = self.source_camera(side)
            cx, cy = self.cv_maps(side)
            if isinstance(img, np.ndarray) and img.ndim >= 3 and img.shape[1:3] == cam.image_size[::-1] \
                    and img.shape[:2] != cam.image_size[::-1]:
                out.append(np.stack([remap(check_image(im, cam.image_size, f"{side} image {i}"), cx, cy,
                                           self.valid[side], interpolation) for i, im in enumerate(img)]))
            else:
                out.append(remap(check_image(img, cam.image_size, f"{side} image"), cx, cy, self.valid[side],
                                 interpolation))
        return out[0], out[1]

    # -- points ------------------------------------------------------------------------------------
    def rectify_points(self, side: str, pixels) -> np.ndarray:
        """Rectified pixels (N, 2) of fisheye pixels (N, 2) seen by ``side``; NaN rows where the ray is
        outside the rectified view's valid range (perspective: behind its image plane) or the input is
        NaN / outside the fisheye's valid range."""
        side = _check_side(side)
        q = as_pixels(pixels, f"{side} pixels", nan_ok=True)
        rays = self.source_camera(side).unproject(q.reshape(-1, 2), nan_ok=True)
        return self.output_camera.project(rays @ self.R_rect[side].T, nan_ok=True).reshape(q.shape)

    def unrectify_points(self, side: str, pixels) -> np.ndarray:
        """Fisheye pixels (N, 2) of rectified pixels (N, 2) (the inverse of :meth:`rectify_points`)."""
        side = _check_side(side)
        q = as_pixels(pixels, "rectified pixels", nan_ok=True)
        rays = self.output_camera.unproject(q.reshape(-1, 2), nan_ok=True)
        return self.source_camera(side).project(rays @ self.R_rect[side], nan_ok=True).reshape(q.shape)

    def points_from_disparity(self, pixels, disparity, frame: str = "left") -> np.ndarray:
        """3-D points (N, 3) in metres from rectified left pixels (N, 2) and disparities (N,) px.

        ``disparity = u_left - u_right`` on the common row ``v``.  The two rays (the output
        camera's ``unproject`` of ``(u, v)`` and ``(u - d, v)``) lie in one epipolar plane and are
        intersected there exactly; this works for lat-lon pixels beyond 90 degrees too.  Rows are
        NaN where the rays do not meet in front of both cameras (d <= 0, invalid pixels).

        Parameters
        ----------
        frame : {'left', 'rectified'}
            Return points in the left camera frame (the rig frame, default) or the rectified-left frame.
        """
        q = as_pixels(pixels, "rectified left pixels", nan_ok=True).reshape(-1, 2)
        d = np.asarray(disparity, dtype=np.float64).reshape(-1)
        if d.shape != (len(q),):
            raise InputError(f"disparity must have one value per pixel ({len(q)}), got shape {np.shape(disparity)}")
        if frame not in ("left", "rectified"):
            raise InputError(f"frame must be 'left' or 'rectified', got {frame!r}")
        cam = self.output_camera
        rl = cam.unproject(q, nan_ok=True)
        rr = cam.unproject(np.stack([q[:, 0] - d, q[:, 1]], -1), nan_ok=True)
        B = self.baseline
        k = np.sum(rl * rr, axis=1)
        det = np.sum(np.cross(rl, rr) ** 2, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            lam_l = B * (rl[:, 0] - k * rr[:, 0]) / det
            lam_r = B * (k * rl[:, 0] - rr[:, 0]) / det
            ok = (det > 0) & (lam_l > 0) & (lam_r > 0) & np.isfinite(lam_l) & np.isfinite(lam_r)
        p = rl * np.where(ok, lam_l, np.nan)[:, None]
        if frame == "left":
            p = p @ self.R_rect["left"]  # R^T applied to row vectors
        return p

    def disparity_of_points(self, points_left) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(pixels_left (N, 2), pixels_right (N, 2), disparity (N,))`` of 3-D points in the left frame
        (m), in the rectified images -- the inverse of :meth:`points_from_disparity`."""
        p = as_points(points_left, "points", nan_ok=True).reshape(-1, 3)
        pr = p @ self.R_rect["left"].T
        ql = self.output_camera.project(pr, nan_ok=True)
        qr = self.output_camera.project(pr - np.array([self.baseline, 0.0, 0.0]), nan_ok=True)
        return ql, qr, ql[:, 0] - qr[:, 0]


def _check_side(side) -> str:
    if side not in SIDES:
        raise InputError(f"side must be 'left' or 'right', got {side!r}")
    return side


def rectify_rig(
    rig: StereoRig,
    kind: str = "perspective",
    fov: float | None = None,
    size: tuple[int, int] | None = None,
    *,
    exact: bool = False,
    step: int = DEFAULT_STEP,
    tol: float = DEFAULT_TOL,
) -> RectifiedRig:
    """Rectify a stereo rig: common frame with x along the baseline, one output camera for both sides.

    Parameters
    ----------
    rig : StereoRig
    kind : {'perspective', 'latlon'}
    fov : float, optional
        Degrees.  Perspective: horizontal field of the rectified view (< 180; default 100 reduced to
        what both cameras cover; an explicit fov that is not covered raises).  Lat-lon: the part of
        each lens's field to keep (default: all of it).
    size : (width, height), optional
        Of the rectified images; default keeps the sharper source's centre resolution.
    exact, step, tol
        Map building (:func:`stereo_fisheye.rectify_maps.build_map`).

    Returns
    -------
    RectifiedRig

    Raises
    ------
    InputError
        Not a rig, unknown kind, bad size, fov >= 180 for perspective or not covered, cameras that
        look along the baseline.
    """
    if not isinstance(rig, StereoRig):
        raise InputError(f"rectify_rig needs a StereoRig, got {type(rig).__name__}")
    kind = _check_kind(kind)
    fov = _check_fov(fov, kind)
    size = _check_size(size)
    R_left, R_right = rectifying_rotation(rig)
    focal = max(max(_centre_focal(rig.left)), max(_centre_focal(rig.right)))
    cams = {"left": rig.left, "right": rig.right}
    if kind == "latlon":
        cams = {s: _field_camera(c, fov) for s, c in cams.items()}
    R_rect = {"left": R_left, "right": R_right}
    sources = [(cams[s], R_rect[s].T) for s in SIDES]
    if kind == "perspective":
        out, choice = _choose_perspective(fov, size, sources, focal, rig.left.image_size)
    else:
        out, choice = _choose_latlon(size, sources, focal)
    maps, valid, infos = {}, {}, {}
    for s in SIDES:
        mx, my, ok, info = build_map(out, cams[s], R_rect[s].T, step=step, tol=tol, exact=exact)
        if kind == "perspective" and not ok.all():
            raise InputError(
                f"the {s} rectification map has {int((~ok).sum())} pixels outside the camera's field; "
                "choose a smaller fov or kind='latlon'"
            )
        maps[s], valid[s], infos[s] = (mx, my), ok, info
    B = float(np.linalg.norm(rig.right_center_in_left))
    choice["maps"] = {s: infos[s].__dict__ for s in SIDES}
    return RectifiedRig(rig, kind, R_rect, out, B, maps, valid, choice)


# -- collinearity (the paper's accuracy check) ------------------------------------------------------------


@dataclass
class Collinearity:
    """Straightness of grid rows and columns after correction to the central projection.

    Each line's standard deviation is ``sqrt(sum d_i^2 / (n - 2))`` with ``d_i`` the orthogonal
    distances (px, in the corrected image) to the total-least-squares line through its ``n``
    points (a line has two parameters); pooled figures pool the sums and the degrees of freedom.

    Attributes
    ----------
    row_std : (rows,) px, NaN for rows with fewer than 3 usable points
    col_std : (cols,) px
    rows : float
        Pooled over the rows -- the paper's figure (0.4157 px on its real data).
    cols : float
        Pooled over the columns.
    overall : float
        Pooled over rows and columns.
    max_distance : float
        Largest |d_i| over all lines (px).
    n_points : int
        Detected points used.
    n_excluded : int
        Detected points that have no central projection (90 degrees or more off the axis).
    output_camera : CameraModel
        The central projection the points were corrected to.
    """

    row_std: np.ndarray
    col_std: np.ndarray
    rows: float
    cols: float
    overall: float
    max_distance: float
    n_points: int
    n_excluded: int
    output_camera: CameraModel

    @property
    def std(self) -> float:
        return self.rows


def _line_fit(p: np.ndarray) -> tuple[float, int, float]:
    """(sum of squared orthogonal distances, degrees of freedom, max distance) of a TLS line."""
    c = p - p.mean(axis=0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    d = c @ vt[-1]
    return float(np.sum(d * d)), len(p) - 2, float(np.max(np.abs(d)))


def collinearity(camera: CameraModel, detection, target, output_camera: CameraModel | None = None) -> Collinearity:
    """The paper's collinearity check (Zhao §5): grid rows corrected to the central projection.

    Every detected centre is unprojected by ``camera`` and projected by a perspective camera with
    the source's focal length in pixels and principal point (the paper's corrected image,
    §4.5.1), or by ``output_camera``; then a straight line is fitted to each row and each column
    of the grid.

    Parameters
    ----------
    camera : CameraModel
        The (calibrated) camera that took the image.
    detection : Detection
        Detected centres with grid ids (``row * cols + col``).
    target : grid target (``.rows``, ``.cols``, ``.lines()``)
    output_camera : CameraModel, optional
        Another central projection to correct to.

    Returns
    -------
    Collinearity
        Per row / column standard deviations and pooled figures (px).

    Raises
    ------
    InputError
        Not a camera / detection / grid target, a detection from an image of another size, or no
        row or column with 3 or more usable points.
    """
    from .detection import Detection

    camera = _check_camera(camera)
    if not isinstance(detection, Detection):
        raise InputError(f"detection must be a Detection, got {type(detection).__name__}")
    if not all(hasattr(target, a) for a in ("lines", "rows", "cols")):
        raise InputError(f"target must be a grid target (rows, cols, lines()), got {type(target).__name__}")
    if tuple(detection.image_size) != tuple(camera.image_size):
        raise InputError(
            f"the detection is from a {detection.image_size[0]}x{detection.image_size[1]} image but the camera is "
            f"{camera.image_size[0]}x{camera.image_size[1]}"
        )
    if output_camera is None:
        fx, fy = _centre_focal(camera)
        c = _centre_pixel(camera)
        output_camera = CameraModel("perspective", [1.0, fx, fy, c[0], c[1]], camera.image_size)
    else:
        _check_camera(output_camera, "output_camera")
    rays = camera.unproject(detection.points, nan_ok=True) if len(detection) else np.zeros((0, 3))
    qc = output_camera.project(rays, nan_ok=True) if len(detection) else np.zeros((0, 2))
    usable = np.all(np.isfinite(qc), axis=1)
    corrected = {int(i): q for i, q, ok in zip(detection.ids, qc, usable) if ok}
    lines = target.lines()
    n_rows = int(target.rows)

    def fit(group):
        stds, ss_all, dof_all, dmax = [], 0.0, 0, 0.0
        for ids in group:
            pts = np.array([corrected[int(i)] for i in ids if int(i) in corrected]).reshape(-1, 2)
            if len(pts) < 3:
                stds.append(np.nan)
                continue
            ss, dof, dm = _line_fit(pts)
            stds.append(np.sqrt(ss / dof))
            ss_all += ss
            dof_all += dof
            dmax = max(dmax, dm)
        return np.array(stds), ss_all, dof_all, dmax

    rs, rss, rdof, rmax = fit(lines[:n_rows])
    cs, css, cdof, cmax = fit(lines[n_rows:])
    if rdof + cdof == 0:
        raise InputError("no grid row or column has 3 or more usable detected points")
    pooled = lambda ss, dof: float(np.sqrt(ss / dof)) if dof else float("nan")  # noqa: E731
    return Collinearity(
        row_std=rs, col_std=cs, rows=pooled(rss, rdof), cols=pooled(css, cdof), overall=pooled(rss + css, rdof + cdof),
        max_distance=max(rmax, cmax), n_points=int(usable.sum()), n_excluded=int((~usable).sum()),
        output_camera=output_camera,
    )
