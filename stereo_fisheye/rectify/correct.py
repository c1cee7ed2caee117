"""Correction of one image to another projection (Zhao 2019 §4.5): indirect (inverse map, bicubic) and
direct (forward splatting) correction, the map reused across images."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import CameraModel
from ..errors import InputError
from .cameras import (
    _centre_focal,
    _check_camera,
    _check_fov,
    _check_kind,
    _check_size,
    _choose_latlon,
    _choose_perspective,
    _field_camera,
    field_choice,
)
from .maps import (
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

METHODS = ("indirect", "direct")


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
    fov, field = field_choice([camera], fov, kind)
    fx, fy = _centre_focal(camera)
    eye = np.eye(3)
    if kind == "perspective":
        out, choice = _choose_perspective(fov, size, [(camera, eye)], max(fx, fy), camera.image_size)
        src = camera
    else:
        src = _field_camera(camera, fov)
        out, choice = _choose_latlon(size, [(src, eye)], max(fx, fy))
    choice.update(field)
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
