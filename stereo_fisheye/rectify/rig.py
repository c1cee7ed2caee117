"""Image correction and stereo rectification (Zhao 2019 §4.5).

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
from typing import Any

import numpy as np

from ..camera import CameraModel
from ..errors import InputError
from ..models.base import as_pixels, as_points
from ..rig import StereoRig
from .cameras import (
    _centre_focal,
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
    build_map,
    check_image,
    check_interpolation,
    opencv_maps,
    remap,
)

SIDES = ("left", "right")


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

    def remap(self, left, right, interpolation: str = "bicubic", backend: str = "opencv", device: Any = None,
              kernel: str = "auto"):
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
        kernel : {'auto', 'grid_sample'}
            ``torch`` only: on the CPU, ``auto`` resamples with OpenCV's faster kernel (same results as
            the OpenCV backend, tensors in, tensors out); ``grid_sample`` always uses torch's.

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
            from .torch_backend import remap_pair

            return remap_pair(self, left, right, interpolation, device, kernel)
        if backend != "opencv":
            raise InputError(f"backend must be 'opencv' or 'torch', got {backend!r}")
        check_interpolation(interpolation)
        return self._remap_side("left", left, interpolation), self._remap_side("right", right, interpolation)

    def _remap_side(self, side: str, img, interpolation: str):
        """One side through OpenCV's remap: an image, or a batch (N, H, W[, C]) looped."""
        cam = self.source_camera(side)
        cx, cy = self.cv_maps(side)
        if isinstance(img, np.ndarray) and img.ndim >= 3 and img.shape[1:3] == cam.image_size[::-1] \
                and img.shape[:2] != cam.image_size[::-1]:
            return np.stack([remap(check_image(im, cam.image_size, f"{side} image {i}"), cx, cy,
                                   self.valid[side], interpolation) for i, im in enumerate(img)])
        return remap(check_image(img, cam.image_size, f"{side} image"), cx, cy, self.valid[side], interpolation)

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
    fov, field = field_choice([rig.left, rig.right], fov, kind)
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
    choice.update(field)
    choice["maps"] = {s: infos[s].__dict__ for s in SIDES}
    return RectifiedRig(rig, kind, R_rect, out, B, maps, valid, choice)
