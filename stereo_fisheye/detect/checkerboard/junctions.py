"""The board's X junctions, and the whole board's lattice linked straight from them (the first try of
step 1 in :mod:`.lattice`): the half-resolution saddle points that group into one compact patch give
the board's box (the crop OpenCV's search takes first) and, where they hold the whole board, its
lattice without any search."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...targets import CheckerboardTarget
from .lattice import _Lattice


# The board's box: saddle peaks of the half-resolution image that show an X on a ring of this radius
# (half-resolution pixels), the strongest LOCATE_PEAKS of them
LOCATE_RING = 4
LOCATE_PEAKS = 200
_LOC_ANG = np.arange(16) * (2 * np.pi / 16)
_LOC_DU = np.round(LOCATE_RING * np.cos(_LOC_ANG)).astype(int)
_LOC_DV = np.round(LOCATE_RING * np.sin(_LOC_ANG)).astype(int)


@dataclass
class _Junctions:
    """The X junctions of the half-resolution image that group into the board (``_board_junctions``)."""

    pts: np.ndarray  # (N, 2) full-resolution pixels (to about a pixel: half-resolution peaks)
    spacing: float  # the typical distance to a junction's second neighbour
    shape: tuple[int, int]  # the image's (h, w)

    def box(self) -> tuple[int, int, int, int] | None:
        """A box ``(x0, y0, x1, y1)`` (inclusive pixels) that should hold the whole board: the
        junctions' span grown by two spacings (the outer squares and their margin); None when it
        would cover most of the image anyway."""
        h, w = self.shape
        x0, y0 = np.maximum(np.floor(self.pts.min(0) - 2.0 * self.spacing), 0).astype(int)
        x1, y1 = np.minimum(np.ceil(self.pts.max(0) + 2.0 * self.spacing), [w - 1, h - 1]).astype(int)
        if (x1 - x0 + 1) * (y1 - y0 + 1) > 0.8 * h * w:
            return None
        return int(x0), int(y0), int(x1), int(y1)


def _board_box(grey: np.ndarray, n_points: int) -> tuple[int, int, int, int] | None:
    """A box ``(x0, y0, x1, y1)`` (inclusive pixels) of ``grey`` that should hold the whole board, for
    a faster lattice search on the crop (see :func:`_board_junctions`, :meth:`_Junctions.box`)."""
    found = _board_junctions(grey, n_points)
    return None if found is None else found.box()


def _board_junctions(grey: np.ndarray, n_points: int) -> _Junctions | None:
    """The X junctions of ``grey`` (grey levels 0..255, 8-bit or float) that make up the board;
    None when no compact group of them is seen.

    The strongest saddle points of the half-resolution image (Hessian determinant < 0) that show
    four alternating sectors, opposite sectors alike, on a 16-sample ring are the candidates; the
    largest group of them linked by steps of at most 2.5 typical spacings (the median distance to
    a candidate's second neighbour) is the board.  A speed device (:func:`_junction_lattice`, the
    crop of :func:`_opencv_lattice`): the caller falls back to a whole-image search.
    """
    import cv2
    from scipy.spatial import cKDTree

    half = cv2.resize(grey, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA).astype(np.float32, copy=False)
    s = cv2.GaussianBlur(half, (5, 5), 1.0)
    dxx = cv2.Sobel(s, cv2.CV_32F, 2, 0, ksize=3)
    dyy = cv2.Sobel(s, cv2.CV_32F, 0, 2, ksize=3)
    dxy = cv2.Sobel(s, cv2.CV_32F, 1, 1, ksize=3)
    resp = dxy * dxy - dxx * dyy  # -det(H): large at X junctions
    b = LOCATE_RING + 2
    if min(resp.shape) <= 2 * b + 2:
        return None
    resp[:b] = 0
    resp[-b:] = 0
    resp[:, :b] = 0
    resp[:, -b:] = 0
    dil = cv2.dilate(resp, np.ones((3, 3), np.uint8))
    flat = resp.ravel()
    idx = np.flatnonzero(flat > 0.01 * float(flat.max()))
    idx = idx[flat[idx] >= dil.ravel()[idx]]
    if idx.size > LOCATE_PEAKS:
        idx = idx[np.argpartition(-flat[idx], LOCATE_PEAKS)[:LOCATE_PEAKS]]
    v, u = np.divmod(idx, resp.shape[1])
    val = s[v[:, None] + _LOC_DV, u[:, None] + _LOC_DU]  # (n, 16) nearest samples on the ring
    lo, hi = val.min(1), val.max(1)
    con = hi - lo
    bright = val > ((lo + hi) / 2)[:, None]
    ok = ((bright != np.roll(bright, 1, 1)).sum(1) == 4) & (con > 12.0)
    ok &= np.abs(val - np.roll(val, 8, 1)).mean(1) < 0.2 * con
    x = np.stack([u[ok], v[ok]], 1) * 2.0 + 0.5  # full-resolution pixels
    if len(x) < max(4, n_points // 3):
        return None
    tree = cKDTree(x)
    d3 = np.sort(tree.query(x, 3)[0][:, 2])
    sp = float(0.5 * (d3[(len(d3) - 1) // 2] + d3[len(d3) // 2]))  # the median
    # the largest group of candidates linked by steps of at most 2.5 typical spacings
    grp = _linked_groups(len(x), tree.query_pairs(2.5 * sp, output_type="ndarray"))
    x = x[grp == np.argmax(np.bincount(grp))]
    if len(x) < max(4, n_points // 3):
        return None
    return _Junctions(x, sp, grey.shape)


def _linked_groups(n: int, pairs: np.ndarray) -> np.ndarray:
    """Connected components of ``n`` nodes joined by ``pairs`` (k, 2): each node's label is the
    smallest node of its component (label propagation with pointer jumping; for the few dozen
    candidates of a board, scipy's ``connected_components`` spends ~0.5 ms building its sparse graph)."""
    lab = np.arange(n)
    if len(pairs) == 0:
        return lab
    a, b = pairs[:, 0], pairs[:, 1]
    while True:
        m = np.minimum(lab[a], lab[b])
        new = lab.copy()
        np.minimum.at(new, a, m)
        np.minimum.at(new, b, m)
        new = new[new]
        if np.array_equal(new, lab):
            return lab
        lab = new


JUNCTION_SEEDS = 3  # junctions nearest the group's centre tried as the lattice's seed
JUNCTION_TOL = 0.3  # a predicted corner takes the nearest junction within this share of a step
JUNCTION_MISSING = 4  # most corners of a whole board that may show no junction (placed by prediction)
JUNCTION_MISSING_SHARE = 12  # ... and at most one in this many of the target's corners (none below 12)
JUNCTION_BEND = 0.35  # most a lattice row may bend at a corner, as a share of its step (see below)


def most_missing(target: CheckerboardTarget) -> int:
    """How many of ``target``'s corners a lattice linked from junctions may place by prediction:
    ``JUNCTION_MISSING``, and at most one in ``JUNCTION_MISSING_SHARE`` (a small board is mostly
    border, where a prediction extrapolates)."""
    return min(JUNCTION_MISSING, target.n_points // JUNCTION_MISSING_SHARE)


def _junction_lattice(found: _Junctions, target: CheckerboardTarget) -> _Lattice | None:
    """The whole board's lattice straight from its X junctions (:func:`_board_junctions`), or None.

    From a seed near the group's centre, whose nearest junction and the one most perpendicular
    to it give the two lattice steps, the lattice grows breadth first: each corner predicts its
    four neighbours one step away, the step measured to a neighbour already placed where there is
    one (so it bends with the lens), and a prediction takes the nearest junction within
    ``JUNCTION_TOL`` of a step (along a row, the prediction carries the row's bend on from the two
    corners before).  Two junctions within reach of one prediction, or a junction reached at two
    cells, end the try.  A lattice is returned only where it spans the target's exact rows x cols,
    at most ``most_missing(target)`` of its corners were not reached (each is placed where its
    neighbours on both sides predict, or at a free junction within reach of that, for the
    refinement to find or drop), and its rows and columns are smooth (every second difference
    along them within ``JUNCTION_BEND`` of the step: a stray junction taken at a border cell is
    not).  Anything else is left to OpenCV's search.
    About 1 ms a board (plain Python: a board is a few dozen corners), where OpenCV's search takes
    3 ms on the board's crop and 8-12 ms on a whole 800 x 503 image.
    """
    from scipy.spatial import cKDTree

    x = found.pts
    need = target.n_points - most_missing(target)
    if len(x) < need:
        return None
    tree = cKDTree(x)
    nn = tree.query(x, min(13, len(x)))[1][:, 1:].tolist()
    xs = x.tolist()
    for seed in np.argsort(np.hypot(*(x - x.mean(0)).T))[:JUNCTION_SEEDS].tolist():
        grown = _grow_from_junction(xs, nn, seed, target.n_points)
        if grown is None or len(grown) < need:
            continue
        ij = np.array(list(grown.keys()))
        ij -= ij.min(0)
        if sorted((ij.max(0) + 1).tolist()) != sorted((target.rows, target.cols)):
            continue
        grid = np.full(tuple(ij.max(0) + 1) + (2,), np.nan)
        grid[ij[:, 0], ij[:, 1]] = x[np.array(list(grown.values()))]
        if not _fill_and_snap(grid, x, tree, list(grown.values())):
            continue
        if _is_smooth(grid) and _is_smooth(grid.transpose(1, 0, 2)):
            i, j = np.indices(grid.shape[:2]).reshape(2, -1)
            return _Lattice(np.stack([i, j], 1), grid[i, j], "junctions")
    return None


def _fill_and_snap(grid: np.ndarray, x: np.ndarray, tree, used: list) -> bool:
    """Fill the empty cells of ``grid`` (see :func:`_fill_from_neighbours`), taking a free junction
    of ``x`` (``used``: those placed) where one lies within ``JUNCTION_TOL`` of a step of a cell's
    prediction (one the growth's one-sided prediction missed), and predicting again from it until
    none is taken; False where a cell has nothing to predict it."""
    free = np.ones(len(x), bool)
    free[used] = False
    while True:
        trial = grid.copy()
        if not _fill_from_neighbours(trial):
            return False
        empty = np.argwhere(np.isnan(grid[..., 0]))
        if len(empty) == 0 or not free.any():
            grid[...] = trial
            return True
        steps = [np.hypot(*np.diff(trial, axis=a).reshape(-1, 2).T) for a in (0, 1)]
        reach = JUNCTION_TOL * float(np.median(np.concatenate(steps)))  # of a step along either axis
        d, k = tree.query(trial[empty[:, 0], empty[:, 1]])
        taken = False
        for (a, b), dk, kk in zip(empty.tolist(), d, k):
            if dk < reach and free[kk]:
                grid[a, b], free[kk], taken = x[kk], False, True
        if not taken:
            grid[...] = trial
            return True


def _fill_from_neighbours(grid: np.ndarray) -> bool:
    """Fill the empty (NaN) cells of ``grid`` (I, J, 2) in place, each with the mean of what its
    placed neighbours along both axes predict (the midpoint of the two beside it; else the row
    carried on from the three, or two, before it), repeatedly; False where a cell has nothing to
    predict it."""
    n_i, n_j = grid.shape[:2]
    nan = np.full(2, np.nan)
    while True:
        empty = np.argwhere(np.isnan(grid[..., 0]))
        if len(empty) == 0:
            return True
        filled = False
        for i, j in empty.tolist():
            preds = []
            for di, dj in ((1, 0), (0, 1)):
                at = {s: grid[i + s * di, j + s * dj] if 0 <= i + s * di < n_i and 0 <= j + s * dj < n_j else nan
                      for s in (-3, -2, -1, 1, 2, 3)}
                mid = 0.5 * (at[-1] + at[1])
                if np.all(np.isfinite(mid)):
                    preds.append(mid)
                    continue
                for s in (-1, 1):
                    quad = 3 * at[s] - 3 * at[2 * s] + at[3 * s]
                    lin = 2 * at[s] - at[2 * s]
                    p = quad if np.all(np.isfinite(quad)) else lin
                    if np.all(np.isfinite(p)):
                        preds.append(p)
            if preds:
                grid[i, j] = np.mean(preds, 0)
                filled = True
        if not filled:
            return False


def _is_smooth(grid: np.ndarray) -> bool:
    """Whether every second difference along axis 0 of ``grid`` (I, J, 2) is within
    ``JUNCTION_BEND`` of the mean of its two steps, plus what the junctions' own error allows (each
    is a half-resolution peak, to a pixel in each coordinate: 4 px in a second difference)."""
    if len(grid) < 3:
        return True
    step = np.hypot(*np.diff(grid, axis=0).transpose(2, 0, 1))
    bend = np.hypot(*(grid[2:] - 2 * grid[1:-1] + grid[:-2]).transpose(2, 0, 1))
    return bool(np.all(bend <= JUNCTION_BEND * 0.5 * (step[1:] + step[:-1]) + 4.0))


def _grow_from_junction(xs: list, nn: list, seed: int, n_max: int) -> dict | None:
    """Lattice cell ``(i, j)`` -> junction index, grown from ``seed`` (see :func:`_junction_lattice`);
    None on a contradiction or beyond ``n_max`` cells.  Plain Python over each junction's twelve
    nearest: a board is a few dozen corners, where numpy's per-call cost would dominate."""
    near = [[(q, xs[q]) for q in row] for row in nn]
    sx, sy = xs[seed]
    v = [(xs[q][0] - sx, xs[q][1] - sy) for q in nn[seed][:4]]
    a = v[0]
    la = (a[0] ** 2 + a[1] ** 2) ** 0.5
    cos_b, b = 2.0, v[1]
    for w in v[1:]:
        c = abs(w[0] * a[0] + w[1] * a[1]) / max((w[0] ** 2 + w[1] ** 2) ** 0.5 * la, 1e-12)
        if c < cos_b:
            cos_b, b = c, w
    if cos_b > 0.5:  # no second axis among the nearest four
        return None
    cell = {seed: (0, 0)}
    at = {(0, 0): seed}
    steps = {seed: (a, b)}
    queue = [seed]
    tol2 = JUNCTION_TOL ** 2
    for p in queue:  # grows while iterated: breadth first
        i, j = cell[p]
        px, py = xs[p]
        sa, sb = steps[p]
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):  # steps measured where a neighbour is placed
            q = at.get((i + di, j + dj))
            if q is not None:
                s = di + dj
                d = (s * (xs[q][0] - px), s * (xs[q][1] - py))
                sa, sb = (d, sb) if di else (sa, d)
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            want = (i + di, j + dj)
            if want in at:  # placed from another side (the bends are checked on the whole lattice)
                continue
            s = di + dj
            st = sa if di else sb
            back, back2 = at.get((i - di, j - dj)), at.get((i - 2 * di, j - 2 * dj))
            if back is not None and back2 is not None:  # along a row: its bend carried on
                ex = 3 * px - 3 * xs[back][0] + xs[back2][0]
                ey = 3 * py - 3 * xs[back][1] + xs[back2][1]
            else:
                ex, ey = px + s * st[0], py + s * st[1]
            hit, best, lim, n_near = -1, np.inf, tol2 * (st[0] ** 2 + st[1] ** 2), 0
            for q, (qx, qy) in near[p]:
                d2 = (qx - ex) ** 2 + (qy - ey) ** 2
                if d2 < lim:
                    n_near += 1
                    if d2 < best:
                        hit, best = q, d2
            if n_near > 1:  # two junctions could be this corner: not for this shortcut
                return None
            if hit < 0:
                continue
            if hit in cell:  # a junction at two cells
                return None
            cell[hit], at[want] = want, hit
            d = (s * (xs[hit][0] - px), s * (xs[hit][1] - py))
            steps[hit] = (d, sb) if di else (sa, d)
            queue.append(hit)
        if len(at) > n_max:
            return None
    return at
