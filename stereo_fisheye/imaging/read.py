"""Reading and writing images: safe decoding (grey, colour, 16-bit), the one grey conversion and atomic
writes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, InputError
from ..io.files import write_bytes


def _cv2():
    import cv2

    return cv2


def read_image(path: str | os.PathLike, grey: bool = False) -> np.ndarray:
    """Read an image file as a NumPy array (8 or 16 bit, grey or BGR), unchanged.

    Raises
    ------
    FileFormatError
        If the file does not exist, is empty, or is not an image OpenCV can decode; the message
        names the file.
    """
    cv2 = _cv2()
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"{p}: no such image file")
    data = np.fromfile(str(p), dtype=np.uint8)
    if data.size == 0:
        raise FileFormatError(f"{p}: the file is empty")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError(f"{p}: not a readable image (corrupt, truncated or an unknown format)")
    if grey and img.ndim == 3:
        img = to_grey(img)
    return img


def to_grey(img: np.ndarray) -> np.ndarray:
    """Grey version of a grey, BGR or BGRA image: the one grey conversion of the package.

    uint8, uint16 and float32 keep their dtype; other numeric types become float32 first (what
    OpenCV converts).  A single-channel (H, W, 1) image loses its channel axis.
    """
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 1:
        return img[..., 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        cv2 = _cv2()
        src = img if img.dtype in (np.uint8, np.uint16, np.float32) else img.astype(np.float32)
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(np.ascontiguousarray(src), code)
    raise InputError(f"image: expected (H, W), (H, W, 3) or (H, W, 4), got shape {img.shape}")


def write_image(path: str | os.PathLike, img: np.ndarray) -> Path:
    """Write an image atomically; the format follows the suffix."""
    cv2 = _cv2()
    p = Path(path)
    suffix = p.suffix.lower() or ".png"
    ok, buf = cv2.imencode(suffix, np.ascontiguousarray(img))
    if not ok:
        raise InputError(f"{p}: cannot encode an image of shape {img.shape}, dtype {img.dtype} as {suffix}")
    return write_bytes(p, buf.tobytes())
