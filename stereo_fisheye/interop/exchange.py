"""Cameras and rigs in the formats other tools read: OpenCV, Kalibr, COLMAP, ROS.

=========  ==========================================  =============================================
format     file                                        models it holds exactly
=========  ==========================================  =============================================
opencv     ``cv2.FileStorage`` YAML: ``K``, ``D``      ``fisheye`` (``cv2.fisheye``: K + k1..k4) and
           (``K1 D1 K2 D2 R T`` for a rig)             ``pinhole`` (K + k1 k2 p1 p2 k3)
kalibr     camchain YAML ``cam0``/``cam1``,            ``pinhole-equi`` and ``pinhole-radtan``
           ``T_cn_cnm1`` (X_cam1 = T X_cam0)           (k1 k2 p1 p2)
colmap     ``cameras.txt`` lines                       ``OPENCV_FISHEYE`` (fx fy cx cy k1..k4) and
           ``ID MODEL WIDTH HEIGHT PARAMS``            ``FULL_OPENCV``; one line per camera, no rig
ros        ``camera_info`` YAML (camera_calibration_   ``equidistant`` and ``plumb_bob``; a rig is
           parsers layout), one file per camera        two files whose R and P hold the transform
=========  ==========================================  =============================================

Which of our models a format holds
----------------------------------
* ``kannala_brandt`` (any number of terms up to 5) *is* the OpenCV fisheye model: ``fx = k1 mu``,
  ``fy = k1 mv``, ``D_i = k_{i+1} / k1`` (Zhao 2019 eq 9 in OpenCV's form) — written exactly, read back to
  projections equal within rounding (1e-9 px).  ``equidistant`` is its one-term case, and
  ``kannala_brandt_decentered`` with ``p1 = p2 = 0`` is it too.
* ``pinhole_brown`` is OpenCV's classic model (its p1 and p2 swapped, see models_extra).
* Everything else (the other classic projections, decentring, lat-lon) cannot be held: the closest
  four-coefficient fisheye model is fitted over the camera's valid image (least squares on pixel
  positions, rays up to ``theta_max``) and the fit error (rms and max, px) is reported in
  :class:`ExportResult` — a user sees what the export loses.

Pixel conventions: OpenCV, Kalibr and ROS put the centre of the top-left pixel at (0, 0), as we do;
COLMAP puts it at (0.5, 0.5), so its principal point is ours + 0.5.  None of these tools can
project rays at or beyond 90 degrees (they work on the z = 1 plane); the parameters still describe
the lens exactly, but points behind the camera plane must not be projected with them.
Covariances and provenance do not survive an export (none of these formats has room for them).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..camera import CameraModel
from ..errors import FileFormatError, InputError
from ..io.files import read_json, read_structured, read_text, write_text
from ..io.guard import OutputGuard
from ..rig import StereoRig
from .colmap import _colmap_text, _read_colmap
from .kalibr import _kalibr_text, _read_kalibr
from .native import FORMATS, _native
from .opencv import _opencv_text, _read_opencv
from .ros import _import_ros_pair, _read_ros, _ros_texts


@dataclass
class ExportResult:
    """What :func:`export_camera` made.

    Attributes
    ----------
    format : str
    files : dict
        File name (the path written, or a suggested name) -> text.
    exact : bool
        Whether the format holds the camera(s) exactly (else ``fit`` says how close it is).
    fit : list of dict
        Per fitted camera: ``camera`` (left/right/camera), ``from`` (our model), ``rms_px``,
        ``max_px``, ``n``, ``theta_max_deg``.
    notes : list of str
        What the format cannot carry (covariance, rays beyond 90 degrees, a rig transform).
    written : list of Path
        Files written (empty without ``path``).
    """

    format: str
    files: dict[str, str]
    exact: bool
    fit: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    written: list[Path] = field(default_factory=list)
    model: str = ""

    def describe(self) -> str:
        lines = [f"{self.format}: {self.model}, " + ("exact" if self.exact else "fitted (not exact)")]
        for f in self.fit:
            lines.append(f"  {f['camera']}: closest fisheye model to {f['from']!r}: fit error rms "
                         f"{f['rms_px']:.3g} px, max {f['max_px']:.3g} px over {f['n']} rays up to "
                         f"{f['theta_max_deg']:.1f} deg")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def export_camera(
    camera_or_rig: CameraModel | StereoRig,
    format: str,
    path: str | os.PathLike | None = None,
    *,
    name: str = "camera",
    theta_max_deg: float | None = None,
    inputs: Sequence[str | os.PathLike] = (),
    overwrite: bool = True,
) -> ExportResult:
    """Write a camera or a rig in another tool's format.

    Parameters
    ----------
    camera_or_rig : CameraModel or StereoRig
    format : {"opencv", "kalibr", "colmap", "ros"}
        See the module docstring for what each holds.
    path : path, optional
        File to write (atomically).  For ``ros`` and a rig, two files are written: ``-left`` and
        ``-right`` are inserted before the suffix.  Without a path nothing is written and the
        texts are in ``.files``.
    name : str
        Camera name where the format has one (ROS ``camera_name``).
    theta_max_deg : float, optional
        Largest incidence angle over which a model the format cannot hold is fitted (default: the
        camera's valid range).
    inputs : paths, optional
        Files this export was made from: no written file may be one of them (the ``-left`` /
        ``-right`` files of a rig included).
    overwrite : bool
        Replace existing files (default, as Python writers do); ``False`` refuses them.  Every file
        is checked before the first is written.

    Returns
    -------
    ExportResult
        The texts, whether the export is exact, and the fit error where it is not.

    Raises
    ------
    InputError
        Unknown format, not a camera or rig.
    ModelError
        A camera to which no fisheye model can be fitted.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> cam = sf.CameraModel("kannala_brandt", [1.0, -0.02, 0.001, 300.0, 300.0, 399.5, 251.5], (800, 503))
    >>> res = sf.export_camera(cam, "colmap")
    >>> res.exact, res.files["cameras.txt"].splitlines()[-1].split()[1]
    (True, 'OPENCV_FISHEYE')
    """
    fmt = str(format).lower()
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {format!r}; one of {', '.join(FORMATS)}")
    if isinstance(camera_or_rig, StereoRig):
        rig = camera_or_rig
        cams = [("left", rig.left), ("right", rig.right)]
    elif isinstance(camera_or_rig, CameraModel):
        rig = None
        cams = [("camera", camera_or_rig)]
    else:
        raise InputError(f"export_camera needs a CameraModel or a StereoRig, got {type(camera_or_rig).__name__}")
    allow = {"opencv": ("fisheye", "pinhole"), "kalibr": ("fisheye", "pinhole"), "colmap": ("fisheye", "pinhole"),
             "ros": ("fisheye", "pinhole")}[fmt]
    items = []
    for label, cam in cams:
        nat = _native(cam, allow, theta_max_deg)
        if fmt == "kalibr" and nat.kind == "pinhole" and abs(nat.D[4]) > 0:
            nat = _native(cam, ("fisheye",), theta_max_deg)  # radtan has no k3: fit the fisheye model
        if nat.fit is not None:
            nat.fit["camera"] = label
        items.append((label, nat))
    notes = []
    if any(c.covariance is not None for _, c in cams):
        notes.append(f"the {fmt} format has no room for the covariance; it is not exported")
    for label, cam in cams:
        if cam.lens.prior(cam.params) is not None:  # a regularised correction field (kannala_brandt_spline)
            fit = next(n.fit for lb, n in items if lb == label)
            notes.append(f"{label}: the {fmt} format cannot hold the {cam.model} correction field (a smooth non-radial "
                         f"displacement over the image); the closest fisheye model is written instead, fit error rms "
                         f"{fit['rms_px']:.3g} px, max {fit['max_px']:.3g} px")
    if any(c.theta_max > np.pi / 2 for _, c in cams):
        notes.append("the lens sees beyond 90 degrees; the other tool's projection works on the z = 1 plane and "
                     "cannot project rays at or behind 90 degrees (the parameters are unaffected)")
    kinds = sorted({n.kind for _, n in items})
    model_name = {"opencv": {"fisheye": "cv2.fisheye (K, D)", "pinhole": "OpenCV pinhole (K, D)"},
                  "kalibr": {"fisheye": "pinhole-equi", "pinhole": "pinhole-radtan"},
                  "colmap": {"fisheye": "OPENCV_FISHEYE", "pinhole": "FULL_OPENCV"},
                  "ros": {"fisheye": "equidistant", "pinhole": "plumb_bob"}}[fmt]
    res = ExportResult(fmt, {}, all(n.exact for _, n in items), [n.fit for _, n in items if n.fit is not None],
                       notes, model=" / ".join(model_name[k] for k in kinds))
    default = {"opencv": "camera.yml", "kalibr": "camchain.yaml", "colmap": "cameras.txt", "ros": f"{name}.yaml"}[fmt]
    base = Path(path) if path is not None else Path(default)
    if fmt == "opencv":
        texts = [("", _opencv_text(items, rig))]
    elif fmt == "kalibr":
        texts = [("", _kalibr_text(items, rig))]
    elif fmt == "colmap":
        texts = [("", _colmap_text(items))]
        if rig is not None:
            notes.append("cameras.txt holds intrinsics only: the rig transform is not exported "
                         f"(R, t = {np.round(rig.R, 6).tolist()}, {np.round(rig.t, 6).tolist()})")
    else:
        texts = _ros_texts(items, rig, name)
    guard = OutputGuard(inputs, overwrite=overwrite)
    planned = []
    for tag, text in texts:
        p = base.with_name(base.stem + tag + base.suffix) if tag else base
        res.files[str(p) if path is not None else p.name] = text
        if path is not None:
            planned.append((guard.add(p, f"{fmt} file"), text))
    with guard:  # every file checked before the first is written; a failed write takes them back
        for p, text in planned:
            res.written.append(write_text(p, text))
    return res


def _detect_format(text: str) -> str:
    head = text.lstrip()[:200]
    if head.startswith("%YAML") or "!!opencv-matrix" in text:
        return "opencv"
    if head.startswith("{") and '"format"' in text:
        return "json"
    body = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if body and all(re.fullmatch(r"\s*\d+\s+[A-Z_]+\s+\d+\s+\d+(\s+\S+)*\s*", ln) for ln in body):
        return "colmap"
    import yaml

    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError:
        d = None
    if isinstance(d, dict):
        if "cam0" in d:
            return "kalibr"
        if "camera_matrix" in d:
            return "ros"
    raise FileFormatError("not a camera file of a known format (opencv, kalibr, colmap, ros, or ours)")


def import_camera(
    source: str | os.PathLike | Sequence[str | os.PathLike],
    format: str | None = None,
    *,
    camera_id: int | None = None,
    distortion_model: str | None = None,
    image_size: tuple[int, int] | None = None,
) -> CameraModel | StereoRig:
    """Read a camera or a rig written by OpenCV, Kalibr, COLMAP, ROS (or by this package).

    Parameters
    ----------
    source : path, or a pair of paths
        A pair ``(left, right)`` of ROS ``camera_info`` files gives a rig (the transform from
        their rectification and projection matrices).
    format : {"opencv", "kalibr", "colmap", "ros", "json"}, optional
        Default: recognised from the content.
    camera_id : int, optional
        Which camera of a COLMAP ``cameras.txt`` that holds several.
    distortion_model : str, optional
        ROS: read the coefficients as this model whatever the file says (for mislabelled files).
        Without it, four coefficients labelled ``plumb_bob`` (which has five) are read as the
        fisheye model, as the ROS fisheye calibrator writes them, and ``camera.meta`` says so.
    image_size : (width, height), optional
        For OpenCV files that do not record it (e.g. the output of OpenCV's stereo sample).

    Returns
    -------
    CameraModel or StereoRig

    Raises
    ------
    FileFormatError
        Unreadable, unrecognised or malformed files, unsupported models; the message names the file.
    InputError
        Unknown format name.
    """
    if isinstance(source, (list, tuple)):
        if len(source) != 2:
            raise InputError("import_camera takes one path, or two (left, right) ROS camera_info files")
        return _import_ros_pair(source[0], source[1], distortion_model)
    fmt = format.lower() if format else None
    if fmt is not None and fmt not in FORMATS + ("json",):
        raise InputError(f"unknown format {format!r}; one of {', '.join(FORMATS)}, json")
    path = Path(source)
    text = read_text(path, "camera file")
    try:
        fmt = fmt or _detect_format(text)
    except FileFormatError as exc:
        raise FileFormatError(f"{path}: {exc}") from None
    what = str(path)
    if fmt == "json":
        d = read_json(path, "camera file")
        if isinstance(d, dict) and d.get("format") == "stereo-fisheye/rig":
            return StereoRig.from_dict(d)
        return CameraModel.from_dict(d)
    if fmt == "opencv":
        return _read_opencv(text, what, image_size)
    if fmt == "colmap":
        return _read_colmap(text, what, camera_id)
    d = read_structured(path, "camera file")
    if not isinstance(d, dict):
        raise FileFormatError(f"{what}: not a YAML mapping")
    if fmt == "kalibr":
        return _read_kalibr(d, what)
    return _read_ros(d, what, distortion_model)[0]
