"""Batch records: one JSON per pair with the fingerprints of its inputs and settings, their reuse on a
rerun, the summary table (CSV) and the summary page."""

from __future__ import annotations

import csv
import hashlib
import html
import io as _stdio
import json
import math
import os
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from ...errors import FileFormatError, InputError
from ...io.files import _json_default, _nan_to_none, read_json, to_json
from ..report.html import _table, _table_ends, _table_row, page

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


# failure kinds: "input" (the pair's own fault; final for unchanged inputs), "io" (an operating-system
# error such as a permission; retried), "error" (an unexpected exception; retried), "worker-lost"
# (the worker died while measuring the pair, more often than the scheduler allows; retried)
FINAL_FAILURES = ("input",)


_SUMMARY_FIRST = ("pair", "status", "failure_kind", "failure_type", "reason", "left", "right", "elapsed_s")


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
    text = json.dumps(_round(json.loads(to_json(obj))), sort_keys=True, separators=(",", ":"))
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


def file_signature(path: str | os.PathLike, content: bool = True) -> dict | None:
    """``{"name", "size", "mtime_ns", "sha256"}`` of a file (``sha256`` of its bytes with ``content``),
    or None if it cannot be read."""
    p = Path(path)
    try:
        st = p.stat()
        sig = {"name": p.name, "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}
        if content:
            h = hashlib.sha256()
            with open(p, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
            sig["sha256"] = h.hexdigest()
    except OSError:
        return None
    return sig


_CODE: list[str] = []


def code_fingerprint() -> str:
    """``<version>+<sha256 of the package's source files>[:16]``: what measured a result.  Results of
    another version of the code are measured again on a rerun (the same version number with edited
    sources counts as another version)."""
    if not _CODE:
        from ..._version import __version__

        root = Path(__file__).resolve().parents[2]
        h = hashlib.sha256()
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            try:
                h.update(f.read_bytes())
            except OSError:
                pass
        _CODE.append(f"{__version__}+{h.hexdigest()[:16]}")
    return _CODE[0]


def record_digest(rec: Mapping) -> str:
    """SHA-256 of a result's content (everything but the digest itself): a result edited by hand, or
    damaged, no longer matches and is measured again."""
    body = {k: v for k, v in rec.items() if k != "integrity"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
                          .encode("utf-8")).hexdigest()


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
    from ...io.pairs import Pairing, pair_files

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


def read_result(path: str | os.PathLike) -> dict | None:
    """A pair result file as a dict, or None if it is missing, unreadable or not a result file."""
    p = Path(path)
    if not p.is_file():
        return None
    try:
        d = read_json(p, "pair result")
    except (FileFormatError, OSError):
        return None
    if not isinstance(d, dict) or d.get("format") != PAIR_FORMAT or d.get("version") != FORMAT_VERSION:
        return None
    return d



read_batch_result = read_result  # the public name (sf.read_batch_result)

def _same_input(recorded: Any, current: dict | None) -> bool:
    if not isinstance(recorded, Mapping) or current is None:
        return False
    return all(recorded.get(k) == current[k] for k in ("name", "size", "mtime_ns", "sha256") if k in current)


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
    return _ordered_columns({k for r in rows for k in r})


def _ordered_columns(keys) -> list[str]:
    return list(_SUMMARY_FIRST) + sorted(set(keys) - set(_SUMMARY_FIRST), key=_column_key)


def _is_figure(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class RowStats:
    """What the summary files need of every row, gathered in one pass over them: the columns, each
    numeric figure of the good pairs (compact arrays, 8 bytes a value), the failed rows and the
    pairs whose uncertainty does not hold.  The rows themselves are not kept."""

    def __init__(self, rows: Iterable[Mapping] = ()):
        self.keys: set = set()
        self.values: dict[str, array] = {}
        self.failed: list[dict] = []
        self.flagged: list[dict] = []
        for r in rows:
            self.add(r)

    def add(self, r: Mapping) -> Mapping:
        self.keys.update(r)
        if r.get("status") != "ok":
            self.failed.append(dict(r))
            return r
        for k, v in r.items():
            if _is_figure(v) and (k not in _SUMMARY_FIRST or k == "elapsed_s"):
                self.values.setdefault(k, array("d")).append(float(v))
        if r.get("pair_check.uncertainty_holds") is False:
            self.flagged.append({k: r.get(k) for k in ("pair", "pair_check.reasons")})
        return r

    @property
    def columns(self) -> list[str]:
        return _ordered_columns(self.keys)

    def numeric(self) -> list[tuple[str, int, float, float, float, float]]:
        """(column, n, mean, median, min, max) of every numeric measurement column over the ok pairs."""
        out = []
        for col in self.columns:
            x = self.values.get(col)
            if x:
                a = np.frombuffer(x, dtype=float)
                out.append((col, int(a.size), float(a.mean()), float(np.median(a)), float(a.min()), float(a.max())))
        return out


def _csv_chunks(columns: Sequence[str], rows: Iterable[Mapping]) -> Iterator[str]:
    """The summary CSV, a row at a time."""
    buf = _stdio.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else v) for k, v in r.items()})
        yield buf.getvalue()
        buf.seek(0)
        buf.truncate()
    yield buf.getvalue()


def _csv_text(rows: Sequence[Mapping]) -> str:
    return "".join(_csv_chunks(_columns(rows), rows))


def summary_json_chunks(head: Mapping, rows: Iterable[Mapping]) -> Iterator[str]:
    """``summary.json`` (``head`` plus ``"pairs"``: the rows), a row at a time."""
    text = to_json(dict(head))
    yield text[: text.rindex("}")].rstrip() + (",\n" if head else "") + '  "pairs": ['
    sep = "\n"
    for r in rows:
        yield sep + "    " + json.dumps(_nan_to_none(r), default=_json_default, allow_nan=False)
        sep = ",\n"
    yield "\n  ]\n}\n"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else "NaN"
    return "" if v is None else str(v)


_ROWS_HERE = "\x00rows\x00"  # where the pairs' rows go in the page


def report_html_chunks(summary: Mapping, stats: RowStats, rows: Iterable[Mapping]) -> Iterator[str]:
    """The batch report (:func:`report_html`), its table of pairs written a row at a time from ``rows``
    (the figures over the pairs and the failures come from ``stats``, gathered over the same rows)."""
    c = summary.get("counts", {})
    e = html.escape
    parts = [
        "<h1>Batch measurement</h1>",
        f"<p class='muted'>{e(str(summary.get('made_by', '')))} — {e(str(summary.get('finished', '')))}</p>",
        _table(["pairs", "ok", "failed", "measured this run", "reused", "workers", "pairs/s this run"],
               [[str(c.get("total", 0)), str(c.get("ok", 0)), str(c.get("failed", 0)), str(c.get("measured", 0)),
                 str(c.get("skipped", 0)), e(_fmt(summary.get("workers"))), e(_fmt(summary.get("pairs_per_s")))]]),
        f"<p>Rig fingerprint <code>{e(str(summary.get('rig_fingerprint', ''))[:16])}</code>; "
        f"target {e(json.dumps(summary.get('target', {})))}; pairs by {e(str(summary.get('pairing_rule', '')))}.</p>",
    ]
    um = summary.get("unmatched") or {}
    if um.get("left") or um.get("right"):
        parts.append(f"<p><b>Without a partner</b> (not measured): left {e(', '.join(um.get('left', [])))}; "
                     f"right {e(', '.join(um.get('right', [])))}</p>")
    numeric = stats.numeric()
    if numeric:
        parts.append("<h2>Figures over the measured pairs</h2>")
        parts.append(_table(["figure", "n", "mean", "median", "min", "max"],
                            [[e(col), str(n)] + [_fmt(v) for v in (mean, med, lo, hi)]
                             for col, n, mean, med, lo, hi in numeric]))
    if stats.failed:
        parts.append("<h2>Failed pairs</h2>")
        parts.append(_table(["pair", "kind", "error", "reason"],
                            [[e(_fmt(r.get(k))) for k in ("pair", "failure_kind", "failure_type", "reason")]
                             for r in stats.failed], ["failed"] * len(stats.failed)))
    cols = [k for k in stats.columns if k not in ("failure_kind", "failure_type", "reason")][:24]
    parts.append("<h2>Pairs</h2>")
    start, end = _table_ends(cols)
    head, tail = page("stereo-fisheye batch report", [*parts, _ROWS_HERE]).split(_ROWS_HERE)
    yield head + start
    for r in rows:
        yield _table_row([e(_fmt(r.get(k))) for k in cols], "" if r.get("status") == "ok" else "failed")
    yield end + tail


def report_html(summary: Mapping) -> str:
    """A self-contained HTML page over a batch summary: counts, statistics of every figure over the
    measured pairs, the failures with their reasons, and one line per pair."""
    rows = summary.get("pairs", [])
    return "".join(report_html_chunks(summary, RowStats(rows), rows))
