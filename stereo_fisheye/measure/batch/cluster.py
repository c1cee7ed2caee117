"""Dask clusters for a batch: a local cluster sized to the machine or a scheduler by address, and the
device (CPU / CUDA) the workers use."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

import numpy as np

from ...errors import InputError

DEFAULT_SCHEDULER_TIMEOUT = 10.0  # s to wait for a scheduler given by address


def default_workers() -> int:
    """The number of CPU cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def connect(scheduler: str, timeout: float = DEFAULT_SCHEDULER_TIMEOUT):
    """A ``distributed.Client`` of the scheduler at ``scheduler`` (``tcp://host:port``).

    Raises
    ------
    InputError
        If no Dask scheduler answers there within ``timeout`` seconds (the message names the address).
    """
    from distributed import Client

    if not isinstance(scheduler, str) or not scheduler.strip():
        raise InputError(f"scheduler address must be text such as tcp://host:8786, got {scheduler!r}")
    if not (isinstance(timeout, (int, float)) and 0 < timeout < 3600):
        raise InputError(f"scheduler timeout must be in (0, 3600) seconds, got {timeout!r}")
    try:
        return Client(scheduler, timeout=f"{float(timeout)}s", set_as_default=False)
    except Exception as exc:  # OSError on no answer; anything else when something else answers
        raise InputError(f"no Dask scheduler answered at {scheduler} within {timeout:g} s "
                         f"({type(exc).__name__}: {str(exc)[:200]})") from None


_QUIET_CLUSTER = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.admin.system-monitor.interval": "5s",
    # Dask sets MALLOC_TRIM_THRESHOLD_=65536 in its workers (against fragmentation in long dataframe
    # work); it also freezes glibc's mmap threshold, so that every image-sized array is a fresh mmap:
    # 4x the page faults of a plain process and ~7 ms more system time per pair measured. Unset here.
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    # the dashboard's task stream keeps the last 100 000 tasks by default (in the scheduler, which a
    # local cluster runs in the client's process: the client would grow with the batch); the last
    # 1 000 are what the dashboard shows
    "distributed.scheduler.dashboard.tasks.task-stream-length": 1000,
    # ... and every submission's graph for its last 100 "computations" (one per chunk submitted here)
    "distributed.diagnostics.computations.max-history": 4,
}


def _wait_for_a_worker(client, scheduler: str, timeout: float) -> None:
    """Refuse a scheduler without workers (the batch would wait for ever) after ``timeout`` s."""
    try:
        client.wait_for_workers(1, timeout=timeout)
    except Exception:
        raise InputError(f"the Dask scheduler at {scheduler} has no workers (waited {timeout:g} s); start "
                         f"some (dask worker {scheduler}) or run without --scheduler") from None


@contextlib.contextmanager
def _sigint_ignored_by_children():
    """Start worker processes with SIGINT ignored (an ignored signal stays ignored in a new Python
    process): Ctrl-C reaches the whole process group, and only the client should act on it.  The
    client itself only ignores it for the moment the processes are started (a Ctrl-C in that second
    is not seen; the next one is)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class _Interrupts:
    """Ctrl-C held back while the client is inside a Dask call, and raised as soon as it returns.

    ``distributed`` answers a KeyboardInterrupt that lands inside one of its blocking calls by
    cancelling the call from its event loop; where the interrupt comes before the call has started,
    that cancel fails and its traceback is printed from the loop's thread (distributed 2026.11) — a
    Ctrl-C must end a batch with one line.  So for the batch (``watching``) SIGINT gets a handler
    that raises at once outside ``shielded()`` sections and, inside one, marks the interrupt and
    raises when the section ends; the clean-up's sections (``deliver=False``) only swallow it.  The
    waits for results (``as_completed``) poll in Python and stay outside: Ctrl-C there is immediate.
    Only in the main thread; elsewhere, and where someone else handles SIGINT, nothing changes."""

    def __init__(self) -> None:
        self.depth = 0
        self.pending = False

    @contextlib.contextmanager
    def watching(self):
        import signal
        import threading

        if (threading.current_thread() is not threading.main_thread()
                or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
            yield
            return

        def handler(signum, frame):
            if self.depth:
                self.pending = True
            else:
                raise KeyboardInterrupt

        old = signal.signal(signal.SIGINT, handler)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, old)
            self.depth, self.pending = 0, False

    @contextlib.contextmanager
    def shielded(self, deliver: bool = True):
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if self.depth == 0 and self.pending:
                self.pending = False
                if deliver:
                    raise KeyboardInterrupt


interrupts = _Interrupts()


def check_workers(workers) -> int:
    """The local cluster's process count: ``workers``, or one per core; a bad value is InputError."""
    n = default_workers() if workers is None else workers
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= 1024:
        raise InputError(f"workers must be a whole number from 1 to 1024, got {workers!r}")
    return int(n)


def local_cluster(workers: int | None = None):
    """A local ``dask.distributed`` cluster of ``workers`` processes (default: one per core), one
    thread each, its HTTP server on a free loopback port, quiet logs; returns ``(cluster, client)``."""
    import logging

    from distributed import Client, LocalCluster

    n = check_workers(workers)
    import dask

    # CPU for the measurements rather than for the cluster's self-observation: the workers' statistical
    # profiler (samples the running task every 10 ms) is off, and the event-loop tick (20 ms) and the
    # system monitor (0.5 s) run less often — 5 % of a core idle becomes 2 %; and no malloc trimming
    with dask.config.set(_QUIET_CLUSTER), _sigint_ignored_by_children():
        cluster = LocalCluster(n_workers=int(n), threads_per_worker=1, processes=True,
                               dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
    try:
        client = Client(cluster, set_as_default=False)
    except BaseException:
        cluster.close()
        raise
    return cluster, client


def _device_name(device: str) -> str:
    if device not in ("auto", "cpu", "cuda") and not (isinstance(device, str) and device.startswith("cuda:")
                                                      and device[5:].isdigit()):
        raise InputError(f"device must be auto, cpu, cuda or cuda:N, got {device!r}")
    return device


def _check_device(client, device: str) -> str:
    """The device the workers will rectify on: ``device``, or for ``auto`` cuda if every worker has
    a CUDA device, else cpu; a CUDA device asked for where there is none is an error."""
    if _device_name(device) == "cpu":
        return "cpu"
    avail = client.run(_cuda_available)
    has = bool(avail) and all(avail.values())
    if device == "auto":
        return "cuda" if has else "cpu"
    if not has:
        no = [w for w, ok in avail.items() if not ok]
        raise InputError(f"device {device} asked for, but no CUDA device is available on worker(s) {no} "
                         "(torch.cuda.is_available() is False); use --device cpu")
    return device


def _cuda_available() -> bool:
    if sys.platform.startswith("linux") and not any(Path("/dev").glob("nvidia[0-9]*")):
        return False  # no NVIDIA device node: no need to import torch to know
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())
