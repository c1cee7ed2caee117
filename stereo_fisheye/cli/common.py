"""Helpers shared by the verb modules: progress bars, tables, loading inputs."""

from __future__ import annotations

import sys
from typing import Iterable, Sequence


def pair_arguments(parser, rig_help: str = "rig file (stereo-fisheye calibrate-rig)") -> None:
    """``--rig RIG LEFT RIGHT``: the arguments of every verb that works on one image pair."""
    parser.add_argument("--rig", required=True, help=rig_help)
    parser.add_argument("left", help="left image")
    parser.add_argument("right", help="right image")


def progress(iterable: Iterable, total: int | None = None, desc: str = "", disable: bool | None = None,
             then: str | None = None):
    """Progress on stderr: a tqdm bar on a terminal, otherwise a line every few seconds (``desc: k/n``)
    and one at the end, so that logs of long runs show where they are.  ``then``: a line printed
    when the loop is done (the next, silent phase: "fitting ...").  ``disable=True``: nothing."""
    if disable is True:
        return _then(iterable, None)
    if sys.stderr.isatty() and disable is None:
        from tqdm import tqdm

        return _then(tqdm(iterable, total=total, desc=desc, file=sys.stderr, leave=False), then)
    return _then(_lines(iterable, total, desc), then)


LINE_EVERY_S = 5.0  # seconds between progress lines when stderr is not a terminal


def _lines(iterable, total, desc):
    import time

    t0 = last = time.monotonic()
    k = 0
    for k, item in enumerate(iterable, 1):
        yield item
        now = time.monotonic()
        if now - last >= LINE_EVERY_S:
            last = now
            print(f"{desc}: {k}/{total if total is not None else '?'} ({now - t0:.0f} s)", file=sys.stderr, flush=True)
    if time.monotonic() - t0 >= 2.0 or total is None or k >= 1:
        print(f"{desc}: {k}/{total if total is not None else k} done ({time.monotonic() - t0:.1f} s)",
              file=sys.stderr, flush=True)


def _then(iterable, then):
    yield from iterable
    if then:
        phase(then)


def phase(text: str) -> None:
    """One line on stderr announcing a phase that prints nothing else while it runs."""
    print(f"{text} ...", file=sys.stderr, flush=True)


def table(rows: Sequence[Sequence], header: Sequence[str] | None = None) -> str:
    """A plain-text table with aligned columns."""
    cells = [[str(c) for c in r] for r in ([header] if header else []) + list(rows)]
    if not cells:
        return ""
    widths = [max(len(r[i]) if i < len(r) else 0 for r in cells) for i in range(max(len(r) for r in cells))]
    lines = []
    for j, r in enumerate(cells):
        lines.append("  ".join(c.rjust(widths[i]) if i else c.ljust(widths[i]) for i, c in enumerate(r)))
        if header and j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def guard(args, inputs: Iterable = ()):
    """The output guard of one verb: its inputs, and ``--overwrite`` as the user gave it."""
    from .. import OutputGuard

    return OutputGuard(inputs, overwrite=bool(getattr(args, "overwrite", False)))
