"""The saddle-fit iterations of :func:`refine._refine` as one compiled loop (numba), for windows laid
out by a quadratic map (the board frame; the image frame is its identity case).

The numpy loop in ``refine`` is the reference and the fallback: it runs where numba is not
installed, where ``STEREO_FISHEYE_JIT=0`` is set, and for the camera-patch windows (they project
through a lens model).  numba is imported, and the loop compiled (or loaded from numba's cache,
~0.3 s), on first use.

This loop does the same arithmetic per corner: bicubic samples as ``cv2.remap`` takes them (Keys'
kernel, a = -0.75, float weights, border replicated), the same order statistics, the squash in
float32 (tanh through exp) and the quadratic fit in float64, so the two agree to float rounding
(tests compare them).  What it saves is numpy's per-call cost on small arrays, and the samples of
windows that have converged.
"""

from __future__ import annotations

import os

import numpy as np

_ENABLED: bool | None = None  # numba found and not disabled (None: not looked for yet)
_COMPILED = False


def available() -> bool:
    """Whether the compiled loop can run here: numba installed and ``STEREO_FISHEYE_JIT`` not 0
    (looked up without importing numba: only the first refinement pays that)."""
    global _ENABLED
    if _ENABLED is None:
        import importlib.util

        off = os.environ.get("STEREO_FISHEYE_JIT", "1").strip().lower() in ("0", "false", "no", "off")
        _ENABLED = not off and importlib.util.find_spec("numba") is not None
    return _ENABLED


def _bicubic(img, x, y):  # one sample of a float32 image, as cv2.remap INTER_CUBIC (replicated border)
    H, W = img.shape
    A = np.float32(-0.75)
    one = np.float32(1.0)
    ix = int(np.floor(x))
    iy = int(np.floor(y))
    fx = np.float32(x - ix)
    fy = np.float32(y - iy)
    x1, gx = fx + one, one - fx
    wx0 = ((A * x1 - np.float32(5) * A) * x1 + np.float32(8) * A) * x1 - np.float32(4) * A
    wx1 = ((A + np.float32(2)) * fx - (A + np.float32(3))) * fx * fx + one
    wx2 = ((A + np.float32(2)) * gx - (A + np.float32(3))) * gx * gx + one
    wx3 = one - wx0 - wx1 - wx2
    y1, gy = fy + one, one - fy
    wy0 = ((A * y1 - np.float32(5) * A) * y1 + np.float32(8) * A) * y1 - np.float32(4) * A
    wy1 = ((A + np.float32(2)) * fy - (A + np.float32(3))) * fy * fy + one
    wy2 = ((A + np.float32(2)) * gy - (A + np.float32(3))) * gy * gy + one
    wy3 = one - wy0 - wy1 - wy2
    if ix >= 1 and iy >= 1 and ix + 2 < W and iy + 2 < H:  # the 4 x 4 block inside the image
        return (wy0 * (img[iy - 1, ix - 1] * wx0 + img[iy - 1, ix] * wx1 + img[iy - 1, ix + 1] * wx2
                       + img[iy - 1, ix + 2] * wx3)
                + wy1 * (img[iy, ix - 1] * wx0 + img[iy, ix] * wx1 + img[iy, ix + 1] * wx2 + img[iy, ix + 2] * wx3)
                + wy2 * (img[iy + 1, ix - 1] * wx0 + img[iy + 1, ix] * wx1 + img[iy + 1, ix + 1] * wx2
                         + img[iy + 1, ix + 2] * wx3)
                + wy3 * (img[iy + 2, ix - 1] * wx0 + img[iy + 2, ix] * wx1 + img[iy + 2, ix + 1] * wx2
                         + img[iy + 2, ix + 2] * wx3))
    c0 = min(max(ix - 1, 0), W - 1)
    c1 = min(max(ix, 0), W - 1)
    c2 = min(max(ix + 1, 0), W - 1)
    c3 = min(max(ix + 2, 0), W - 1)
    s = np.float32(0.0)
    for i in range(4):
        r = min(max(iy - 1 + i, 0), H - 1)
        wy = wy0 if i == 0 else (wy1 if i == 1 else (wy2 if i == 2 else wy3))
        s += wy * (img[r, c0] * wx0 + img[r, c1] * wx1 + img[r, c2] * wx2 + img[r, c3] * wx3)
    return s


def _select(a, lo, hi, k):  # a[k] after partial sorting a[lo:hi + 1] in place (quickselect)
    while hi > lo:
        mid = (lo + hi) // 2
        # median of three as the pivot
        if a[mid] < a[lo]:
            a[mid], a[lo] = a[lo], a[mid]
        if a[hi] < a[lo]:
            a[hi], a[lo] = a[lo], a[hi]
        if a[hi] < a[mid]:
            a[hi], a[mid] = a[mid], a[hi]
        pivot = a[mid]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return a[k]
    return a[k]


def _iterate(img, origin, coef, L, c, scale, off, P, R0, iters, tol, squash, k0, k1, k2, fail, done, det):
    """Run the saddle iterations of every window in place on ``c`` (n, 2) patch coordinates;
    ``fail``, ``done`` (n,) bool and ``det`` (n,) as the numpy loop leaves them."""
    H, W = img.shape
    m = off.shape[0]
    vals = np.empty(m, np.float32)
    work = np.empty(m, np.float32)
    sq = np.empty(m, np.float32)
    fit = np.empty(6)
    for n in range(c.shape[0]):
        for _ in range(iters):
            if done[n] or fail[n]:
                break
            sa = scale[n]
            inv_l = 1.0 / L[n]
            bad = False
            for j in range(m):
                s_ = (c[n, 0] + off[j, 0] * sa) * inv_l
                t_ = (c[n, 1] + off[j, 1] * sa) * inv_l
                qx = (coef[n, 0, 0] + s_ * coef[n, 1, 0] + t_ * coef[n, 2, 0] + s_ * s_ * coef[n, 3, 0]
                      + s_ * t_ * coef[n, 4, 0] + t_ * t_ * coef[n, 5, 0] + origin[n, 0])
                qy = (coef[n, 0, 1] + s_ * coef[n, 1, 1] + t_ * coef[n, 2, 1] + s_ * s_ * coef[n, 3, 1]
                      + s_ * t_ * coef[n, 4, 1] + t_ * t_ * coef[n, 5, 1] + origin[n, 1])
                # positions are float32 for the sampler (cv2.remap's maps are), as in the numpy loop
                qx32 = np.float32(qx)
                qy32 = np.float32(qy)
                if not (qx >= 1.0 and qx <= W - 2.0 and qy >= 1.0 and qy <= H - 2.0):
                    bad = True
                    vals[j] = np.float32(0.0)
                else:
                    vals[j] = _bicubic(img, qx32, qy32)
            for j in range(m):
                work[j] = vals[j]
            p0 = _select(work, 0, m - 1, k0)  # each selection leaves the larger values above it
            p1 = _select(work, k0 + 1, m - 1, k1)
            p2 = _select(work, k1 + 1, m - 1, k2)
            sc = np.float32(squash) * (p2 - p0)
            if sc < np.float32(1e-6):
                sc = np.float32(1e-6)
            for j in range(m):  # tanh from expf: libm's tanh is four times slower here
                sq[j] = np.float32(1.0) - np.float32(2.0) / (np.exp(np.float32(2.0) * (vals[j] - p1) / sc)
                                                          + np.float32(1.0))
            for r in range(6):
                acc = 0.0
                for j in range(m):
                    acc += float(sq[j]) * P[r, j]
                fit[r] = acc
            a_, b_, c_, d_, e_ = fit[0], fit[1], fit[2], fit[3], fit[4]
            dt = 4.0 * a_ * c_ - b_ * b_
            sx = (-2.0 * c_ * d_ + b_ * e_) / dt if dt != 0.0 else np.inf
            sy = (-2.0 * a_ * e_ + b_ * d_) / dt if dt != 0.0 else np.inf
            sn = np.hypot(sx, sy)
            det[n] = dt / sa**4
            if bad or not (dt < 0.0) or not np.isfinite(sn):
                fail[n] = True
                break
            if sn > R0:
                f = R0 / sn * 0.5
                sx *= f
                sy *= f
            c[n, 0] += sx * sa
            c[n, 1] += sy * sa
            if sn * sa < tol:
                done[n] = True


def _compile() -> None:
    """Compile the three functions in place (from numba's on-disk cache after the first time): the
    loop finds the other two as module globals when it is compiled."""
    global _bicubic, _select, _iterate, _COMPILED
    import numba

    fast = {"reassoc", "contract", "arcp"}  # reordering and fused multiply-adds; NaN and inf kept
    _bicubic = numba.njit(cache=True, nogil=True, fastmath=fast)(_bicubic)
    _select = numba.njit(cache=True, nogil=True)(_select)
    _iterate = numba.njit(cache=True, nogil=True, fastmath=fast)(_iterate)
    _COMPILED = True


def iterate(img, origin, coef, L, c, scale, off, P, R0, iters, tol, squash, kth, fail, done, det) -> None:
    """The compiled loop (see the module docstring); arrays are converted to the types it takes."""
    if not available():
        raise RuntimeError("the compiled saddle loop needs numba (pip install numba), or STEREO_FISHEYE_JIT is 0")
    if not _COMPILED:
        _compile()
    _iterate(np.ascontiguousarray(img, np.float32), np.ascontiguousarray(origin, np.float64),
             np.ascontiguousarray(coef, np.float64), np.ascontiguousarray(L, np.float64), c,
             np.ascontiguousarray(scale, np.float64), np.ascontiguousarray(off, np.float64),
             np.ascontiguousarray(P, np.float64), float(R0), int(iters), float(tol), float(squash),
             int(kth[0]), int(kth[1]), int(kth[2]), fail, done, det)
