"""Grid labelling for the circle-grid detector: blob graph, lattice growth, ids.

Each blob's moment ellipse gives the local affine map of the board (a circle images to an ellipse
with the same local foreshortening as the grid around it).  In the frame where a blob's ellipse
is a unit circle, the grid neighbours of a circle lie at ``pitch / radius`` in four directions at
right angles, and the diagonals at ``sqrt(2)`` times that: a scale- and tilt-invariant test that
works however curved the rows are, because it is applied one step at a time.  Labels grow from a
seed over these steps; any conflict (one blob reached with two labels, or two blobs with one
label) removes the blobs involved, and the grid is relabelled.  Pure maths; no file I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .blobs import Blobs, _median_rows, inv_2x2, sqrtm_2x2

# lattice steps in the order of their direction angle: +a, +b, -a, -b (b = a turned by +90 deg in
# (u, v) coordinates, i.e. clockwise on the screen)
STEPS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])


ANGLE_TOL = np.radians(22.0)


DIST_LO, DIST_HI = 0.70, 1.50  # accepted neighbour distance / (pitch / radius); diagonals are told apart by angle


@dataclass
class Lattice:
    """Lattice coordinates ``ab`` (m, 2) of the blobs ``index`` (m,) (indices into the candidates)."""

    index: np.ndarray
    ab: np.ndarray
    conflicts: int


def neighbour_edges(blobs: Blobs, ratio: float, k: int = 8):
    """Candidate grid-neighbour pairs ``(i, j)`` and their direction angle in the normalised frame.

    ``ratio`` is pitch / radius of the target.  Returns arrays ``i, j, angle, distance`` with both
    directions of every accepted pair (distance in units of ``ratio``).  Diagonal neighbours
    (``sqrt(2)`` farther) may be among them: the growth tells them apart by angle.
    """
    from scipy.spatial import cKDTree

    n = len(blobs)
    if n < 2:
        e = np.zeros(0, np.int64)
        return e, e, np.zeros(0), np.zeros(0)
    kk = min(k, n - 1)
    tree = cKDTree(blobs.centres)
    _, nb = tree.query(blobs.centres, kk + 1)
    i = np.repeat(np.arange(n), kk)
    j = nb[:, 1:].reshape(-1)
    keep = j < n
    i, j = i[keep], j[keep]
    # unique unordered pairs
    a, b = np.minimum(i, j), np.maximum(i, j)
    key = np.unique(a * n + b)
    a, b = key // n, key % n
    # normalised offset with the mean of the two ellipses: A A^T = 4 cov
    M = 2.0 * (blobs.cov[a] + blobs.cov[b])
    W = inv_2x2(sqrtm_2x2(M))
    d = blobs.centres[b] - blobs.centres[a]
    dn = np.einsum("nij,nj->ni", W, d)
    dist = np.linalg.norm(dn, axis=1) / ratio
    area_ratio = blobs.area[a] / blobs.area[b]
    ok = (dist > DIST_LO) & (dist < DIST_HI) & (area_ratio < 3.0) & (area_ratio > 1 / 3.0)
    # each blob's own ellipse must agree on the distance too (guards against odd pairs)
    W_own = inv_2x2(sqrtm_2x2(4.0 * blobs.cov))  # once per blob, not per pair
    for s in (a, b):
        ds = np.linalg.norm(np.einsum("nij,nj->ni", W_own[s], d), axis=1) / ratio
        ok &= (ds > DIST_LO * 0.9) & (ds < DIST_HI * 1.1)
    a, b, dn, dist = a[ok], b[ok], dn[ok], dist[ok]
    ang = np.arctan2(dn[:, 1], dn[:, 0])
    ii = np.concatenate([a, b])
    jj = np.concatenate([b, a])
    aa = np.concatenate([ang, np.arctan2(-dn[:, 1], -dn[:, 0])])
    return ii, jj, aa, np.concatenate([dist, dist])


def _wrap(x):
    return (x + np.pi) % (2 * np.pi) - np.pi


class _Adjacency:
    """The edges ``(ii -> jj, angle aa, distance dd)`` grouped by their first blob: ``adj[v]`` is
    ``(neighbours, angles, distances)`` of blob ``v`` (arrays), ``lists[v]`` its ``(neighbour,
    angle)`` pairs as Python numbers (what :func:`grow_lattice` walks)."""

    def __init__(self, n, ii, jj, aa, dd):
        order = np.argsort(ii, kind="stable")
        self.jj, self.aa, self.dd = jj[order], aa[order], dd[order]
        self.starts = np.searchsorted(ii[order], np.arange(n + 1)).tolist()
        j, a, st = self.jj.tolist(), self.aa.tolist(), self.starts
        self.lists = [list(zip(j[st[v]:st[v + 1]], a[st[v]:st[v + 1]])) for v in range(n)]

    def __getitem__(self, v):
        a, b = self.starts[v], self.starts[v + 1]
        return self.jj[a:b], self.aa[a:b], self.dd[a:b]


def _cross_score(nbrs, angs, dists):
    """How well a blob's neighbours form a cross; returns (score, reference angle).

    The reference (the +a direction) is taken from one of the two nearest neighbours: in the
    normalised frame the nearest neighbours are grid-axis neighbours, diagonals are sqrt(2) farther.
    """
    if nbrs.size < 3:
        return -1.0, 0.0
    best = (-1.0, 0.0)
    for ref in angs[np.argsort(dists)[:2]]:
        rel = _wrap(angs - ref)
        m = np.round(rel / (np.pi / 2))
        dev = np.abs(rel - m * np.pi / 2)
        hit = dev < ANGLE_TOL
        slots = np.unique(np.mod(m[hit], 4))
        score = slots.size - dev[hit].mean() if hit.any() else 0.0
        if score > best[0]:
            best = (float(score), float(ref))
    return best


def grow_lattice(nbrs: list, allowed: np.ndarray, seed: int, ref: float):
    """Breadth-first lattice labelling from ``seed`` whose +a direction has angle ``ref``.

    ``nbrs[v]`` lists ``(neighbour, angle)`` pairs of blob ``v`` (angles in its normalised frame).

    Returns ``(index, ab, bad)``: the labelled blobs, their lattice coordinates and the blobs
    involved in a conflict (reached with two labels, or two blobs for one label).
    """
    pi = math.pi
    half_pi = pi / 2
    two_pi = 2 * pi
    tol = float(ANGLE_TOL)  # a Python float: comparisons with a numpy scalar are slow
    sin, cos = math.sin, math.cos
    ok = allowed.tolist()
    label: dict[int, tuple[int, int]] = {seed: (0, 0)}
    owner: dict[tuple[int, int], int] = {(0, 0): seed}
    refs = {seed: ref}
    bad: set[int] = set()
    q = deque([seed])
    steps = [tuple(x) for x in STEPS.tolist()]
    while q:
        v = q.popleft()
        r = refs[v]
        count = [0, 0, 0, 0]  # neighbours that fit each direction
        hit = [None, None, None, None]  # (neighbour, angle) of the last of them
        s_sin = s_cos = 0.0
        for w, a in nbrs[v]:
            if not ok[w]:
                continue
            rel = (a - r + pi) % two_pi - pi
            m = round(rel / half_pi)
            dev = rel - m * half_pi
            if -tol < dev < tol:
                slot = m % 4
                count[slot] += 1
                hit[slot] = (w, a)
                s_sin += sin(dev)
                s_cos += cos(dev)
        if not any(count):
            continue
        # local refinement of the reference angle from all neighbours that fit
        r = r + math.atan2(s_sin, s_cos)
        refs[v] = r
        la, lb = label[v]
        for slot in range(4):
            if count[slot] != 1:  # none, or two neighbours in one direction: ambiguous, skip it
                continue
            w, a = hit[slot]
            lab = (la + steps[slot][0], lb + steps[slot][1])
            if w in label:
                if label[w] != lab:
                    bad.update((v, w))
                continue
            if lab in owner:
                bad.update((w, owner[lab]))
                continue
            label[w] = lab
            owner[lab] = w
            # +a direction at w: from the actual step v -> w (follows curved rows)
            refs[w] = a - slot * half_pi
            q.append(w)
    idx = np.array(sorted(label), dtype=np.int64)
    ab = np.array([label[int(k)] for k in idx], dtype=np.int64).reshape(-1, 2)
    return idx, ab, bad


def label_lattice(blobs: Blobs, ratio: float, max_points: int, min_points: int = 4) -> Lattice | None:
    """The largest consistently labelled lattice among the blobs, or None."""
    n = len(blobs)
    if n < min_points:
        return None
    ii, jj, aa, dd = neighbour_edges(blobs, ratio)
    if ii.size == 0:
        return None
    allowed = np.ones(n, bool)
    degree = np.bincount(ii, minlength=n)
    adj = _Adjacency(n, ii, jj, aa, dd)
    nbrs = adj.lists
    # seeds: blobs with a full cross of neighbours, nearest the middle of the well-connected blobs
    # first (scores computed lazily: most images need one seed)
    cand = np.flatnonzero(degree >= 4)
    if cand.size == 0:
        cand = np.flatnonzero(degree >= 3)
    if cand.size == 0:
        return None
    best: Lattice | None = None
    tried = 0
    visited = np.zeros(n, bool)
    med = _median_rows(blobs.centres[cand].T)
    order = cand[np.argsort(np.linalg.norm(blobs.centres[cand] - med, axis=1))]
    refs = np.zeros(n)
    scored = 0
    for seed in order:
        if visited[seed] or tried >= 6 or scored >= 200:
            continue
        scored += 1
        score, refs[seed] = _cross_score(*adj[seed])
        if score < 3.5:
            continue
        tried += 1
        allowed_s = allowed.copy()
        for _round in range(4):
            idx, ab, bad = grow_lattice(nbrs, allowed_s, int(seed), float(refs[seed]))
            if not bad:
                break
            allowed_s[list(bad)] = False
            if not allowed_s[seed]:
                break
        visited[idx] = True
        if bad or not allowed_s[seed]:
            continue
        lat = Lattice(idx, ab, 0)
        if best is None or idx.size > best.index.size:
            best = lat
        if idx.size >= 0.5 * max_points:
            break
    if best is None or best.index.size < min_points:
        return None
    return best


def check_smoothness(centres: np.ndarray, ab: np.ndarray, tol: float = 0.5) -> np.ndarray:
    """Mask of points whose position fits the rows and columns through their neighbours.

    A point is rejected if the second difference along a or b (``p[k+1] - 2 p[k] + p[k-1]``)
    exceeds ``tol`` times the local step length ``|p[k+1] - p[k-1]| / 2``.
    """
    lo = ab.min(0) - 1
    dims = ab.max(0) - lo + 2
    grid = np.full((dims[0], dims[1]), -1, np.int64)
    a, b = ab[:, 0] - lo[0], ab[:, 1] - lo[1]
    grid[a, b] = np.arange(len(ab))
    ok = np.ones(len(ab), bool)
    for da, db in ((1, 0), (0, 1)):
        j0 = grid[a - da, b - db]
        j1 = grid[a + da, b + db]
        both = (j0 >= 0) & (j1 >= 0)
        p0, p1 = centres[j0[both]], centres[j1[both]]
        step = 0.5 * np.linalg.norm(p1 - p0, axis=1)
        sec = np.linalg.norm(p1 - 2 * centres[both] + p0, axis=1)
        ok[np.flatnonzero(both)[sec > tol * step]] = False
    return ok


def cell_support(centres: np.ndarray, ab: np.ndarray, tol: float = 0.3) -> np.ndarray:
    """Mask of points that are a corner of at least one good 2 x 2 cell of the lattice.

    A cell is good when its four centres form a parallelogram to within ``tol`` of its mean side
    (``|p00 + p11 - p10 - p01|``; real cells, even tilted 60 degrees at the rim of a fisheye
    image, stay below 0.2).  A chance chain of blobs rarely closes cells; a grid always does.
    """
    lo = ab.min(0)
    dims = ab.max(0) - lo + 2
    grid = np.full((dims[0], dims[1]), -1, np.int64)
    a, b = ab[:, 0] - lo[0], ab[:, 1] - lo[1]
    grid[a, b] = np.arange(len(ab))
    j00 = grid[a, b]
    j10, j01, j11 = grid[a + 1, b], grid[a, b + 1], grid[a + 1, b + 1]
    full = (j10 >= 0) & (j01 >= 0) & (j11 >= 0)
    ok = np.zeros(len(ab), bool)
    if not full.any():
        return ok
    c00, c10, c01, c11 = (centres[j[full]] for j in (j00, j10, j01, j11))
    side = 0.25 * (np.linalg.norm(c10 - c00, axis=1) + np.linalg.norm(c01 - c00, axis=1)
                   + np.linalg.norm(c11 - c10, axis=1) + np.linalg.norm(c11 - c01, axis=1))
    good = np.linalg.norm(c00 + c11 - c10 - c01, axis=1) < tol * side
    for j in (j00, j10, j01, j11):
        ok[j[full][good]] = True
    return ok


ROTATIONS = (np.array([[1, 0], [0, 1]]), np.array([[0, 1], [-1, 0]]),
             np.array([[-1, 0], [0, -1]]), np.array([[0, -1], [1, 0]]))  # (col, row) = M @ (a, b)


def grid_direction(points: np.ndarray, cr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean image directions (unit) of increasing column and row: affine fit of points to (col, row)."""
    X = np.column_stack([cr.astype(np.float64), np.ones(len(cr))])
    coef, *_ = np.linalg.lstsq(X, points, rcond=None)
    ec, er = coef[0], coef[1]
    return ec / max(np.linalg.norm(ec), 1e-12), er / max(np.linalg.norm(er), 1e-12)
