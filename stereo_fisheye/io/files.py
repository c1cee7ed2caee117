"""Files in and out: images, JSON, YAML — the only module that touches the file system.

Every writer is atomic (write to a temporary file in the same folder, then ``os.replace``), so an
interrupted run never leaves a half-written file, and :mod:`.guard` (the output guard) hears of every file
written, so that a failed call can take its outputs back.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from ..errors import FileFormatError
from .guard import note_write

MAX_TEXT_FILE_BYTES = 32 * 1024 * 1024  # camera/rig/target/truth files are small; refuse giants


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp")


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files of a folder in natural sort order (``img2`` before ``img10``)."""
    d = Path(folder)
    if not d.is_dir():
        raise FileFormatError(f"{d}: not a folder")
    files = [f for f in d.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=natural_key)


def natural_key(path: str | os.PathLike) -> list:
    import re

    name = Path(path).name
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write bytes atomically: a temporary file in the same folder, then ``os.replace``."""
    return write_chunks(path, (data,))


def write_chunks(path: str | os.PathLike, chunks: Iterable[bytes | str]) -> Path:
    """Write ``chunks`` (bytes, or text as UTF-8) one after the other, atomically (as :func:`write_bytes`):
    a large file written as it is made, never held whole in memory.  An exception from ``chunks``
    leaves nothing behind."""
    p = Path(path)
    new_dirs = _make_parents(p)
    existed = p.exists()
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=str(p.parent))
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual permissions
        with os.fdopen(fd, "wb") as fh:
            for c in chunks:
                fh.write(c.encode("utf-8") if isinstance(c, str) else c)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    note_write(p, existed, new_dirs)
    return p


def _make_parents(p: Path) -> list[Path]:
    """Create the missing folders above ``p``; returns those created, outermost first."""
    missing = []
    d = p.parent
    while not d.exists() and d != d.parent:
        missing.append(d)
        d = d.parent
    p.parent.mkdir(parents=True, exist_ok=True)
    return list(reversed(missing))


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def to_json(obj: Any) -> str:
    """JSON text of ``obj`` (NumPy arrays as lists; NaN written as null)."""
    return json.dumps(_nan_to_none(obj), indent=2, default=_json_default, allow_nan=False)


def _nan_to_none(o: Any):
    if isinstance(o, float):  # np.float64 too (a float subclass); math.isfinite: no NumPy call per number
        return o if math.isfinite(o) else None
    if isinstance(o, np.ndarray):
        if o.dtype.kind == "f":
            return _nan_to_none(o.tolist())
        return o.tolist()
    if isinstance(o, dict):
        return {k: _nan_to_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_nan_to_none(v) for v in o]
    if isinstance(o, np.floating):
        return _nan_to_none(float(o))
    return o


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as JSON, atomically."""
    return write_text(path, to_json(obj) + "\n")


def read_text(path: str | os.PathLike, what: str = "file") -> str:
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"{p}: no such {what}")
    size = p.stat().st_size
    if size > MAX_TEXT_FILE_BYTES:
        raise FileFormatError(f"{p}: {size} bytes is far too large for a {what}")
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise FileFormatError(f"{p}: not UTF-8 text, so not a {what} ({exc})") from exc


def read_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """Parse a JSON file; malformed or hostile content raises :class:`FileFormatError`."""
    text = read_text(path, what)
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise FileFormatError(f"{path}: not valid JSON for a {what} ({exc})") from exc


def read_structured(path: str | os.PathLike, what: str = "file") -> Any:
    """Parse a YAML or JSON file with ``yaml.safe_load`` (JSON is YAML)."""
    import yaml

    text = read_text(path, what)
    if text.count("&") > 1000 or text.count("*") > 10000:
        raise FileFormatError(f"{path}: too many YAML anchors/aliases for a {what}; refusing to expand it")
    try:
        return yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError) as exc:
        raise FileFormatError(f"{path}: not valid YAML/JSON for a {what} ({exc})") from exc


class JsonSpool:
    """Records (JSON-able dicts) kept on disk instead of in memory: appended as they come, read
    back by key in any order.  The file is hidden (``.<name>.part``: a killed run's leftover is
    removed with the other partial writes) and deleted by :meth:`close`.  Only the key -> offset
    table stays in memory."""

    def __init__(self, folder: str | os.PathLike, name: str):
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".part", dir=str(folder))
        self.path = Path(tmp)
        self._fh = os.fdopen(fd, "w+b")
        self._at: dict[str, int] = {}

    def put(self, key: str, record: dict) -> None:
        """Store ``record`` under ``key`` (a later put of the same key replaces it)."""
        self._fh.seek(0, os.SEEK_END)
        self._at[key] = self._fh.tell()
        self._fh.write(json.dumps(_nan_to_none(record), default=_json_default, allow_nan=False).encode("utf-8") + b"\n")

    def __contains__(self, key: str) -> bool:
        return key in self._at

    def get(self, key: str) -> dict:
        self._fh.flush()
        self._fh.seek(self._at[key])
        return json.loads(self._fh.readline())

    def iter(self, keys: Iterable[str]) -> Iterator[dict]:
        """The records of ``keys``, in that order."""
        for k in keys:
            yield self.get(k)

    def close(self) -> None:
        try:
            self._fh.close()
        finally:
            try:
                self.path.unlink()
            except OSError:
                pass

