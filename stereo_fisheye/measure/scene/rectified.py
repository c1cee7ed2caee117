"""The rectified grey pair both scene measurements work on, and the checks of their inputs."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ...errors import InputError
from ...imaging.read import read_image, to_grey
from ...rectify.maps import check_image
from ...rectify.rig import RectifiedRig, rectify_rig
from ...rig import StereoRig
from .match import noise_sigma


@dataclass
class RectifiedPair:
    """Both images of a pair on one rectified view: float32 grey, NaN outside each side's field.

    ``noise``: the grey-level noise of the rectified images (:func:`match.noise_sigma`, the mean of
    the two sides); ``names``: the image files (when given as paths), so that writers never
    replace them.
    """

    rect: RectifiedRig
    left: np.ndarray
    right: np.ndarray
    noise: float
    names: tuple
    left_colour: np.ndarray | None = None


def _load(image, what: str):
    if isinstance(image, (str, os.PathLike)):
        return read_image(image), str(image)
    if not isinstance(image, np.ndarray):
        raise InputError(f"{what} must be an image array or a file path, got {type(image).__name__}")
    return image, None


def _grey32(img: np.ndarray) -> np.ndarray:
    g = to_grey(img) if img.ndim == 3 else img
    return np.asarray(g, np.float32)


def _prefilter(img: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The image inside its field, NaN outside it and within 2 px of its edge (where the bicubic
    resampling mixed in the black outside the lens)."""
    import cv2

    inner = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8), borderValue=0).astype(bool)
    return np.where(inner, img, np.nan).astype(np.float32)


def rectified_pair(rig, left_image, right_image, kind: str = "latlon", *, rectified: RectifiedRig | None = None,
                   fov: float | None = None, size=None) -> RectifiedPair:
    """Check the inputs, rectify the rig (or reuse ``rectified``, made for this rig) and resample both
    images to grey float32 with NaN outside each side's field."""
    if not isinstance(rig, StereoRig):
        raise InputError(f"a StereoRig is needed, got {type(rig).__name__}")
    left, ln = _load(left_image, "left_image")
    right, rn = _load(right_image, "right_image")
    check_image(left, rig.left.image_size, f"left image{f' {ln}' if ln else ''}")
    check_image(right, rig.right.image_size, f"right image{f' {rn}' if rn else ''}")
    if left.shape == right.shape and left.dtype == right.dtype and np.array_equal(left, right):
        raise InputError("the left and right images are identical: give the two images of one stereo pair")
    if rectified is not None:
        if not isinstance(rectified, RectifiedRig) or rectified.rig is not rig:
            raise InputError("rectified must be the RectifiedRig of this rig (sf.rectify_rig(rig, kind))")
        rect = rectified
    else:
        rect = rectify_rig(rig, kind, fov=fov, size=size)
    gl, gr = _grey32(left), _grey32(right)
    lr, rr = rect.remap(gl, gr, interpolation="bicubic")
    lr = _prefilter(lr, rect.valid["left"])
    rr = _prefilter(rr, rect.valid["right"])
    n = np.nanmean([noise_sigma(lr), noise_sigma(rr)])
    if not np.isfinite(n) or n <= 0:
        n = 1.0
    colour = None
    if left.ndim == 3 and left.shape[2] >= 3:
        colour = rect.remap(np.ascontiguousarray(left[..., :3]), np.ascontiguousarray(right[..., :3]))[0]
    return RectifiedPair(rect, lr, rr, float(n), tuple(x for x in (ln, rn) if x), colour)


def max_disparity(rect: RectifiedRig, min_range: float) -> float:
    """The largest disparity (px) of a point ``min_range`` metres from the left camera, anywhere in the
    rectified view: the parallax angle is at most ``2 asin(B / (2 r))``; lat-lon pixels span ``mu`` per
    radian; perspective ones ``f B / Z`` with ``Z >= r cos(theta)``, theta up to the view's corner."""
    if not (np.isfinite(min_range) and min_range > 0):
        raise InputError(f"min_range must be a positive distance in metres, got {min_range!r}")
    B = rect.baseline
    if min_range <= B / 2:
        raise InputError(f"min_range ({min_range:g} m) must exceed half the baseline ({B / 2:g} m)")
    cam = rect.output_camera
    if rect.kind == "latlon":
        return float(cam.params[0] * 2 * np.arcsin(B / (2 * min_range)))
    corner = cam.unproject(np.array([[-0.5, -0.5]]), nan_ok=True)[0]
    return float(cam.params[1] * B / (min_range * max(float(corner[2]), 0.05)))
