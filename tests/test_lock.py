"""The batch folder's lock under races and crashes: concurrent processes, a killed holder, a stale
file, release by a non-owner."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stereo_fisheye.errors import InputError
from stereo_fisheye.measure.batch.lock import _FolderLock
from stereo_fisheye.measure.batch.records import LOCK


def _contender(trials: list[tuple[str, float]], results) -> None:
    """For each trial ``(folder, start)``: try to take the lock once at ``start``; inside it, claim a
    marker that only one may hold.  Puts ``(trial, outcome)``."""
    from pathlib import Path

    for k, (folder, start) in enumerate(trials):
        results.put((k, _attempt(Path(folder), start)))


def _attempt(folder, start: float) -> str:
    lock = _FolderLock(folder)
    time.sleep(max(0.0, start - time.time() - 0.05))
    while time.time() < start:  # the last 50 ms spun, so that the contenders start together
        pass
    try:
        lock.acquire()
    except InputError:
        return "refused"
    marker = os.path.join(folder, "inside")
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        lock.release()
        return "TWO HOLDERS"
    time.sleep(0.2)
    os.close(fd)
    os.unlink(marker)
    lock.release()
    return "held"


def test_concurrent_processes_take_a_stale_lock_one_at_a_time(tmp_path):
    # 10 trials, each a stale lock (a dead process's) that 8 processes try to take at the same moment;
    # the same 8 processes run every trial (spawning 8 per trial cost most of the test's time)
    ctx = mp.get_context("spawn")
    trials = []
    t0 = time.time() + 4.0  # the contenders' start-up (a fresh interpreter each, the package imported)
    for trial in range(10):
        folder = tmp_path / f"t{trial}"
        folder.mkdir()
        dead = subprocess.Popen([sys.executable, "-c", "pass"])
        dead.wait()
        (folder / LOCK).write_text(json.dumps({"host": socket.gethostname(), "pid": dead.pid}))  # stale
        trials.append((str(folder), t0 + 0.6 * trial))
    q = ctx.Queue()
    procs = [ctx.Process(target=_contender, args=(trials, q)) for _ in range(8)]
    for p in procs:
        p.start()
    got = [q.get(timeout=60) for _ in range(len(procs) * len(trials))]
    for p in procs:
        p.join(30)
    for k, (folder, _) in enumerate(trials):
        mine = [o for t, o in got if t == k]
        assert len(mine) == len(procs)
        assert "TWO HOLDERS" not in mine
        assert "held" in mine  # the stale lock was taken over
        assert not (Path(folder) / LOCK).exists()  # the last holder removed it


def test_a_live_holder_is_refused_by_name_and_a_killed_one_leaves_no_lock(tmp_path):
    code = ("import sys, time; from pathlib import Path; from stereo_fisheye.measure.batch.lock import _FolderLock; "
            "l = _FolderLock(Path(sys.argv[1])); l.acquire(); print('locked', flush=True); time.sleep(60)")
    holder = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        mine = _FolderLock(tmp_path)
        with pytest.raises(InputError, match=f"in use by another measure-batch run \\(pid {holder.pid} on "):
            mine.acquire()
        mine.release()  # not the owner: releases nothing
        assert (tmp_path / LOCK).exists()
        with pytest.raises(InputError):
            _FolderLock(tmp_path).acquire()  # still held
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)
        mine.acquire()  # the kernel dropped the dead process's lock
        assert json.loads((tmp_path / LOCK).read_text())["pid"] == os.getpid()
        mine.release()
        assert not (tmp_path / LOCK).exists()
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()


def test_release_is_idempotent_and_never_removes_a_newer_lock(tmp_path):
    a = _FolderLock(tmp_path)
    a.acquire()
    a.release()
    b = _FolderLock(tmp_path)
    b.acquire()
    a.release()  # a second release of an old holder
    assert (tmp_path / LOCK).exists() and b.held
    with pytest.raises(InputError):
        _FolderLock(tmp_path).acquire()
    b.release()
    assert not (tmp_path / LOCK).exists()
