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
    size = header_size(data[:HEADER_BYTES].tobytes())
    limit = max_image_pixels()
    if size is not None and size[0] * size[1] > limit:
        raise FileFormatError(
            f"{p}: its header says {size[0]} x {size[1]} pixels, more than the limit of {limit:,} pixels "
            f"(raise it with the environment variable {MAX_PIXELS_ENV})")
    try:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # OpenCV's own limits (CV_IO_MAX_IMAGE_PIXELS), a codec's refusal
        raise FileFormatError(f"{p}: OpenCV cannot decode it ({' '.join(str(exc).split())[-160:]})") from None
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
    """Write an image atomically; the format follows the suffix, and the image keeps its depth.

    8-bit images go to any format; 16-bit ones to PNG, TIFF and PNM, and are refused (not
    saturated) by 8-bit formats such as JPEG; float images stay float in TIFF and are scaled
    explicitly elsewhere — values in [0, 1] to the format's full range (65535 in PNG/PNM, 255 in
    8-bit formats), NaN to 0 — and refused when their values lie outside [0, 1].
    """
    cv2 = _cv2()
    p = Path(path)
    suffix = p.suffix.lower() or ".png"
    img = _encodable(p, np.asarray(img))
    ok, buf = cv2.imencode(suffix, np.ascontiguousarray(img))
    if not ok:
        raise InputError(f"{p}: cannot encode an image of shape {img.shape}, dtype {img.dtype} as {suffix}")
    return write_bytes(p, buf.tobytes())


SIXTEEN_BIT_SUFFIXES = (".png", ".tif", ".tiff", ".pgm", ".ppm", ".pnm")
FLOAT_SUFFIXES = (".tif", ".tiff", ".exr", ".pfm")


def check_image_format(path: str | os.PathLike, img: np.ndarray) -> None:
    """Raise :class:`InputError` if ``img``'s depth cannot be written to ``path``'s format without
    loss (checked before the work that makes the output; :func:`write_image` checks again)."""
    _encodable(Path(path), np.asarray(img), dry=True)


def _encodable(p: Path, img: np.ndarray, dry: bool = False) -> np.ndarray:
    suffix = p.suffix.lower() or ".png"
    kind = img.dtype.kind
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        if suffix in SIXTEEN_BIT_SUFFIXES:
            return img
        raise InputError(f"{p}: a 16-bit image cannot be written as {suffix} (8 bits) without losing its depth; "
                         f"write {', '.join(SIXTEEN_BIT_SUFFIXES[:3])} instead")
    if kind == "f":
        if suffix in FLOAT_SUFFIXES:
            return img if dry else img.astype(np.float32, copy=False)
        if dry:
            return img
        finite = img[np.isfinite(img)]
        if finite.size and (finite.min() < -1e-6 or finite.max() > 1 + 1e-6):
            raise InputError(f"{p}: a float image with values in [{finite.min():.4g}, {finite.max():.4g}] (not "
                             f"[0, 1]) cannot be written as {suffix} without choosing a scale; write .tif to keep it")
        top, dtype = (65535, np.uint16) if suffix in SIXTEEN_BIT_SUFFIXES else (255, np.uint8)
        return np.round(np.clip(np.nan_to_num(img, nan=0.0), 0.0, 1.0) * top).astype(dtype)
    if kind == "b":
        return img.astype(np.uint8) * 255
    raise InputError(f"{p}: cannot write an image of dtype {img.dtype} (8-bit, 16-bit or float images only)")


# -- image size from the header, before decoding ------------------------------------------------

MAX_PIXELS_ENV = "STEREO_FISHEYE_MAX_IMAGE_PIXELS"
DEFAULT_MAX_IMAGE_PIXELS = 150_000_000
HEADER_BYTES = 1 << 16


def max_image_pixels() -> int:
    """The largest image (width x height) :func:`read_image` decodes: ``$STEREO_FISHEYE_MAX_IMAGE_PIXELS``
    or 150 million."""
    text = os.environ.get(MAX_PIXELS_ENV)
    if not text:
        return DEFAULT_MAX_IMAGE_PIXELS
    try:
        v = int(float(text))
    except ValueError:
        raise InputError(f"{MAX_PIXELS_ENV}={text!r}: expected a number of pixels") from None
    if v < 1:
        raise InputError(f"{MAX_PIXELS_ENV}={text!r}: must be positive")
    return v


def header_size(head: bytes) -> tuple[int, int] | None:
    """(width, height) from the first bytes of a PNG, JPEG, TIFF, BMP, PNM or WebP file; None when
    the header does not say (an unknown format, or one whose size lies further in)."""
    import struct

    try:
        if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
            return struct.unpack(">II", head[16:24])
        if head[:2] == b"BM" and len(head) >= 26:
            w, h = struct.unpack("<ii", head[18:26])
            return abs(w), abs(h)
        if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
            chunk = head[12:16]
            if chunk == b"VP8X":
                w = int.from_bytes(head[24:27], "little") + 1
                h = int.from_bytes(head[27:30], "little") + 1
                return w, h
            if chunk == b"VP8 ":
                w, h = struct.unpack("<HH", head[26:30])
                return w & 0x3FFF, h & 0x3FFF
            if chunk == b"VP8L":
                b = int.from_bytes(head[21:25], "little")
                return (b & 0x3FFF) + 1, ((b >> 14) & 0x3FFF) + 1
            return None
        if head[:2] in (b"II", b"MM"):
            return _tiff_size(head)
        if head[:2] == b"\xff\xd8":
            return _jpeg_size(head)
        if head[:1] == b"P" and head[1:2] in b"123456":
            return _pnm_size(head)
    except (struct.error, IndexError, ValueError):
        return None
    return None


def _jpeg_size(head: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 < len(head):
        if head[i] != 0xFF:
            return None
        marker = head[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg = int.from_bytes(head[i + 2:i + 4], "big")
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            h = int.from_bytes(head[i + 5:i + 7], "big")
            w = int.from_bytes(head[i + 7:i + 9], "big")
            return w, h
        i += 2 + seg
    return None


def _tiff_size(head: bytes) -> tuple[int, int] | None:
    import struct

    e = "<" if head[:2] == b"II" else ">"
    if struct.unpack(e + "H", head[2:4])[0] != 42:
        return None
    off = struct.unpack(e + "I", head[4:8])[0]
    n = struct.unpack(e + "H", head[off:off + 2])[0]
    size: dict[int, int] = {}
    for k in range(n):
        tag, typ, _count, value = struct.unpack(e + "HHI4s", head[off + 2 + 12 * k: off + 14 + 12 * k])
        if tag in (256, 257):
            size[tag] = struct.unpack(e + ("H" if typ == 3 else "I"), value[: 2 if typ == 3 else 4])[0]
    return (size[256], size[257]) if len(size) == 2 else None


def _pnm_size(head: bytes) -> tuple[int, int] | None:
    tokens: list[bytes] = []
    for line in head[2:].split(b"\n"):
        line = line.split(b"#", 1)[0]
        tokens.extend(line.split())
        if len(tokens) >= 2:
            return int(tokens[0]), int(tokens[1])
    return None
