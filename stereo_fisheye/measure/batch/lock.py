"""The output folder's lock and partial writes: one process measures into a folder at a time; leftovers
of an interrupted run are removed."""

from __future__ import annotations

import datetime as _dt
import json
import os
import socket
from pathlib import Path
from typing import Any, Mapping

from ...errors import FileFormatError, InputError
from ...io.files import read_json
from .records import BATCH_FORMAT, LOCK, MANIFEST, RECTIFIED, RESULTS, read_result


class _FolderLock:
    """An exclusive lock on an output folder (a file created with O_EXCL naming host and pid).

    A lock left by a process of this host that no longer runs is taken over; one held by a live
    process, or by another host, is refused.
    """

    def __init__(self, out: Path):
        self.path = out / LOCK
        self.held = False

    def acquire(self) -> None:
        me = {"host": socket.gethostname(), "pid": os.getpid(),
              "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                other = self._holder()
                if other and other.get("host") == me["host"] and not _pid_alive(other.get("pid")):
                    try:
                        os.unlink(self.path)  # stale: its process is gone
                    except FileNotFoundError:
                        pass
                    continue
                who = f"pid {other.get('pid')} on {other.get('host')}" if other else "an unknown process"
                raise InputError(
                    f"{self.path.parent} is in use by another measure-batch run ({who}); wait for it, or if "
                    f"it is no longer running remove {self.path}") from None
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(me))
            self.held = True
            return
        raise InputError(f"cannot lock {self.path.parent}")  # pragma: no cover - lost a race twice

    def _holder(self) -> dict | None:
        try:
            d = json.loads(self.path.read_text())
            return d if isinstance(d, dict) else None
        except (OSError, ValueError):
            return None

    def release(self) -> None:
        if self.held:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            self.held = False


def _pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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
