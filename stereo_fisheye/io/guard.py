"""The one output guard: every file a call will write is checked before any work, and what the call
wrote is taken back if it fails.

A call (a CLI verb, or an API writer) lists its inputs and then every output it will write —
derived names included (``OUT-left.yaml``, ``OUT/rectified/left/0001.png``, synth's images).  An
output is refused, with one line naming it, when it

* resolves to one of the inputs (by path or by being the same file through a link) — always;
* already exists and the caller did not allow overwriting (``--overwrite`` on the command line);
* is a folder, lies under a file, has a name the file system cannot hold, or lies in a folder that
  cannot be written;
* is named twice by the same call.

While a guard is active (``with guard:``) every atomic write of :mod:`stereo_fisheye.io.files` is
recorded; if the block raises, the files and folders the call created are removed again, so a
failed call leaves no partial output behind.
"""

from __future__ import annotations

import contextvars
import os
from pathlib import Path
from typing import Iterable

from ..errors import InputError

NAME_MAX = 255  # bytes of one path component on the usual file systems (ext4, xfs, APFS, NTFS)

# the guard whose block is running, if any (io.files.write_bytes reports to it)
_ACTIVE: contextvars.ContextVar["OutputGuard | None"] = contextvars.ContextVar("stereo_fisheye_guard", default=None)


def _resolve(path: Path) -> Path:
    try:
        return path.resolve()
    except (RuntimeError, OSError) as exc:  # a symlink loop (RuntimeError before Python 3.13)
        raise InputError(f"{path}: cannot resolve the path ({exc})") from None


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except (OSError, RuntimeError):
        return None
    return (st.st_dev, st.st_ino)


class OutputGuard:
    """Checks a call's outputs against its inputs and the file system, before any work.

    Parameters
    ----------
    inputs : paths the call reads (files; a folder given here protects only itself)
    overwrite : allow replacing existing files that are not inputs (inputs are never replaced)
    flag : how the caller names the permission to overwrite, for the error message
    """

    def __init__(self, inputs: Iterable[str | os.PathLike] = (), *, overwrite: bool = False,
                 flag: str = "--overwrite"):
        self.overwrite = bool(overwrite)
        self.flag = flag
        self._inputs: dict[Path, Path] = {}
        self._inodes: dict[tuple[int, int], Path] = {}
        self.planned: dict[Path, str] = {}
        self.created: list[Path] = []
        self.created_dirs: list[Path] = []
        self._token = None
        self.add_inputs(inputs)

    # -- inputs --------------------------------------------------------------------------------
    def add_inputs(self, inputs: Iterable[str | os.PathLike]) -> None:
        for i in inputs:
            if i is None:
                continue
            p = Path(i)
            self._inputs[_resolve(p)] = p
            ident = _identity(p)
            if ident is not None:
                self._inodes[ident] = p

    def is_input(self, path: str | os.PathLike) -> bool:
        p = Path(path)
        return _resolve(p) in self._inputs or (_identity(p) or (-1, -1)) in self._inodes

    # -- outputs -------------------------------------------------------------------------------
    def add(self, path: str | os.PathLike, what: str = "output") -> Path:
        """Check one output file; returns it as a Path."""
        p = Path(path)
        for part in p.parts:
            if len(os.fsencode(part)) > NAME_MAX:
                raise InputError(f"{what} {p}: the name {part[:40]}... is longer than {NAME_MAX} bytes, "
                                 "more than a file system holds")
        r = _resolve(p)
        if r in self._inputs or (_identity(p) or (-1, -1)) in self._inodes:
            src = self._inputs.get(r) or self._inodes.get(_identity(p))
            raise InputError(f"{what} {p} is one of the inputs ({src}); refusing to overwrite an input")
        if r in self.planned:
            raise InputError(f"{what} {p} is also the {self.planned[r]} of this call; give another name")
        if p.is_dir():
            raise InputError(f"{what} {p} is a folder; give a file name")
        if p.exists() or p.is_symlink():
            if not self.overwrite:
                raise InputError(f"{what} {p} already exists; pass {self.flag} to replace it")
        self._check_parent(p, what)
        self.planned[r] = what
        return p

    def add_folder(self, path: str | os.PathLike, what: str = "output folder") -> Path:
        """Check a folder the call writes into (created if missing)."""
        p = Path(path)
        for part in p.parts:
            if len(os.fsencode(part)) > NAME_MAX:
                raise InputError(f"{what} {p}: a name is longer than {NAME_MAX} bytes")
        r = _resolve(p)
        if r in self._inputs and not p.is_dir():
            raise InputError(f"{what} {p} is the input {self._inputs[r]}")
        if p.exists() and not p.is_dir():
            raise InputError(f"{what} {p} exists and is not a folder")
        self._check_parent(p / "x", what)
        return p

    def _check_parent(self, p: Path, what: str) -> None:
        parent = p.parent
        while not parent.exists() and not parent.is_symlink():
            if parent == parent.parent:
                break
            parent = parent.parent
        if parent.is_symlink() and not parent.exists():
            raise InputError(f"{what} {p}: {parent} is a broken link")
        if not parent.is_dir():
            raise InputError(f"{what} {p}: {parent} is a file, not a folder")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise InputError(f"{what} {p}: the folder {parent} is not writable")

    # -- taking back a failed call -------------------------------------------------------------
    def __enter__(self) -> "OutputGuard":
        self._token = _ACTIVE.set(self)
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._token is not None:
            _ACTIVE.reset(self._token)
            self._token = None
        if exc_type is not None:
            self.rollback()
        return False

    def rollback(self) -> None:
        """Remove the files and (then empty) folders this guard saw created."""
        for f in reversed(self.created):
            try:
                f.unlink()
            except OSError:
                pass
        for d in reversed(self.created_dirs):
            try:
                d.rmdir()
            except OSError:
                pass
        self.created.clear()
        self.created_dirs.clear()

    def _wrote(self, path: Path, existed: bool, new_dirs: list[Path]) -> None:
        if not existed:
            self.created.append(path)
        self.created_dirs.extend(new_dirs)


def note_write(path: Path, existed: bool, new_dirs: list[Path]) -> None:
    """Called by the atomic writers after a file is in place."""
    g = _ACTIVE.get()
    if g is not None:
        g._wrote(path, existed, new_dirs)


def check_output(out: str | os.PathLike, inputs: Iterable[str | os.PathLike], *, overwrite: bool = True) -> Path:
    """Refuse an output path that is (or resolves to) one of the inputs, is a folder, or lies where
    nothing can be written; with ``overwrite=False`` also one that exists."""
    return OutputGuard(inputs, overwrite=overwrite).add(out)


def guard_write(path: str | os.PathLike, inputs: Iterable = ()) -> Path:
    """What an API writer calls before writing: ``path`` may replace an existing file (as Python
    writers do) but never one of ``inputs`` (those that are files), a folder, or a path under a file."""
    files = [i for i in inputs if isinstance(i, (str, os.PathLike)) and Path(i).is_file()]
    return OutputGuard(files, overwrite=True).add(path)
