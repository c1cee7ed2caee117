"""Views for calibration: loading images or detections, detecting where needed, and validating them
(image sizes, duplicates, enough points), each rejection with its reason."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..detect.detection import Detection
from ..errors import CalibrationError, InputError
from ..rig import StereoRig
from ..targets import PlanarTarget


@dataclass
class _Views:
    dets: list  # Detection | None per view
    names: list[str]
    sources: list  # image array or path (for re-detection) or None
    rejected: list[dict]
    image_size: tuple[int, int]
    notes: dict = field(default_factory=dict)  # view -> why it has no detection


def _view_name(v, i: int, names: Sequence[str] | None) -> str:
    if names is not None:
        return str(names[i])
    if isinstance(v, (str, os.PathLike)):
        return Path(v).name
    return f"view {i}"


def _check_target(target) -> PlanarTarget:
    if not isinstance(target, PlanarTarget):
        raise InputError(
            f"target must be a CircleGridTarget or CheckerboardTarget (sf.load_target), got {type(target).__name__}")
    return target


def _load(views, names, side: str = "", skip_bad: bool = False, notes: dict | None = None):
    """Images read (grey) or Detections taken as they are: ``(items, names, sources)``.

    With ``skip_bad`` an unreadable file becomes an empty view whose reason goes into ``notes``.
    """
    from ..errors import FileFormatError
    from ..imaging.read import read_image, to_grey

    if isinstance(views, (str, os.PathLike, np.ndarray, Detection)) or not isinstance(views, Iterable):
        raise InputError(f"{side}views must be a sequence of images (arrays or paths) or Detections")
    views = list(views)
    if names is not None and len(names) != len(views):
        raise InputError(f"{side}names: {len(names)} names for {len(views)} views")
    items, nm, src = [], [], []
    for i, v in enumerate(views):
        name = _view_name(v, i, names)
        nm.append(name)
        img = None
        if v is None or isinstance(v, Detection):
            pass
        elif isinstance(v, (str, os.PathLike)):
            try:
                img = read_image(v, grey=True)
            except (FileFormatError, OSError) as exc:
                if not skip_bad:
                    raise
                if notes is not None:
                    notes[i] = f"skipped, unreadable: {exc}"
                v = None
        elif isinstance(v, np.ndarray):
            if v.ndim not in (2, 3) or v.size == 0:
                raise InputError(f"{side}{name}: an image must be an (H, W) or (H, W, 3) array, got shape {v.shape}")
            img = to_grey(v)
        else:
            raise InputError(f"{side}{name}: expected an image (array or path) or a Detection, got {type(v).__name__}")
        items.append(v if img is None else None)
        src.append(img)
    return items, nm, src


def _missing(dets, names, sources, side: str, notes: dict | None = None) -> list[dict]:
    out = []
    notes = notes or {}
    for i, d in enumerate(dets):
        if d is None:
            why = notes.get(i) or ("no target detected in the image" if sources[i] is not None
                                   else "no detection (None): the target was not found in this view")
            out.append({"view": names[i], "index": i, "side": side.strip() or None, "reason": why, "ids": None})
    return out


def _duplicates(dets, src, nm, notes: dict) -> list:
    """Views with the same image content or the same detection as an earlier one: used once."""
    import hashlib

    seen_img: dict = {}
    seen_det: dict = {}
    dets = list(dets)
    for i, d in enumerate(dets):
        if d is None:
            continue
        if src[i] is not None:
            a = np.ascontiguousarray(src[i])
            key = (a.shape, hashlib.sha1(a.tobytes()).hexdigest())
            if key in seen_img:
                notes[i] = f"duplicate of {nm[seen_img[key]]} (identical image content): used once"
                dets[i] = src[i] = None
                continue
            seen_img[key] = i
        key = (d.ids.tobytes(), np.round(d.points, 6).tobytes())
        if key in seen_det:
            notes[i] = f"duplicate of {nm[seen_det[key]]} (identical detections): used once"
            dets[i] = src[i] = None
            continue
        seen_det[key] = i
    return dets


def _validate(dets, nm, src, target: PlanarTarget, image_size, side: str = "", skip_bad: bool = False,
              notes: dict | None = None) -> _Views:
    """Image sizes agree (and with ``image_size``), ids within the target; None views listed.

    With ``skip_bad`` views of another size than the majority are left out with a note instead
    of raising.  Duplicated views (identical image or detections) are always used once.
    """
    notes = dict(notes or {})
    src = list(src)
    dets = _duplicates(dets, src, nm, notes)
    if skip_bad and image_size is None:
        count: dict = {}
        for d in dets:
            if d is not None:
                count[tuple(d.image_size)] = count.get(tuple(d.image_size), 0) + 1
        if len(count) > 1:
            major = max(count, key=lambda k: count[k])
            for i, d in enumerate(dets):
                if d is not None and tuple(d.image_size) != major:
                    notes[i] = (f"skipped: image size {tuple(d.image_size)} differs from the majority {major} "
                                f"({count[major]} views)")
                    dets[i] = src[i] = None
    sizes: dict = {}
    for i, d in enumerate(dets):
        if d is not None:
            sizes.setdefault(tuple(d.image_size), i)
    if image_size is not None:
        try:
            isz = (int(image_size[0]), int(image_size[1]))
        except Exception:
            raise InputError(f"image_size must be (width, height), got {image_size!r}") from None
        for i, d in enumerate(dets):
            if d is not None and tuple(d.image_size) != isz:
                raise InputError(f"{side}{nm[i]}: image size {d.image_size} differs from image_size={isz}")
    elif len(sizes) > 1:
        (s0, i0), (s1, i1) = list(sizes.items())[:2]
        raise InputError(f"{side}views have different image sizes: {nm[i0]} is {s0}, {nm[i1]} is {s1}")
    elif not sizes:
        raise CalibrationError(f"{side}no view has a detection (of {len(dets)} views); nothing to calibrate")
    else:
        isz = next(iter(sizes))
    for i, d in enumerate(dets):
        if d is None or len(d) == 0:
            continue
        if d.ids.max() >= target.n_points:
            raise InputError(
                f"{side}{nm[i]}: feature ids go up to {int(d.ids.max())} but the target {target!r} has "
                f"{target.n_points} features: wrong target (rows x cols)?")
    return _Views(list(dets), list(nm), list(src), _missing(dets, nm, src, side, notes), isz, notes)


def _prepare(views, target: PlanarTarget, image_size, names, side: str = "", detector=None,
             progress=None, skip_bad: bool = False) -> _Views:
    """Turn images / paths / Detections into Detections, validated against the target."""
    notes: dict = {}
    items, nm, src = _load(views, names, side, skip_bad, notes)

    def one(i):
        return (items[i], None) if src[i] is None else _detect_explain(src[i], target, None, detector)

    found = _map_views(one, len(items), progress if any(x is not None for x in src) else None,
                       parallel=detector is None and sum(x is not None for x in src) >= PARALLEL_MIN)
    dets = []
    for i, (d, why) in enumerate(found):
        if d is None and why:
            notes[i] = f"no target detected: {why}"
        dets.append(d)
    return _validate(dets, nm, src, target, image_size, side, skip_bad, notes)


# images detected in forked worker processes, one per core, when there are at least this many
PARALLEL_MIN = 4
_JOB: list = []  # the per-view function, inherited by the forked workers (never pickled)


def detection_workers() -> int:
    """Processes that detect a calibration's images: ``STEREO_FISHEYE_WORKERS`` if set, else the
    cores this process may run on (1: everything in this process)."""
    env = os.environ.get("STEREO_FISHEYE_WORKERS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise InputError(f"STEREO_FISHEYE_WORKERS must be a whole number, got {env!r}") from None
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _worker_init() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent hears Ctrl-C and ends the pool
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _run_job(i: int):
    return _JOB[0](i)


def _map_views(fn, n: int, progress=None, parallel: bool = True) -> list:
    """``[fn(i) for i in range(n)]`` in order; over the cores in forked processes where it pays
    (image detection: each view is independent), ``progress`` wrapping the views as they finish.
    An exception of ``fn`` reaches the caller as it is."""
    import multiprocessing as mp

    workers = min(detection_workers(), n) if parallel else 1
    out: list = [None] * n
    if workers < 2 or not _can_fork():
        it: Iterable = range(n) if progress is None else progress(range(n))
        for i in it:
            out[i] = fn(i)
        return out
    _JOB.append(fn)
    try:
        # the first view here: what it loads on first use (imports, compiled kernels, caches) the
        # forked workers then inherit instead of each loading it again
        out[0] = fn(0)
        with mp.get_context("fork").Pool(workers, initializer=_worker_init) as pool:
            def finished():
                yield 0
                for i, r in enumerate(pool.imap(_run_job, range(1, n)), start=1):
                    out[i] = r
                    yield i

            for _ in (finished() if progress is None else progress(finished())):
                pass
    finally:
        _JOB.clear()
    return out


def _can_fork() -> bool:
    """Work may go to forked children: more than one core, fork available, and not inside a worker
    already (a detection worker, or a Dask / multiprocessing daemon, which may not have children)."""
    import multiprocessing as mp

    return (detection_workers() >= 2 and "fork" in mp.get_all_start_methods() and not _JOB
            and not mp.current_process().daemon)


def _child(fn, conn) -> None:  # pragma: no cover - runs in the forked child
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent hears Ctrl-C and ends the child
    try:
        out = (True, fn())
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent, raised there
        out = (False, exc)
    try:
        conn.send(out)
    except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result: said, not hung
        conn.send((False, RuntimeError(f"a forked calibration job's result could not be sent back: {exc}")))
    conn.close()


def _run_forked(fns: Sequence) -> list:
    """``[fn() for fn in fns]``: the first here, the others at once in forked children (one each) where
    :func:`_can_fork`, else in turn here.  The first exception, in the order of ``fns``, is raised."""
    if len(fns) < 2 or not _can_fork():
        return [fn() for fn in fns]
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    kids = []
    done = set()  # children whose result is in: left to exit on their own (reaped by multiprocessing
    # when the next child starts, or at exit), not waited for (a large process takes ~10 ms to end)
    try:
        for fn in fns[1:]:
            recv, send = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_child, args=(fn, send), daemon=True)
            proc.start()
            send.close()
            kids.append((proc, recv))
        out = [fns[0]()]
        for proc, recv in kids:
            try:
                ok, val = recv.recv()
            except EOFError:
                raise RuntimeError(f"a forked calibration job ended without a result (exit code "
                                   f"{proc.exitcode})") from None
            done.add(proc.pid)
            if not ok:
                raise val
            out.append(val)
        return out
    finally:
        for proc, recv in kids:
            recv.close()
            if proc.pid in done:
                continue
            if proc.is_alive():
                proc.terminate()
            proc.join()


def _redetect(raw: Detection | None, src, target, camera, detector):
    """One view detected with ``camera`` (bias-corrected centres): the first detection's correction
    redone on its kept edges where it has them (the same result without the image work:
    :func:`~stereo_fisheye.detect.circles.detector.bias_correct`), else the image detected again."""
    from ..targets import CircleGridTarget

    if detector is None and raw is not None and raw.edges is not None and not raw.info.get("bias_corrected") \
            and isinstance(target, CircleGridTarget):
        from ..detect.circles.detector import bias_correct

        return bias_correct(raw, target, camera)
    return _detect(src, target, camera, detector)


def _detect_pairs(items_l, items_r, src_l, src_r, target, detector, rig: StereoRig | None, progress=None,
                  raw: tuple[list, list] | None = None):
    """Detections of both sides; a circle grid seen in both images is labelled consistently.

    ``raw``: the first, camera-free detections of every pair; with a rig, each is then corrected
    through it (:func:`_redetect`) instead of detected again."""
    from ..targets import CircleGridTarget

    def one(i):
        a = items_l[i] if src_l[i] is None else None
        b = items_r[i] if src_r[i] is None else None
        if src_l[i] is not None and src_r[i] is not None and detector is None \
                and isinstance(target, CircleGridTarget):
            from ..detect.labels import detect_circle_grid_pair, match_circle_labels

            if rig is not None and raw is not None and raw[0][i] is not None and raw[1][i] is not None:
                a, b = match_circle_labels(_redetect(raw[0][i], src_l[i], target, rig.left, detector),
                                           _redetect(raw[1][i], src_r[i], target, rig.right, detector), target, rig)
            else:
                a, b = detect_circle_grid_pair(src_l[i], src_r[i], target, rig)
        else:
            if src_l[i] is not None:
                a = (_redetect(raw[0][i], src_l[i], target, rig.left, detector) if rig is not None and raw is not None
                     else _detect(src_l[i], target, rig.left if rig is not None else None, detector))
            if src_r[i] is not None:
                b = (_redetect(raw[1][i], src_r[i], target, rig.right, detector) if rig is not None and raw is not None
                     else _detect(src_r[i], target, rig.right if rig is not None else None, detector))
        return a, b

    n_img = sum(x is not None for x in src_l + src_r)
    # image work over the cores; a round that only corrects kept edges (raw) is cheap where it is
    found = _map_views(one, len(items_l), progress if n_img else None,
                       parallel=detector is None and raw is None and n_img >= PARALLEL_MIN)
    return [a for a, _ in found], [b for _, b in found]


def _detect_explain(img, target, camera, detector):
    """``(Detection or None, reason or None)``: the detector's own reason when nothing is found."""
    from ..targets import CheckerboardTarget, CircleGridTarget

    if detector is None and isinstance(target, CheckerboardTarget):
        from ..detect.checkerboard.detector import detect_checkerboard_verbose

        d, info = detect_checkerboard_verbose(img, target, camera)
        return d, info.get("reason")
    if detector is None and isinstance(target, CircleGridTarget):
        from ..detect.circles.detector import detect_circle_grid_explain

        info: dict = {}
        d = detect_circle_grid_explain(img, target, camera, info)
        return d, info.get("reason")
    return _detect(img, target, camera, detector), None


def _detect(img, target, camera, detector):
    if detector is not None:
        return detector(img, target, camera)
    from ..detect import detect

    return detect(img, target, camera=camera)
