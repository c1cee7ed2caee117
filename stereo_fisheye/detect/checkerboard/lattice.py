"""Checkerboard detection on fisheye images: find the inner corners, label them, refine them.

Pipeline
--------
1. **Find** a lattice of corners.  First a shortcut for a whole board in view: the X junctions of
   the half-resolution image that group into one compact patch (``junctions._board_junctions``)
   are linked into the target's rows x cols lattice directly (``junctions._junction_lattice``;
   ~1 ms where OpenCV's search takes 3-12 ms; on 107 of the 116 real GMSL captures).  Otherwise
   OpenCV's classic detector (``cv2.findChessboardCorners``), on the junctions' box first, finds
   whole boards quickly and copes with fisheye images of moderate distortion; when it fails (strong
   distortion, a board cut by the image border or the image circle, an occluded corner) our own
   lattice grower takes over: saddle-point candidates from the Hessian of the smoothed image, each
   checked for the four-sector X pattern of a checkerboard corner, grown into a lattice from a seed
   by predicting each neighbour from the two before it (so the lattice may bend with the lens).
2. **Label** the lattice with target ids ``row * cols + col`` (see *Labelling rule* below).  A
   partial lattice is labelled only where the labels are unambiguous.
3. **Refine** every corner to sub-pixel accuracy with a saddle-point fit: a weighted quadratic
   surface fitted to the (squashed, see ``SQUASH``) intensity in a small window, moved to its
   saddle point until it stops moving.  An ideal X junction of two straight edges is
   point-symmetric about its centre, so the fit is unbiased there whatever the angle between the
   edges.  Under fisheye distortion the edges are curved, which breaks that symmetry; so after a
   first pass in the image, each window is sampled in the *board frame*: a quadratic map from
   lattice offsets to pixels, fitted to the corner's lattice neighbours, straightens the edges
   without any lens model.  Corners with too few neighbours for that map use, when ``camera=`` is
   given, a small *locally undistorted* perspective patch about the corner's ray (edges straight
   again; the patch solution is projected back through the camera), else the image-frame fit.
   Measured on rendered fisheye views (800 x 503, 190 degrees, noise 2 grey levels): 0.018 px rms
   against the truth, where ``cv2.cornerSubPix`` gives 0.052 px.

Labelling rule
--------------
* The board is seen from its printed side, so the labelling keeps the board's handedness: in
  the image (u right, v down) turning from the board's +x axis (increasing column) to its +y
  axis (increasing row) is clockwise.  Mirror labellings are never produced.
* The corner squares of the board are taken to be dark (the OpenCV pattern convention and the one
  :mod:`stereo_fisheye.synthetic` renders): square ``(-1, -1)`` next to corner 0 is dark.  When
  ``rows + cols`` is odd this fixes id 0 uniquely (the board is not symmetric under a half turn).
* When the pattern *is* symmetric under a half turn (``rows + cols`` even, e.g. 8 x 6; also for
  square boards, under quarter turns), the image decides: **the board's +x axis points to the right
  in the image** — of the equivalent labellings the one whose mean row direction (id 0 -> id
  ``cols - 1``) has the largest rightward component ``du / |d|`` is chosen.  ``info["orientation"]``
  says which rule decided and ``info["orientation_margin"]`` how clearly (near 0: the board's rows
  are nearly vertical in the image).
* A stereo pair must share one labelling of the board.  Near the vertical the image rule can
  pick different labellings in the two images; :func:`align_pair_labels` relabels the right
  detection to agree with the left one (by the direction of the board's axes in both images).
* A partial lattice smaller than the target is placed on the board only when its position is
  fixed: it spans the whole board in that direction, or the board's edge is seen on that side
  (the predicted next corner lies well inside the image and shows no X junction there).  A lattice
  larger than the target means a wrong target file: the image is rejected and ``info`` of the
  returned failure says so (see :func:`detect_checkerboard_verbose`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...errors import InputError
from ...imaging.read import to_grey
from ...imaging.sample import sample
from ...targets import CheckerboardTarget


def _prepare(image) -> tuple[np.ndarray, np.ndarray]:
    """``(grey float32 in 0..255, grey uint8 normalised)`` of an image array."""

    if not isinstance(image, np.ndarray):
        raise InputError(f"image must be a NumPy array (H, W) or (H, W, 3), got {type(image).__name__}")
    img = image
    if img.ndim == 3 and img.shape[2] in (1, 3, 4):
        img = to_grey(img)
    if img.ndim != 2:
        raise InputError(f"image must have shape (H, W), (H, W, 3) or (H, W, 4), got {image.shape}")
    if img.shape[0] < 16 or img.shape[1] < 16:
        raise InputError(f"image of shape {img.shape} is too small for a checkerboard")
    if img.dtype == np.bool_ or not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
        raise InputError(f"image dtype {img.dtype} is not a grey-level type")
    if img.dtype == np.uint8:  # the common case: percentiles from a histogram, both images by tables
        import cv2

        lo, hi = _percentiles_u8(img[::4, ::4], (0.5, 99.5))
        if hi - lo <= 0:
            return np.zeros(img.shape, np.float32), np.zeros(img.shape, np.uint8)
        table = (np.arange(256, dtype=np.float32) - np.float32(lo)) * np.float32(255.0 / (hi - lo))
        img = np.ascontiguousarray(img)
        return cv2.LUT(img, table), cv2.LUT(img, np.clip(table, 0, 255).astype(np.uint8))
    f = img.astype(np.float32)
    if not np.all(np.isfinite(f)):
        raise InputError("image has non-finite pixels")
    sub = f[::4, ::4]
    lo, hi = float(np.percentile(sub, 0.5)), float(np.percentile(sub, 99.5))
    if hi - lo <= 0:
        return np.zeros_like(f), np.zeros(f.shape, np.uint8)
    g = (f - np.float32(lo)) * np.float32(255.0 / (hi - lo))
    return g.astype(np.float32, copy=False), np.clip(g, 0, 255).astype(np.uint8)


def _percentiles_u8(a: np.ndarray, qs) -> list[float]:
    """``np.percentile(a, q)`` (linear interpolation) of an 8-bit array, from its histogram."""
    cum = np.cumsum(np.bincount(a.ravel(), minlength=256))
    n = int(cum[-1])
    out = []
    for q in qs:
        pos = q / 100.0 * (n - 1)
        k = int(np.floor(pos))
        v0 = int(np.searchsorted(cum, k, side="right"))  # the value at rank k (0-based)
        v1 = int(np.searchsorted(cum, min(k + 1, n - 1), side="right"))
        out.append(float(v0 + (pos - k) * (v1 - v0)))
    return out


def _percentiles_last_axis(a: np.ndarray, qs) -> list[np.ndarray]:
    """``np.percentile(a, q, axis=-1)`` (linear interpolation) for each ``q`` of ``qs``, from one
    partial sort of the last axis (float64; a 0-d array for a 1-d ``a``)."""
    n = a.shape[-1]
    ranks = [q / 100.0 * (n - 1) for q in qs]
    kth = sorted({min(int(k) + d, n - 1) for k in ranks for d in (0, 1)})
    part = np.partition(a, kth, axis=-1)
    out = []
    for k in ranks:
        i = int(k)
        lo = part[..., i].astype(np.float64)
        out.append(lo + (k - i) * (part[..., min(i + 1, n - 1)] - lo))
    return out


@dataclass
class _Lattice:
    """Corner positions with integer lattice coordinates (i along one board axis, j the other)."""

    ij: np.ndarray  # (K, 2) int
    pts: np.ndarray  # (K, 2) float pixels
    method: str
    # board edges seen at the lattice's border: keys 'i-', 'i+', 'j-', 'j+' -> True (edge seen)
    edges: dict = field(default_factory=dict)

    def neighbours(self) -> tuple[np.ndarray, np.ndarray]:
        """Index of the +i and +j neighbour of every point (-1 where absent)."""
        key = {tuple(v): k for k, v in enumerate(self.ij.tolist())}
        ni = np.array([key.get((a + 1, b), -1) for a, b in self.ij.tolist()], dtype=int)
        nj = np.array([key.get((a, b + 1), -1) for a, b in self.ij.tolist()], dtype=int)
        return ni, nj


def _local_spacing(lat: _Lattice) -> np.ndarray:
    """Per-point distance to its nearest lattice neighbour (pixels)."""
    n = len(lat.pts)
    out = np.full(n, np.nan)
    if n == 0:
        return out
    grid, lo = _index_grid(lat)
    a, b = (lat.ij - lo).T
    for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        m = grid[a + da, b + db]
        d = np.where(m >= 0, np.linalg.norm(lat.pts[np.maximum(m, 0)] - lat.pts, axis=1), np.nan)
        out = np.fmin(out, d)
    return out


def _index_grid(lat: _Lattice, pad: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``(grid, lo)``: lattice point index at ``grid[i - lo[0], j - lo[1]]`` (-1 where none), with
    ``pad`` empty cells around the lattice so that neighbour look-ups need no bounds checks."""
    lo = lat.ij.min(0) - pad
    grid = np.full(tuple(lat.ij.max(0) - lo + pad + 1), -1, int)
    grid[tuple((lat.ij - lo).T)] = np.arange(len(lat.ij))
    return grid, lo


def _axis_vectors(lat: _Lattice) -> tuple[np.ndarray, np.ndarray]:
    """Per-point image vectors of one lattice step along +i and +j (central/one-sided differences)."""
    n = len(lat.pts)
    if n == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    grid, lo = _index_grid(lat)
    a, b = (lat.ij - lo).T
    out = []
    for da, db in ((1, 0), (0, 1)):
        p, m = grid[a + da, b + db], grid[a - da, b - db]
        hp, hm = (p >= 0)[:, None], (m >= 0)[:, None]
        P, M = lat.pts[np.maximum(p, 0)], lat.pts[np.maximum(m, 0)]
        v = np.where(hp & hm, (P - M) / 2, np.where(hp, P - lat.pts, np.where(hm, lat.pts - M, np.nan)))
        out.append(v)
    return out[0], out[1]


def _corner_colours(smooth: np.ndarray, lat: _Lattice) -> np.ndarray:
    """+1 where the squares on the lattice's (+i, +j) diagonal of a corner are dark, -1 where the
    other diagonal is, 0 where it cannot be told."""
    ex, ey = _axis_vectors(lat)
    d1 = 0.5 * (ex + ey)
    d2 = 0.5 * (ex - ey)
    p = lat.pts
    s = np.stack([p + d1, p - d1, p + d2, p - d2], 1)
    val = sample(smooth, s, margin=1).astype(np.float64)
    a = val[:, 0] + val[:, 1]
    b = val[:, 2] + val[:, 3]
    with np.errstate(invalid="ignore"):
        c = np.sign(b - a)
    return np.nan_to_num(c, nan=0.0)


def _opencv_lattice(g8: np.ndarray, target: CheckerboardTarget, slow: bool,
                    box: tuple[int, int, int, int] | None = None) -> _Lattice | None:
    """OpenCV's lattice of a whole board (``slow``: the sector-based detector).  With ``box``
    (:meth:`.junctions._Junctions.box`), the classic detector searches that crop first (3 x faster on a board that
    fills a third of the image) and the whole image only where the crop finds no board."""
    import cv2

    size = (target.cols, target.rows)
    tries = []
    if not slow and box is not None:
        x0, y0, x1, y1 = box

        def cropped():
            ok, c = cv2.findChessboardCorners(g8[y0:y1 + 1, x0:x1 + 1], size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH)
            return ok, (c + np.array([x0, y0], np.float32) if ok and c is not None else c)

        tries.append(("opencv-classic", cropped))
    if not slow:
        tries.append(("opencv-classic", lambda: cv2.findChessboardCorners(
            g8, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH)))
    if slow:
        tries.append(("opencv-sb", lambda: cv2.findChessboardCornersSB(
            g8, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE)))
    for name, fn in tries:
        ok, corners = fn()
        if ok and corners is not None and len(corners) == target.n_points:
            pts = corners.reshape(-1, 2).astype(np.float64)
            r, c = np.divmod(np.arange(target.n_points), target.cols)
            return _Lattice(np.stack([c, r], 1), pts, name)
    return None


def _saddle_candidates(smooth: np.ndarray, sigma: float, max_n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions and strengths of saddle points of the smoothed image (Hessian det < 0)."""
    import cv2

    s = cv2.GaussianBlur(smooth, (0, 0), sigma)
    dxx = cv2.Sobel(s, cv2.CV_32F, 2, 0, ksize=3)
    dyy = cv2.Sobel(s, cv2.CV_32F, 0, 2, ksize=3)
    dxy = cv2.Sobel(s, cv2.CV_32F, 1, 1, ksize=3)
    resp = np.maximum(dxy * dxy - dxx * dyy, 0)  # -det(H): large at X junctions
    resp[:3] = 0
    resp[-3:] = 0
    resp[:, :3] = 0
    resp[:, -3:] = 0
    k = max(3, int(2 * round(sigma * 1.5) + 1))
    dil = cv2.dilate(resp, np.ones((k, k), np.uint8))
    thr = 0.02 * float(np.percentile(resp[resp > 0], 99.9)) if np.any(resp > 0) else 0.0
    peak = (resp >= dil) & (resp > thr)
    v, u = np.nonzero(peak)
    strength = resp[v, u]
    order = np.argsort(-strength)[:max_n]
    return np.stack([u[order], v[order]], 1).astype(np.float64), strength[order]


def _ring_test(smooth: np.ndarray, pts: np.ndarray, radius) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check the X pattern on a ring around each point.

    ``radius`` is one radius (px) or one per point.  Returns ``(ok, contrast, edge_angles (N, 4))``:
    ok where the ring shows exactly four alternating sectors (two dark, two bright, opposite
    sectors alike); the angles (rad) of the four dark/bright transitions, in increasing order.
    """
    n_a = 48
    ang = np.arange(n_a) * (2 * np.pi / n_a)
    ring = np.stack([np.cos(ang), np.sin(ang)], -1)
    rad = np.broadcast_to(np.asarray(radius, np.float64), (len(pts),))
    val = sample(smooth, pts[:, None, :] + ring[None] * rad[:, None, None], margin=1).astype(np.float64)
    ok = np.all(np.isfinite(val), axis=1)
    val = np.nan_to_num(val)
    lo, hi = _percentiles_last_axis(val, (10, 90))
    contrast = hi - lo
    mid = (lo + hi) / 2
    b = val > mid[:, None]
    trans = b != np.roll(b, -1, axis=1)
    ok &= trans.sum(1) == 4
    ok &= contrast > 12.0
    # opposite sectors alike: value at angle a close to value at a + pi
    opp = np.abs(val - np.roll(val, n_a // 2, axis=1)).mean(1)
    ok &= opp < 0.12 * contrast
    edges = np.full((len(pts), 4), np.nan)
    k = np.nonzero(ok)[0]
    if k.size:
        idx = np.nonzero(trans[k])[1].reshape(-1, 4)  # the four transitions of each, ascending
        # sub-sample the crossing of the mid level
        a0 = np.take_along_axis(val[k], idx, 1) - mid[k, None]
        a1 = np.take_along_axis(val[k], (idx + 1) % n_a, 1) - mid[k, None]
        edges[k] = (idx + a0 / (a0 - a1)) * (2 * np.pi / n_a)
    return ok, contrast, edges


def _grow_lattice(pts: np.ndarray, lines: np.ndarray, score: np.ndarray, max_points: int = 1000,
                  n_seeds: int = 30) -> _Lattice | None:
    """Grow the largest lattice through candidate corners.

    ``pts`` (N, 2) candidate pixels, ``lines`` (N, 4) the angles of the two edge lines through
    each (and their opposites), ``score`` (N,) seed preference.  A seed takes as neighbours the
    nearest candidates along its four edge directions; the lattice then grows row by row, each new
    corner predicted from the two or three before it (so it bends with the lens) and accepted
    within 30 % of a step of the prediction.
    """
    from scipy.spatial import cKDTree

    n = len(pts)
    if n < 5:
        return None
    tree = cKDTree(pts)
    k_nb = min(16, n)
    best: dict | None = None
    in_lattice = np.zeros(n, bool)
    tried = 0
    for seed in np.argsort(-score):
        if tried >= n_seeds:
            break
        if in_lattice[seed] or not np.all(np.isfinite(lines[seed])):
            continue
        tried += 1
        dd, ii = tree.query(pts[seed], k=k_nb)
        nb = {}
        for key, ang in (((1, 0), lines[seed, 0]), ((-1, 0), lines[seed, 2]),
                         ((0, 1), lines[seed, 1]), ((0, -1), lines[seed, 3])):
            d = np.array([np.cos(ang), np.sin(ang)])
            bestk, bests = -1, np.inf
            for i in ii[1:]:
                v = pts[i] - pts[seed]
                along = float(v @ d)
                if along <= 1.5:
                    continue
                perp = abs(v[0] * d[1] - v[1] * d[0])
                if perp < 0.3 * along and along < bests:
                    bestk, bests = int(i), along
            nb[key] = (bestk, bests)
        if min(v[0] for v in nb.values()) < 0:
            continue
        # opposite neighbours at similar distances (a lattice, not clutter)
        r1 = nb[(1, 0)][1] / nb[(-1, 0)][1]
        r2 = nb[(0, 1)][1] / nb[(0, -1)][1]
        if not (0.5 < r1 < 2 and 0.5 < r2 < 2):
            continue
        grid: dict[tuple[int, int], int] = {(0, 0): int(seed)}
        for key, (i, _) in nb.items():
            grid[key] = i
        if len(set(grid.values())) != 5:
            continue
        taken = set(grid.values())
        frontier = list(grid.keys())
        while frontier and len(grid) < max_points:
            new_frontier = []
            for (a, b) in frontier:
                k = grid[(a, b)]
                for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    t = (a + da, b + db)
                    if t in grid:
                        continue
                    prev = grid.get((a - da, b - db))
                    if prev is not None:
                        step = pts[k] - pts[prev]
                        pred = pts[k] + step
                        prev2 = grid.get((a - 2 * da, b - 2 * db))
                        if prev2 is not None:
                            pred = 3 * pts[k] - 3 * pts[prev] + pts[prev2]
                    else:
                        # parallelogram from a side neighbour's step in the same direction
                        pred = None
                        for sa, sb in ((db, da), (-db, -da)):
                            s1, s2 = grid.get((a + sa, b + sb)), grid.get((a + sa + da, b + sb + db))
                            if s1 is not None and s2 is not None:
                                step = pts[s2] - pts[s1]
                                pred = pts[k] + step
                                break
                        if pred is None:
                            continue
                    tol = 0.3 * float(np.linalg.norm(step))
                    dd2, ii2 = tree.query(pred, k=min(3, n))
                    for d2, i2 in zip(np.atleast_1d(dd2), np.atleast_1d(ii2)):
                        if d2 <= tol and int(i2) not in taken and _along_a_line(lines[i2], pts[i2] - pts[k]):
                            grid[t] = int(i2)
                            taken.add(int(i2))
                            new_frontier.append(t)
                            break
            frontier = new_frontier
        in_lattice[list(taken)] = True
        if best is None or len(grid) > len(best):
            best = grid
    if best is None:
        return None
    best = _prune_spurs(best)
    if len(best) < 5:
        return None
    ij = np.array(list(best.keys()))
    return _Lattice(ij - ij.min(0), pts[np.array(list(best.values()))], "lattice")


def _along_a_line(lines: np.ndarray, step: np.ndarray, tol_deg: float = 20.0) -> bool:
    """Whether ``step`` runs along one of a corner's two edge lines (angles mod pi)."""
    a = np.arctan2(step[1], step[0])
    d = np.abs((lines[:2] - a + np.pi / 2) % np.pi - np.pi / 2)
    return bool(np.min(d) < np.radians(tol_deg))


def _prune_spurs(grid: dict) -> dict:
    """Drop lattice points with fewer than two lattice neighbours (chains grown into clutter)."""
    grid = dict(grid)
    while True:
        drop = [k for k in grid if sum(((k[0] + a, k[1] + b) in grid) for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1))) < 2]
        if not drop:
            return grid
        for k in drop:
            del grid[k]


def _trim_to_target(lat: _Lattice, target: CheckerboardTarget) -> _Lattice:
    """Remove sparse border lines of a grown lattice until it fits the target (either way round);
    a line is sparse when it holds at most 60 % of the points of the fullest parallel line.  A
    lattice that cannot be trimmed so is returned as it is (the labelling then reports it)."""
    ij = lat.ij.copy()
    keep = np.ones(len(ij), bool)
    big, small = max(target.rows, target.cols), min(target.rows, target.cols)
    while keep.sum() >= 4:
        sub = ij[keep]
        ext = sub.max(0) - sub.min(0) + 1
        if max(ext) <= big and min(ext) <= small:
            break
        options = []
        for ax in (0, 1):
            counts = np.bincount(sub[:, ax] - sub[:, ax].min())
            for end, cnt in ((sub[:, ax].min(), counts[0]), (sub[:, ax].max(), counts[-1])):
                if cnt <= 0.6 * counts.max():
                    options.append((cnt, ax, end))
        if not options:
            break
        cnt, ax, end = min(options)
        keep &= ~(ij[:, ax] == end)
    if keep.all():
        return lat
    sub = ij[keep]
    return _Lattice(sub - sub.min(0), lat.pts[keep], lat.method, {})


def _board_edges(smooth: np.ndarray, lat: _Lattice, valid_mask: np.ndarray | None, mask_step: int = 1) -> dict:
    """What lies beyond each border of the lattice (keys ``i-``, ``i+``, ``j-``, ``j+``):

    ``"edge"``   the next row of corners would be well inside the image but shows no X junctions:
                 the board ends there;
    ``"more"``   most of the next row shows X junctions: the board goes on;
    ``"unseen"`` the next row is mostly outside the image (or its image circle), so nothing can be said.

    ``valid_mask`` (optional) marks the image circle on the image subsampled by ``mask_step``.
    """
    grid, lo = _index_grid(lat)
    imin, jmin = lat.ij.min(0)
    imax, jmax = lat.ij.max(0)
    h, w = smooth.shape
    out = {}
    tests = []  # (side, predicted corners inside the image, ring radius): one ring test for all
    for name, axis, val, sgn in (("i-", 0, imin, -1), ("i+", 0, imax, 1), ("j-", 1, jmin, -1), ("j+", 1, jmax, 1)):
        d = np.array((sgn, 0) if axis == 0 else (0, sgn))
        k = np.nonzero(lat.ij[:, axis] == val)[0]
        prev = grid[tuple((lat.ij[k] - d - lo).T)]
        k, prev = k[prev >= 0], prev[prev >= 0]
        if k.size == 0:
            out[name] = "unseen"
            continue
        step = lat.pts[k] - lat.pts[prev]
        preds = lat.pts[k] + step
        rads = np.hypot(step[:, 0], step[:, 1])
        m = 0.5 * rads
        inside = (preds[:, 0] > m) & (preds[:, 0] < w - 1 - m) & (preds[:, 1] > m) & (preds[:, 1] < h - 1 - m)
        if valid_mask is not None and np.any(inside):
            qi = np.clip(np.round(preds).astype(int), 0, [w - 1, h - 1]) // mask_step
            inside &= valid_mask[qi[:, 1], qi[:, 0]]
        if inside.sum() < max(2, 0.6 * len(preds)):
            out[name] = "unseen"
            continue
        tests.append((name, preds[inside], max(2.0, 0.3 * float(np.median(rads)))))
    if tests:
        ok = _ring_test(smooth, np.concatenate([t[1] for t in tests]),
                        np.concatenate([np.full(len(t[1]), t[2]) for t in tests]))[0]
        start = 0
        for name, p, _ in tests:
            frac = float(ok[start:start + len(p)].mean())
            start += len(p)
            out[name] = "edge" if frac < 0.2 else ("more" if frac > 0.6 else "unseen")
    return {k: out[k] for k in ("i-", "i+", "j-", "j+")}
