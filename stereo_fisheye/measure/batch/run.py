"""Survey scale: measure many image pairs on a Dask cluster, resumably, with one result file per pair.

:func:`measure_batch` runs :func:`stereo_fisheye.measure_pair` on every pair of a folder (or of a
list of pairs) on a ``dask.distributed`` cluster — a local one sized to the machine by default, or an
existing one by address — and writes into an output folder::

    OUT/batch.json            the manifest: rig (and its fingerprint), target, settings, last run
    OUT/pairs/<id>.json       one result per pair: the measurement's figures and 3-D points, or why
                              it failed, plus the fingerprints and input-file signatures that make it
                              reusable
    OUT/pairs/<id>.measurement.json   the whole measurement (``full=True``)
    OUT/pairs/<id>.ply        the pair's point cloud (``ply=True``)
    OUT/rectified/{left,right}/<id>.png   the rectified pair (``rectified=True``)
    OUT/summary.json, OUT/summary.csv, OUT/report.html   over the whole batch

``<id>`` is the left image's file stem.

How it stays correct at scale
-----------------------------
* **One result per pair, written atomically** (:mod:`stereo_fisheye.io`), by the worker that measured
  it, *after* the pair's other outputs (PLY, rectified images): a result file that exists is complete.
  An interrupted run loses nothing already written; a run killed in the middle of a write leaves at
  most a hidden ``.part`` file, removed by the next run.
* **Resumable.** A rerun skips every pair whose result parses and carries the same rig fingerprint,
  the same settings fingerprint (target, measurement options) and the same input signature (name,
  size and modification time of both images), and whose outputs exist with the recorded sizes.
  Failures caused by the pair itself (a corrupt file, no target in view: the package's typed errors)
  are final for unchanged inputs; other failures (an unexpected exception, a lost worker, an
  operating-system error) are retried by the next run, as are all failures with ``retry_failed``.
* **A failing pair never stops the batch**; it is recorded with its reason. Pairs whose worker died
  (``KilledWorker``) are tried once more at the end, one at a time — so a pair that crashes its
  worker is recorded as ``worker-lost`` without taking the pairs queued beside it along.
* **Memory bounded.** Tasks carry file paths, never pixels: the workers read the images. The rig and
  target travel once, in a worker plugin that every worker — also one started later to replace a
  lost one — receives once. At most a few tasks per worker are in flight at a time, and the client
  keeps no summary row in memory: each goes to a spool file as it arrives (only the pair's status
  stays), and the summary files are written from it a row at a time.
* **One rig per output folder.** A folder holding results of another rig is refused unless
  ``force=True`` (which removes those results).

On a cluster of several machines every worker must see the images and the output folder at the
paths the client gives (a shared file system): workers read the images and write the results.

The rectified images (``rectified=True``) are made by :func:`stereo_fisheye.rectify_rig` once per
worker: on the CPU by its default (OpenCV) path, pair by pair; on a GPU (``device="cuda"``) by its
torch path, several pairs per call.
"""

from __future__ import annotations

import datetime as _dt
import functools
import os
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Mapping

from ...errors import InputError
from ...io.files import JsonSpool, write_chunks, write_json
from .cluster import (
    check_workers,
    DEFAULT_SCHEDULER_TIMEOUT,
    _check_device,
    _device_name,
    _wait_for_a_worker,
    connect,
    interrupts,
    local_cluster,
)
from .lock import _check_folder_rig, _FolderLock, _remove_partial_writes
from .records import (
    BATCH_FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    RECTIFIED,
    REPORT_HTML,
    RESULTS,
    SUMMARY_CSV,
    SUMMARY_FORMAT,
    SUMMARY_JSON,
    PairTask,
    RowStats,
    _csv_chunks,
    _describe,
    _digest,
    _settings_fingerprint,
    code_fingerprint,
    collect_pairs,
    read_result,
    report_html_chunks,
    rig_fingerprint,
    summary_json_chunks,
    summary_row,
)
from .worker import (
    _finish_record,
    _Job,
    _new_record,
    _paths,
    _reusable,
    _run_chunk,
    _worker_plugin_class,
    _write_record,
)


@dataclass
class BatchProgress:
    """What a progress callback receives after every finished task."""

    total: int
    done: int  # pairs with a good result (reused or measured now)
    failed: int  # pairs whose result is a failure
    skipped: int  # pairs whose result was reused

    @property
    def remaining(self) -> int:
        return self.total - self.done - self.failed


@dataclass
class BatchResult:
    """What :func:`measure_batch` did.

    Attributes
    ----------
    out_dir : the output folder
    counts : ``total``, ``ok``, ``failed``, ``measured`` (this run), ``skipped`` (reused)
    unmatched : file names without a partner (``left``, ``right``)
    elapsed_s, workers, pairs_per_s : this run's wall time, worker threads and throughput
    files : paths of ``summary_json``, ``summary_csv``, ``report_html``, ``manifest``
    failures : the summary rows of the pairs that failed
    flagged : ``pair`` and ``pair_check.reasons`` of the measured pairs whose uncertainty does not hold
    rows : one summary row per pair (see :func:`summary_row`), in the pairing's order: read from
        ``summary.json`` when first asked for (a batch keeps no row in memory)
    """

    out_dir: Path
    counts: dict
    unmatched: dict
    elapsed_s: float
    workers: int
    pairs_per_s: float | None
    files: dict = field(default_factory=dict)
    failures: list[dict] = field(default_factory=list)
    flagged: list[dict] = field(default_factory=list)

    @functools.cached_property
    def rows(self) -> list[dict]:
        from ...io.files import read_json

        return list(read_json(self.files["summary_json"], "batch summary").get("pairs", []))

    @property
    def all_ok(self) -> bool:
        return not self.failures

    def result_path(self, pair_id: str) -> Path:
        return self.out_dir / RESULTS / f"{pair_id}.json"


def _interrupts_watched(fn):
    """Run ``fn`` with Ctrl-C held back inside its Dask calls (see :class:`.cluster._Interrupts`)."""
    @functools.wraps(fn)
    def watched(*args, **kwargs):
        with interrupts.watching():
            return fn(*args, **kwargs)
    return watched


@_interrupts_watched
def measure_batch(
    rig,
    pairs,
    target,
    client=None,
    *,
    out_dir: str | os.PathLike | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    ply: bool = False,
    full: bool = False,
    rectified: bool = False,
    device: str = "auto",
    force: bool = False,
    overwrite: bool = False,
    check_plausible: bool = True,
    reuse_other_versions: bool = False,
    retry_failed: bool = False,
    allow_unmatched: bool = False,
    scheduler_timeout: float = DEFAULT_SCHEDULER_TIMEOUT,
    chunk_size: int | None = None,
    measure_fn: Callable | None = None,
    measure_kw: Mapping | None = None,
    rectify_kw: Mapping | None = None,
    rectify_backend: str | None = None,
    progress: Callable[[BatchProgress], None] | None = None,
    made_by: str | None = None,
) -> BatchResult:
    """Measure every pair of a survey on a Dask cluster; resumable, one result file per pair.

    Parameters
    ----------
    rig : StereoRig or path of a rig file
    pairs : folder holding ``left/`` and ``right/``, a :class:`~stereo_fisheye.pairs.Pairing`, or a
        sequence of (left, right) image paths (see :func:`collect_pairs`)
    target : PlanarTarget or path of a target file
    client : distributed.Client, optional
        Run on this client's cluster (left open). Without it: the cluster at ``scheduler``, or a new
        local cluster of ``workers`` processes (default: one per core) with one thread each, closed
        at the end.
    out_dir : output folder (default: ``<pairs folder>/batch``); see the module docstring for its layout
    ply : also write each pair's point cloud (``Measurement.save_ply``)
    full : also write each pair's whole measurement (``Measurement.to_dict``: covariances, every
        distance, every line) as ``<id>.measurement.json``; the result file itself always holds the
        summary figures and the 3-D points
    rectified : also write each pair's rectified images (:func:`stereo_fisheye.rectify_rig`, built once
        per worker; ``rectify_kw`` are its options, e.g. ``{"kind": "latlon"}``)
    device : ``"auto"`` (a GPU if every worker has one, else the CPU), ``"cpu"``, ``"cuda"`` or
        ``"cuda:N"`` — where the rectified images are made
    rectify_backend : ``None`` (torch on a GPU, OpenCV on the CPU), ``"opencv"`` or ``"torch"``
    force : replace results of another rig in ``out_dir`` instead of refusing
    overwrite : write into a folder that is not a batch folder although it holds files of the names the
        batch writes (inputs are never replaced: an output that is an input is always refused)
    check_plausible : refuse rig and target files of implausible size (see :func:`stereo_fisheye.load_rig`)
    reuse_other_versions : keep results written by another version of the code (default: measured again;
        every result records the code that made it, and its own content digest)
    retry_failed : measure again the pairs whose earlier failure was their own (corrupt, no target)
    allow_unmatched : measure the pairs found even if some files have no partner
    scheduler_timeout : seconds to wait for the scheduler at ``scheduler``
    chunk_size : pairs per task (default: 8 when rectifying on a GPU, so that pairs go in batches;
        otherwise guided: up to 8 at first, fewer as the pairs run out, single pairs at the end)
    measure_fn : ``fn(rig, left_path, right_path, target, **measure_kw)`` returning an object with
        ``to_dict()`` (and ``save_ply(path)`` for ``ply``); default :func:`stereo_fisheye.measure_pair`.
        It must be importable by the workers (a module-level function).
    progress : called with a :class:`BatchProgress` once at the start and after every task
    made_by : provenance text recorded in every result (default: the package version)

    Returns
    -------
    BatchResult
        Counts and one summary row per pair; the files are in ``out_dir``. Pairs that fail do not
        raise: they are rows with ``status == "failed"`` and a ``reason``.

    Raises
    ------
    InputError
        Files without a partner, no pairs, an output folder holding another rig's results (without
        ``force``) or in use by another run, a scheduler that does not answer within
        ``scheduler_timeout``, a CUDA device asked for where there is none, bad option values.
    FileFormatError
        An unreadable rig or target file, a pairs folder without ``left/`` and ``right/``.
    KeyboardInterrupt
        Passed on after the cluster is shut down; everything written so far stays valid.

    Example
    -------
    >>> res = sf.measure_batch("rig.json", "survey/", "target.yaml", out_dir="out/")  # doctest: +SKIP
    >>> res.counts                                                                  # doctest: +SKIP
    {'total': 240, 'ok': 238, 'failed': 2, 'measured': 240, 'skipped': 0}
    """
    from ..._version import __version__
    from ...rig import StereoRig, load_rig
    from ...targets import PlanarTarget, load_target

    t_start = time.perf_counter()
    rig_path = rig if isinstance(rig, (str, os.PathLike)) else None
    target_path = target if isinstance(target, (str, os.PathLike)) else None
    if isinstance(rig, (str, os.PathLike)):
        rig = load_rig(rig, check_plausible=check_plausible)
    if not isinstance(rig, StereoRig):
        raise InputError(f"rig must be a StereoRig or a rig file, got {type(rig).__name__}")
    if isinstance(target, (str, os.PathLike)):
        target = load_target(target, check_plausible=check_plausible)
    if not isinstance(target, PlanarTarget):
        raise InputError(f"target must be a target or a target file, got {type(target).__name__}")
    if measure_fn is not None and not callable(measure_fn):
        raise InputError("measure_fn must be callable")
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise InputError(f"chunk_size must be a whole number >= 1, got {chunk_size!r}")
    if rectify_backend not in (None, "opencv", "torch"):
        raise InputError(f"rectify_backend must be None, 'opencv' or 'torch', got {rectify_backend!r}")
    if rectify_kw is not None and not isinstance(rectify_kw, Mapping):
        raise InputError("rectify_kw must be a mapping of rectify_rig options")
    rectify_kw = dict(rectify_kw or {})
    if client is not None and scheduler is not None:
        raise InputError("give either a client or a scheduler address, not both")
    if client is None and scheduler is None:
        check_workers(workers)  # before any work, even where no cluster turns out to be needed
    tasks, pairing = collect_pairs(pairs, allow_unmatched=allow_unmatched)
    if out_dir is None:
        if not isinstance(pairs, (str, os.PathLike)):
            raise InputError("out_dir is needed when the pairs are not given as a folder")
        out_dir = Path(pairs) / "batch"
    out = Path(out_dir)
    _check_outputs(out, tasks, rig_path, target_path, ply=ply, full=full, rectified=rectified,
                   overwrite=overwrite or force)
    measure_kw = dict(measure_kw or {})
    rig_fp = rig_fingerprint(rig)
    settings_fp = _settings_fingerprint(target, measure_kw, measure_fn)

    out.mkdir(parents=True, exist_ok=True)
    lock = _FolderLock(out)
    lock.acquire()
    own_cluster = own_client = None
    plugin_name = None
    spool = None
    try:
        _check_folder_rig(out, rig_fp, force)
        _remove_partial_writes(out)
        (out / RESULTS).mkdir(exist_ok=True)
        made = made_by or f"stereo-fisheye {__version__} measure-batch"

        key = f"stereo-fisheye-batch-{rig_fp[:12]}-{uuid.uuid4().hex[:8]}"
        job = _Job(key=key, out_dir=str(out.resolve()), rig_fp=rig_fp, settings_fp=settings_fp, ply=bool(ply),
                   full=bool(full), rectified=bool(rectified), device=_device_name(device),
                   rectify_backend=rectify_backend, rectify_kw=rectify_kw,
                   rectify_fp=_digest({"kw": _describe(rectify_kw), "backend": rectify_backend}),
                   measure_kw=measure_kw, measure_fn=measure_fn, made_by=made, code=code_fingerprint(),
                   reuse_other_versions=bool(reuse_other_versions))

        # what earlier runs left that is still good (read before any cluster: a finished batch
        # run again starts none); every pair's summary row goes to a spool on disk, only its
        # status stays in memory (the client stays flat over thousands of pairs)
        spool = JsonSpool(out, "summary-rows")
        ok_of: dict[str, bool] = {}
        todo: list[PairTask] = []
        for t in tasks:
            rec = read_result(out / RESULTS / f"{t.pair_id}.json")
            if _reusable(rec, t, job, retry_failed):
                row = summary_row(rec)  # type: ignore[arg-type]
                spool.put(t.pair_id, row)
                ok_of[t.pair_id] = row["status"] == "ok"
            else:
                todo.append(t)
        skipped = len(ok_of)

        if todo and client is None:
            with interrupts.shielded():
                if scheduler is not None:
                    client = own_client = connect(scheduler, scheduler_timeout)
                    _wait_for_a_worker(client, scheduler, scheduler_timeout)
                else:
                    own_cluster, client = local_cluster(workers)
                    own_client = client
        if todo and rectified:
            with interrupts.shielded():
                job = replace(job, device=_check_device(client, device))
        dev = job.device
        manifest = {
            "format": BATCH_FORMAT, "version": FORMAT_VERSION, "rig_fingerprint": rig_fp,
            "settings_fingerprint": settings_fp, "rig": rig.to_dict(), "target": target.to_dict(),
            "settings": {"ply": job.ply, "full": job.full, "rectified": job.rectified, "device": dev,
                         "measure_kw": _describe(measure_kw), "measure_fn": _describe(measure_fn),
                         "rectify_kw": _describe(job.rectify_kw), "rectify_backend": rectify_backend},
            "made_by": made, "started": _now(),
        }
        write_json(out / MANIFEST, manifest)
        state = BatchProgress(total=len(tasks), done=sum(ok_of.values()), failed=len(ok_of) - sum(ok_of.values()),
                              skipped=skipped)
        if progress:
            progress(state)

        with interrupts.shielded():
            nthreads = max(1, sum(client.nthreads().values())) if client is not None else 0
        t_run = time.perf_counter()
        if todo:
            plugin_name = key
            with interrupts.shielded():
                client.register_plugin(_worker_plugin_class()(key, rig, target), name=plugin_name)
            chunks = _chunks(todo, nthreads, job, chunk_size)
            for chunk_rows in _run_chunks(client, chunks, job, window=2 * nthreads + 2):
                for r in chunk_rows:
                    spool.put(r["pair"], r)
                    ok_of[r["pair"]] = r["status"] == "ok"
                    if r["status"] == "ok":
                        state.done += 1
                    else:
                        state.failed += 1
                if progress:
                    progress(state)
        run_s = time.perf_counter() - t_run
        measured = len(todo)

        n_ok = sum(ok_of[t.pair_id] for t in tasks)
        counts = {"total": len(tasks), "ok": n_ok, "failed": len(tasks) - n_ok, "measured": measured,
                  "skipped": skipped}
        elapsed = time.perf_counter() - t_start
        pps = measured / run_s if measured and run_s > 0 else None
        summary = {
            "format": SUMMARY_FORMAT, "version": FORMAT_VERSION, "made_by": made, "finished": _now(),
            "rig_fingerprint": rig_fp, "target": target.to_dict(), "settings": manifest["settings"],
            "pairing_rule": pairing["rule"],
            "unmatched": {"left": pairing["unmatched_left"], "right": pairing["unmatched_right"]},
            "counts": counts, "workers": nthreads, "elapsed_s": round(elapsed, 3),
            "pairs_per_s": None if pps is None else round(pps, 3),
        }
        files = {"summary_json": out / SUMMARY_JSON, "summary_csv": out / SUMMARY_CSV,
                 "report_html": out / REPORT_HTML, "manifest": out / MANIFEST}
        ids = [t.pair_id for t in tasks]
        # three passes over the spool, in the pairing's order, each file written as it is made: the
        # JSON (gathering what the others need), the CSV (its columns known), the report
        stats = RowStats()
        write_chunks(files["summary_json"], summary_json_chunks(summary, map(stats.add, spool.iter(ids))))
        write_chunks(files["summary_csv"], _csv_chunks(stats.columns, spool.iter(ids)))
        write_chunks(files["report_html"], report_html_chunks(summary, stats, spool.iter(ids)))
        manifest["finished"] = summary["finished"]
        manifest["counts"] = counts
        write_json(out / MANIFEST, manifest)
        return BatchResult(out_dir=out, counts=counts, unmatched=summary["unmatched"], elapsed_s=elapsed,
                           workers=nthreads, pairs_per_s=pps, files=files, failures=stats.failed,
                           flagged=stats.flagged)
    finally:
        if spool is not None:
            spool.close()
        with interrupts.shielded(deliver=False):  # a second Ctrl-C does not cut the clean-up short
            if plugin_name is not None and own_cluster is None:
                try:
                    client.unregister_worker_plugin(plugin_name)
                except Exception:  # the client may be gone (interrupt); the plugin dies with the cluster
                    pass
            if own_client is not None:
                try:
                    own_client.close(timeout=10)
                except Exception:
                    pass
            if own_cluster is not None:
                try:
                    own_cluster.close(timeout=10)
                except Exception:
                    pass
            lock.release()


def _check_outputs(out: Path, tasks: list[PairTask], rig_path, target_path, *, ply: bool, full: bool,
                   rectified: bool, overwrite: bool) -> None:
    """Every file the batch may write, checked before any work: none may be an input (always refused),
    and in a folder that is not a batch folder none may exist already (unless ``overwrite``)."""
    from ...io.guard import OutputGuard

    g = OutputGuard([*(p for t in tasks for p in (t.left, t.right)), rig_path, target_path], overwrite=True)
    g.add_folder(out, "batch output folder")
    own = (out / MANIFEST).is_file() or any(read_result(f) is not None for f in (out / RESULTS).glob("*.json"))
    names = [out / SUMMARY_JSON, out / SUMMARY_CSV, out / REPORT_HTML, out / MANIFEST]
    for t in tasks:
        names.append(out / RESULTS / f"{t.pair_id}.json")
        if ply:
            names.append(out / RESULTS / f"{t.pair_id}.ply")
        if full:
            names.append(out / RESULTS / f"{t.pair_id}.measurement.json")
        if rectified:
            names += [out / RECTIFIED / side / f"{t.pair_id}.png" for side in ("left", "right")]
    for p in names:
        g.add(p, "batch output")  # refuses an input, a folder in the way, an unwritable place
        if not own and not overwrite and p.exists():
            raise InputError(f"{p} exists and {out} is not a batch folder (no {MANIFEST}, no results); use another output "
                             "folder, or --overwrite to replace such files")


def _chunks(todo: list, nthreads: int, job: _Job, chunk_size: int | None = None) -> list[list]:
    """The tasks' pairs, in order: ``chunk_size`` pairs each where given; 8 when rectifying on a GPU
    (one batched call); otherwise guided, as in OpenMP's guided schedule — each task takes a
    ``2 x nthreads``-th of the pairs left (at most 8), so that the first tasks are large (Dask's
    client and scheduler spend ~4 ms of CPU per task, taken from the workers when every core
    works) and the last ones single pairs (no worker waits long for the last task to finish)."""
    if chunk_size is None and job.rectified and job.device.startswith("cuda"):
        chunk_size = 8
    out, i = [], 0
    while i < len(todo):
        size = chunk_size or int(max(1, min(8, (len(todo) - i) // (2 * max(1, nthreads)))))
        out.append(todo[i:i + size])
        i += size
    return out


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _run_chunks(client, chunks: list[list[PairTask]], job: _Job, window: int) -> Iterable[list[dict]]:
    """Submit the chunks with at most ``window`` in flight; yield each chunk's rows as it finishes.

    A chunk lost with its workers (``KilledWorker``: the worker died while it ran, or while it was
    queued there, as often as the scheduler allows) may hold one pair that kills workers and others
    that were only near it; so its pairs are tried again at the end, one at a time, alone on the
    cluster. A pair that is lost again, or a task that raised, gets a failure record, written here."""
    from itertools import islice

    from distributed import as_completed

    of: dict = {}
    ac = as_completed(loop=client.loop)

    def submit(chunk: list[PairTask]):
        with interrupts.shielded():
            f = client.submit(_run_chunk, chunk, job, pure=False,
                              key=f"measure-pair-{job.key[-8:]}-{chunk[0].pair_id}-{uuid.uuid4().hex[:6]}")
        of[f.key] = chunk
        return f

    def result(f):
        """A finished future's rows (or its exception), released after; Ctrl-C held back meanwhile."""
        with interrupts.shielded():
            try:
                return f.result()
            finally:
                f.release()

    suspects: list[PairTask] = []
    it = iter(chunks)
    try:
        for chunk in islice(it, window):
            ac.add(submit(chunk))
        for f in ac:  # waits in Python: Ctrl-C here is immediate
            chunk = of.pop(f.key)
            rows = None
            try:
                rows = result(f)
            except Exception as exc:
                if _worker_lost(exc):
                    suspects.extend(chunk)
                else:
                    rows = [_record_lost(t, job, exc) for t in chunk]
            nxt = next(it, None)
            if nxt is not None:
                ac.add(submit(nxt))
            if rows:
                yield rows
        for t in suspects:
            f = submit([t])
            for _ in as_completed([f], loop=client.loop):
                pass
            try:
                rows = result(f)
            except Exception as exc:
                rows = [_record_lost(t, job, exc)]
            finally:
                of.pop(f.key, None)
            yield rows
    finally:
        with interrupts.shielded(deliver=False):
            for f in list(ac.futures):
                f.cancel()


def _worker_lost(exc: BaseException) -> bool:
    return type(exc).__name__ in ("KilledWorker", "FutureCancelledError", "CancelledError")


def _record_lost(task: PairTask, job: _Job, exc: BaseException) -> dict:
    """Client side: record a pair whose task did not come back (e.g. its worker was killed) — unless
    its worker wrote a result for it in this run before it died."""
    old = read_result(_paths(job, task.pair_id)["json"])
    if old is not None and old.get("run") == job.key:
        return summary_row(old)
    t0 = (time.perf_counter(), time.process_time())
    rec = _new_record(task, job)
    name = type(exc).__name__
    kind = "worker-lost" if _worker_lost(exc) else "error"
    rec.update(status="failed", failure={"kind": kind, "type": name, "message": str(exc)[:500] or name})
    _finish_record(rec, job, t0)
    rec["elapsed_s"] = rec["cpu_s"] = None
    _write_record(_paths(job, task.pair_id)["json"], rec)
    return summary_row(rec)
