"""The output folder's lock and partial writes: one process measures into a folder at a time; leftovers
of an interrupted run are removed."""

from __future__ import annotations

import datetime as _dt
import json
import os
import socket
from pathlib import Path
from typing import Mapping

from ...errors import FileFormatError, InputError
from ...io.files import read_json
from .records import BATCH_FORMAT, LOCK, MANIFEST, RECTIFIED, RESULTS, read_result


class _FolderLock:
    """An exclusive lock on an output folder, correct under races and crashes.

    The lock is an advisory ``flock`` on the file ``.measure-batch.lock`` in the folder, which also
    names its holder (host, pid, start).  The kernel drops the lock when its process ends, however
    it ends (SIGKILL included), so a lock left by a dead process is no lock: the next run takes it,
    and when several race for it exactly one wins.  The holder removes the file on release (only
    the file it locked: a waiter that opened the old file sees it is gone and tries again), and a
    lock object that does not hold the lock releases nothing.
    """

    def __init__(self, out: Path):
        self.path = out / LOCK
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        import fcntl

        me = {"host": socket.gethostname(), "pid": os.getpid(),
              "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
        for _ in range(1000):  # each retry means the holder released in between: bounded in practice
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                other = self._holder()
                who = f"pid {other.get('pid')} on {other.get('host')}" if other else "another process"
                raise InputError(
                    f"{self.path.parent} is in use by another measure-batch run ({who}); wait for it to "
                    "finish") from None
            except OSError:
                os.close(fd)
                raise
            if not self._is_our_file(fd):  # released (and removed) between our open and our lock
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(me).encode("utf-8"), 0)
            self._fd = fd
            return
        raise InputError(f"cannot lock {self.path.parent}: its lock file keeps changing")  # pragma: no cover

    def _is_our_file(self, fd: int) -> bool:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return False
        mine = os.fstat(fd)
        return (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino)

    def _holder(self) -> dict | None:
        try:
            d = json.loads(self.path.read_text())
            return d if isinstance(d, dict) else None
        except (OSError, ValueError):
            return None

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if self._is_our_file(fd):
                os.unlink(self.path)
        except OSError:
            pass
        finally:
            os.close(fd)  # drops the flock


def _remove_partial_writes(out: Path) -> int:
    """Delete the temporary files of atomic writes that a killed run left behind."""
    n = 0
    for d in (out, out / RESULTS, out / RECTIFIED / "left", out / RECTIFIED / "right"):
        if d.is_dir():
            for f in d.glob(".*.part"):
                try:
                    f.unlink()
                    n += 1
                except OSError:
                    pass
    return n


def _check_folder_rig(out: Path, rig_fp: str, force: bool) -> None:
    """Refuse an output folder that holds results of another rig (unless ``force``: remove them)."""
    man_path = out / MANIFEST
    other = None
    if man_path.exists():
        try:
            man = read_json(man_path, "batch manifest")
            other = man.get("rig_fingerprint") if isinstance(man, dict) and man.get("format") == BATCH_FORMAT else "?"
        except FileFormatError:
            other = "?"
    if other is not None and other != rig_fp:
        if not force:
            what = "an unreadable batch manifest" if other == "?" else f"results of another rig ({other[:12]})"
            raise InputError(f"{out} holds {what}; use another output folder, or --force to replace them")
    # the manifest may be gone while results remain: look at them too
    stale = []
    res = out / RESULTS
    if res.is_dir():
        for f in res.glob("*.json"):
            rec = read_result(f)
            if rec is not None and rec.get("rig_fingerprint") != rig_fp:
                if not force:
                    raise InputError(f"{out} holds results of another rig (e.g. {f.name}); use another output "
                                     "folder, or --force to replace them")
                stale.append((f, rec))
    for f, rec in stale:
        for o in (rec.get("outputs") or {}).values():
            if isinstance(o, Mapping) and isinstance(o.get("path"), str):
                p = (out / o["path"]).resolve()
                if out.resolve() in p.parents:
                    p.unlink(missing_ok=True)
        f.unlink(missing_ok=True)
