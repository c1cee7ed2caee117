"""Labelling a checkerboard lattice with the target's ids: the lattice's orientation from the board's
colours and extent, among the grid's symmetries."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...targets import CheckerboardTarget
from .lattice import _axis_vectors, _Lattice
from .refine import _offsets

_TRANSFORMS = [np.array(m) for m in (
    [[1, 0], [0, 1]], [[-1, 0], [0, -1]], [[-1, 0], [0, 1]], [[1, 0], [0, -1]],
    [[0, 1], [1, 0]], [[0, -1], [-1, 0]], [[0, -1], [1, 0]], [[0, 1], [-1, 0]],
)]


@dataclass
class _Labelling:
    ids: np.ndarray
    rule: str
    margin: float
    colour_sign: int
    reason: str = ""


def _label(lat: _Lattice, target: CheckerboardTarget, colours: np.ndarray | None) -> _Labelling:
    """Give lattice points target ids (see the module docstring's rule)."""
    ex, ey = _axis_vectors(lat)
    mex = np.nanmean(ex, 0)
    mey = np.nanmean(ey, 0)
    ext = lat.ij.max(0) - lat.ij.min(0) + 1
    cands = []
    too_small = False
    for T in _TRANSFORMS:
        cr = lat.ij @ T.T  # target (col, row) up to an offset
        cr = cr - cr.min(0)
        W, H = cr.max(0) + 1
        if W > target.cols or H > target.rows:
            continue
        # image direction of target +col and +row: T maps lattice -> target, inverse = T.T
        Ti = T.T
        dc = Ti[0, 0] * mex + Ti[1, 0] * mey
        dr = Ti[0, 1] * mex + Ti[1, 1] * mey
        cross = dc[0] * dr[1] - dc[1] * dr[0]
        if not cross > 0:
            continue
        # what lies beyond each border, in target terms
        seen = {"c-": "unseen", "c+": "unseen", "r-": "unseen", "r+": "unseen"}
        for name, what in lat.edges.items():
            vec = np.zeros(2, int)
            vec[0 if name[0] == "i" else 1] = 1 if name[1] == "+" else -1
            tv = T @ vec
            side = ("c" if tv[0] else "r") + ("+" if tv.sum() > 0 else "-")
            seen[side] = what
        if (W == target.cols and "more" in (seen["c-"], seen["c+"])) or \
                (H == target.rows and "more" in (seen["r-"], seen["r+"])):
            too_small = True
            continue
        edge_lo_c, edge_hi_c = seen["c-"] == "edge", seen["c+"] == "edge"
        edge_lo_r, edge_hi_r = seen["r-"] == "edge", seen["r+"] == "edge"
        offs_c = _offsets(target.cols, W, edge_lo_c, edge_hi_c)
        offs_r = _offsets(target.rows, H, edge_lo_r, edge_hi_r)
        for c0 in offs_c:
            for r0 in offs_r:
                cc = cr + [c0, r0]
                score = 0.0
                if colours is not None and np.any(colours != 0):
                    # colour on target's (+c, +r) diagonal = lattice diagonal T^-1 (1, 1)
                    dlat = Ti @ np.array([1, 1])
                    same = dlat[0] == dlat[1]
                    col_t = colours if same else -colours
                    parity = np.where((cc.sum(1) % 2) == 0, 1, -1)
                    score = float(np.mean(col_t * parity))
                cands.append((T, c0, r0, cc, dc, score))
    if not cands:
        if too_small:
            return _Labelling(np.zeros(0, int), "", 0.0, 0,
                              f"the board goes on beyond the {target.cols} x {target.rows} corners of the "
                              "target: wrong target file? (it has fewer corners than the board)")
        if max(ext) > max(target.rows, target.cols) or min(ext) > min(target.rows, target.cols):
            return _Labelling(np.zeros(0, int), "", 0.0, 0,
                              f"the board has at least {max(ext)} x {min(ext)} inner corners, more than the "
                              f"target's {target.cols} x {target.rows}: wrong target file?")
        return _Labelling(np.zeros(0, int), "", 0.0, 0,
                          f"the board's edges are seen around {ext[0]} x {ext[1]} corners, but the target has "
                          f"{target.cols} x {target.rows}: wrong target file?")
    # colour consistency is a hard check on the lattice (a checkerboard alternates)
    if colours is not None and np.any(colours != 0):
        if max(abs(c[5]) for c in cands) < 0.8:
            return _Labelling(np.zeros(0, int), "", 0.0, 0,
                              "corner colours do not alternate like a checkerboard")
        pos = [c for c in cands if c[5] > 0]
        rule = "colour"
        if pos:
            cands = pos
        else:
            rule = "colour (inverted print)"
    else:
        rule = "geometry"
    # the offset must be fixed: all candidates must be related by a symmetry of the board that the
    # image rule resolves (same shape after the transform); several offsets = ambiguous
    per_T: dict[int, list] = {}
    for c in cands:
        per_T.setdefault(id(c[0]), []).append(c)
    if any(len(v) > 1 for v in per_T.values()):
        return _Labelling(np.zeros(0, int), "", 0.0, 0,
                          f"partial board ({ext[0]} x {ext[1]} corners) whose place on the "
                          f"{target.cols} x {target.rows} target is ambiguous")
    margins = [c[4][0] / max(np.linalg.norm(c[4]), 1e-12) for c in cands]
    k = int(np.argmax(margins))
    best = cands[k]
    if len(cands) > 1:
        rule = rule + "+image" if rule != "geometry" else "image"
        others = sorted(margins, reverse=True)
        margin = float(others[0] - others[1]) / 2
    else:
        margin = 1.0
    cc = best[3]
    ids = cc[:, 1] * target.cols + cc[:, 0]
    return _Labelling(ids.astype(np.int64), rule, margin, int(np.sign(best[5])) if best[5] else 0)
