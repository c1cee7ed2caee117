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
  ``fy = k1 mv``, ``D_i = k_{i+1} / k1`` (METHODS.md §1) — written exactly, read back to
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
from typing import Any, Sequence

import numpy as np

from . import io as _io
from .camera import CameraModel
from .errors import FileFormatError, InputError, ModelError
from .rig import StereoRig

FORMATS = ("opencv", "kalibr", "colmap", "ros")
COLMAP_PIXEL_OFFSET = 0.5  # COLMAP: centre of the top-left pixel at (0.5, 0.5)


# -- native form of a camera: what the formats hold ----------------------------------------------


@dataclass
class _Native:
    """A camera as the formats see it: ``kind`` "fisheye" (K, D = k1..k4) or "pinhole" (K, D =
    OpenCV's k1 k2 p1 p2 k3), exact or fitted."""

    kind: str
    K: np.ndarray
    D: np.ndarray
    image_size: tuple[int, int]
    exact: bool
    fit: dict | None = None


def _fisheye_exact(cam: CameraModel) -> tuple[np.ndarray, np.ndarray] | None:
    if cam.model == "kannala_brandt":
        K, D = cam.to_opencv_fisheye()
        return K, D[:4]
    if cam.model == "equidistant":
        f, mu, mv, u0, v0 = cam.params
        return np.array([[f * mu, 0, u0], [0, f * mv, v0], [0, 0, 1.0]]), np.zeros(4)
    if cam.model == "kannala_brandt_decentered":
        names = cam.param_names
        p = dict(zip(names, cam.params))
        if p.get("p1", 0.0) == 0.0 and p.get("p2", 0.0) == 0.0:
            ks = [p[n] for n in names if re.fullmatch(r"k\d", n)]
            kb = CameraModel("kannala_brandt", [*ks, p["mu"], p["mv"], p["u0"], p["v0"]], cam.image_size, fov=cam.fov)
            return _fisheye_exact(kb)
    return None


def _pinhole_exact(cam: CameraModel) -> tuple[np.ndarray, np.ndarray] | None:
    if cam.model != "pinhole_brown":
        return None
    f, k1, k2, k3, p1, p2, mu, mv, u0, v0 = cam.params
    K = np.array([[f * mu, 0, u0], [0, f * mv, v0], [0, 0, 1.0]])
    # models_extra: our p1 / p2 are the paper's roles; OpenCV's are swapped
    return K, np.array([k1, k2, p2, p1, k3])


def fit_opencv_fisheye(camera: CameraModel, theta_max_deg: float | None = None,
                       grid: int = 48) -> tuple[np.ndarray, np.ndarray, dict]:
    """The OpenCV fisheye model (K, D = k1..k4) closest to any camera.

    Pixels on a ``grid x grid`` lattice over the image are unprojected with ``camera`` (rays up to
    ``theta_max_deg``, default the camera's valid range) and the fisheye parameters are fitted by
    least squares so that they project those rays back to the same pixels.

    Returns
    -------
    K (3, 3), D (4,), info
        ``info``: ``rms_px``, ``max_px`` (fit error over the grid), ``n`` (rays), ``theta_max_deg``.

    Raises
    ------
    ModelError
        When the camera's image holds too few valid rays to fit, or the fit diverges.
    """
    from scipy.optimize import least_squares

    w, h = camera.image_size
    uu, vv = np.meshgrid(np.linspace(0, w - 1, grid), np.linspace(0, h - 1, grid))
    q = np.stack([uu.ravel(), vv.ravel()], -1)
    v, ok = camera.unproject_valid(q)
    tmax = camera.theta_max if theta_max_deg is None else min(camera.theta_max, np.radians(theta_max_deg))
    with np.errstate(invalid="ignore"):
        ok &= np.arccos(np.clip(v[:, 2], -1, 1)) <= tmax
    if ok.sum() < 20:
        raise ModelError(f"camera {camera.model!r} has only {int(ok.sum())} valid rays on its image: nothing to fit")
    v, q = v[ok], q[ok]
    c0 = camera.project([[0.0, 0.0, 1.0]])[0]
    e = 1e-3
    fx0 = (camera.project([[np.sin(e), 0.0, np.cos(e)]])[0, 0] - c0[0]) / e
    fy0 = (camera.project([[0.0, np.sin(e), np.cos(e)]])[0, 1] - c0[1]) / e
    x0 = np.array([0.0, 0.0, 0.0, 0.0, fx0, fy0, c0[0], c0[1]])

    def cam_of(x):
        return CameraModel("kannala_brandt", [1.0, *x[:4], *x[4:]], camera.image_size)

    def res(x):
        try:
            qq = cam_of(x).project(v, nan_ok=True)
        except ModelError:
            return np.full(2 * len(v), 1e6)
        return np.nan_to_num((qq - q).ravel(), nan=1e3)

    def jac(x):
        try:
            _, _, Jk, valid = cam_of(x).project_jacobians(v, nan_ok=True)
        except ModelError:
            return np.zeros((2 * len(v), 8))
        J = Jk[:, :, 1:]  # every parameter but k1 (held at 1: OpenCV's gauge)
        return np.nan_to_num(J.reshape(-1, 8))

    sol = least_squares(res, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=500)
    d = np.hypot(*(cam_of(sol.x).project(v, nan_ok=True) - q).T)
    if not np.all(np.isfinite(d)):
        raise ModelError(f"fitting an OpenCV fisheye model to the {camera.model!r} camera failed")
    fx, fy, cx, cy = sol.x[4:]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    info = {"from": camera.model, "rms_px": float(np.sqrt(np.mean(d**2))), "max_px": float(d.max()),
            "n": int(len(d)), "theta_max_deg": float(np.degrees(tmax))}
    return K, sol.x[:4].copy(), info


def _native(cam: CameraModel, allow: Sequence[str], theta_max_deg: float | None) -> _Native:
    if "fisheye" in allow:
        ex = _fisheye_exact(cam)
        if ex is not None:
            return _Native("fisheye", ex[0], ex[1], cam.image_size, True)
    if "pinhole" in allow:
        ex = _pinhole_exact(cam)
        if ex is not None:
            return _Native("pinhole", ex[0], ex[1], cam.image_size, True)
    K, D, info = fit_opencv_fisheye(cam, theta_max_deg)
    return _Native("fisheye", K, D, cam.image_size, False, info)


def _camera_of(nat_kind: str, K: np.ndarray, D: np.ndarray, image_size, what: str) -> CameraModel:
    """Our camera from a native (K, D) pair."""
    K = np.asarray(K, float)
    D = np.asarray(D, float).reshape(-1)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise FileFormatError(f"{what}: the camera matrix must be 3 x 3 finite numbers")
    if not np.all(np.isfinite(D)):
        raise FileFormatError(f"{what}: distortion coefficients must be finite")
    try:
        if nat_kind == "fisheye":
            if D.size != 4:
                raise FileFormatError(f"{what}: a fisheye (equidistant) model has 4 coefficients, got {D.size}")
            return CameraModel.from_opencv_fisheye(K, D, image_size)
        if D.size not in (4, 5):
            raise FileFormatError(f"{what}: a pinhole (plumb_bob / radtan) model has 4 or 5 coefficients, got {D.size}")
        k1, k2, p1c, p2c = D[:4]
        k3 = D[4] if D.size == 5 else 0.0
        if abs(K[0, 1]) > 1e-12 * abs(K[0, 0]):
            raise FileFormatError(f"{what}: the camera matrix has a skew term; our models have none")
        return CameraModel("pinhole_brown", [1.0, k1, k2, k3, p2c, p1c, K[0, 0], K[1, 1], K[0, 2], K[1, 2]], image_size)
    except (ModelError, InputError) as exc:
        raise FileFormatError(f"{what}: {exc}") from exc


# -- results -------------------------------------------------------------------------------------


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


# -- writers -------------------------------------------------------------------------------------


def _cv2():
    import cv2

    return cv2


def _opencv_text(items: list[tuple[str, _Native]], rig: StereoRig | None) -> str:
    cv2 = _cv2()
    fs = cv2.FileStorage("export.yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("generator", "stereo-fisheye")
    if rig is None:
        _, n = items[0]
        fs.write("camera_model", n.kind)
        fs.write("image_width", int(n.image_size[0]))
        fs.write("image_height", int(n.image_size[1]))
        fs.write("K", n.K)
        fs.write("D", n.D.reshape(-1, 1))
    else:
        for i, (_, n) in enumerate(items, start=1):
            fs.write(f"camera_model{i}", n.kind)
            fs.write(f"image_width{i}", int(n.image_size[0]))
            fs.write(f"image_height{i}", int(n.image_size[1]))
            fs.write(f"K{i}", n.K)
            fs.write(f"D{i}", n.D.reshape(-1, 1))
        fs.write("R", rig.R)
        fs.write("T", rig.t.reshape(3, 1))
    return fs.releaseAndGetString()


def _yaml_dump(d: Any) -> str:
    import yaml

    class _D(yaml.SafeDumper):
        pass

    def _float(dumper, x):
        return dumper.represent_scalar("tag:yaml.org,2002:float", repr(float(x)))

    _D.add_representer(float, _float)
    return yaml.dump(d, Dumper=_D, sort_keys=False, default_flow_style=None, width=1000)


def _kalibr_cam(n: _Native, topic: str) -> dict:
    if n.kind == "fisheye":
        model, coeffs = "equidistant", n.D[:4]
    else:
        model, coeffs = "radtan", n.D[:4]
    return {
        "camera_model": "pinhole",
        "intrinsics": [float(n.K[0, 0]), float(n.K[1, 1]), float(n.K[0, 2]), float(n.K[1, 2])],
        "distortion_model": model,
        "distortion_coeffs": [float(c) for c in coeffs],
        "resolution": [int(n.image_size[0]), int(n.image_size[1])],
        "rostopic": topic,
    }


def _kalibr_text(items: list[tuple[str, _Native]], rig: StereoRig | None) -> str:
    d: dict[str, Any] = {"cam0": _kalibr_cam(items[0][1], "/cam0/image_raw")}
    if rig is not None:
        c1 = {"T_cn_cnm1": [[float(x) for x in row] for row in _homogeneous(rig.R, rig.t)]}
        c1.update(_kalibr_cam(items[1][1], "/cam1/image_raw"))
        d["cam1"] = c1
    return _yaml_dump(d)


def _homogeneous(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _colmap_text(items: list[tuple[str, _Native]]) -> str:
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(items)}",
             "# written by stereo-fisheye; principal points shifted by +0.5 px (COLMAP's pixel centres)"]
    for i, (_, n) in enumerate(items, start=1):
        fx, fy = n.K[0, 0], n.K[1, 1]
        cx, cy = n.K[0, 2] + COLMAP_PIXEL_OFFSET, n.K[1, 2] + COLMAP_PIXEL_OFFSET
        if n.kind == "fisheye":
            model, params = "OPENCV_FISHEYE", [fx, fy, cx, cy, *n.D[:4]]
        else:
            k1, k2, p1, p2, k3 = n.D
            model, params = "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
        lines.append(f"{i} {model} {n.image_size[0]} {n.image_size[1]} " + " ".join(repr(float(p)) for p in params))
    return "\n".join(lines) + "\n"


def _ros_cam(n: _Native, name: str, R_rect: np.ndarray, P: np.ndarray) -> str:
    d = {
        "image_width": int(n.image_size[0]),
        "image_height": int(n.image_size[1]),
        "camera_name": name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in n.K.ravel()]},
        "distortion_model": "equidistant" if n.kind == "fisheye" else "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": int(n.D.size), "data": [float(x) for x in n.D]},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in R_rect.ravel()]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": [float(x) for x in P.ravel()]},
    }
    return _yaml_dump(d)


def _ros_texts(items: list[tuple[str, _Native]], rig: StereoRig | None, name: str) -> list[tuple[str, str]]:
    if rig is None:
        _, n = items[0]
        P = np.hstack([n.K, np.zeros((3, 1))])
        return [("", _ros_cam(n, name, np.eye(3), P))]
    from .rectify import rectifying_rotation

    R1, R2 = rectifying_rotation(rig)
    nl, nr = items[0][1], items[1][1]
    f = float(np.mean([nl.K[0, 0], nl.K[1, 1], nr.K[0, 0], nr.K[1, 1]]))
    cx, cy = (nl.image_size[0] - 1) / 2, (nl.image_size[1] - 1) / 2
    P1 = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0.0]])
    T = R2 @ rig.t  # right camera in the rectified frame: X_rect_r = X_rect_l + T, T = (-baseline, ~0, ~0)
    P2 = P1.copy()
    P2[0, 3] = f * T[0]
    P2[1, 3] = f * T[1]
    return [("-left", _ros_cam(nl, f"{name}/left", R1, P1)), ("-right", _ros_cam(nr, f"{name}/right", R2, P2))]


def export_camera(
    camera_or_rig: CameraModel | StereoRig,
    format: str,
    path: str | os.PathLike | None = None,
    *,
    name: str = "camera",
    theta_max_deg: float | None = None,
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
    for tag, text in texts:
        p = base.with_name(base.stem + tag + base.suffix) if tag else base
        res.files[str(p) if path is not None else p.name] = text
        if path is not None:
            res.written.append(_io.write_text(p, text))
    return res


# -- readers -------------------------------------------------------------------------------------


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


def _read_opencv(text: str, what: str, image_size=None) -> CameraModel | StereoRig:
    cv2 = _cv2()
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except cv2.error as exc:
        raise FileFormatError(f"{what}: OpenCV cannot parse it ({str(exc).strip().splitlines()[-1]})") from None

    def mat(key):
        node = fs.getNode(key)
        if node.empty():
            return None
        if node.isSeq():  # a plain list (OpenCV's stereo sample writes D1: [ ... ])
            return np.array([node.at(i).real() for i in range(node.size())], float)
        m = node.mat()
        if m is None:
            raise FileFormatError(f"{what}: {key} is not a matrix")
        return np.asarray(m, float)

    def num(key):
        node = fs.getNode(key)
        return None if node.empty() else int(node.real())

    def kind(key):
        node = fs.getNode(key)
        return "fisheye" if node.empty() else node.string()

    if mat("K") is not None:
        K, D = mat("K"), mat("D")
        if D is None:
            raise FileFormatError(f"{what}: has K but no D")
        size = (num("image_width"), num("image_height"))
        if None in size and image_size is not None:
            size = tuple(image_size)
        if None in size:
            raise FileFormatError(f"{what}: image_width / image_height are missing (give image_size=)")
        return _camera_of(_kind_of(kind("camera_model"), D, what), K, D, size, what)
    if mat("K1") is not None:
        out = []
        for i in (1, 2):
            K, D = mat(f"K{i}"), mat(f"D{i}")
            if K is None or D is None:
                raise FileFormatError(f"{what}: a rig file needs K1, D1, K2, D2")
            size = (num(f"image_width{i}") or num("image_width"), num(f"image_height{i}") or num("image_height"))
            if None in size and image_size is not None:
                size = tuple(image_size)
            if None in size:
                raise FileFormatError(f"{what}: image size missing (image_width{i} / image_height{i}; "
                                      "give image_size=)")
            out.append(_camera_of(_kind_of(kind(f"camera_model{i}") if not fs.getNode(f"camera_model{i}").empty()
                                           else kind("camera_model"), D, what), K, D, size, what))
        R, T = mat("R"), mat("T")
        if R is None or T is None:
            raise FileFormatError(f"{what}: a rig file needs R and T")
        try:
            return StereoRig(out[0], out[1], R, T.reshape(-1))
        except InputError as exc:
            raise FileFormatError(f"{what}: {exc}") from exc
    raise FileFormatError(f"{what}: no K (camera) or K1/K2 (rig) matrices")


def _kind_of(name: str, D: np.ndarray, what: str) -> str:
    name = (name or "fisheye").lower()
    if name in ("fisheye", "equidistant", "kannala_brandt", "pinhole-equi"):
        return "fisheye"
    if name in ("pinhole", "plumb_bob", "radtan", "pinhole-radtan"):
        return "pinhole"
    raise FileFormatError(f"{what}: camera model {name!r} is not supported (fisheye or pinhole)")


def _read_kalibr(d: dict, what: str) -> CameraModel | StereoRig:
    def cam(key):
        c = d.get(key)
        if not isinstance(c, dict):
            raise FileFormatError(f"{what}: {key} is not a mapping")
        for k in ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution"):
            if k not in c:
                raise FileFormatError(f"{what}: {key} lacks {k!r}")
        if c["camera_model"] != "pinhole":
            raise FileFormatError(f"{what}: {key}: camera_model {c['camera_model']!r} is not supported (pinhole)")
        try:
            fu, fv, pu, pv = (float(x) for x in c["intrinsics"])
            w, h = (int(x) for x in c["resolution"])
            D = np.array([float(x) for x in c["distortion_coeffs"]])
        except (TypeError, ValueError):
            raise FileFormatError(f"{what}: {key}: intrinsics must be 4 numbers, resolution 2 integers") from None
        dm = c["distortion_model"]
        if dm in ("equidistant", "equi"):
            k = "fisheye"
        elif dm in ("radtan", "none"):
            k = "pinhole"
            D = np.zeros(4) if dm == "none" else D
        else:
            raise FileFormatError(f"{what}: {key}: distortion_model {dm!r} is not supported (equidistant, radtan)")
        K = np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1.0]])
        return _camera_of(k, K, D, (w, h), f"{what} {key}")

    c0 = cam("cam0")
    if "cam1" not in d:
        return c0
    c1 = cam("cam1")
    T = d["cam1"].get("T_cn_cnm1")
    try:
        T = np.array(T, float)
    except (TypeError, ValueError):
        raise FileFormatError(f"{what}: cam1 T_cn_cnm1 must be a 4 x 4 matrix of numbers") from None
    if T.shape != (4, 4):
        raise FileFormatError(f"{what}: cam1 T_cn_cnm1 must be 4 x 4, got shape {T.shape}")
    try:
        return StereoRig(c0, c1, T[:3, :3], T[:3, 3])
    except InputError as exc:
        raise FileFormatError(f"{what}: {exc}") from exc


def _read_colmap(text: str, what: str, camera_id: int | None) -> CameraModel:
    rows = {}
    for ln in text.splitlines():
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        tok = ln.split()
        try:
            cid, model, w, h = int(tok[0]), tok[1], int(tok[2]), int(tok[3])
            params = np.array([float(x) for x in tok[4:]])
        except (ValueError, IndexError):
            raise FileFormatError(f"{what}: malformed camera line {ln.strip()!r}") from None
        rows[cid] = (model, (w, h), params)
    if not rows:
        raise FileFormatError(f"{what}: no camera lines")
    if camera_id is None:
        if len(rows) > 1:
            raise FileFormatError(f"{what}: holds cameras {sorted(rows)}; say which (camera_id=)")
        camera_id = next(iter(rows))
    if camera_id not in rows:
        raise FileFormatError(f"{what}: no camera {camera_id} (it holds {sorted(rows)})")
    model, size, p = rows[camera_id]
    need = {"OPENCV_FISHEYE": 8, "FULL_OPENCV": 12, "OPENCV": 8, "PINHOLE": 4, "SIMPLE_PINHOLE": 3}
    if model not in need:
        raise FileFormatError(f"{what}: COLMAP model {model!r} is not supported ({', '.join(need)})")
    if p.size != need[model]:
        raise FileFormatError(f"{what}: {model} takes {need[model]} parameters, got {p.size}")
    if model == "SIMPLE_PINHOLE":
        p = np.array([p[0], p[0], p[1], p[2]])
    fx, fy, cx, cy = p[:4]
    K = np.array([[fx, 0, cx - COLMAP_PIXEL_OFFSET], [0, fy, cy - COLMAP_PIXEL_OFFSET], [0, 0, 1.0]])
    if model == "OPENCV_FISHEYE":
        return _camera_of("fisheye", K, p[4:8], size, what)
    if model == "FULL_OPENCV":
        if np.any(p[9:12] != 0):
            raise FileFormatError(f"{what}: FULL_OPENCV with rational terms k4..k6 is not supported")
        return _camera_of("pinhole", K, p[4:9], size, what)
    D = np.zeros(5)
    if model == "OPENCV":
        D[:4] = p[4:8]
    return _camera_of("pinhole", K, D, size, what)


def _ros_matrix(d: dict, key: str, shape: tuple[int, int], what: str) -> np.ndarray:
    m = d.get(key)
    if not isinstance(m, dict) or "data" not in m:
        raise FileFormatError(f"{what}: {key} must be a mapping with rows, cols, data")
    try:
        a = np.array([float(x) for x in m["data"]])
    except (TypeError, ValueError):
        raise FileFormatError(f"{what}: {key} data must be numbers") from None
    if shape[0] * shape[1] and a.size != shape[0] * shape[1]:
        raise FileFormatError(f"{what}: {key} must hold {shape[0] * shape[1]} numbers, got {a.size}")
    return a.reshape(shape) if shape[0] * shape[1] else a


def _read_ros(d: dict, what: str, distortion_model: str | None) -> tuple[CameraModel, np.ndarray, np.ndarray, list]:
    for k in ("image_width", "image_height", "camera_matrix", "distortion_model", "distortion_coefficients"):
        if k not in d:
            raise FileFormatError(f"{what}: lacks {k!r}")
    K = _ros_matrix(d, "camera_matrix", (3, 3), what)
    D = _ros_matrix(d, "distortion_coefficients", (0, 0), what)
    notes = []
    dm = distortion_model or str(d["distortion_model"])
    if distortion_model is None and dm == "plumb_bob" and D.size == 4:
        # camera_calibration's fisheye calibrator (as in this project's real data set) labels its
        # four k1..k4 coefficients plumb_bob; plumb_bob itself has five
        dm = "equidistant"
        notes.append("4 coefficients labelled plumb_bob read as the fisheye (equidistant) model")
    if dm in ("equidistant", "kannala_brandt", "fisheye"):
        kind = "fisheye"
    elif dm in ("plumb_bob", "radtan"):
        kind = "pinhole"
    elif dm == "rational_polynomial" and D.size == 8 and np.all(D[5:] == 0):
        kind, D = "pinhole", D[:5]
    else:
        raise FileFormatError(f"{what}: distortion_model {dm!r} with {D.size} coefficients is not supported "
                              "(equidistant, plumb_bob)")
    try:
        size = (int(d["image_width"]), int(d["image_height"]))
    except (TypeError, ValueError):
        raise FileFormatError(f"{what}: image_width / image_height must be integers") from None
    cam = _camera_of(kind, K, D, size, what)
    R = _ros_matrix(d, "rectification_matrix", (3, 3), what) if "rectification_matrix" in d else np.eye(3)
    P = _ros_matrix(d, "projection_matrix", (3, 4), what) if "projection_matrix" in d else None
    if notes:
        cam.meta["import_notes"] = notes
    return cam, R, P, notes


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
    text = _io.read_text(path, "camera file")
    try:
        fmt = fmt or _detect_format(text)
    except FileFormatError as exc:
        raise FileFormatError(f"{path}: {exc}") from None
    what = str(path)
    if fmt == "json":
        d = _io.read_json(path, "camera file")
        if isinstance(d, dict) and d.get("format") == "stereo-fisheye/rig":
            return StereoRig.from_dict(d)
        return CameraModel.from_dict(d)
    if fmt == "opencv":
        return _read_opencv(text, what, image_size)
    if fmt == "colmap":
        return _read_colmap(text, what, camera_id)
    d = _io.read_structured(path, "camera file")
    if not isinstance(d, dict):
        raise FileFormatError(f"{what}: not a YAML mapping")
    if fmt == "kalibr":
        return _read_kalibr(d, what)
    return _read_ros(d, what, distortion_model)[0]


def _import_ros_pair(left, right, distortion_model) -> StereoRig:
    cams = []
    for p in (left, right):
        d = _io.read_structured(p, "camera_info file")
        if not isinstance(d, dict):
            raise FileFormatError(f"{p}: not a YAML mapping")
        cam, R, P, _ = _read_ros(d, str(p), distortion_model)
        if P is None:
            raise FileFormatError(f"{p}: a stereo camera_info needs projection_matrix")
        cams.append((cam, R, P))
    (cl, R1, P1), (cr, R2, P2) = cams
    if not (P2[0, 0] > 0 and P2[1, 1] > 0):
        raise FileFormatError(f"{right}: projection_matrix has no focal length")
    T = np.array([P2[0, 3] / P2[0, 0], P2[1, 3] / P2[1, 1], 0.0]) - np.array([P1[0, 3] / P1[0, 0], P1[1, 3] / P1[1, 1], 0.0])
    try:
        from .rig import check_rotation

        R1 = check_rotation(R1, f"{left} rectification_matrix")
        R2 = check_rotation(R2, f"{right} rectification_matrix")
        # X_rect_r = X_rect_l + T with X_rect_l = R1 X_l, X_rect_r = R2 X_r
        return StereoRig(cl, cr, R2.T @ R1, R2.T @ T)
    except InputError as exc:
        raise FileFormatError(str(exc)) from exc
