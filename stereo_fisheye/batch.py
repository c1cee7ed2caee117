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
  keeps only one small summary row per pair.
* **One rig per output folder.** A folder holding results of another rig is refused unless
  ``force=True`` (which removes those results).

On a cluster of several machines every worker must see the images and the output folder at the
paths the client gives (a shared file system): workers read the images and write the results.

The rectified images (``rectified=True``) are made by :func:`stereo_fisheye.rectify_rig` once per
worker: on the CPU by its default (OpenCV) path, pair by pair; on a GPU (``device="cuda"``) by its
torch path, several pairs per call.
"""

from __future__ import annotations

import csv
import datetime as _dt
import hashlib
import html
import io as _stdio
import json
import math
import os
import socket
import sys
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from . import io as _io
from .errors import FileFormatError, InputError, StereoFisheyeError

BATCH_FORMAT = "stereo-fisheye/batch"
PAIR_FORMAT = "stereo-fisheye/batch-pair"
SUMMARY_FORMAT = "stereo-fisheye/batch-summary"
FORMAT_VERSION = 1

MANIFEST = "batch.json"
RESULTS = "pairs"
RECTIFIED = "rectified"
LOCK = ".measure-batch.lock"
SUMMARY_JSON = "summary.json"
SUMMARY_CSV = "summary.csv"
REPORT_HTML = "report.html"

DEFAULT_SCHEDULER_TIMEOUT = 10.0  # s to wait for a scheduler given by address

# failure kinds: "input" (the pair's own fault; final for unchanged inputs), "io" (an operating-system
# error such as a permission; retried), "error" (an unexpected exception; retried), "worker-lost"
# (the worker died while measuring the pair, more often than the scheduler allows; retried)
FINAL_FAILURES = ("input",)

_SUMMARY_FIRST = ("pair", "status", "failure_kind", "failure_type", "reason", "left", "right", "elapsed_s")


# -- fingerprints and signatures ----------------------------------------------------------------


def _strip_meta(d: Any) -> Any:
    if isinstance(d, Mapping):
        return {k: _strip_meta(v) for k, v in d.items() if k != "meta"}
    if isinstance(d, (list, tuple)):
        return [_strip_meta(v) for v in d]
    return d


def _round(o: Any) -> Any:
    if isinstance(o, float):
        return float(f"{o:.12g}")  # immune to round-off (a rotation re-orthonormalised on loading)
    if isinstance(o, dict):
        return {k: _round(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_round(v) for v in o]
    return o


def _digest(obj: Any) -> str:
    text = json.dumps(_round(json.loads(_io.to_json(obj))), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def rig_fingerprint(rig) -> str:
    """SHA-256 (hex) of what a rig measures with: both cameras (model, parameters, image size,
    covariance), ``R``, ``t`` and the rig covariance, to 12 significant digits — not its provenance
    (``meta``), so the same rig saved twice, or loaded again, has one fingerprint."""
    return _digest(_strip_meta(rig.to_dict()))


def _describe(v: Any) -> Any:
    """A JSON-friendly stand-in for an option value (functions by their qualified name)."""
    if callable(v):
        return f"{getattr(v, '__module__', '?')}.{getattr(v, '__qualname__', type(v).__name__)}"
    if isinstance(v, Mapping):
        return {str(k): _describe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_describe(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if v is None or isinstance(v, (str, int, float, bool, np.generic)):
        return v
    return repr(v)


def _settings_fingerprint(target, measure_kw: Mapping, measure_fn: Callable | None) -> str:
    return _digest({"target": target.to_dict(), "measure_kw": _describe(dict(measure_kw)),
                    "measure_fn": None if measure_fn is None else _describe(measure_fn)})


def file_signature(path: str | os.PathLike) -> dict | None:
    """``{"name", "size", "mtime_ns"}`` of a file, or None if it cannot be stat'ed."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return None
    return {"name": p.name, "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


# -- the pairs -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairTask:
    """One pair to measure: its id (the left file's stem) and the two image paths."""

    pair_id: str
    left: str
    right: str


def collect_pairs(pairs, allow_unmatched: bool = False) -> tuple[list[PairTask], dict]:
    """The pairs of a batch, with ids, and what found no partner.

    Parameters
    ----------
    pairs : folder, :class:`stereo_fisheye.pairs.Pairing`, or sequence of (left, right) paths
        A folder must hold ``left/`` and ``right/``; their files are paired by
        :func:`stereo_fisheye.pairs.pair_files`.
    allow_unmatched : bool
        Measure the pairs found even if some files have no partner (they are listed in the summary).

    Returns
    -------
    tasks : list of PairTask, in the pairing's order
    info : dict with ``rule`` (how the files were paired), ``unmatched_left``, ``unmatched_right``
        (file names)

    Raises
    ------
    FileFormatError
        A folder without ``left/`` and ``right/`` or without images.
    InputError
        Files without a partner (unless ``allow_unmatched``), no pairs at all, a malformed pair, or
        the same pair listed twice.
    """
    from .pairs import Pairing, pair_files

    info: dict = {"rule": "given list", "unmatched_left": [], "unmatched_right": []}
    if isinstance(pairs, (str, os.PathLike)):
        root = Path(pairs)
        if not root.is_dir():
            raise FileFormatError(f"{root}: not a folder (a pairs folder holds left/ and right/)")
        if not (root / "left").is_dir() or not (root / "right").is_dir():
            raise FileFormatError(f"{root}: a pairs folder must hold left/ and right/ sub-folders")
        pairs = pair_files(root / "left", root / "right")
    if isinstance(pairs, Pairing):
        info = {"rule": pairs.rule, "unmatched_left": [p.name for p in pairs.unmatched_left],
                "unmatched_right": [p.name for p in pairs.unmatched_right]}
        if (pairs.unmatched_left or pairs.unmatched_right) and not allow_unmatched:
            raise InputError(
                f"{pairs.describe()}; every image needs a partner — rename or remove those files, or "
                "allow unmatched files (--skip-unmatched) to measure the pairs found")
        pairs = pairs.pairs
    try:
        seq = [(Path(a), Path(b)) for a, b in pairs]
    except (TypeError, ValueError):
        raise InputError("pairs must be a folder, a Pairing or a sequence of (left, right) paths") from None
    if not seq:
        raise InputError("no pairs to measure")
    stems: dict[str, int] = {}
    for a, _ in seq:
        stems[a.stem] = stems.get(a.stem, 0) + 1
    tasks, seen = [], set()
    for a, b in seq:
        pid = a.stem if stems[a.stem] == 1 else a.name.replace(".", "_")
        if pid in seen or not pid or pid.startswith("."):
            raise InputError(f"pair {a.name} / {b.name}: listed twice or unusable name for a result file")
        seen.add(pid)
        tasks.append(PairTask(pid, str(a.resolve()), str(b.resolve())))
    return tasks, info


# -- the job, as the workers see it ---------------------------------------------------------------


@dataclass(frozen=True)
class _Job:
    key: str  # names the worker plugin that holds rig and target
    out_dir: str
    rig_fp: str
    settings_fp: str
    ply: bool
    full: bool
    rectified: bool
    device: str
    rectify_backend: str | None
    rectify_kw: dict
    rectify_fp: str
    measure_kw: dict
    measure_fn: Callable | None
    made_by: str


_WORKER_INPUTS: dict[str, tuple[Any, Any]] = {}  # plugin key -> (rig, target), per worker process
_RECTIFIERS: dict[str, Any] = {}  # plugin key -> RectifiedRig, per worker process


def _worker_plugin_class():
    from distributed import WorkerPlugin

    class BatchInputs(WorkerPlugin):
        """Carries the rig and the target to every worker once (also to workers started later)."""

        def __init__(self, key: str, rig, target):
            self.key, self.rig, self.target = key, rig, target

        # this class travels by value; the module's own dictionaries are reached through an import
        def setup(self, worker):
            from stereo_fisheye import batch

            batch._WORKER_INPUTS[self.key] = (self.rig, self.target)
            if getattr(getattr(worker, "state", None), "nthreads", None) == 1:
                import cv2

                cv2.setNumThreads(1)  # one task per process: no oversubscription of the cores

        def teardown(self, worker):
            from stereo_fisheye import batch

            batch._WORKER_INPUTS.pop(self.key, None)
            batch._RECTIFIERS.pop(self.key, None)

    return BatchInputs


def _paths(job: _Job, pair_id: str) -> dict[str, Path]:
    out = Path(job.out_dir)
    return {
        "json": out / RESULTS / f"{pair_id}.json",
        "measurement": out / RESULTS / f"{pair_id}.measurement.json",
        "ply": out / RESULTS / f"{pair_id}.ply",
        "rectified_left": out / RECTIFIED / "left" / f"{pair_id}.png",
        "rectified_right": out / RECTIFIED / "right" / f"{pair_id}.png",
    }


def _wanted_outputs(job: _Job) -> list[str]:
    return (["measurement"] if job.full else []) + (["ply"] if job.ply else []) + (["rectified_left", "rectified_right"] if job.rectified else [])


def _failure(exc: BaseException) -> dict:
    if isinstance(exc, StereoFisheyeError):
        kind = "input"
    elif isinstance(exc, OSError):
        kind = "io"
    else:
        kind = "error"
    msg = str(exc) or type(exc).__name__
    d = {"kind": kind, "type": type(exc).__name__, "message": msg}
    if kind == "error":
        d["traceback"] = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)[-6:])
    return d


def _figures(d: Mapping) -> dict:
    """The scalar figures of a measurement's dictionary: its ``summary`` block (all of it when there
    is none), nested keys joined by dots (``distances.mean_abs_mm``)."""
    src = d.get("summary") if isinstance(d.get("summary"), Mapping) else d
    return json.loads(_io.to_json(_flatten(src)))


def _new_record(task: PairTask, job: _Job) -> dict:
    return {
        "format": PAIR_FORMAT,
        "version": FORMAT_VERSION,
        "pair": task.pair_id,
        "run": job.key,
        "status": None,
        "rig_fingerprint": job.rig_fp,
        "settings_fingerprint": job.settings_fp,
        "inputs": {"left": dict(file_signature(task.left) or {}, path=task.left),
                   "right": dict(file_signature(task.right) or {}, path=task.right)},
        "outputs": {},
    }


def _finish_record(rec: dict, job: _Job, t0: tuple[float, float]) -> dict:
    rec["elapsed_s"] = round(time.perf_counter() - t0[0], 6)
    rec["cpu_s"] = round(time.process_time() - t0[1], 6)  # of the whole worker process
    rec["finished"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")
    rec["host"] = socket.gethostname()
    rec["pid"] = os.getpid()
    rec["made_by"] = job.made_by
    return rec


def _has_summary_and_points(m: Any) -> bool:
    """A :class:`stereo_fisheye.Measurement` (or alike): summary dict, ids, points, point_std()."""
    return (isinstance(getattr(m, "summary", None), Mapping) and hasattr(m, "ids") and hasattr(m, "points")
            and callable(getattr(m, "point_std", None)))


def _points(d: Mapping) -> dict | None:
    """The 3-D points of a measurement's dictionary (ids, xyz_m, std_m) as plain lists (NaN -> None),
    if it has them."""
    p = d.get("points")
    if not (isinstance(p, Mapping) and all(k in p for k in ("ids", "xyz_m"))):
        return None
    out = {"ids": [int(i) for i in np.asarray(p["ids"]).reshape(-1)]}
    for k in ("xyz_m", "std_m"):
        if k in p:
            a = np.asarray(p[k], dtype=float)
            out[k] = np.where(np.isfinite(a), a, None).tolist()
    return out


def _write_record(path: Path, rec: dict) -> None:
    """A pair record as one line of compact JSON, atomically (the C encoder: a fraction of a
    millisecond, where indented JSON goes through Python's slow path)."""
    _io.write_text(path, json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n")


def _measure_one(task: PairTask, rig, target, job: _Job, fn: Callable) -> tuple[dict, tuple[float, float]]:
    """Measure one pair, write its full measurement file and PLY if asked; the record is not written yet."""
    t0 = (time.perf_counter(), time.process_time())
    rec = _new_record(task, job)
    paths = _paths(job, task.pair_id)
    try:
        m = fn(rig, task.left, task.right, target, **job.measure_kw)
        if not job.full and _has_summary_and_points(m):
            # what the record holds, without building the whole dictionary (covariances, distances)
            d = {"summary": m.summary,
                 "points": {"ids": m.ids, "xyz_m": m.points, "std_m": m.point_std()}}
        else:
            d = m.to_dict() if hasattr(m, "to_dict") else m
        if not isinstance(d, Mapping):
            raise TypeError(f"the measurement function returned {type(m).__name__}, which has no to_dict()")
        rec["figures"] = _figures(d)
        pts = _points(d)
        if pts is not None:
            rec["points"] = pts
        if job.full:
            _io.write_text(paths["measurement"], _io.to_json(d) + "\n")
            rec["outputs"]["measurement"] = _output_signature(job, paths["measurement"])
        if job.ply:
            m.save_ply(paths["ply"])
            rec["outputs"]["ply"] = _output_signature(job, paths["ply"])
        rec["status"] = "ok"
    except Exception as exc:  # every failure of one pair is recorded; none stops the batch
        rec.pop("figures", None)
        rec.pop("points", None)
        rec.update(status="failed", failure=_failure(exc))
    return rec, t0


def _output_signature(job: _Job, path: Path) -> dict:
    return {"path": str(path.relative_to(job.out_dir)), "size": int(path.stat().st_size)}


def _run_chunk(chunk: Sequence[PairTask], job: _Job) -> list[dict]:
    """Worker side: measure a few pairs, write their outputs and result files; return summary rows."""
    try:
        rig, target = _WORKER_INPUTS[job.key]
    except KeyError:
        raise RuntimeError(f"this worker did not receive the batch's rig ({job.key}); was the plugin removed?") from None
    fn = job.measure_fn
    if fn is None:
        from .measure import measure_pair as fn
    rows = []
    # a task run again because its result was lost with a worker finds what it wrote the first time
    earlier = {t.pair_id: read_result(_paths(job, t.pair_id)["json"]) for t in chunk}
    again = {pid for pid, rec in earlier.items() if rec is not None and rec.get("run") == job.key}
    chunk = [t for t in chunk if t.pair_id not in again]
    rows.extend(summary_row(earlier[pid]) for pid in sorted(again))  # type: ignore[arg-type]

    def finish(task: PairTask, rec: dict, t0) -> None:
        _finish_record(rec, job, t0)
        _write_record(_paths(job, task.pair_id)["json"], rec)  # last: a result file that exists is complete
        rows.append(summary_row(rec))

    if not job.rectified:  # each result is written as soon as its pair is measured
        for task in chunk:
            finish(task, *_measure_one(task, rig, target, job, fn))
        return rows
    done = [_measure_one(task, rig, target, job, fn) for task in chunk]
    _rectify_chunk(chunk, [rec for rec, _ in done], rig, job)  # all of the chunk at once
    for task, (rec, t0) in zip(chunk, done):
        finish(task, rec, t0)
    return rows


def _rectifier(rig, job: _Job):
    """The worker's RectifiedRig for this batch (maps built once per worker process)."""
    if job.key not in _RECTIFIERS:
        from .rectify import rectify_rig

        _RECTIFIERS[job.key] = rectify_rig(rig, **job.rectify_kw)
    return _RECTIFIERS[job.key]


def _rectify_chunk(chunk: Sequence[PairTask], records: list[dict], rig, job: _Job) -> None:
    """Write the rectified images of the measured pairs of a chunk — the torch path resamples all
    of them in one call (equal-sized images are stacked), the OpenCV path pair by pair."""
    backend = job.rectify_backend or ("torch" if job.device.startswith("cuda") else "opencv")
    device = None if job.device == "auto" else job.device
    todo = [(t, r) for t, r in zip(chunk, records) if r["status"] == "ok"]
    if not todo:
        return

    def fail(rec: dict, exc: BaseException) -> None:
        rec.update(status="failed", failure=_failure(exc))
        rec["failure"]["message"] = f"rectification: {rec['failure']['message']}"
        rec.pop("figures", None)
        rec.pop("points", None)

    try:
        rect = _rectifier(rig, job)
    except Exception as exc:
        for _, rec in todo:
            fail(rec, exc)
        return
    pending = []
    for task, rec in todo:
        try:
            pending.append((task, rec, _io.read_image(task.left), _io.read_image(task.right)))
        except Exception as exc:
            fail(rec, exc)
    if not pending:
        return
    lefts, rights = [p[2] for p in pending], [p[3] for p in pending]
    try:
        if backend == "torch" and len(pending) > 1 and len({a.shape for a in lefts + rights}) == 1:
            out_l, out_r = rect.remap(np.stack(lefts), np.stack(rights), backend="torch", device=device)
            outs = list(zip(out_l, out_r))
        else:
            outs = [rect.remap(a, b, backend=backend, device=device) for a, b in zip(lefts, rights)]
    except Exception as exc:
        for _, rec, _, _ in pending:
            fail(rec, exc)
        return
    for (task, rec, _, _), (left, right) in zip(pending, outs):
        paths = _paths(job, task.pair_id)
        try:
            for side, img in (("rectified_left", left), ("rectified_right", right)):
                _io.write_image(paths[side], _as_image(img))
                rec["outputs"][side] = dict(_output_signature(job, paths[side]), settings=job.rectify_fp)
        except Exception as exc:
            fail(rec, exc)


def _as_image(img) -> np.ndarray:
    if hasattr(img, "detach"):  # a torch tensor, (C, H, W) or (H, W)
        img = img.detach().cpu().numpy()
        if img.ndim == 3:
            img = np.moveaxis(img, 0, -1)
            if img.shape[-1] == 1:
                img = img[..., 0]
    return np.asarray(img)


# -- reading results back -----------------------------------------------------------------------


def read_result(path: str | os.PathLike) -> dict | None:
    """A pair result file as a dict, or None if it is missing, unreadable or not a result file."""
    p = Path(path)
    if not p.is_file():
        return None
    try:
        d = _io.read_json(p, "pair result")
    except (FileFormatError, OSError):
        return None
    if not isinstance(d, dict) or d.get("format") != PAIR_FORMAT or d.get("version") != FORMAT_VERSION:
        return None
    return d


def _same_input(recorded: Any, current: dict | None) -> bool:
    if not isinstance(recorded, Mapping) or current is None:
        return False
    return all(recorded.get(k) == current[k] for k in ("name", "size", "mtime_ns"))


def _reusable(rec: dict | None, task: PairTask, job: _Job, retry_failed: bool) -> bool:
    """Whether an existing result stands for the pair as it is now, with these settings."""
    if rec is None or rec.get("pair") != task.pair_id:
        return False
    if rec.get("rig_fingerprint") != job.rig_fp or rec.get("settings_fingerprint") != job.settings_fp:
        return False
    inputs = rec.get("inputs")
    if not isinstance(inputs, Mapping):
        return False
    if not (_same_input(inputs.get("left"), file_signature(task.left))
            and _same_input(inputs.get("right"), file_signature(task.right))):
        return False
    status = rec.get("status")
    if status == "failed":
        f = rec.get("failure")
        return not retry_failed and isinstance(f, Mapping) and f.get("kind") in FINAL_FAILURES
    if status != "ok" or not isinstance(rec.get("figures"), Mapping):
        return False
    outputs = rec.get("outputs")
    if not isinstance(outputs, Mapping):
        return False
    for name in _wanted_outputs(job):
        o = outputs.get(name)
        if not isinstance(o, Mapping):
            return False
        if name.startswith("rectified") and o.get("settings") != job.rectify_fp:
            return False  # made with other rectification options
        p = Path(job.out_dir) / str(o.get("path", ""))
        try:
            if p.stat().st_size != o.get("size"):
                return False
        except OSError:
            return False
    return True


# -- summary rows, summary files and the report ------------------------------------------------


def _flatten(d: Mapping, prefix: str = "", depth: int = 0, out: dict | None = None) -> dict:
    out = {} if out is None else out
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, bool) or isinstance(v, str) and len(v) <= 80:
            out[name] = v
        elif isinstance(v, (int, float)) or v is None:
            out[name] = v
        elif isinstance(v, Mapping) and depth < 2:
            _flatten(v, name + ".", depth + 1, out)
    return out


def summary_row(rec: Mapping) -> dict:
    """One line of the batch summary from a pair result: pair, status, reason, inputs, time and the
    measurement's scalar figures (nested keys joined by dots, e.g. ``distances.mean_abs_mm``)."""
    inputs = rec.get("inputs") or {}
    f = rec.get("failure") or {}
    row = {
        "pair": rec.get("pair"),
        "status": rec.get("status"),
        "failure_kind": f.get("kind"),
        "failure_type": f.get("type"),
        "reason": f.get("message"),
        "left": (inputs.get("left") or {}).get("name"),
        "right": (inputs.get("right") or {}).get("name"),
        "elapsed_s": rec.get("elapsed_s"),
    }
    figures = rec.get("figures")
    if isinstance(figures, Mapping):
        for k, v in figures.items():
            if k not in row:
                row[k] = v
    return row


_HEADLINE = ("n_points", "distances.mean_abs_mm", "distances.rms_mm", "distances.p95_abs_mm", "distances.max_abs_mm",
             "distances.coverage_95", "reprojection_rms_px", "straightness.rms_mm", "planarity.rms_mm",
             "shape.rms_mm")


def _column_key(k: str) -> tuple:
    """Headline figures of a measurement first, then the rest grouped by name."""
    return (_HEADLINE.index(k), "") if k in _HEADLINE else (len(_HEADLINE), k)


def _columns(rows: Sequence[Mapping]) -> list[str]:
    extra = sorted({k for r in rows for k in r} - set(_SUMMARY_FIRST), key=_column_key)
    return list(_SUMMARY_FIRST) + extra


def _csv_text(rows: Sequence[Mapping]) -> str:
    buf = _stdio.StringIO()
    w = csv.DictWriter(buf, fieldnames=_columns(rows), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    return buf.getvalue()


def _numeric_stats(rows: Sequence[Mapping]) -> list[tuple[str, int, float, float, float, float]]:
    """(column, n, mean, median, min, max) of every numeric measurement column over the ok pairs."""
    ok = [r for r in rows if r.get("status") == "ok"]
    out = []
    for col in _columns(rows):
        if col in _SUMMARY_FIRST and col != "elapsed_s":
            continue
        vals = [r.get(col) for r in ok]
        x = np.array([v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool) and v is not None],
                     dtype=float)
        x = x[np.isfinite(x)]
        if x.size:
            out.append((col, int(x.size), float(x.mean()), float(np.median(x)), float(x.min()), float(x.max())))
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else "NaN"
    return "" if v is None else str(v)


def report_html(summary: Mapping) -> str:
    """A self-contained HTML page over a batch summary: counts, statistics of every figure over the
    measured pairs, the failures with their reasons, and one line per pair."""
    rows = summary.get("pairs", [])
    c = summary.get("counts", {})
    e = html.escape
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>stereo-fisheye batch report</title>",
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;margin:1em 0}"
        "td,th{border:1px solid #bbb;padding:2px 6px;font-size:13px}th{background:#eee}"
        "tr.failed td{background:#fdd}.num{text-align:right}</style></head><body>",
        "<h1>Batch measurement</h1>",
        f"<p>{e(str(summary.get('made_by', '')))} — {e(str(summary.get('finished', '')))}</p>",
        "<table><tr><th>pairs</th><th>ok</th><th>failed</th><th>measured this run</th><th>reused</th>"
        "<th>workers</th><th>pairs/s this run</th></tr>",
        f"<tr><td class=num>{c.get('total', 0)}</td><td class=num>{c.get('ok', 0)}</td>"
        f"<td class=num>{c.get('failed', 0)}</td><td class=num>{c.get('measured', 0)}</td>"
        f"<td class=num>{c.get('skipped', 0)}</td><td class=num>{e(_fmt(summary.get('workers')))}</td>"
        f"<td class=num>{e(_fmt(summary.get('pairs_per_s')))}</td></tr></table>",
        f"<p>Rig fingerprint <code>{e(str(summary.get('rig_fingerprint', ''))[:16])}</code>; "
        f"target {e(json.dumps(summary.get('target', {})))}; pairs by {e(str(summary.get('pairing_rule', '')))}.</p>",
    ]
    um = summary.get("unmatched") or {}
    if um.get("left") or um.get("right"):
        parts.append(f"<p><b>Without a partner</b> (not measured): left {e(', '.join(um.get('left', [])))}; "
                     f"right {e(', '.join(um.get('right', [])))}</p>")
    stats = _numeric_stats(rows)
    if stats:
        parts.append("<h2>Figures over the measured pairs</h2><table><tr><th>figure</th><th>n</th><th>mean</th>"
                     "<th>median</th><th>min</th><th>max</th></tr>")
        for col, n, mean, med, lo, hi in stats:
            parts.append(f"<tr><td>{e(col)}</td><td class=num>{n}</td>"
                         + "".join(f"<td class=num>{_fmt(v)}</td>" for v in (mean, med, lo, hi)) + "</tr>")
        parts.append("</table>")
    failed = [r for r in rows if r.get("status") != "ok"]
    if failed:
        parts.append("<h2>Failed pairs</h2><table><tr><th>pair</th><th>kind</th><th>error</th><th>reason</th></tr>")
        for r in failed:
            parts.append(f"<tr class=failed><td>{e(_fmt(r.get('pair')))}</td><td>{e(_fmt(r.get('failure_kind')))}"
                         f"</td><td>{e(_fmt(r.get('failure_type')))}</td><td>{e(_fmt(r.get('reason')))}</td></tr>")
        parts.append("</table>")
    cols = [k for k in _columns(rows) if k not in ("failure_kind", "failure_type", "reason")][:24]
    parts.append("<h2>Pairs</h2><table><tr>" + "".join(f"<th>{e(k)}</th>" for k in cols) + "</tr>")
    for r in rows:
        cls = "" if r.get("status") == "ok" else " class=failed"
        parts.append(f"<tr{cls}>" + "".join(f"<td>{e(_fmt(r.get(k)))}</td>" for k in cols) + "</tr>")
    parts.append("</table></body></html>\n")
    return "\n".join(parts)


# -- the output folder --------------------------------------------------------------------------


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
            man = _io.read_json(man_path, "batch manifest")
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


# -- Dask ---------------------------------------------------------------------------------------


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
}


def _wait_for_a_worker(client, scheduler: str, timeout: float) -> None:
    """Refuse a scheduler without workers (the batch would wait for ever) after ``timeout`` s."""
    try:
        client.wait_for_workers(1, timeout=timeout)
    except Exception:
        raise InputError(f"the Dask scheduler at {scheduler} has no workers (waited {timeout:g} s); start "
                         f"some (dask worker {scheduler}) or run without --scheduler") from None


def local_cluster(workers: int | None = None):
    """A local ``dask.distributed`` cluster of ``workers`` processes (default: one per core), one
    thread each, its HTTP server on a free loopback port, quiet logs; returns ``(cluster, client)``."""
    import logging

    from distributed import Client, LocalCluster

    n = default_workers() if workers is None else workers
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= 1024:
        raise InputError(f"workers must be a whole number from 1 to 1024, got {workers!r}")
    import dask

    # CPU for the measurements rather than for the cluster's self-observation: the workers' statistical
    # profiler (samples the running task every 10 ms) is off, and the event-loop tick (20 ms) and the
    # system monitor (0.5 s) run less often — 5 % of a core idle becomes 2 %; and no malloc trimming
    with dask.config.set(_QUIET_CLUSTER):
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


# -- the batch ----------------------------------------------------------------------------------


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
    rows : one summary row per pair (see :func:`summary_row`), in the pairing's order
    counts : ``total``, ``ok``, ``failed``, ``measured`` (this run), ``skipped`` (reused)
    unmatched : file names without a partner (``left``, ``right``)
    elapsed_s, workers, pairs_per_s : this run's wall time, worker threads and throughput
    files : paths of ``summary_json``, ``summary_csv``, ``report_html``, ``manifest``
    """

    out_dir: Path
    rows: list[dict]
    counts: dict
    unmatched: dict
    elapsed_s: float
    workers: int
    pairs_per_s: float | None
    files: dict = field(default_factory=dict)

    @property
    def failures(self) -> list[dict]:
        return [r for r in self.rows if r.get("status") != "ok"]

    @property
    def all_ok(self) -> bool:
        return not self.failures

    def result_path(self, pair_id: str) -> Path:
        return self.out_dir / RESULTS / f"{pair_id}.json"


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
    retry_failed : measure again the pairs whose earlier failure was their own (corrupt, no target)
    allow_unmatched : measure the pairs found even if some files have no partner
    scheduler_timeout : seconds to wait for the scheduler at ``scheduler``
    chunk_size : pairs per task (default: 8 when rectifying on a GPU, so that pairs go in batches;
        otherwise 1 to 4, fewer tasks for many pairs while every worker gets >= 8 tasks)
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
    from . import __version__
    from .rig import StereoRig, load_rig
    from .targets import PlanarTarget, load_target

    t_start = time.perf_counter()
    if isinstance(rig, (str, os.PathLike)):
        rig = load_rig(rig)
    if not isinstance(rig, StereoRig):
        raise InputError(f"rig must be a StereoRig or a rig file, got {type(rig).__name__}")
    if isinstance(target, (str, os.PathLike)):
        target = load_target(target)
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
    tasks, pairing = collect_pairs(pairs, allow_unmatched=allow_unmatched)
    if out_dir is None:
        if not isinstance(pairs, (str, os.PathLike)):
            raise InputError("out_dir is needed when the pairs are not given as a folder")
        out_dir = Path(pairs) / "batch"
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    inputs = {t.left for t in tasks} | {t.right for t in tasks}
    if str(out.resolve()) in inputs:
        raise InputError(f"output {out} is one of the inputs")
    measure_kw = dict(measure_kw or {})
    rig_fp = rig_fingerprint(rig)
    settings_fp = _settings_fingerprint(target, measure_kw, measure_fn)

    out.mkdir(parents=True, exist_ok=True)
    lock = _FolderLock(out)
    lock.acquire()
    own_cluster = own_client = None
    plugin_name = None
    try:
        _check_folder_rig(out, rig_fp, force)
        _remove_partial_writes(out)
        (out / RESULTS).mkdir(exist_ok=True)
        made = made_by or f"stereo-fisheye {__version__} measure-batch"

        if client is None:
            if scheduler is not None:
                client = own_client = connect(scheduler, scheduler_timeout)
                _wait_for_a_worker(client, scheduler, scheduler_timeout)
            else:
                own_cluster, client = local_cluster(workers)
                own_client = client
        dev = _check_device(client, device) if rectified else _device_name(device)
        key = f"stereo-fisheye-batch-{rig_fp[:12]}-{uuid.uuid4().hex[:8]}"
        job = _Job(key=key, out_dir=str(out.resolve()), rig_fp=rig_fp, settings_fp=settings_fp, ply=bool(ply),
                   full=bool(full), rectified=bool(rectified), device=dev, rectify_backend=rectify_backend,
                   rectify_kw=rectify_kw,
                   rectify_fp=_digest({"kw": _describe(rectify_kw), "backend": rectify_backend}),
                   measure_kw=measure_kw, measure_fn=measure_fn, made_by=made)
        manifest = {
            "format": BATCH_FORMAT, "version": FORMAT_VERSION, "rig_fingerprint": rig_fp,
            "settings_fingerprint": settings_fp, "rig": rig.to_dict(), "target": target.to_dict(),
            "settings": {"ply": job.ply, "full": job.full, "rectified": job.rectified, "device": dev,
                         "measure_kw": _describe(measure_kw), "measure_fn": _describe(measure_fn),
                         "rectify_kw": _describe(job.rectify_kw), "rectify_backend": rectify_backend},
            "made_by": made, "started": _now(),
        }
        _io.write_json(out / MANIFEST, manifest)

        # what earlier runs left that is still good
        rows: dict[str, dict] = {}
        todo: list[PairTask] = []
        for t in tasks:
            rec = read_result(out / RESULTS / f"{t.pair_id}.json")
            if _reusable(rec, t, job, retry_failed):
                rows[t.pair_id] = summary_row(rec)  # type: ignore[arg-type]
            else:
                todo.append(t)
        skipped = len(rows)
        state = BatchProgress(total=len(tasks), done=sum(r["status"] == "ok" for r in rows.values()),
                              failed=sum(r["status"] != "ok" for r in rows.values()), skipped=skipped)
        if progress:
            progress(state)

        nthreads = max(1, sum(client.nthreads().values()))
        t_run = time.perf_counter()
        if todo:
            plugin_name = key
            client.register_plugin(_worker_plugin_class()(key, rig, target), name=plugin_name)
            csize = chunk_size or _default_chunk(len(todo), nthreads, job)
            chunks = [todo[i:i + csize] for i in range(0, len(todo), csize)]
            for chunk_rows in _run_chunks(client, chunks, job, window=2 * nthreads + 2):
                for r in chunk_rows:
                    rows[r["pair"]] = r
                    if r["status"] == "ok":
                        state.done += 1
                    else:
                        state.failed += 1
                if progress:
                    progress(state)
        run_s = time.perf_counter() - t_run
        measured = len(todo)

        ordered = [rows[t.pair_id] for t in tasks]
        counts = {"total": len(tasks), "ok": sum(r["status"] == "ok" for r in ordered),
                  "failed": sum(r["status"] != "ok" for r in ordered), "measured": measured, "skipped": skipped}
        elapsed = time.perf_counter() - t_start
        pps = measured / run_s if measured and run_s > 0 else None
        summary = {
            "format": SUMMARY_FORMAT, "version": FORMAT_VERSION, "made_by": made, "finished": _now(),
            "rig_fingerprint": rig_fp, "target": target.to_dict(), "settings": manifest["settings"],
            "pairing_rule": pairing["rule"],
            "unmatched": {"left": pairing["unmatched_left"], "right": pairing["unmatched_right"]},
            "counts": counts, "workers": nthreads, "elapsed_s": round(elapsed, 3),
            "pairs_per_s": None if pps is None else round(pps, 3), "pairs": ordered,
        }
        files = {"summary_json": out / SUMMARY_JSON, "summary_csv": out / SUMMARY_CSV,
                 "report_html": out / REPORT_HTML, "manifest": out / MANIFEST}
        _io.write_json(files["summary_json"], summary)
        _io.write_text(files["summary_csv"], _csv_text(ordered))
        _io.write_text(files["report_html"], report_html(summary))
        manifest["finished"] = summary["finished"]
        manifest["counts"] = counts
        _io.write_json(out / MANIFEST, manifest)
        return BatchResult(out_dir=out, rows=ordered, counts=counts, unmatched=summary["unmatched"],
                           elapsed_s=elapsed, workers=nthreads, pairs_per_s=pps, files=files)
    finally:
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


def _default_chunk(n: int, nthreads: int, job: _Job) -> int:
    """Pairs per task: 8 when rectifying on a GPU (one batched call), else up to 4 when there are
    many pairs (fewer tasks: less scheduling per pair) while keeping >= 8 tasks per worker thread."""
    if job.rectified and job.device.startswith("cuda"):
        return 8
    return int(max(1, min(4, n // (8 * max(1, nthreads)))))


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
        f = client.submit(_run_chunk, chunk, job, pure=False,
                          key=f"measure-pair-{job.key[-8:]}-{chunk[0].pair_id}-{uuid.uuid4().hex[:6]}")
        of[f.key] = chunk
        return f

    suspects: list[PairTask] = []
    it = iter(chunks)
    try:
        for chunk in islice(it, window):
            ac.add(submit(chunk))
        for f in ac:
            chunk = of.pop(f.key)
            rows = None
            try:
                rows = f.result()
            except Exception as exc:
                if _worker_lost(exc):
                    suspects.extend(chunk)
                else:
                    rows = [_record_lost(t, job, exc) for t in chunk]
            finally:
                f.release()
            nxt = next(it, None)
            if nxt is not None:
                ac.add(submit(nxt))
            if rows:
                yield rows
        for t in suspects:
            f = submit([t])
            try:
                rows = f.result()
            except Exception as exc:
                rows = [_record_lost(t, job, exc)]
            finally:
                of.pop(f.key, None)
                f.release()
            yield rows
    finally:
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
