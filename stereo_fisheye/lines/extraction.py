"""Line extraction for the target-free correction (Yang et al. 2012, §3.2: dark curves of the image):
ridge points, chains, joins across gaps and sub-pixel placement across each curve."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.cluster.hierarchy import DisjointSet
from scipy.sparse.csgraph import connected_components

from ..errors import InputError
from ..imaging.read import to_grey
from ..imaging.sample import sample
from .model import GREY_THRESHOLD


def _grey_float(image) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype == object or not (np.issubdtype(img.dtype, np.number) or img.dtype == bool):
        raise InputError(f"image: expected a numeric array, got dtype {img.dtype}")
    if img.ndim == 3 and img.shape[2] in (1, 3, 4):
        img = to_grey(img)
    if img.ndim != 2:
        raise InputError(f"image: expected (H, W), (H, W, 3) or (H, W, 4), got shape {np.asarray(image).shape}")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise InputError(f"image: {img.shape[1]}x{img.shape[0]} is too small to hold lines")
    g = img.astype(np.float64)
    if not np.all(np.isfinite(g)):
        raise InputError("image: contains NaN or infinite values")
    if np.asarray(image).dtype == np.uint16:
        g = g / 257.0  # thresholds are on the 8-bit scale
    return g


def _structure_tensor(g: np.ndarray, sigma: float = 1.0, rho: float = 2.0):
    """Line direction (unit, along the line) and coherence in [0, 1] of every pixel."""
    from scipy import ndimage as ndi

    s = ndi.gaussian_filter(g, sigma, mode="nearest")
    gx = ndi.sobel(s, axis=1, mode="nearest") / 8.0
    gy = ndi.sobel(s, axis=0, mode="nearest") / 8.0
    jxx = ndi.gaussian_filter(gx * gx, rho, mode="nearest")
    jxy = ndi.gaussian_filter(gx * gy, rho, mode="nearest")
    jyy = ndi.gaussian_filter(gy * gy, rho, mode="nearest")
    tr = jxx + jyy
    dif = np.hypot(jxx - jyy, 2 * jxy)
    with np.errstate(invalid="ignore", divide="ignore"):
        coh = np.where(tr > 1e-12, dif / np.where(tr > 1e-12, tr, 1.0), 0.0)
    ang_normal = 0.5 * np.arctan2(2 * jxy, jxx - jyy)  # dominant gradient direction = line normal
    ang = ang_normal + np.pi / 2
    return np.stack([np.cos(ang), np.sin(ang)], -1), coh


def _walk_chain(links, seen, s0: int) -> list[int]:
    """Follow the links from sample ``s0`` to the end of its chain, marking what it visits."""
    chain = [s0]
    seen[s0] = True
    cur, prev = s0, -1
    while True:
        nxt = [x for x in links[cur] if x != prev and not seen[x]]
        if not nxt:
            return chain
        prev, cur = cur, nxt[0]
        seen[cur] = True
        chain.append(cur)


def _track_lines(
    P: np.ndarray,
    tdir: np.ndarray,
    good: np.ndarray,
    max_gap: float,
    min_points: int,
    min_length: float,
) -> list[np.ndarray]:
    """Group sample points into lines (index arrays ordered along each line).

    Each sample with a clear direction (``good``: not at a crossing) picks its best neighbour
    ahead and behind along its own line direction: within ``max_gap`` pixels, lateral offset
    below 1.1 px + 2 % of the distance, neighbour direction within 25 degrees; the score is the
    distance ahead plus 4 times the lateral offset.  Mutual choices are linked into chains
    (pieces of lines), which :func:`_join_pieces` then joins across crossings and long gaps.
    """
    from scipy.spatial import cKDTree

    gi = np.nonzero(good)[0]
    if gi.size < 2:
        return []
    Q = P[gi]
    T = tdir[gi]
    m = len(Q)
    k = min(16, m)
    dist, nb = cKDTree(Q).query(Q, k=k, distance_upper_bound=max_gap)
    dist, nb = dist[:, 1:], nb[:, 1:]  # drop self
    valid = nb < m
    nbc = np.where(valid, nb, 0)
    v = Q[nbc] - Q[:, None, :]  # (m, k-1, 2)
    f = np.einsum("ijk,ik->ij", v, T)
    lat = np.abs(v[..., 0] * T[:, None, 1] - v[..., 1] * T[:, None, 0])
    agree = np.abs(np.einsum("ijk,ik->ij", T[nbc], T)) >= np.cos(np.radians(25.0))
    base_ok = valid & agree
    choice = np.full((m, 2), -1, dtype=np.int64)  # best neighbour ahead (+t) and behind (-t)
    for side, sgn in ((0, 1.0), (1, -1.0)):
        ff = sgn * f
        ok = base_ok & (ff > 0.5) & (lat <= 1.1 + 0.02 * ff)
        score = np.where(ok, ff + 4.0 * lat, np.inf)
        j = np.argmin(score, axis=1)
        has = np.isfinite(score[np.arange(m), j])
        choice[has, side] = nbc[np.arange(m), j][has]
    # mutual links: i chose j on one side and j chose i on one of its sides
    links = [[] for _ in range(m)]
    for side in (0, 1):
        i = np.nonzero(choice[:, side] >= 0)[0]
        j = choice[i, side]
        back = (choice[j, 0] == i) | (choice[j, 1] == i)
        for a_, b_ in zip(i[back], j[back]):
            if b_ not in links[a_]:
                links[a_].append(int(b_))
            if a_ not in links[b_]:
                links[b_].append(int(a_))
    seen = np.zeros(m, dtype=bool)
    pieces = []
    order = sorted(range(m), key=lambda i: len(links[i]))  # start from chain ends
    for s0 in order:
        if seen[s0] or len(links[s0]) > 1:
            continue
        chain = _walk_chain(links, seen, s0)
        if len(chain) >= 2:
            pieces.append(gi[np.array(chain)])
    for s0 in range(m):  # closed loops (rare): cut anywhere
        if not seen[s0] and links[s0]:
            pieces.append(gi[np.array(_walk_chain(links, seen, s0))])
    lines = _merge_overlapping(P, _join_pieces(P, pieces))
    out = []
    for ln in lines:
        if ln.size < min_points or np.hypot(*(P[ln[-1]] - P[ln[0]])) < min_length:
            continue
        if _smooth_rms(P[ln]) > 0.5:  # not one smooth curve: two lines mixed up where they crowd
            continue
        out.append(ln)
    return out


def _merge_overlapping(P: np.ndarray, lines: list[np.ndarray], dist: float = 1.5) -> list[np.ndarray]:
    """Merge lines that run along the same curve (parallel staircases of one thick dark line).

    Two lines are merged when most (60 %) of the samples of the shorter lie within ``dist``
    pixels of the other; the merged samples are re-ordered along the line.
    """
    from scipy.spatial import cKDTree

    if len(lines) < 2:
        return lines
    lo = np.array([P[ln].min(axis=0) for ln in lines]) - dist
    hi = np.array([P[ln].max(axis=0) for ln in lines]) + dist
    trees = [cKDTree(P[ln]) for ln in lines]
    edges = []
    for i in range(len(lines)):
        overlap = np.all((lo <= hi[i]) & (hi >= lo[i]), axis=1)
        for j in np.nonzero(overlap)[0]:
            if j <= i:
                continue
            a, b = (i, j) if len(lines[i]) <= len(lines[j]) else (j, i)
            d, _ = trees[b].query(P[lines[a]], distance_upper_bound=dist)
            if np.mean(np.isfinite(d)) >= 0.6:
                edges.append((a, b))
    n = len(lines)
    e = np.array(edges, dtype=np.intp).reshape(-1, 2)
    _, label = connected_components(sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False)
    groups: dict[int, list[np.ndarray]] = {}
    for i, ln in enumerate(lines):
        groups.setdefault(int(label[i]), []).append(ln)
    out = []
    for members in groups.values():
        if len(members) == 1:
            out.append(members[0])
            continue
        idx = np.unique(np.concatenate(members))
        pts = P[idx]
        m = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - m, full_matrices=False)
        out.append(idx[np.argsort((pts - m) @ vt[0], kind="stable")])
    return out


def _smooth_rms(pts: np.ndarray) -> float:
    """RMS residual (px) of a quartic fitted in the chord frame (a distorted line is smooth)."""
    d = pts[-1] - pts[0]
    nd = float(np.hypot(*d))
    if nd < 1e-9:
        return np.inf
    d = d / nd
    x = (pts - pts[0]) @ d
    y = (pts - pts[0]) @ np.array([-d[1], d[0]])
    deg = min(4, len(pts) - 1)
    xs = (x - x.mean()) / max(float(np.ptp(x)), 1e-9)
    res = y - np.polyval(np.polyfit(xs, y, deg), xs)
    return float(np.sqrt(np.mean(res**2)))


def _curve_fit_rms(pts: np.ndarray) -> tuple[float, float]:
    """RMS and max residual (px) of a parabola fitted to ``pts`` in the frame of its chord."""
    d = pts[-1] - pts[0]
    nd = float(np.hypot(*d))
    if nd < 1e-9:
        return np.inf, np.inf
    d = d / nd
    x = (pts - pts[0]) @ d
    y = (pts - pts[0]) @ np.array([-d[1], d[0]])
    deg = 2 if len(pts) >= 6 else 1
    res = y - np.polyval(np.polyfit(x, y, deg), x)
    return float(np.sqrt(np.mean(res**2))), float(np.abs(res).max())


def _join_pieces(P: np.ndarray, pieces: list[np.ndarray], max_join: float = 250.0, base: float = 80.0) -> list[np.ndarray]:
    """Join pieces of one line that the walk could not connect (crossings, sparse samples).

    Two ends are joined when they face each other within ``max_join`` pixels (end directions
    within 20 degrees) and one parabola fits the last ``base`` px of one piece together with the
    first ``base`` px of the other (RMS <= 0.5 px, max <= 1.3 px, and hardly worse than each piece
    alone).  Greedy by gap, each end used once, no cycles.
    """
    from scipy.spatial import cKDTree

    n = len(pieces)
    if n < 2:
        return pieces
    # end 2 i = start of piece i, 2 i + 1 = its end; ``part[e]`` runs from inside the piece to end e
    part, direc = [], []
    for p in pieces:
        pts = P[p]
        for q in (pts[::-1], pts):
            near = q[np.hypot(*(q - q[-1]).T) <= base]
            part.append(near)
            d = near[-1] - near[0] if len(near) >= 2 else np.zeros(2)
            nd = float(np.hypot(*d))
            direc.append(d / nd if nd > 1e-9 else np.zeros(2))
    ends = np.array([q[-1] for q in part])
    alone = [_curve_fit_rms(q) if len(q) >= 3 else (0.0, 0.0) for q in part]
    cos_face = np.cos(np.radians(20.0))
    direc = np.array(direc)
    pairs = cKDTree(ends).query_pairs(max_join, output_type="ndarray")
    cand = []
    if len(pairs):
        a, b = pairs[:, 0], pairs[:, 1]
        gap = ends[b] - ends[a]
        dist = np.hypot(gap[:, 0], gap[:, 1])
        unit = gap / np.maximum(dist, 1e-9)[:, None]
        sizes = np.array([len(q) for q in part])
        ok = (a // 2 != b // 2) & (sizes[a] >= 3) & (sizes[b] >= 3)
        ok &= np.einsum("ij,ij->i", direc[a], -direc[b]) >= cos_face
        ok &= (dist <= 1e-9) | (
            (np.einsum("ij,ij->i", direc[a], unit) >= cos_face) & (np.einsum("ij,ij->i", direc[b], -unit) >= cos_face)
        )
        for ea, eb, dd in zip(a[ok], b[ok], dist[ok]):
            rms, mx = _curve_fit_rms(np.concatenate([part[ea], part[eb][::-1]]))
            if rms <= 0.5 and mx <= 1.3 and rms <= max(alone[ea][0], alone[eb][0]) + 0.2:
                cand.append((float(dd), int(ea), int(eb)))
    link = -np.ones(2 * n, dtype=np.int64)  # end -> the end it is joined to
    chains = DisjointSet(range(n))  # pieces joined so far: a join within one chain would close a loop
    for _, a, b in sorted(cand):
        if link[a] >= 0 or link[b] >= 0 or chains.connected(a // 2, b // 2):
            continue
        chains.merge(a // 2, b // 2)
        link[a], link[b] = b, a
    out = []
    seen = np.zeros(n, dtype=bool)
    for i in range(n):
        if seen[i]:
            continue
        entry = 2 * i  # walk back to the chain's free end: we enter a piece at ``entry``
        while link[entry] >= 0:
            entry = link[entry] ^ 1
            if entry // 2 == i:
                break
        chain = []
        while True:
            pj = entry // 2
            seen[pj] = True
            chain.append(pieces[pj] if entry % 2 == 0 else pieces[pj][::-1])
            leave = entry ^ 1
            if link[leave] < 0 or seen[link[leave] // 2]:
                break
            entry = link[leave]
        out.append(np.concatenate(chain))
    return out


def extract_lines(
    image: np.ndarray,
    threshold: float = GREY_THRESHOLD,
    *,
    min_points: int = 8,
    min_length: float = 30.0,
    coherence: float = 0.5,
    max_gap: float = 30.0,
    subpixel: bool = False,
    detector: str = "minima",
    sigma: float = 1.0,
    return_weights: bool = False,
):
    """Sample points of the distorted straight lines of an image, grouped per line.

    Two detectors (``detector``):

    ``"minima"`` (the paper's, default here)
        Integer pixels that are local grey minima below ``threshold`` (below).
    ``"ridge"`` (sub-pixel, what :func:`estimate_line_correction` uses by default)
        The centre line of every dark ridge, to a fraction of a pixel: the image is smoothed with a
        Gaussian of ``sigma`` px; at each pixel the Hessian's largest eigenvalue ``lambda`` (the
        curvature of the grey profile across the line) and its eigenvector ``n`` (the line normal)
        give the position of the profile's minimum along ``n``, ``t = -(n . grad) / lambda``
        (Steger 1998); a pixel is a sample when that minimum lies inside it, ``lambda`` stands out
        of the noise (above 6 robust standard deviations of ``lambda`` over the image and above
        15 % of the strong ridges' ``lambda``) and the ridge is one-directional (the other
        eigenvalue below half of ``lambda``: not a crossing).  Samples within ``2 sigma + 1`` px of
        the image border are dropped (there the smoothing sees the border).  ``threshold`` is not used.  The
        weight of a sample is ``lambda^2`` (its position variance goes as ``1 / lambda^2`` under
        image noise), normalised to a median of 1 and clipped to [0.05, 4].
    ``"edge"`` (sub-pixel, for straight *edges*: a checkerboard, a building against the sky)
        The steepest point of every grey step, to a fraction of a pixel: after the same smoothing,
        a pixel whose gradient magnitude is a maximum along the gradient (non-maximum
        suppression, bilinear neighbours at +-1 px) is a sample, moved to the vertex of the
        parabola through the three magnitudes; the magnitude must stand out of the noise as for
        ridges, and samples within 2 sigma + 2 px of a junction (structure-tensor coherence
        below 0.6: corners of a checkerboard, crossings) are left out of the grouping.  Weight:
        the squared magnitude, normalised as for ridges.  Edges of both polarities on one line
        (a checkerboard row) are one line.

    A sample (``"minima"``) is a pixel that is the darkest of its 8-neighbourhood (ties allowed) and darker
    than ``threshold`` (8-bit grey levels; the paper's 40) -- the paper's threshold condition 1.
    Samples are grouped into lines by following each line from sample to sample (see
    :func:`_track_lines`): the next sample lies ahead within ``max_gap`` pixels, close to the path
    predicted from the line so far, with an agreeing local direction (structure tensor).  Where
    lines cross the direction is ambiguous (coherence below ``coherence``): such samples are
    stepped over, never kept.

    Parameters
    ----------
    image : (H, W) or (H, W, 3|4) ndarray
        Dark lines on a lighter background; uint8 (uint16 is scaled to 8 bit, float taken as is).
    threshold : float
        Grey level below which a pixel can be a line sample (8-bit scale).
    min_points, min_length : int, float
        Lines with fewer samples, or shorter (pixels end to end), are dropped.
    coherence : float
        Structure-tensor coherence below which a sample is treated as a crossing.
    max_gap : float
        Largest gap (pixels) between consecutive samples of one line.
    subpixel : bool
        Refine each sample across the line by a parabola through three grey values (not in the
        paper; off by default; "minima" only).
    detector : {"minima", "ridge", "edge"}
        See above.
    sigma : float
        Smoothing of the ridge detector (pixels, > 0); about half the line width or more.
    return_weights : bool
        Also return the samples' weights (1 for "minima").

    Returns
    -------
    list of (N_i, 2) float ndarray
        Sample pixels ``(u, v)`` of each line, ordered along the line.  Empty when the image has
        no lines.  With ``return_weights``: ``(lines, weights)``, one (N_i,) array per line.

    Raises
    ------
    InputError
        For an image that is not a 2-D grey or colour array, or holds non-finite values.
    """
    from scipy import ndimage as ndi

    if detector not in ("minima", "ridge", "edge"):
        raise InputError(f"detector must be 'minima', 'ridge' or 'edge', got {detector!r}")
    if not (np.isfinite(sigma) and 0.3 <= sigma <= 10):
        raise InputError(f"sigma must be 0.3 to 10 pixels, got {sigma!r}")
    g = _grey_float(image)
    if detector in ("ridge", "edge"):
        P, tdir, good, wts = (_ridge_samples if detector == "ridge" else _edge_samples)(g, float(sigma))
        # the smoothed derivatives are not the image's within ~2 sigma of its border
        m = np.ceil(2 * sigma) + 1
        h, w = g.shape
        inside = (P[:, 0] >= m) & (P[:, 0] <= w - 1 - m) & (P[:, 1] >= m) & (P[:, 1] <= h - 1 - m)
        P, tdir, good, wts = P[inside], tdir[inside], good[inside], wts[inside]
        groups = _track_lines(P, tdir, good, max_gap, min_points, min_length) if len(P) else []
        order = sorted(range(len(groups)), key=lambda i: (-len(groups[i]), float(P[groups[i][0], 1]), float(P[groups[i][0], 0])))
        lines = [P[groups[i]] for i in order]
        return (lines, [wts[groups[i]] for i in order]) if return_weights else lines
    minima = (g <= ndi.minimum_filter(g, size=3, mode="nearest")) & (g < threshold)
    if not minima.any():
        return ([], []) if return_weights else []
    tdir_img, coh = _structure_tensor(g)
    my, mx, P = _collapse_plateaus(g, minima, tdir_img)
    tdir = tdir_img[my, mx]
    good = coh[my, mx] >= coherence
    groups = _track_lines(P, tdir, good, max_gap, min_points, min_length)
    if subpixel:
        P = _refine_across(g, P, tdir)
    lines = [P[idx] for idx in groups]
    lines.sort(key=lambda p: (-len(p), float(p[0, 1]), float(p[0, 0])))
    if return_weights:
        return lines, [np.ones(len(p)) for p in lines]
    return lines


RIDGE_NEWTON_STEPS = 2


def _ridge_samples(g: np.ndarray, sigma: float):
    """Sub-pixel centres of dark ridges (see :func:`extract_lines`, ``detector="ridge"``).

    Returns positions (N, 2), line directions (N, 2), the one-directional flag (N,) and weights (N,).
    """
    from scipy import ndimage as ndi

    d = {o: ndi.gaussian_filter(g, sigma, order=o, mode="nearest") for o in ((0, 1), (1, 0), (0, 2), (2, 0), (1, 1))}
    gx, gy, gxx, gyy, gxy = d[(0, 1)], d[(1, 0)], d[(0, 2)], d[(2, 0)], d[(1, 1)]
    half_tr = 0.5 * (gxx + gyy)
    rad = np.hypot(0.5 * (gxx - gyy), gxy)
    lam, lam2 = half_tr + rad, half_tr - rad  # largest (across a dark line) and smallest eigenvalue
    ang = 0.5 * np.arctan2(2 * gxy, gxx - gyy)  # eigenvector of lam: the line normal
    nx, ny = np.cos(ang), np.sin(ang)
    med = float(np.median(lam))
    noise = 1.4826 * float(np.median(np.abs(lam - med)))
    strong = float(np.percentile(lam, 99.5))
    thr = max(med + 6.0 * noise, 0.15 * strong, 1e-9)
    cand = lam > thr
    with np.errstate(invalid="ignore", divide="ignore"):
        t = -(gx * nx + gy * ny) / np.where(cand, lam, 1.0)
    ox, oy = t * nx, t * ny
    cand &= (np.abs(ox) <= 0.5) & (np.abs(oy) <= 0.5)
    yy, xx = np.nonzero(cand)
    P = np.stack([xx + ox[yy, xx], yy + oy[yy, xx]], -1)
    tdir = np.stack([-ny[yy, xx], nx[yy, xx]], -1)
    # the Taylor step from the pixel centre is biased by where the centre falls on the profile
    # (pixel locking): Newton steps on the derivatives interpolated at the sample itself remove it
    fields = [np.asarray(f, np.float32) for f in (gx, gy, gxx, gyy, gxy)]
    for _ in range(RIDGE_NEWTON_STEPS):
        sx, sy, sxx, syy, sxy = (sample(f, P, "bicubic", replicate=True).astype(np.float64) for f in fields)
        a = 0.5 * np.arctan2(2 * sxy, sxx - syy)
        n1, n2 = np.cos(a), np.sin(a)
        lam_p = 0.5 * (sxx + syy) + np.hypot(0.5 * (sxx - syy), sxy)
        with np.errstate(invalid="ignore", divide="ignore"):
            tt = np.where(lam_p > 0, -(sx * n1 + sy * n2) / lam_p, 0.0)
        tt = np.clip(np.nan_to_num(tt), -0.5, 0.5)
        P = P + tt[:, None] * np.stack([n1, n2], -1)
    # crossings: where the other eigenvalue is ridge-like too; the profile there is no line's,
    # so every sample within 2 sigma + 2 px of one is left out of the grouping
    cross = ndi.binary_dilation(lam2 > 0.35 * thr, iterations=int(np.ceil(2 * sigma + 2)))
    good = (np.abs(lam2[yy, xx]) < 0.5 * lam[yy, xx]) & ~cross[yy, xx]
    w = lam[yy, xx] ** 2
    w = np.clip(w / max(float(np.median(w)), 1e-300), 0.05, 4.0) if w.size else w
    return P, tdir, good, w


def _collapse_plateaus(g: np.ndarray, minima: np.ndarray, tdir: np.ndarray, max_run: int = 5):
    """One sample per flat run of tied minima across a line (saturated or thick lines).

    A minimum whose neighbour across the line (one pixel along the normal) is a minimum of the
    same grey level belongs to a flat run; the run is replaced by its midpoint, kept at the run's
    first pixel.  Returns the kept pixels (rows, columns) and the sample positions (N, 2).
    """
    h, w = g.shape
    my, mx = np.nonzero(minima)
    n = np.stack([-tdir[my, mx, 1], tdir[my, mx, 0]], -1)
    # orient the normal to the positive half-plane, so that every run has one first pixel
    flip = (n[:, 1] < 0) | ((n[:, 1] == 0) & (n[:, 0] < 0))
    n[flip] = -n[flip]
    step = np.rint(n).astype(np.intp)
    val = g[my, mx]

    def tied(k: int) -> np.ndarray:
        yy, xx = my + k * step[:, 1], mx + k * step[:, 0]
        inside = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
        yy, xx = np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)
        return inside & minima[yy, xx] & (g[yy, xx] == val)

    first = ~tied(-1)  # no tied minimum behind: this pixel starts its run
    length = np.ones(my.size)
    going = np.ones(my.size, dtype=bool)
    for k in range(1, max_run):
        going &= tied(k)
        length += going
    P = np.stack([mx, my], -1).astype(np.float64) + (0.5 * (length - 1))[:, None] * step
    return my[first], mx[first], P[first]


def _order_along(p: np.ndarray) -> np.ndarray:
    m = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - m, full_matrices=False)
    return p[np.argsort((p - m) @ vt[0], kind="stable")]


def _refine_across(g: np.ndarray, pts: np.ndarray, tdir: np.ndarray) -> np.ndarray:
    """Parabola through the grey values at -1, 0, +1 pixel along the line normal."""
    n = np.stack([-tdir[:, 1], tdir[:, 0]], -1)
    gm = sample(g, pts - n, "bilinear")
    g0 = g[pts[:, 1].astype(np.intp), pts[:, 0].astype(np.intp)]
    gp = sample(g, pts + n, "bilinear")
    den = gm - 2 * g0 + gp
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(den > 1e-9, 0.5 * (gm - gp) / np.where(den > 1e-9, den, 1.0), 0.0)
    off = np.clip(np.nan_to_num(off), -0.5, 0.5)
    return pts + off[:, None] * n


def _edge_samples(g: np.ndarray, sigma: float):
    """Sub-pixel steepest points of grey steps (see :func:`extract_lines`, ``detector="edge"``).

    Returns positions (N, 2), edge directions (N, 2), the away-from-junctions flag (N,) and weights.
    """
    from scipy import ndimage as ndi

    gx = ndi.gaussian_filter(g, sigma, order=(0, 1), mode="nearest")
    gy = ndi.gaussian_filter(g, sigma, order=(1, 0), mode="nearest")
    mag = np.hypot(gx, gy)
    med = float(np.median(mag))
    noise = 1.4826 * float(np.median(np.abs(mag - med)))
    thr = max(med + 6.0 * noise, 0.15 * float(np.percentile(mag, 99.5)), 1e-9)
    yy, xx = np.nonzero(mag > thr)
    if yy.size == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0)
    n = np.stack([gx[yy, xx], gy[yy, xx]], -1) / mag[yy, xx, None]
    p0 = np.stack([xx, yy], -1).astype(np.float64)
    m0 = mag[yy, xx]
    mm = sample(mag, p0 - n, "bilinear", fill=0.0)
    mp = sample(mag, p0 + n, "bilinear", fill=0.0)
    peak = (m0 >= mm) & (m0 > mp)
    den = mm - 2 * m0 + mp
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(den < -1e-12, 0.5 * (mm - mp) / np.where(den < -1e-12, den, -1.0), 0.0)
    t = np.clip(np.nan_to_num(t), -0.5, 0.5)
    P = (p0 + t[:, None] * n)[peak]
    n = n[peak]
    tdir = np.stack([-n[:, 1], n[:, 0]], -1)
    _, coh = _structure_tensor(g, sigma, 2.0)
    junction = ndi.binary_dilation(coh < 0.6, iterations=int(np.ceil(2 * sigma + 2))) & (mag > 0.5 * thr)
    good = ~junction[yy[peak], xx[peak]]
    w = m0[peak] ** 2
    w = np.clip(w / max(float(np.median(w)), 1e-300), 0.05, 4.0)
    return P, tdir, good, w
