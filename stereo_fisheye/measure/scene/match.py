"""Matching along the rows of a rectified pair: sub-pixel NCC for points, sub-pixel refinement of a
dense disparity, image noise, and the disparity uncertainty these give.

Everything here works on a *rectified* pair (:class:`~stereo_fisheye.RectifiedRig`): the match of a
left pixel ``(u, v)`` lies on the same row of the right image at ``(u - d, v)``, ``d > 0`` the
disparity in pixels.  Images are float32 grey arrays with NaN outside each side's field.

Disparity uncertainty
---------------------
Matching a window whose pixels differ between the two images by independent errors of variance
``s^2`` (grey levels^2: the noise of both images and what the match leaves unexplained, the
window's variance times ``1 - NCC^2``, at least twice the image noise) determines ``d`` to first
order with variance ``s^2 / sum(g^2)``, ``g`` the image gradient along the row over the window (the
Gauss-Newton normal equation of the window's sum of squared differences).  That assumes what the
match leaves unexplained is white; it is not: the two views sample a texture at different phases
and stretch a slanted surface's texture differently, and the rectification resamples both, so the
residual is correlated over the window and the formula understates the error (on rendered rooms
with known depth, 95 % intervals from it alone cover about 30 % of the errors).

So the error is also *measured*, on the disparities themselves (:func:`disparity_scatter`): over a
window twice the match window, a plane is fitted to the matched disparities (a plane in the
rectified view is what a smooth surface gives locally) and the scatter about it is the matching
error of that neighbourhood, whatever its cause.  Each match's sigma is the larger of the two.  No
constant is fitted to truth; the tests check the coverage on rendered scenes of two texture scales
and two resolutions (binomial bounds).  Where a surface bends or ends inside the window the scatter
grows: the sigma is conservative there.
"""

from __future__ import annotations

import numpy as np

from ...imaging.sample import sample

SIGMA_FLOOR = 0.0  # px: an optional floor added in quadrature to each match's sigma (none by default)


def noise_sigma(img: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Standard deviation (grey levels) of white noise in an image, by Immerkaer's (1996) estimator:
    the mean absolute response to the Laplacian-difference kernel, which cancels smooth structure.
    ``mask``: pixels to use (their 3 x 3 neighbourhoods must be inside it); NaN pixels are skipped."""
    import cv2

    f = np.asarray(img, np.float64)
    k = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])
    ok = np.isfinite(f) if mask is None else (np.asarray(mask, bool) & np.isfinite(f))
    ok = cv2.erode(ok.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0).astype(bool)
    r = cv2.filter2D(np.nan_to_num(f), -1, k, borderType=cv2.BORDER_REPLICATE)
    if ok.sum() < 100:
        return float("nan")
    # the kernel's norm is 6; textured scenes leave some structure in the response, so the median
    # absolute response (0.6745 sigma for Gaussian noise) rather than Immerkaer's mean
    return float(np.median(np.abs(r[ok])) / (6.0 * 0.6745))


def _patches(img: np.ndarray, cu: np.ndarray, cv: np.ndarray, half: int) -> np.ndarray:
    """(n, k, 2h+1, 2h+1) bicubic patches of ``img`` centred at (cu, cv) (n, k); NaN off the image
    or where the image is NaN."""
    o = np.arange(-half, half + 1, dtype=np.float64)
    qu = cu[..., None, None] + o[None, :]
    qv = cv[..., None, None] + o[:, None]
    qu, qv = np.broadcast_arrays(qu, qv)
    return sample(img, np.stack([qu, qv], -1), "bicubic", margin=0.0)


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """NCC of patches a (n, 1, p, p) with b (n, k, p, p): (n, k); NaN where either has a NaN or no
    contrast."""
    a = a - np.mean(a, axis=(-2, -1), keepdims=True)
    b = b - np.mean(b, axis=(-2, -1), keepdims=True)
    num = np.sum(a * b, axis=(-2, -1))
    den = np.sqrt(np.sum(a * a, axis=(-2, -1)) * np.sum(b * b, axis=(-2, -1)))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def _curve(fixed: np.ndarray, other: np.ndarray, u: np.ndarray, v: np.ndarray, shifts: np.ndarray,
           half: int, sign: float) -> np.ndarray:
    """NCC (n, k) of the patch of ``fixed`` at (u, v) against ``other`` at (u + sign * shifts, v)."""
    a = _patches(fixed, u[:, None], v[:, None], half)
    b = _patches(other, u[:, None] + sign * shifts, np.broadcast_to(v[:, None], shifts.shape), half)
    return _ncc(a, b)


def _peaks(c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best index, best value and the best *other* local maximum (at least 3 steps away) of each row
    of ``c`` (n, k); NaN entries are never peaks."""
    cc = np.where(np.isfinite(c), c, -np.inf)
    best = np.argmax(cc, axis=1)
    r = np.arange(len(c))
    bval = cc[r, best]
    left = np.concatenate([np.full((len(c), 1), -np.inf), cc[:, :-1]], 1)
    right = np.concatenate([cc[:, 1:], np.full((len(c), 1), -np.inf)], 1)
    local = (cc >= left) & (cc >= right) & np.isfinite(cc)
    far = np.abs(np.arange(c.shape[1])[None, :] - best[:, None]) >= 3
    second = np.max(np.where(local & far, cc, -np.inf), axis=1)
    return best, bval, second


def match_points(left: np.ndarray, right: np.ndarray, q: np.ndarray, d_max: float, *, half: int = 7,
                 min_score: float = 0.8, margin: float = 0.1, noise: float = 1.0,
                 sigma_floor: float = SIGMA_FLOOR) -> dict:
    """Search each rectified left pixel ``q`` (n, 2) along its row of the right image.

    NCC of a ``(2 half + 1)^2`` window at every whole disparity in ``[0, d_max]``, the best peak
    refined on a 0.05 px grid and a parabola through the three best, and checked three ways:

    * ``score >= min_score`` (else ``no_match``);
    * no other local maximum of the curve within ``margin`` of the best (else ``ambiguous``: a
      repeated pattern, or two surfaces);
    * the right window, searched back along the left row, finds the left pixel again within 1 px
      (else ``ambiguous``).

    Returns a dict of (n,) arrays: ``disparity`` (px, NaN unless ok), ``score``, ``second`` (the best
    other peak), ``status`` (str), ``sigma`` (px: the disparity's standard deviation, module
    docstring: the larger of the noise formula's and the measured scatter about the point),
    ``scatter`` (px, NaN where not measured).
    """
    n = len(q)
    u, v = q[:, 0].astype(np.float64), q[:, 1].astype(np.float64)
    status = np.full(n, "ok", dtype=object)
    disp = np.full(n, np.nan)
    score = np.full(n, np.nan)
    second = np.full(n, np.nan)
    sigma = np.full(n, np.nan)
    a = _patches(left, u[:, None], v[:, None], half)[:, 0]
    inside = np.all(np.isfinite(a), axis=(1, 2)) & np.isfinite(u) & np.isfinite(v)
    status[~inside] = "out_of_view"
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return {"disparity": disp, "score": score, "second": second, "status": status, "sigma": sigma}
    shifts = np.arange(0, int(np.ceil(d_max)) + 1, dtype=np.float64)
    scatter = np.full(n, np.nan)
    for s0 in range(0, idx.size, 64):
        ii = idx[s0:s0 + 64]
        c = _curve(left, right, u[ii], v[ii], np.broadcast_to(shifts, (ii.size, shifts.size)), half, -1.0)
        best, bval, sec = _peaks(c)
        none = ~np.isfinite(bval)
        # sub-pixel: NCC on a fine grid around the whole-pixel peak, then a parabola through its top
        fine = np.arange(-1.0, 1.0 + 1e-9, 0.05)
        dd = shifts[best][:, None] + fine[None, :]
        cf = _curve(left, right, u[ii], v[ii], dd, half, -1.0)
        cfz = np.where(np.isfinite(cf), cf, -np.inf)
        j = np.clip(np.argmax(cfz, axis=1), 1, len(fine) - 2)
        r = np.arange(ii.size)
        y0, y1, y2 = cfz[r, j - 1], cfz[r, j], cfz[r, j + 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            den = y0 - 2 * y1 + y2
            off = np.where(np.isfinite(den) & (den < 0), 0.5 * (y0 - y2) / den, 0.0)
        d = dd[r, j] + np.clip(off, -1, 1) * 0.05
        sc = np.maximum(y1, bval)
        # back along the left row from the right match
        back = _curve(right, left, u[ii] - d, v[ii], np.broadcast_to(shifts, (ii.size, shifts.size)), half, 1.0)
        bb, _, _ = _peaks(back)
        st = np.full(ii.size, "ok", dtype=object)
        st[(sec >= sc - margin) | (np.abs(shifts[bb] - d) > 1.0)] = "ambiguous"
        st[none | ~(sc >= min_score)] = "no_match"
        # the disparity's sigma from the left window's gradient along the row
        g = 0.5 * (_patches(left, (u[ii] + 1)[:, None], v[ii][:, None], half)[:, 0]
                   - _patches(left, (u[ii] - 1)[:, None], v[ii][:, None], half)[:, 0])
        sg = np.nansum(g * g, axis=(1, 2))
        # what the match leaves unexplained: noise of both images and the change of appearance
        var_l = np.nanvar(a[ii], axis=(1, 2))
        var_res = np.maximum(var_l * (1.0 - np.clip(sc, -1, 1) ** 2), 2.0 * noise**2)
        with np.errstate(divide="ignore", invalid="ignore"):
            sig = np.sqrt(var_res / sg)
        st[(st == "ok") & ~np.isfinite(sig)] = "no_match"
        # the matching error measured about the point: the scatter of its neighbours' disparities
        good = st == "ok"
        if good.any():
            scatter[ii[good]] = _point_scatter(left, right, u[ii][good], v[ii][good], d[good], half, min_score)
        disp[ii] = np.where(st == "ok", d, np.nan)
        score[ii] = np.where(np.isfinite(sc), sc, np.nan)
        second[ii] = np.where(np.isfinite(sec), sec, np.nan)
        status[ii] = st
        sigma[ii] = np.where(st == "ok", sig, np.nan)
    sigma, _ = combine_sigma(sigma, scatter, np.isfinite(scatter) & np.isfinite(sigma))
    sigma = np.sqrt(sigma**2 + sigma_floor**2)
    return {"disparity": disp, "score": score, "second": second, "status": status, "sigma": sigma,
            "scatter": scatter}


# neighbours of a point whose disparities measure its matching error: a 5 x 5 grid spanning twice
# the match window (as the dense map's scatter window)
_GRID = 5


def _point_scatter(left, right, u, v, d, half: int, min_score: float) -> np.ndarray:
    """The matching error (px) about each matched point: its neighbours on a 5 x 5 grid spanning
    twice the match window are matched by Gauss-Newton from the point's disparity, and the rms
    scatter of the grid's disparities about their least-squares plane (``n - 3`` degrees of
    freedom) is returned; NaN where fewer than half the grid could be matched."""
    n = len(u)
    step = 4 * half / (_GRID - 1)  # the grid spans 4 half + 1 = 2 (2 half + 1) - 1 pixels, as the dense window
    g = (np.arange(_GRID) - (_GRID - 1) / 2) * step
    gx, gy = (a.ravel() for a in np.meshgrid(g, g))
    cu, cv = u[:, None] + gx[None], v[:, None] + gy[None]  # (n, 25)
    a = _patches(left, cu, cv, half)  # (n, 25, p, p)
    az = a - np.mean(a, axis=(-2, -1), keepdims=True)
    dd = np.repeat(d[:, None], gx.size, 1)
    for _ in range(4):
        b = _patches(right, cu - dd, cv, half)
        gb = 0.5 * (_patches(right, cu - dd + 1, cv, half) - _patches(right, cu - dd - 1, cv, half))
        e = az - (b - np.mean(b, axis=(-2, -1), keepdims=True))
        gz = gb - np.mean(gb, axis=(-2, -1), keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            dd = dd + np.clip(-np.sum(gz * e, axis=(-2, -1)) / np.sum(gz * gz, axis=(-2, -1)), -1, 1)
    b = _patches(right, cu - dd, cv, half)
    ok = np.isfinite(dd) & (np.abs(dd - d[:, None]) < 2 * half) & (_ncc(a.reshape(-1, 1, *a.shape[2:]),
                                                                    b.reshape(-1, 1, *b.shape[2:]))[:, 0].reshape(n, -1) >= min_score)
    # every point's plane at once: the normal equations of the grid points that matched
    A = np.stack([np.ones_like(gx), gx, gy], 1)  # (25, 3)
    wt = ok.astype(np.float64)
    y = np.where(ok, dd, 0.0)
    enough = ok.sum(1) >= (gx.size + 1) // 2  # (at least 13 of the grid: never collinear)
    out = np.full(n, np.nan)
    if enough.any():
        AtA = np.einsum("nk,ki,kj->nij", wt[enough], A, A)
        beta = np.linalg.solve(AtA, ((wt[enough] * y[enough]) @ A)[..., None])[..., 0]
        r = (y[enough] - beta @ A.T) * wt[enough]
        out[enough] = np.sqrt(np.sum(r * r, 1) / (wt[enough].sum(1) - 3))
    return out


def combine_sigma(formula: np.ndarray, scatter: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, float]:
    """Each match's sigma (module docstring): the larger of the noise formula's and the measured
    scatter where the scatter was measured; elsewhere the formula's times the median ratio of the
    two over the matches where both are known (at least 1).  Returns ``(sigma, ratio)``."""
    ratio = float(np.median(scatter[measured] / formula[measured])) if measured.any() else 1.0
    if not np.isfinite(ratio) or ratio < 1:
        ratio = 1.0
    return np.where(measured, np.maximum(formula, scatter), formula * ratio), ratio


def refine_disparity(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, valid: np.ndarray, *,
                     half: int = 3, iterations: int = 3, noise: float = 1.0,
                     sigma_floor: float = SIGMA_FLOOR, min_score: float = 0.8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel refinement of a dense disparity (H, W) by Gauss-Newton on each pixel's window.

    Each step warps the right image by the current disparity (bicubic), takes the zero-mean
    difference to the left window and solves the window's 1-D normal equation for the disparity
    update (at most 1 px a step).  Returns ``(disparity, sigma (px), valid)``: pixels whose update
    ran away (moved more than 1 px in all), whose window has no gradient or whose refined windows
    correlate below ``min_score`` (NCC) become invalid.
    """
    import cv2

    h, w = left.shape
    L = np.nan_to_num(left).astype(np.float32)
    Rr = np.nan_to_num(right).astype(np.float32)
    gx = cv2.Sobel(Rr, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)  # central difference along the row
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    d0 = np.where(valid, disparity, 0.0).astype(np.float32)
    d = d0.copy()
    k = (2 * half + 1, 2 * half + 1)

    def box(x):
        return cv2.boxFilter(x, -1, k, normalize=True, borderType=cv2.BORDER_REFLECT)

    mL = box(L)
    for _ in range(iterations):
        mx = uu - d
        Rw = cv2.remap(Rr, mx, vv, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        Gw = cv2.remap(gx, mx, vv, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        e = (L - mL) - (Rw - box(Rw))
        gz = Gw - box(Gw)
        num = box(gz * e)
        den = box(gz * gz)
        with np.errstate(invalid="ignore", divide="ignore"):
            step = np.where(den > 0, -num / den, 0.0)
        d = d + np.clip(step, -1.0, 1.0).astype(np.float32)
    npx = float(k[0] * k[1])
    with np.errstate(invalid="ignore", divide="ignore"):
        var_res = np.maximum(box(e * e) * npx / (npx - 1), 2.0 * noise**2)  # what the last step left
        sig = np.sqrt(var_res / (den * npx) + sigma_floor**2)
        Rw = cv2.remap(Rr, uu - d, vv, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        Rz = Rw - box(Rw)
        Lz = L - mL
        ncc = box(Lz * Rz) / np.sqrt(box(Lz * Lz) * box(Rz * Rz))
    ok = valid & np.isfinite(sig) & (den > 0) & (np.abs(d - d0) <= 1.0) & (ncc >= min_score)
    return np.where(ok, d, np.nan), np.where(ok, sig, np.nan), ok


def disparity_scatter(disparity: np.ndarray, valid: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The local matching error of a disparity map (module docstring): at every pixel, the rms
    scatter (px) of the valid disparities of the ``size x size`` window about their least-squares
    plane (``n - 3`` degrees of freedom).  Returns ``(scatter (H, W), measured (H, W) bool)``;
    ``measured`` is False where fewer than half the window's pixels are valid."""
    import cv2

    h, w = disparity.shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    m = np.asarray(valid, bool) & np.isfinite(disparity)
    wt = m.astype(np.float64)
    d = np.where(m, disparity, 0.0).astype(np.float64)

    def bsum(a):
        return cv2.boxFilter(a, cv2.CV_64F, (size, size), normalize=False, borderType=cv2.BORDER_CONSTANT)

    # window moments, taken about each window's centre (x = u - u0, y = v - v0)
    n, su, sv = bsum(wt), bsum(wt * uu), bsum(wt * vv)
    suu, suv, svv = bsum(wt * uu * uu), bsum(wt * uu * vv), bsum(wt * vv * vv)
    sd, sdu, sdv, sdd = bsum(d), bsum(d * uu), bsum(d * vv), bsum(d * d)
    x1, y1 = su - uu * n, sv - vv * n
    xx = suu - 2 * uu * su + uu * uu * n
    yy = svv - 2 * vv * sv + vv * vv * n
    xy = suv - uu * sv - vv * su + uu * vv * n
    dx, dy = sdu - uu * sd, sdv - vv * sd
    measured = m & (n >= 0.5 * size * size)
    A = np.stack([np.stack([n, x1, y1], -1), np.stack([x1, xx, xy], -1), np.stack([y1, xy, yy], -1)], -2)[measured]
    b = np.stack([sd, dx, dy], -1)[measured]
    beta = np.linalg.solve(A, b[..., None])[..., 0]
    rss = sdd[measured] - np.sum(beta * b, -1)
    out = np.full((h, w), np.nan)
    out[measured] = np.sqrt(np.maximum(rss, 0.0) / (n[measured] - 3))
    return out, measured
