"""Sub-pixel checkerboard corners: a saddle fit in image, camera (through the lens model) or lattice
coordinates, and the completion of a lattice by prediction and refinement."""

from __future__ import annotations

import functools

import numpy as np

from ...imaging.sample import sample
from . import saddle_jit
from .lattice import _index_grid, _Lattice, _local_spacing, _ring_test


@functools.lru_cache(maxsize=32)
def _window(radius: int) -> tuple[np.ndarray, np.ndarray]:
    r = np.arange(-radius, radius + 1, dtype=np.float64)
    dx, dy = np.meshgrid(r, r)
    off = np.stack([dx.ravel(), dy.ravel()], -1)
    m = (off**2).sum(1) <= (radius + 0.5) ** 2
    off = off[m]
    sw = 0.6 * radius
    wgt = np.exp(-(off**2).sum(1) / (2 * sw * sw))
    off.flags.writeable = wgt.flags.writeable = False  # shared by every call (cached)
    return off, wgt


@functools.lru_cache(maxsize=32)
def _window_solver(radius: int) -> np.ndarray:
    """The weighted least-squares solver (6, M) of a quadratic surface on ``_window(radius)``:
    coefficients ``a, b, c, d, e, g`` of ``a x^2 + b x y + c y^2 + d x + e y + g`` = P @ samples."""
    off, wgt = _window(radius)
    x, y = off[:, 0], off[:, 1]
    A = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], 1)
    Aw = A * wgt[:, None]
    P = np.linalg.solve(A.T @ Aw, Aw.T)
    P.flags.writeable = False
    return P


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


_D = np.arange(-2, 3)
_DA, _DB = (x.ravel() for x in np.meshgrid(_D, _D, indexing="ij"))
_LATTICE_A = np.stack([np.ones(25), _DA, _DB, _DA * _DA, _DA * _DB, _DB * _DB], 1).astype(float)
_LATTICE_W = np.sqrt(np.exp(-(_DA * _DA + _DB * _DB) / 2.0))
_PINV: dict[bytes, np.ndarray | None] = {}


def _lattice_pinv(mask: np.ndarray) -> np.ndarray | None:
    """The weighted pseudo-inverse (6, m) of the quadratic lattice map for the neighbours ``mask``
    (25,) of a 5 x 5 neighbourhood, or None when they do not determine it; kept per pattern (a
    board shows the same few patterns in every image)."""
    key = mask.tobytes()
    if key not in _PINV:
        pinv = None
        if mask.sum() >= 6:
            A = _LATTICE_A[mask] * _LATTICE_W[mask, None]
            if np.linalg.matrix_rank(A, tol=1e-6) == 6:
                pinv = np.linalg.pinv(A)
        if len(_PINV) < 4096:
            _PINV[key] = pinv
        return pinv
    return _PINV[key]


class _LatticeMap:
    """Windows sampled in board coordinates: a quadratic map from lattice offsets to pixels, fitted
    to the neighbouring corners (up to two steps away), straightens the board's curved edges
    without a lens model."""

    def __init__(self, lat: "_Lattice"):
        # neighbours within two lattice steps, as a (n, 25) index table (-1: absent)
        grid, lo = _index_grid(lat, pad=2)
        nb = grid[(lat.ij[:, 0:1] - lo[0] + _DA), (lat.ij[:, 1:2] - lo[1] + _DB)]
        # points sharing a neighbourhood pattern share one weighted pseudo-inverse, laid out on all
        # 25 offsets (zero where a neighbour is absent) so that one product serves every point
        present = nb >= 0
        _, first, inverse = np.unique(present @ (1 << np.arange(25)), return_index=True, return_inverse=True)
        pinvs = [_lattice_pinv(present[f]) for f in first]
        solvable = np.array([p is not None for p in pinvs])
        full = np.zeros((len(pinvs), 6, 25))
        for g, (f, pinv) in enumerate(zip(first, pinvs)):
            if pinv is not None:
                full[g][:, present[f]] = pinv
        inverse = inverse.ravel()
        tgt = np.where(present[..., None], lat.pts[np.maximum(nb, 0)] - lat.pts[:, None, :], 0.0)
        self.coef = np.einsum("ncm,nmd->ncd", full[inverse], tgt * _LATTICE_W[None, :, None])
        self.good = solvable[inverse]
        self.coef[~self.good] = np.nan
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
# a saddle fit has converged when its step is below this (px; far below the noise of a corner)
TOL_PX = 1e-3


def _refine(smooth: np.ndarray, pts: np.ndarray, spacing: np.ndarray, mapper=None, iters: int = 12,
            radius: np.ndarray | None = None, tol: float = TOL_PX,
            jit: bool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Saddle-point refinement of ``pts`` (N, 2) on windows laid out by ``mapper`` (default: the
    image itself).  Returns ``(points, ok, strength)``; points that fail keep their input value.

    ``jit``: run the iterations in the compiled loop of :mod:`.saddle_jit` (default: where numba
    is installed; image- and board-frame windows only) or in numpy (False)."""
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
    sel = np.nonzero(mapper.good)[0]
    if sel.size == 0:
        return out, ok, strength
    # one window for all: the largest radius's, scaled to each point's radius (a window is a
    # Gaussian-weighted disc of the continuous image, so its samples need not fall on pixels)
    rad = np.asarray(radius, np.float64)[sel]
    R0 = int(rad.max())
    off, _ = _window(R0)
    P = _window_solver(R0)
    scale = rad / R0
    m = len(off)
    kth = (m // 10, m // 2, (9 * m) // 10)
    c = mapper.start(sel)
    done = np.zeros(sel.size, bool)
    fail = np.zeros(sel.size, bool)
    det = np.zeros(sel.size)
    quadratic = isinstance(mapper, (_ImageMap, _LatticeMap))
    if jit is None:
        jit = quadratic and saddle_jit.available()
    elif jit and not (quadratic and saddle_jit.available()):
        raise RuntimeError("the compiled saddle loop needs numba and an image- or board-frame mapper")
    if jit:
        if isinstance(mapper, _LatticeMap):
            origin, coef, L = mapper.pts[sel], mapper.coef[sel], mapper.L[sel]
        else:  # the image frame: the identity quadratic map
            origin, L = np.zeros((sel.size, 2)), np.ones(sel.size)
            coef = np.zeros((sel.size, 6, 2))
            coef[:, 1, 0] = coef[:, 2, 1] = 1.0
        saddle_jit.iterate(smooth, origin, coef, L, c, scale, off, P, R0, iters, tol, SQUASH, kth, fail, done, det)
    for _ in range(0 if jit else iters):  # the numpy loop (the compiled one has run them all)
        act = np.nonzero(~(done | fail))[0]  # only windows still moving are sampled again
        if act.size == 0:
            break
        sa = scale[act][:, None, None]
        q = mapper.to_image(sel[act], c[act][:, None, :] + off[None] * sa)
        val = sample(smooth, q, margin=1).astype(np.float32)  # float32 halves the cost of what follows
        finite = np.isfinite(val)
        bad = ~np.all(finite, 1)
        vv = np.where(finite, val, np.float32(0))
        part = np.partition(vv, kth, axis=1)
        mid = part[:, kth[1]:kth[1] + 1]
        sc = np.float32(SQUASH) * (part[:, kth[2]:kth[2] + 1] - part[:, kth[0]:kth[0] + 1])
        sq = np.tanh((vv - mid) / np.maximum(sc, np.float32(1e-6)))
        sq[~finite] = 0.0
        coef = sq @ P.T  # (n, 6): a, b, c, d, e, g in window units (pixels / scale)
        a_, b_, c_, d_, e_ = coef[:, 0], coef[:, 1], coef[:, 2], coef[:, 3], coef[:, 4]
        dt = 4 * a_ * c_ - b_ * b_
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = (-2 * c_ * d_ + b_ * e_) / dt
            sy = (-2 * a_ * e_ + b_ * d_) / dt
        step = np.stack([sx, sy], 1)
        sn = np.hypot(sx, sy)
        det[act] = dt / scale[act] ** 4  # in pixel units
        f_new = bad | ~(dt < 0) | ~np.isfinite(sn)
        fail[act] |= f_new
        # a step beyond the window is not trusted: move half a window that way
        big = sn > R0
        step[big] *= (R0 / sn[big])[:, None] * 0.5
        step[f_new] = 0
        c[act] += step * scale[act][:, None]
        done[act] |= sn * scale[act] < tol
    final = mapper.to_image(sel, c[:, None, :])[:, 0, :]
    moved = np.linalg.norm(final - pts[sel], axis=1)
    good_sel = ~fail & np.all(np.isfinite(final), 1) & (moved < np.maximum(2.0, 0.8 * rad))
    out[sel[good_sel]] = final[good_sel]
    ok[sel] = good_sel
    strength[sel] = np.where(good_sel, np.sqrt(np.abs(det)), 0.0)
    return out, ok, strength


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


SUBPIX_ITERS, SUBPIX_EPS = 20, 0.01  # the first pass (cv2.cornerSubPix): iterations, step (px)
REFIT_PX = 1.5  # a board-frame fit that moves a corner this far (px) from its first pass is done again


def _refine_corners(smooth: np.ndarray, lat: "_Lattice", camera=None):
    """Two-pass refinement: the corners placed to a few hundredths of a pixel in the image frame
    (``cv2.cornerSubPix``: only the lattice map's neighbours depend on it), then a saddle fit in the
    board frame (:class:`_LatticeMap`); corners the lattice map cannot serve (too few neighbours)
    use the camera's undistorted patch when a camera is given, else our image-frame saddle fit."""
    import cv2

    spacing = _local_spacing(lat)
    sp = np.nan_to_num(spacing, nan=10.0)
    win = int(np.clip(np.round(0.28 * sp.min()), 2, 7))
    first = cv2.cornerSubPix(smooth, lat.pts.astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, SUBPIX_ITERS, SUBPIX_EPS)).reshape(-1, 2)
    first = first.astype(np.float64)
    strayed = ~np.all(np.isfinite(first), 1) | (np.hypot(*(first - lat.pts).T) > 0.3 * sp)
    first[strayed] = lat.pts[strayed]
    r2 = np.clip(np.round(0.38 * sp), 2, 9).astype(int)
    lm = _LatticeMap(_Lattice(lat.ij, first, lat.method, lat.edges))
    pts, ok2, s2 = _refine(smooth, first, spacing, lm, radius=r2)
    fitted = ok2 & lm.good
    if np.any(fitted & (np.hypot(*(pts - first).T) > REFIT_PX)):
        # a first pass that was off (a start the image-frame pass could not reach) bent the map of
        # its neighbourhood: map and fit again from the fitted corners
        first = np.where(fitted[:, None], pts, first)
        lm = _LatticeMap(_Lattice(lat.ij, first, lat.method, lat.edges))
        pts, ok2, s2 = _refine(smooth, first, spacing, lm, radius=r2)
    use = ok2 & lm.good
    ok = use.copy()
    strength = np.where(use, s2, 0.0)
    how = {"board-frame": int(use.sum())}
    rest = np.nonzero(~use)[0]
    if camera is not None and rest.size:
        cm = _CameraMap(camera, first[rest])
        p3, ok3, s3 = _refine(smooth, first[rest], spacing[rest], cm, radius=r2[rest])
        use3 = ok3 & cm.good
        pts[rest[use3]], strength[rest[use3]], ok[rest[use3]] = p3[use3], s3[use3], True
        how["camera-patch"] = int(use3.sum())
        rest = rest[~use3]
    if rest.size:  # the image-frame saddle fit
        r1 = np.clip(np.round(0.28 * sp[rest]), 2, 7).astype(int)
        p1, ok1, s1 = _refine(smooth, lat.pts[rest], spacing[rest], radius=r1)
        pts[rest[ok1]], strength[rest[ok1]], ok[rest[ok1]] = p1[ok1], s1[ok1], True
        how["image-frame"] = int(ok1.sum())
    pts = np.where(ok[:, None], pts, lat.pts)
    return pts, ok, strength, "saddle fit: " + ", ".join(f"{k} {v}" for k, v in how.items() if v)
