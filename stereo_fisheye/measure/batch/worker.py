"""The worker side of a batch: measuring (and rectifying) chunks of pairs where the rig and target are
loaded once per worker, each pair's record written atomically."""

from __future__ import annotations

import datetime as _dt
import json
import os
import socket
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ...errors import StereoFisheyeError
from ...imaging.read import read_image, write_image
from ...io.files import to_json, write_text
from .records import (
    FINAL_FAILURES,
    FORMAT_VERSION,
    PAIR_FORMAT,
    RECTIFIED,
    RESULTS,
    PairTask,
    _flatten,
    _same_input,
    code_fingerprint,
    file_signature,
    read_result,
    record_digest,
    summary_row,
)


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
    code: str = ""  # records.code_fingerprint() of the client
    reuse_other_versions: bool = False


_WORKER_INPUTS: dict[str, tuple[Any, Any]] = {}  # plugin key -> (rig, target), per worker process


_RECTIFIERS: dict[str, Any] = {}  # plugin key -> RectifiedRig, per worker process


def _ignore_sigint() -> None:
    """In a worker process: leave Ctrl-C (sent to the whole process group) to the client, which
    shuts the cluster down; otherwise every worker prints its own KeyboardInterrupt traceback."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _worker_plugin_class():
    from distributed import WorkerPlugin

    class BatchInputs(WorkerPlugin):
        """Carries the rig and the target to every worker once (also to workers started later)."""

        def __init__(self, key: str, rig, target):
            self.key, self.rig, self.target = key, rig, target

        # this class travels by value; the module's own dictionaries are reached through an import
        def setup(self, worker):
            from .worker import _WORKER_INPUTS

            _WORKER_INPUTS[self.key] = (self.rig, self.target)
            _ignore_sigint()  # Ctrl-C is the client's to handle: a worker that a nanny restarted ignores it too
            if getattr(getattr(worker, "state", None), "nthreads", None) == 1:
                import cv2

                cv2.setNumThreads(1)  # one task per process: no oversubscription of the cores

        def teardown(self, worker):
            from .worker import _RECTIFIERS, _WORKER_INPUTS

            _WORKER_INPUTS.pop(self.key, None)
            _RECTIFIERS.pop(self.key, None)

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
    out = json.loads(to_json(_flatten(src)))
    check = src.get("pair_check") if isinstance(src.get("pair_check"), Mapping) else None
    if check is not None:  # why a pair does not fit the rig, in full (the flattening drops lists)
        out["pair_check.reasons"] = "; ".join(str(r) for r in check.get("reasons") or [])
    return out


def _new_record(task: PairTask, job: _Job) -> dict:
    return {
        "format": PAIR_FORMAT,
        "version": FORMAT_VERSION,
        "pair": task.pair_id,
        "run": job.key,
        "status": None,
        "rig_fingerprint": job.rig_fp,
        "settings_fingerprint": job.settings_fp,
        "code": code_fingerprint(),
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
    rec["integrity"] = record_digest(rec)
    write_text(path, json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n")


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
            write_text(paths["measurement"], to_json(d) + "\n")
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
        from ..pair import measure_pair as fn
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
        from ...rectify.rig import rectify_rig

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
            pending.append((task, rec, read_image(task.left), read_image(task.right)))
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
                write_image(paths[side], _as_image(img))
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


def _reusable(rec: dict | None, task: PairTask, job: _Job, retry_failed: bool) -> bool:
    """Whether an existing result stands for the pair as it is now, with these settings."""
    if rec is None or rec.get("pair") != task.pair_id:
        return False
    if rec.get("rig_fingerprint") != job.rig_fp or rec.get("settings_fingerprint") != job.settings_fp:
        return False
    if rec.get("integrity") != record_digest(rec):
        return False  # edited or damaged: measured again
    if rec.get("code") != job.code and not job.reuse_other_versions:
        return False  # measured by another version of the code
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
