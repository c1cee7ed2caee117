"""OpenCV's YAML / JSON camera and stereo files (``cv2.FileStorage`` layout): writing and reading."""

from __future__ import annotations

import numpy as np

from ..camera import CameraModel
from ..errors import FileFormatError, InputError
from ..rig import StereoRig
from .kalibr import _kind_of
from .native import _camera_of, _cv2, _Native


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
