"""Kalibr's camchain YAML (``pinhole`` + ``equidistant`` cameras, ``T_cn_cnm1``): writing and reading."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..camera import CameraModel
from ..errors import FileFormatError, InputError
from ..rig import StereoRig
from .native import _camera_of, _homogeneous, _Native, _yaml_dump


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
