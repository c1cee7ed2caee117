"""Pairing left and right image files of a stereo capture.

Rules, tried in order (the first that pairs every file, else the one that pairs the most):

1. ``equal``: equal file names in ``left/`` and ``right/`` (``0007.png`` / ``0007.png``);
2. ``left-right word``: names equal once a left/right word is swapped (``left07.jpg`` /
   ``right07.jpg``, ``cam_L_3.png`` / ``cam_R_3.png``);
3. ``natural order``: the i-th file of each folder in natural sort order (only when both folders
   hold the same number of images).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import FileFormatError, InputError
from .files import list_images

_WORDS = [("left", "right"), ("Left", "Right"), ("LEFT", "RIGHT"), ("l", "r"), ("L", "R")]


@dataclass
class Pairing:
    """Result of :func:`pair_files`."""

    pairs: list[tuple[Path, Path]]
    rule: str
    unmatched_left: list[Path] = field(default_factory=list)
    unmatched_right: list[Path] = field(default_factory=list)

    def describe(self) -> str:
        s = f"{len(self.pairs)} pairs by {self.rule}"
        if self.unmatched_left or self.unmatched_right:
            s += (f"; no partner: {[p.name for p in self.unmatched_left]} (left), "
                  f"{[p.name for p in self.unmatched_right]} (right)")
        return s


def _neutral(name: str, side: int) -> str:
    stem, suffix = os.path.splitext(name)
    for pair in _WORDS:
        w = pair[side]
        if len(w) == 1:
            # a single letter only as a separate token: cam_L_3, L3, 3L
            stem2 = re.sub(rf"(?<![A-Za-z]){w}(?![A-Za-z])", "#", stem)
        else:
            stem2 = stem.replace(w, "#")
        if stem2 != stem:
            return stem2 + suffix.lower()
    return stem + suffix.lower()


def pair_files(left_dir: str | os.PathLike, right_dir: str | os.PathLike) -> Pairing:
    """Pair the images of two folders (see the module docstring for the rules).

    One folder given as both sides is refused (:class:`InputError`): a rig is two cameras.
    """
    try:
        same = Path(left_dir).resolve() == Path(right_dir).resolve()
    except (OSError, RuntimeError):
        same = False
    if same:
        raise InputError(f"{left_dir}: given as both the left and the right folder; the same folder cannot hold "
                         "both cameras' images")
    left = list_images(left_dir)
    right = list_images(right_dir)
    if not left or not right:
        raise FileFormatError(f"no images in {left_dir if not left else right_dir}")
    candidates = []
    rn = {p.name: p for p in right}
    eq = [(p, rn[p.name]) for p in left if p.name in rn]
    candidates.append(("equal names", eq))
    rw = {_neutral(p.name, 1): p for p in right}
    word = [(p, rw[_neutral(p.name, 0)]) for p in left if _neutral(p.name, 0) in rw]
    candidates.append(("names differing only in a left/right word", word))
    if len(left) == len(right):
        candidates.append(("natural sort order", list(zip(left, right))))
    rule, pairs = max(candidates, key=lambda c: len(c[1]))  # first of the best (max keeps the first)
    for name, cand in candidates:
        if len(cand) == len(pairs):
            rule, pairs = name, cand
            break
    used_l = {p for p, _ in pairs}
    used_r = {q for _, q in pairs}
    return Pairing(pairs, rule, [p for p in left if p not in used_l], [q for q in right if q not in used_r])
