"""ROS ``camera_info`` YAML (one file per camera, with the rectification of a stereo pair): writing and
reading."""

from __future__ import annotations

import numpy as np

from ..camera import CameraModel
from ..errors import FileFormatError, InputError
from ..io.files import read_structured
from ..rig import StereoRig
from .native import _camera_of, _Native, _yaml_dump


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
    from ..rectify.rig import rectifying_rotation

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


def _import_ros_pair(left, right, distortion_model) -> StereoRig:
    cams = []
    for p in (left, right):
        d = read_structured(p, "camera_info file")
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
        from ..geometry.so3 import check_rotation

        R1 = check_rotation(R1, f"{left} rectification_matrix")
        R2 = check_rotation(R2, f"{right} rectification_matrix")
        # X_rect_r = X_rect_l + T with X_rect_l = R1 X_l, X_rect_r = R2 X_r
        return StereoRig(cl, cr, R2.T @ R1, R2.T @ T)
    except InputError as exc:
        raise FileFormatError(str(exc)) from exc
