"""Checkerboard detection on fisheye images: find the inner corners, label them, refine them.

Pipeline
--------
1. **Find** a lattice of corners.  OpenCV's classic detector (``cv2.findChessboardCorners``) finds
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
from typing import Any

import numpy as np

from .detection import Detection
from .errors import DetectionError, InputError
from .targets import CheckerboardTarget

# --- image preparation -------------------------------------------------------------------------


def _prepare(image) -> tuple[np.ndarray, np.ndarray]:
    """``(grey float32 in 0..255, grey uint8 normalised)`` of an image array."""
    import cv2

    if not isinstance(image, np.ndarray):
        raise InputError(f"image must be a NumPy array (H, W) or (H, W, 3), got {type(image).__name__}")
    img = image
    if img.ndim == 3 and img.shape[2] in (1, 3, 4):
        if img.shape[2] == 1:
            img = img[..., 0]
        else:
            src = img if img.dtype in (np.uint8, np.uint16, np.float32) else img.astype(np.float32)
            img = cv2.cvtColor(src, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise InputError(f"image must have shape (H, W), (H, W, 3) or (H, W, 4), got {image.shape}")
    if img.shape[0] < 16 or img.shape[1] < 16:
        raise InputError(f"image of shape {img.shape} is too small for a checkerboard")
    if img.dtype == np.bool_ or not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
        raise InputError(f"image dtype {img.dtype} is not a grey-level type")
    f = img.astype(np.float32)
    if not np.all(np.isfinite(f)):
        raise InputError("image has non-finite pixels")
    sub = f[::4, ::4]
    lo, hi = float(np.percentile(sub, 0.5)), float(np.percentile(sub, 99.5))
    if hi - lo <= 0:
        return np.zeros_like(f), np.zeros(f.shape, np.uint8)
    g = (f - lo) * (255.0 / (hi - lo))
    g8 = np.clip(g, 0, 255).astype(np.uint8)
    return g.astype(np.float32), g8


# --- lattices ------------------------------------------------------------------------------------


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
    key = {tuple(v): k for k, v in enumerate(lat.ij.tolist())}
    out = np.full(len(lat.pts), np.nan)
    for k, (a, b) in enumerate(lat.ij.tolist()):
        ds = []
        for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            m = key.get((a + da, b + db))
            if m is not None:
                ds.append(np.linalg.norm(lat.pts[m] - lat.pts[k]))
        if ds:
            out[k] = min(ds)
    return out


def _axis_vectors(lat: _Lattice) -> tuple[np.ndarray, np.ndarray]:
    """Per-point image vectors of one lattice step along +i and +j (central/one-sided differences)."""
    key = {tuple(v): k for k, v in enumerate(lat.ij.tolist())}
    ex = np.full((len(lat.pts), 2), np.nan)
    ey = np.full((len(lat.pts), 2), np.nan)
    for k, (a, b) in enumerate(lat.ij.tolist()):
        for out, (da, db) in ((ex, (1, 0)), (ey, (0, 1))):
            p, m = key.get((a + da, b + db)), key.get((a - da, b - db))
            if p is not None and m is not None:
                out[k] = (lat.pts[p] - lat.pts[m]) / 2
            elif p is not None:
                out[k] = lat.pts[p] - lat.pts[k]
            elif m is not None:
                out[k] = lat.pts[k] - lat.pts[m]
    return ex, ey


def _sample(img: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Bicubic samples of ``img`` at pixel positions ``q`` (..., 2); NaN outside the image."""
    import cv2

    shp = q.shape[:-1]
    qq = q.reshape(-1, 2).astype(np.float32)
    n = qq.shape[0]
    # cv2.remap maps must be < 32767 on a side: lay the samples out as a (rows, 4096) map
    width = 4096
    rows = (n + width - 1) // width
    pad = rows * width - n
    qq = np.nan_to_num(qq, nan=-100.0)
    mx = np.concatenate([qq[:, 0], np.zeros(pad, np.float32)]).reshape(rows, width)
    my = np.concatenate([qq[:, 1], np.zeros(pad, np.float32)]).reshape(rows, width)
    out = cv2.remap(img, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    out = out.reshape(-1)[:n].astype(np.float64)
    h, w = img.shape
    inside = (qq[:, 0] >= 1) & (qq[:, 0] <= w - 2) & (qq[:, 1] >= 1) & (qq[:, 1] <= h - 2)
    out[~inside] = np.nan
    return out.reshape(shp)


def _corner_colours(smooth: np.ndarray, lat: _Lattice) -> np.ndarray:
    """+1 where the squares on the lattice's (+i, +j) diagonal of a corner are dark, -1 where the
    other diagonal is, 0 where it cannot be told."""
    ex, ey = _axis_vectors(lat)
    d1 = 0.5 * (ex + ey)
    d2 = 0.5 * (ex - ey)
    p = lat.pts
    s = np.stack([p + d1, p - d1, p + d2, p - d2], 1)
    val = _sample(smooth, s)
    a = val[:, 0] + val[:, 1]
    b = val[:, 2] + val[:, 3]
    with np.errstate(invalid="ignore"):
        c = np.sign(b - a)
    return np.nan_to_num(c, nan=0.0)


# --- OpenCV's whole-board detectors ------------------------------------------------------------


def _opencv_lattice(g8: np.ndarray, target: CheckerboardTarget, slow: bool) -> _Lattice | None:
    import cv2

    size = (target.cols, target.rows)
    tries = []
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


# --- our lattice grower (partial boards, strong distortion) -----------------------------------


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


def _ring_test(smooth: np.ndarray, pts: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check the X pattern on a ring around each point.

    Returns ``(ok, contrast, edge_angles (N, 4))``: ok where the ring shows exactly four
    alternating sectors (two dark, two bright, opposite sectors alike); the angles (rad) of the
    four dark/bright transitions, in increasing order.
    """
    n_a = 48
    ang = np.arange(n_a) * (2 * np.pi / n_a)
    ring = np.stack([np.cos(ang), np.sin(ang)], -1) * radius
    val = _sample(smooth, pts[:, None, :] + ring[None])
    ok = np.all(np.isfinite(val), axis=1)
    val = np.nan_to_num(val)
    lo = np.percentile(val, 10, axis=1)
    hi = np.percentile(val, 90, axis=1)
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
    for k in np.nonzero(ok)[0]:
        idx = np.nonzero(trans[k])[0]
        # sub-sample the crossing of the mid level
        a0 = val[k, idx] - mid[k]
        a1 = val[k, (idx + 1) % n_a] - mid[k]
        frac = a0 / (a0 - a1)
        edges[k] = (idx + frac) * (2 * np.pi / n_a)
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


def _board_edges(smooth: np.ndarray, lat: _Lattice, valid_mask: np.ndarray | None) -> dict:
    """What lies beyond each border of the lattice (keys ``i-``, ``i+``, ``j-``, ``j+``):

    ``"edge"``   the next row of corners would be well inside the image but shows no X junctions:
                 the board ends there;
    ``"more"``   most of the next row shows X junctions: the board goes on;
    ``"unseen"`` the next row is mostly outside the image (or its image circle), so nothing can be said.
    """
    key = {tuple(v): k for k, v in enumerate(lat.ij.tolist())}
    imax, jmax = lat.ij.max(0)
    h, w = smooth.shape
    out = {}
    for name, axis, val, sgn in (("i-", 0, 0, -1), ("i+", 0, imax, 1), ("j-", 1, 0, -1), ("j+", 1, jmax, 1)):
        preds, rads = [], []
        d = (sgn, 0) if axis == 0 else (0, sgn)
        for (a, b), k in key.items():
            if (a, b)[axis] != val:
                continue
            prev = key.get((a - d[0], b - d[1]))
            if prev is None:
                continue
            step = lat.pts[k] - lat.pts[prev]
            preds.append(lat.pts[k] + step)
            rads.append(np.linalg.norm(step))
        if not preds:
            out[name] = "unseen"
            continue
        preds = np.array(preds)
        rads = np.array(rads)
        m = 0.5 * rads
        inside = (preds[:, 0] > m) & (preds[:, 0] < w - 1 - m) & (preds[:, 1] > m) & (preds[:, 1] < h - 1 - m)
        if valid_mask is not None and np.any(inside):
            qi = np.clip(np.round(preds).astype(int), 0, [w - 1, h - 1])
            inside &= valid_mask[qi[:, 1], qi[:, 0]]
        if inside.sum() < max(2, 0.6 * len(preds)):
            out[name] = "unseen"
            continue
        ok, _, _ = _ring_test(smooth, preds[inside], max(2.0, 0.3 * float(np.median(rads))))
        frac = float(ok.mean())
        out[name] = "edge" if frac < 0.2 else ("more" if frac > 0.6 else "unseen")
    return out


# --- sub-pixel refinement --------------------------------------------------------------------------


def _window(radius: int) -> tuple[np.ndarray, np.ndarray]:
    r = np.arange(-radius, radius + 1, dtype=np.float64)
    dx, dy = np.meshgrid(r, r)
    off = np.stack([dx.ravel(), dy.ravel()], -1)
    m = (off**2).sum(1) <= (radius + 0.5) ** 2
    off = off[m]
    sw = 0.6 * radius
    wgt = np.exp(-(off**2).sum(1) / (2 * sw * sw))
    return off, wgt


def _quadratic_solver(off: np.ndarray, wgt: np.ndarray) -> np.ndarray:
    x, y = off[:, 0], off[:, 1]
    A = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], 1)
    Aw = A * wgt[:, None]
    return np.linalg.solve(A.T @ Aw, Aw.T)  # (6, M): coefficients = P @ samples


class _ImageMap:
    """Refinement windows sampled directly in the image (patch pixel = image pixel)."""

    def __init__(self, pts: np.ndarray):
        self.pts = pts
        self.good = np.ones(len(pts), bool)

    def start(self, sel: np.ndarray) -> np.ndarray:
        return self.pts[sel].copy()

    def to_image(self, sel: np.ndarray, c: np.ndarray) -> np.ndarray:
        return c


class _CameraMap:
    """Windows sampled on the tangent plane of each corner's ray: a small perspective patch in which
    the board's edges are straight (the lens's distortion is removed by the camera model)."""

    def __init__(self, camera, pts: np.ndarray):
        self.camera = camera
        v = camera.unproject(pts, nan_ok=True)
        a = np.where(np.abs(v[:, 1:2]) < 0.9, np.array([[0.0, 1.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
        e1 = np.cross(a, v)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(v, e1)
        _, Jp, _, _ = camera.project_jacobians(v, nan_ok=True)
        A = np.stack([np.einsum("nij,nj->ni", Jp, e1), np.einsum("nij,nj->ni", Jp, e2)], -1)  # (N, 2, 2)
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
        self.v, self.e1, self.e2 = v, e1, e2
        self.f = np.sqrt(np.abs(det))  # patch pixels per tangent-plane unit (area preserving)
        self.good = np.all(np.isfinite(v), 1) & np.isfinite(self.f) & (self.f > 0)

    def start(self, sel: np.ndarray) -> np.ndarray:
        return np.zeros((sel.size, 2))

    def to_image(self, sel: np.ndarray, c: np.ndarray) -> np.ndarray:
        shp = c.shape
        c = c.reshape(sel.size, -1, 2)
        pp = c / self.f[sel][:, None, None]
        rays = self.v[sel][:, None, :] + pp[..., :1] * self.e1[sel][:, None, :] + pp[..., 1:] * self.e2[sel][:, None, :]
        return self.camera.project(rays.reshape(-1, 3), nan_ok=True).reshape(shp)


class _LatticeMap:
    """Windows sampled in board coordinates: a quadratic map from lattice offsets to pixels, fitted
    to the neighbouring corners (up to two steps away), straightens the board's curved edges
    without a lens model."""

    def __init__(self, lat: "_Lattice"):
        n = len(lat.pts)
        self.coef = np.full((n, 6, 2), np.nan)
        self.good = np.zeros(n, bool)
        # neighbours within two lattice steps, as a (n, 25) index table (-1: absent)
        lo = lat.ij.min(0) - 2
        shape = lat.ij.max(0) - lo + 3
        grid = np.full(tuple(shape), -1, int)
        grid[tuple((lat.ij - lo).T)] = np.arange(n)
        d = np.arange(-2, 3)
        da, db = (x.ravel() for x in np.meshgrid(d, d, indexing="ij"))
        nb = grid[(lat.ij[:, 0:1] - lo[0] + da), (lat.ij[:, 1:2] - lo[1] + db)]
        A_full = np.stack([np.ones(25), da, db, da * da, da * db, db * db], 1).astype(float)
        w_full = np.sqrt(np.exp(-(da * da + db * db) / 2.0))
        # points sharing a neighbourhood pattern share one weighted pseudo-inverse
        patterns, inverse = np.unique(nb >= 0, axis=0, return_inverse=True)
        for g, mask in enumerate(patterns):
            if mask.sum() < 6:
                continue
            A = A_full[mask] * w_full[mask, None]
            if np.linalg.matrix_rank(A, tol=1e-6) < 6:
                continue
            pinv = np.linalg.pinv(A)  # (6, m)
            members = np.nonzero(inverse.ravel() == g)[0]
            tgt = lat.pts[nb[members][:, mask]] - lat.pts[members][:, None, :]  # (k, m, 2)
            self.coef[members] = np.einsum("cm,kmd->kcd", pinv, tgt * w_full[mask][None, :, None])
            self.good[members] = True
        self.pts = lat.pts
        J = self.coef[:, 1:3, :]  # d pixel / d (di, dj)
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        self.L = np.sqrt(np.abs(det))  # patch pixels per lattice step
        self.good &= np.isfinite(self.L) & (self.L > 2)

    def _board(self, sel, c):
        return c / self.L[sel].reshape((-1,) + (1,) * (c.ndim - 1))

    def start(self, sel: np.ndarray) -> np.ndarray:
        # invert the map's linear part at the corner's own position
        J = self.coef[sel, 1:3, :]
        d = self.pts[sel] - self.pts[sel] - self.coef[sel, 0, :]
        st = np.linalg.solve(np.transpose(J, (0, 2, 1)), d[..., None])[..., 0]
        return st * self.L[sel][:, None]

    def to_image(self, sel: np.ndarray, c: np.ndarray) -> np.ndarray:
        shp = c.shape
        c = c.reshape(sel.size, -1, 2)
        st = c / self.L[sel][:, None, None]
        s_, t_ = st[..., 0], st[..., 1]
        basis = np.stack([np.ones_like(s_), s_, t_, s_ * s_, s_ * t_, t_ * t_], -1)  # (n, M, 6)
        q = np.matmul(basis, self.coef[sel]) + self.pts[sel][:, None, :]
        return q.reshape(shp)


# Intensities in each window are squashed, tanh((I - median) / (SQUASH * (p90 - p10))), before the
# quadratic fit: a pointwise map keeps the point symmetry of an X junction (so no bias), while
# texture, glare and uneven light inside the squares no longer pull the fit (measured on the real
# GMSL set: calibration rms on identical points 0.349 px -> 0.318 px, below cv2.cornerSubPix's
# 0.323 px; on rendered truth 0.021 -> 0.018 px).
SQUASH = 0.15


def _refine(smooth: np.ndarray, pts: np.ndarray, spacing: np.ndarray, mapper=None, iters: int = 12,
            radius: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Saddle-point refinement of ``pts`` (N, 2) on windows laid out by ``mapper`` (default: the
    image itself).  Returns ``(points, ok, strength)``; points that fail keep their input value."""
    n = len(pts)
    out = pts.astype(np.float64).copy()
    ok = np.zeros(n, bool)
    strength = np.zeros(n)
    if n == 0:
        return out, ok, strength
    if mapper is None:
        mapper = _ImageMap(out)
    if radius is None:
        sp = np.nan_to_num(spacing, nan=float(np.nanmedian(spacing)) if np.any(np.isfinite(spacing)) else 10.0)
        radius = np.clip(np.round(0.28 * sp), 2, 7).astype(int)
    for R in np.unique(radius):
        sel = np.nonzero((radius == R) & mapper.good)[0]
        if sel.size == 0:
            continue
        off, wgt = _window(int(R))
        P = _quadratic_solver(off, wgt)
        c = mapper.start(sel)
        done = np.zeros(sel.size, bool)
        fail = np.zeros(sel.size, bool)
        det = np.zeros(sel.size)
        for _ in range(iters):
            q = mapper.to_image(sel, c[:, None, :] + off[None])
            val = _sample(smooth, q)
            bad = ~np.all(np.isfinite(val), 1)
            vv = np.nan_to_num(val)
            srt = np.sort(vv, axis=1)
            m = srt.shape[1]
            mid = srt[:, m // 2: m // 2 + 1]
            sc = SQUASH * (srt[:, (9 * m) // 10: (9 * m) // 10 + 1] - srt[:, m // 10: m // 10 + 1])
            val = np.where(np.isfinite(val), np.tanh((vv - mid) / np.maximum(sc, 1e-6)), np.nan)
            coef = np.nan_to_num(val) @ P.T  # (n, 6): a, b, c, d, e, g
            a_, b_, c_, d_, e_ = coef[:, 0], coef[:, 1], coef[:, 2], coef[:, 3], coef[:, 4]
            det = 4 * a_ * c_ - b_ * b_
            with np.errstate(divide="ignore", invalid="ignore"):
                sx = (-2 * c_ * d_ + b_ * e_) / det
                sy = (-2 * a_ * e_ + b_ * d_) / det
            step = np.stack([sx, sy], 1)
            sn = np.hypot(sx, sy)
            fail |= bad | ~(det < 0) | ~np.isfinite(sn)
            # a step beyond the window is not trusted: move half a window that way
            big = sn > R
            step[big] *= (R / sn[big])[:, None] * 0.5
            step[fail | done] = 0
            c = c + step
            done |= sn < 1e-3
            if np.all(done | fail):
                break
        final = mapper.to_image(sel, c[:, None, :])[:, 0, :]
        moved = np.linalg.norm(final - pts[sel], axis=1)
        good_sel = ~fail & np.all(np.isfinite(final), 1) & (moved < max(2.0, 0.8 * R))
        out[sel[good_sel]] = final[good_sel]
        ok[sel] = good_sel
        strength[sel] = np.where(good_sel, np.sqrt(np.abs(det)), 0.0)
    return out, ok, strength


# --- labelling -----------------------------------------------------------------------------------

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


def _offsets(n: int, w: int, lo: bool, hi: bool) -> list[int]:
    if w == n:
        return [0]
    if lo and hi:
        return []  # both edges seen but fewer corners than the target: wrong size
    if lo:
        return [0]
    if hi:
        return [n - w]
    return list(range(0, n - w + 1))


def _complete_lattice(smooth: np.ndarray, lat: "_Lattice", max_extent: int, rounds: int = 12) -> "_Lattice":
    """Look for corners the lattice lacks: holes inside it and the next row beyond each border.

    Each missing cell is predicted from a local fit to its lattice neighbours (quadratic where
    enough neighbours surround it, else affine), refined there and kept when it converges close
    to the prediction and shows a clean X junction.  Growth stops at ``max_extent`` corners in
    either direction (enough to notice a board larger than the target)."""
    ij, pts = lat.ij.copy(), lat.pts.copy()
    for _ in range(rounds):
        key = {tuple(v): k for k, v in enumerate(ij.tolist())}
        lo, hi = ij.min(0), ij.max(0)
        cand_cells = set()
        for a, b in key:
            for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                c = (a + da, b + db)
                if c in key:
                    continue
                span = np.maximum(hi, c) - np.minimum(lo, c) + 1
                if max(span) > max_extent:
                    continue
                cand_cells.add(c)
        preds, cells, steps = [], [], []
        for a, b in sorted(cand_cells):
            rows, tgt = [], []
            for da in range(-2, 3):
                for db in range(-2, 3):
                    m = key.get((a + da, b + db))
                    if m is not None:
                        rows.append([1.0, da, db, da * da, da * db, db * db])
                        tgt.append(pts[m])
            if len(rows) < 4:
                continue
            A, B = np.array(rows), np.array(tgt)
            ncol = 6 if len(rows) >= 9 and np.linalg.matrix_rank(A) == 6 else 3
            if np.linalg.matrix_rank(A[:, :ncol]) < ncol:
                continue
            coef = np.linalg.lstsq(A[:, :ncol], B, rcond=None)[0]
            step = float(np.sqrt(abs(np.linalg.det(coef[1:3]))))
            if not step > 2:
                continue
            preds.append(coef[0])
            steps.append(step)
            cells.append((a, b))
        if not preds:
            break
        preds, steps = np.array(preds), np.array(steps)
        rad = np.clip(np.round(0.28 * steps), 2, 7).astype(int)
        p, ok, _ = _refine(smooth, preds, steps, radius=rad)
        ok &= np.linalg.norm(p - preds, axis=1) < 0.3 * steps
        # not on top of a corner we have already
        if np.any(ok):
            from scipy.spatial import cKDTree

            d, _ = cKDTree(pts).query(p)
            ok &= d > 0.5 * steps
        if np.any(ok):
            ring_ok = np.zeros(len(p), bool)
            rr = np.clip(0.3 * steps, 2.5, 12.0)
            for R in np.unique(np.round(rr[ok])):
                sel = np.nonzero(ok & (np.round(rr) == R))[0]
                ring_ok[sel] = _ring_test(smooth, p[sel], float(R))[0]
            ok &= ring_ok
        if not np.any(ok):
            break
        ij = np.concatenate([ij, np.array([c for c, k in zip(cells, ok) if k])])
        pts = np.concatenate([pts, p[ok]])
    if len(pts) == len(lat.pts):
        return lat
    return _Lattice(ij - ij.min(0), pts, lat.method, {})


def _refine_corners(smooth: np.ndarray, lat: "_Lattice", camera=None):
    """Two-pass refinement: image-frame saddle fit, then a saddle fit in the board frame
    (:class:`_LatticeMap`); corners the lattice map cannot serve (too few neighbours) use the
    camera's undistorted patch when a camera is given, else keep the image-frame result."""
    spacing = _local_spacing(lat)
    r1 = np.clip(np.round(0.28 * np.nan_to_num(spacing, nan=10.0)), 2, 7).astype(int)
    pts, ok, strength = _refine(smooth, lat.pts, spacing, radius=r1)
    lat1 = _Lattice(lat.ij, pts, lat.method, lat.edges)
    r2 = np.clip(np.round(0.38 * np.nan_to_num(spacing, nan=10.0)), 2, 9).astype(int)
    lm = _LatticeMap(lat1)
    p2, ok2, s2 = _refine(smooth, pts, spacing, lm, radius=r2)
    use = ok & ok2 & lm.good
    how = {"board-frame": int(use.sum())}
    if camera is not None:
        cm = _CameraMap(camera, pts)
        cm.good &= ~use
        p3, ok3, s3 = _refine(smooth, pts, spacing, cm, radius=r2)
        use3 = ok & ok3 & cm.good
        p2[use3], s2[use3] = p3[use3], s3[use3]
        how["camera-patch"] = int(use3.sum())
        use |= use3
    pts[use] = p2[use]
    strength[use] = s2[use]
    how["image-frame"] = int((ok & ~use).sum())
    return pts, ok, strength, "saddle fit: " + ", ".join(f"{k} {v}" for k, v in how.items() if v)


# --- public API ------------------------------------------------------------------------------------


def detect_checkerboard(
    image: np.ndarray,
    target: CheckerboardTarget,
    camera=None,
    *,
    partial: bool = True,
    min_corners: int | None = None,
) -> Detection | None:
    """Find, label and refine the inner corners of a checkerboard in one (fisheye) image.

    Parameters
    ----------
    image : (H, W) or (H, W, 3|4) array
        Grey or BGR(A) image, 8 or 16 bit or float.
    target : CheckerboardTarget
        ``rows x cols`` inner corners; ids are ``row * cols + col`` (see the module docstring for
        the labelling rule, including the half-turn ambiguity of symmetric boards).
    camera : CameraModel, optional
        A (rough) model of the lens.  When given, every corner is refined on a locally undistorted
        patch about its ray, which removes the bias that curved edges cause under strong
        distortion.  Its ``image_size`` must match the image.
    partial : bool
        Also accept a board that is only partly seen (cut by the image border or the image circle,
        occluded) where its labels are unambiguous.
    min_corners : int, optional
        Fewest corners a partial detection may have (default: ``max(6, n_points // 3)``).

    Returns
    -------
    Detection or None
        ``points`` (N, 2) pixels, ``ids`` (N,), ``quality`` (N,) = saddle strength of the fit;
        ``info`` holds ``method`` (which detector found the lattice), ``refinement``,
        ``orientation`` (which rule fixed the labels), ``orientation_margin``, ``partial``,
        ``n_expected``.  None when no board can be labelled reliably; use
        :func:`detect_checkerboard_verbose` to learn why.

    Raises
    ------
    InputError
        For an image that is not an image array, or a camera whose image size differs.
    DetectionError
        For a target that is not a :class:`CheckerboardTarget`.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> from stereo_fisheye.synthetic import classic_camera, render_view
    >>> import numpy as np
    >>> cam = classic_camera("equidistant", 180, (320, 240))
    >>> board = sf.CheckerboardTarget(4, 5, 0.03)
    >>> img = render_view(cam, board, np.eye(3), np.array([-0.06, -0.045, 0.25]))
    >>> det = sf.detect_checkerboard(img, board)
    >>> len(det), det.ids[:3].tolist()
    (20, [0, 1, 2])
    """
    det, _ = detect_checkerboard_verbose(image, target, camera, partial=partial, min_corners=min_corners)
    return det


def detect_checkerboard_verbose(
    image: np.ndarray,
    target: CheckerboardTarget,
    camera=None,
    *,
    partial: bool = True,
    min_corners: int | None = None,
) -> tuple[Detection | None, dict[str, Any]]:
    """As :func:`detect_checkerboard`, plus a diagnostics dictionary (``reason`` when it fails)."""
    import cv2

    if not isinstance(target, CheckerboardTarget):
        raise DetectionError(f"detect_checkerboard needs a CheckerboardTarget, got {type(target).__name__}")
    grey, g8 = _prepare(image)
    h, w = grey.shape
    if camera is not None:
        from .camera import CameraModel

        if not isinstance(camera, CameraModel):
            raise InputError(f"camera must be a CameraModel, got {type(camera).__name__}")
        if tuple(camera.image_size) != (w, h):
            raise InputError(f"camera image size {camera.image_size} differs from the image's ({w}, {h})")
    if min_corners is None:
        min_corners = max(6, target.n_points // 3)
    diag: dict[str, Any] = {"n_expected": target.n_points}
    if float(grey.max() - grey.min()) <= 0:
        diag["reason"] = "blank image"
        return None, diag
    smooth = cv2.GaussianBlur(grey, (0, 0), 1.0)
    lat = _opencv_lattice(g8, target, slow=False)
    if lat is None:
        lat = _own_lattice(smooth, target, camera)
        if lat is None or len(lat.pts) < target.n_points:
            sb = _opencv_lattice(g8, target, slow=True)
            if sb is not None:
                lat = sb
    if lat is None:
        diag["reason"] = "no checkerboard lattice found"
        return None, diag
    diag["method"] = lat.method
    pts, ok, strength, how = _refine_corners(smooth, lat, camera)
    diag["refinement"] = how
    lat = _Lattice(lat.ij[ok], pts[ok], lat.method)
    strength = strength[ok]
    n_before = len(lat.pts)
    ext = lat.ij.max(0) - lat.ij.min(0) + 1
    full = n_before == target.n_points and sorted(ext) == sorted((target.rows, target.cols))
    if not full:
        lat = _complete_lattice(smooth, lat, max(target.rows, target.cols) + 1)
    if len(lat.pts) > n_before:
        # refine the recovered corners like the others (they have neighbours now)
        pts2, ok2, strength2, diag["refinement"] = _refine_corners(smooth, lat, camera)
        lat = _Lattice(lat.ij[ok2], pts2[ok2], lat.method)
        strength = strength2[ok2]
        diag["recovered_corners"] = int(len(lat.pts) - n_before)
    lat.edges = _board_edges(smooth, lat, _image_circle_mask(smooth))
    diag["beyond_borders"] = dict(lat.edges)
    if len(lat.pts) < min_corners or len(lat.pts) < 4:
        diag["reason"] = f"only {len(lat.pts)} corners survived refinement (need {min_corners})"
        return None, diag
    colours = _corner_colours(smooth, lat)
    lab = _label(lat, target, colours)
    if lab.reason:
        diag["reason"] = lab.reason
        return None, diag
    if len(lab.ids) < target.n_points and not partial:
        diag["reason"] = f"partial board ({len(lab.ids)} of {target.n_points} corners) and partial=False"
        return None, diag
    diag.update(
        orientation=lab.rule, orientation_margin=round(float(lab.margin), 4),
        partial=bool(len(lab.ids) < target.n_points), colour_sign=lab.colour_sign,
    )
    order = np.argsort(lab.ids)
    det = Detection(lat.pts[order], lab.ids[order], (w, h), quality=strength[order], info=diag)
    return det, diag


def _own_lattice(smooth: np.ndarray, target: CheckerboardTarget, camera=None) -> _Lattice | None:
    """Our lattice grower: saddle candidates at three scales, the X test, growth from seeds."""
    from scipy.spatial import cKDTree

    found = []
    for sigma in (1.2, 2.0, 3.0):
        cand, _ = _saddle_candidates(smooth, sigma, max_n=1500)
        if len(cand) == 0:
            continue
        r = max(2, int(round(1.5 * sigma)))
        cand, okr, _ = _refine(smooth, cand, np.full(len(cand), 12.0), iters=8, radius=np.full(len(cand), r))
        found.append(cand[okr])
    if not found:
        return None
    cand = np.concatenate(found)
    if len(cand) < 4:
        return None
    # de-duplicate candidates that converged to the same saddle
    keep = np.ones(len(cand), bool)
    for i, j in sorted(cKDTree(cand).query_pairs(1.5)):
        if keep[i] and keep[j]:
            keep[j] = False
    cand = cand[keep]
    good = np.zeros(len(cand), bool)
    edges = np.full((len(cand), 4), np.nan)
    contrast = np.zeros(len(cand))
    for R in (8.0, 5.0, 3.0):  # the largest ring that shows a clean X wins
        sel = np.nonzero(~good)[0]
        if sel.size == 0:
            break
        okk, con, ee = _ring_test(smooth, cand[sel], R)
        good[sel[okk]] = True
        edges[sel[okk]] = ee[okk]
        contrast[sel[okk]] = con[okk]
    if good.sum() < 4:
        return None
    c2, e2, con2 = cand[good], _line_directions(edges[good]), contrast[good]
    lat = _grow_lattice(c2, e2, con2, max_points=target.n_points * 4)
    return None if lat is None else _trim_to_target(lat, target)


def _image_circle_mask(smooth: np.ndarray) -> np.ndarray:
    """Pixels that are not the dark surround of a fisheye image circle (nor a dark border)."""
    import cv2

    dark = smooth < 0.08 * float(np.percentile(smooth[::4, ::4], 99))
    # keep only large dark regions touching the border (the area outside the image circle)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(dark.astype(np.uint8), connectivity=4)
    h, w = smooth.shape
    out = np.ones(smooth.shape, bool)
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        touches = x == 0 or y == 0 or x + bw == w or y + bh == h
        if touches and area > 0.002 * h * w:
            out[lab == k] = False
    return out


def _line_directions(edges: np.ndarray) -> np.ndarray:
    """From the four transition angles of a corner's ring, the two line angles (rad) in columns
    0 and 1 (the mean of the two roughly opposite transitions of each line)."""
    out = np.full_like(edges, np.nan)
    for k, e in enumerate(edges):
        e = np.sort(e)
        # transitions 0 and 2 belong to one line, 1 and 3 to the other
        a = _mean_angle(e[0], e[2] - np.pi)
        b = _mean_angle(e[1], e[3] - np.pi)
        out[k, :2] = [a, b]
        out[k, 2:] = [a + np.pi, b + np.pi]
    return out


def _mean_angle(a: float, b: float) -> float:
    return float(np.arctan2(np.sin(a) + np.sin(b), np.cos(a) + np.cos(b)))


def align_pair_labels(left: Detection, right: Detection, target: CheckerboardTarget) -> tuple[Detection, bool]:
    """Make a stereo pair's two detections label the board alike.

    For a board symmetric under a half turn the per-image rule (board +x to the right in the
    image) can choose different labellings in the two images when the board's rows are nearly
    vertical.  The cameras of a rig look roughly the same way, so the board's row direction
    (id 0 -> id cols-1) points roughly the same way in both images; where it points the opposite
    way the right detection is relabelled by the half turn.

    Returns
    -------
    (right_detection, flipped)

    Raises
    ------
    InputError
        If the detections have too few corners to tell the direction.
    """
    dl = _row_direction(left, target)
    dr = _row_direction(right, target)
    if dl is None or dr is None:
        raise InputError("align_pair_labels: a detection has no two corners on one board row")
    if float(dl @ dr) >= 0:
        return right, False
    r, c = np.divmod(right.ids, target.cols)
    new_ids = (target.rows - 1 - r) * target.cols + (target.cols - 1 - c)
    order = np.argsort(new_ids)
    info = dict(right.info)
    info["orientation"] = str(info.get("orientation", "")) + "+pair"
    flipped = Detection(right.points[order], new_ids[order], right.image_size,
                        quality=None if right.quality is None else right.quality[order], info=info)
    return flipped, True


def _row_direction(det: Detection, target: CheckerboardTarget) -> np.ndarray | None:
    r, c = np.divmod(det.ids, target.cols)
    vecs = []
    for row in np.unique(r):
        m = r == row
        if m.sum() >= 2:
            cs = c[m]
            p = det.points[m]
            i0, i1 = np.argmin(cs), np.argmax(cs)
            vecs.append((p[i1] - p[i0]) / (cs[i1] - cs[i0]))
    if not vecs:
        return None
    v = np.mean(vecs, 0)
    return v / max(np.linalg.norm(v), 1e-12)
