"""Helpers shared by the verb modules: progress bars, tables, loading inputs."""

from __future__ import annotations

import sys
from typing import Iterable, Sequence


def progress(iterable: Iterable, total: int | None = None, desc: str = "", disable: bool | None = None):
    """A progress bar on stderr (tqdm), silent when stderr is not a terminal unless forced."""
    from tqdm import tqdm

    if disable is None:
        disable = not sys.stderr.isatty()
    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, disable=disable, leave=False)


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
