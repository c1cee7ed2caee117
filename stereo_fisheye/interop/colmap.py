"""COLMAP's ``cameras.txt``: writing our cameras as COLMAP models and reading them back (COLMAP puts
the centre of the top-left pixel at (0.5, 0.5))."""

from __future__ import annotations

import numpy as np

from ..camera import CameraModel
from ..errors import FileFormatError
from .native import _camera_of, _Native

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP: centre of the top-left pixel at (0.5, 0.5)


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
