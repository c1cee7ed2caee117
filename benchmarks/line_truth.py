"""An independent check of the line-based correction: grids rendered here, not by the project.

Shared by ``benchmarks/bench_lines.py`` and ``tests/test_lines_truth.py``.  Nothing here uses the
project's renderer or its metrics: the true lens is a radial function ``r_u = F(r_d)`` written out
below, the grid is drawn by inverse mapping (every super-sample of every distorted pixel is sent
through ``F`` to the undistorted plane, where the straight grid lines are), and the errors EA / EM are
computed over radii against ``F`` directly.

Families (``theta_c``: incidence angle at the image corner, ``R_c`` the corner radius, pixels):

``polynomial``  ``r_u = r_d (1 + c rho^2 + c/2 rho^4)``, ``rho = r_d / R_c`` (the paper's own model);
                strength = the corner stretch ``1 + 1.5 c``.
``division``    ``r_u = r_d / (1 - l rho^2)``; strength = the corner stretch ``1 / (1 - l)``.
``equidistant`` ``r_d = f theta``, ``r_u = f tan theta``; strength = ``theta_c`` (degrees).
``equisolid``   ``r_d = 2 f sin(theta / 2)``; strength = ``theta_c``.
``stereographic`` ``r_d = 2 f tan(theta / 2)``; strength = ``theta_c``.

EA / EM of a correction ``C(r)`` (any callable of the distorted radius): over 600 radii evenly spread
in ``(0, R_c]``, ``e(r) = |s C(r) - C_true(r)| / C_true(r)``, the relative error of the corrected
radius; EA is the mean with the ``s`` that minimises it, EM the maximum with the ``s`` that
minimises that.  The *oracle* of a model is the best that model can do on the lens: the minimum of
EA (and, separately, of EM) over all its coefficients, fitted to ``C_true`` itself.
"""

from __future__ import annotations

import numpy as np

FAMILIES = ("polynomial", "division", "equidistant", "equisolid", "stereographic")


def true_mapping(family: str, strength: float, corner_radius: float):
    """``F(r_d) -> r_u`` (pixels) of a family at a strength; vectorised."""
    Rc = float(corner_radius)
    if family == "polynomial":
        c = (strength - 1.0) / 1.5
        return lambda r: r * (1 + c * (r / Rc) ** 2 + 0.5 * c * (r / Rc) ** 4)
    if family == "division":
        lam = 1.0 - 1.0 / strength
        return lambda r: r / (1 - lam * (r / Rc) ** 2)
    tc = np.radians(strength)
    if family == "equidistant":
        f = Rc / tc
        return lambda r: f * np.tan(r / f)
    if family == "equisolid":
        f = Rc / (2 * np.sin(tc / 2))
        return lambda r: f * np.tan(2 * np.arcsin(np.clip(r / (2 * f), 0, 1)))
    if family == "stereographic":
        f = Rc / (2 * np.tan(tc / 2))
        return lambda r: f * np.tan(2 * np.arctan(r / (2 * f)))
    raise ValueError(family)


def _subsamples(family, strength, size, n: int, center_offset):
    """Sub-sample positions (X, Y: distorted pixels from the distortion centre, pixel-major), their
    radius r, the true correction factor s = F(r) / r there, F and the corner radius R_c."""
    w, h = size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    Rc = float(np.hypot(*(c + 0.5)))
    c = c + np.asarray(center_offset, dtype=float)
    F = true_mapping(family, strength, Rc)
    off = (np.arange(n) + 0.5) / n - 0.5
    xs = (np.arange(w)[:, None] + off[None, :]).ravel() - c[0]  # sub-sample columns, pixel-major
    ys = (np.arange(h)[:, None] + off[None, :]).ravel() - c[1]
    X, Y = np.meshgrid(xs, ys)
    r = np.hypot(X, Y)
    eps = 1e-3
    s = np.where(r > eps, F(np.maximum(r, eps)) / np.maximum(r, eps), 1.0)  # C_true(r)
    return X, Y, r, s, F, Rc


def render(family, strength, size=(640, 480), *, spacing=40.0, width=2.0, blur=0.7, noise=2.0,
           phase=(0.31, 0.43), seed=0, supersample=4, min_spacing=9.0, background=220.0, ink=20.0,
           center_offset=(0.0, 0.0)):
    """Grey uint8 image of a straight grid seen through the lens, and ``F``.

    Each pixel is the mean of ``supersample^2`` sub-samples; a sub-sample is ink when its
    undistorted position is within ``width / 2`` distorted pixels of a grid line (the undistorted
    distance over the local stretch of that coordinate); then a Gaussian blur of ``blur`` px and
    Gaussian noise of ``noise`` grey levels.  The grid ends where its distorted spacing drops below
    ``min_spacing`` px.  The distortion centre is the image centre moved by ``center_offset`` px
    (the corner radius ``R_c`` stays the image's).
    """
    from scipy import ndimage as ndi

    w, h = size
    n = supersample
    X, Y, r, s, F, Rc = _subsamples(family, strength, size, n, center_offset)
    eps = 1e-3
    ds = (F(r + eps) - F(np.maximum(r - eps, 0))) / (r + eps - np.maximum(r - eps, 0))  # d r_u / d r_d
    ink_cover = np.zeros_like(r)
    for axis, ph in ((0, phase[0]), (1, phase[1])):
        comp = X if axis == 0 else Y
        u = s * comp
        # |grad of u_axis| w.r.t. the distorted pixel: radial part ds, tangential part s
        with np.errstate(invalid="ignore", divide="ignore"):
            cr = np.where(r > eps, comp / np.maximum(r, eps), 1.0)
        grad = np.sqrt((ds * cr) ** 2 + (s * np.sqrt(np.clip(1 - cr**2, 0, 1))) ** 2)
        g = u / spacing - ph
        d = np.abs(g - np.rint(g)) * spacing / grad
        on = (d < width / 2) & (spacing / grad >= min_spacing)
        ink_cover = np.maximum(ink_cover, on)
    cover = ink_cover.reshape(h, n, w, n).mean(axis=(1, 3))
    img = background - (background - ink) * cover
    if blur > 0:
        img = ndi.gaussian_filter(img, blur, mode="nearest")
    img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), F, Rc


def _radii(Rc: float, r_max: float | None = None) -> np.ndarray:
    top = Rc if r_max is None else min(Rc, float(r_max))
    return np.linspace(top / 600, top, 600)


def errors(C, F, Rc: float, r_max: float | None = None) -> tuple[float, float]:
    """(EA, EM) of a correction factor ``C(r_d)`` against the true mapping (see the module doc);
    ``r_max``: over radii up to this instead of the corner."""
    r = _radii(Rc, r_max)
    q = np.asarray(C(r), dtype=float) / (F(r) / r)
    if not np.all(np.isfinite(q)) or np.any(q <= 0):
        return float("inf"), float("inf")
    # EA: min_s mean |s q - 1| is a weighted median of 1/q with weights q
    o = np.argsort(1 / q)
    cw = np.cumsum(q[o])
    s = (1 / q)[o][min(int(np.searchsorted(cw, 0.5 * cw[-1])), len(q) - 1)]
    ea = float(np.mean(np.abs(s * q - 1)))
    sm = 2.0 / (q.min() + q.max())
    em = float(np.max(np.abs(sm * q - 1)))
    return ea, em


def noise_allowance(c, Rc: float, r_max: float | None = None, draws: int = 400, seed: int = 0) -> tuple[float, float]:
    """What the samples' noise allows: the 95th percentiles of EA and EM between the correction ``c``
    (a refined LineCorrection) and corrections drawn from its own coefficient covariance
    (``info["covariance_normalised_k"]``), over radii up to ``r_max``.  ``(0, 0)`` without one; NaN
    (the target not met) where more than 5 % of the draws are no correction at all."""
    from stereo_fisheye.lines.refine import factor_and_slope

    C = c.info.get("covariance_normalised_k")
    if C is None:
        return 0.0, 0.0
    k = np.asarray(c.info["normalised_k"], float)
    R = float(c.info["normalising_radius_px"])
    rng = np.random.default_rng(seed)
    K = rng.multivariate_normal(k, np.asarray(C, float), draws)

    def factor(kk):
        return lambda r: factor_and_slope(c.model, kk, (np.asarray(r, float) / R) ** 2)[0]

    f0 = factor(k)
    out = np.array([errors(factor(kk), lambda r: r * f0(r), Rc, r_max) for kk in K])
    bad = ~np.all(np.isfinite(out), axis=1)  # draws that are no correction (past a pole of the model)
    if bad.mean() > 0.05:  # the 95th percentile is one of them: nothing can be read (not judged: NaN)
        return float("nan"), float("nan")
    out = out[~bad]
    return float(np.percentile(out[:, 0], 95)), float(np.percentile(out[:, 1], 95))


def within_target(ea: float, em: float, oa: float, om: float, allow: tuple[float, float]) -> bool:
    """#18's target: EA and EM each at most 1.5 x the oracle's, or at most the oracle's plus what the
    samples' noise allows (:func:`noise_allowance`)."""
    return ea <= max(1.5 * oa, oa + allow[0]) and em <= max(1.5 * om, om + allow[1])


def _model_factor(model: str, coef: np.ndarray):
    """``C(r)`` of a model with coefficients in the normalised radius ``r / Rc`` (after the constant 1).

    ``fisheye``: ``C = tan(theta) / (a rho)`` with ``theta = a rho (1 + b2 rho^2 + ...)``, ``a^2 = coef[0]``
    (``tanh`` where ``coef[0] < 0``), written out here apart from the project's formula."""
    def C(r, Rc):
        s = (r / Rc) ** 2
        if model == "fisheye":
            q = float(coef[0])
            B = np.polynomial.polynomial.polyval(s, np.concatenate([[1.0], coef[1:]]))
            a = np.sqrt(abs(q))
            x = a * np.sqrt(s) * B
            with np.errstate(invalid="ignore", divide="ignore"):
                if q > 1e-12:
                    out = np.where(x < np.pi / 2, np.tan(x), np.nan) / (a * np.sqrt(s))
                elif q < -1e-12:
                    out = np.tanh(x) / (a * np.sqrt(s))
                else:
                    out = B.copy()
            return np.where(s > 0, out, 1.0)
        p = np.polynomial.polynomial.polyval(s, np.concatenate([[1.0], coef]))
        return p if model == "polynomial" else 1.0 / p
    return C


def oracle(model: str, n_terms: int, F, Rc: float, r_max: float | None = None) -> tuple[float, float]:
    """(EA, EM) of the best fit of a model (``polynomial``, ``division`` or ``fisheye``, ``n_terms``
    after the constant) to the true mapping: each minimised on its own (over radii up to ``r_max``)."""
    from scipy.optimize import linprog, minimize

    if model == "fisheye":
        return _fisheye_oracle(n_terms, F, Rc, r_max)
    r = _radii(Rc, r_max)
    Ct = F(r) / r
    s = (r / Rc) ** 2
    V = np.stack([s**i for i in range(n_terms + 1)], -1)
    m = len(r)
    out = []
    for kind in ("EA", "EM"):
        # linear start: polynomial |V k / Ct - 1|, division |V q * Ct - 1| (first order in the error)
        A = V / Ct[:, None] if model == "polynomial" else V * Ct[:, None]
        nk = n_terms + 1
        if kind == "EA":  # min mean t, -t <= A k - 1 <= t
            cost = np.concatenate([np.zeros(nk), np.ones(m) / m])
            A_ub = np.block([[A, -np.eye(m)], [-A, -np.eye(m)]])
            bounds = [(None, None)] * nk + [(0, None)] * m
        else:  # min t, |A k - 1| <= t
            cost = np.concatenate([np.zeros(nk), [1.0]])
            A_ub = np.block([[A, -np.ones((m, 1))], [-A, -np.ones((m, 1))]])
            bounds = [(None, None)] * nk + [(0, None)]
        b_ub = np.concatenate([np.ones(m), -np.ones(m)])
        sol = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
        k = sol.x[:nk] / sol.x[0]
        i = 0 if kind == "EA" else 1

        def f(kk, i=i):
            return errors(lambda rr: _model_factor(model, kk)(rr, Rc), F, Rc, r_max)[i]

        best = f(k[1:])
        if model == "division":
            res = minimize(f, k[1:], method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 4000})
            best = min(best, float(res.fun))
        out.append(best)
    return out[0], out[1]


def _fisheye_oracle(n_terms: int, F, Rc: float, r_max: float | None) -> tuple[float, float]:
    """The fisheye family's oracle: a nonlinear model, so Nelder-Mead on EA and on EM, from the
    angle alone matched to the lens's second-order term and from the least-squares fit of the lens's
    angle ``atan(C_true rho)`` by ``a rho B``; the best of the starts (``a^2 = q``)."""
    from scipy.optimize import least_squares, minimize

    r = _radii(Rc, r_max)
    rho = r / Rc
    Ct = F(r) / r
    starts = [np.zeros(n_terms)]
    c1 = (Ct[0] - 1) / rho[0] ** 2  # C ~ 1 + q rho^2 / 3 near the centre
    starts[0][0] = 3 * c1
    # theta(rho) = atan(zoom C_true rho), any zoom: fit a rho B(rho^2) to it, zoom free
    def res(p):
        zoom, a, b = p[0], p[1], p[2:]
        theta = np.arctan(zoom * Ct * rho)
        return a * rho * np.polynomial.polynomial.polyval(rho**2, np.concatenate([[1.0], b])) - theta
    try:
        sol = least_squares(res, np.concatenate([[1.0, np.sqrt(max(3 * c1, 1e-6))], np.zeros(n_terms - 1)]))
        starts.append(np.concatenate([[sol.x[1] ** 2 * np.sign(sol.x[1])], sol.x[2:]]))
    except (ValueError, np.linalg.LinAlgError):
        pass
    out = []
    for i in (0, 1):
        def f(kk, i=i):
            return errors(lambda rr: _model_factor("fisheye", kk)(rr, Rc), F, Rc, r_max)[i]

        best = np.inf
        for x0 in starts:
            best = min(best, f(x0))
            res_ = minimize(f, x0, method="Nelder-Mead",
                            options={"xatol": 1e-12, "fatol": 1e-14, "maxiter": 6000, "maxfev": 12000})
            best = min(best, float(res_.fun))
        out.append(best)
    return out[0], out[1]


def grid_labels(points: np.ndarray, F, size=(640, 480), spacing=40.0, phase=(0.31, 0.43)):
    """For sample points (N, 2) of a rendered grid: (label, distance) of the nearest true grid line.

    ``label`` is ``2 i`` for the i-th vertical line and ``2 j + 1`` for the j-th horizontal one;
    ``distance`` is in undistorted pixels.
    """
    w, h = size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    x = np.asarray(points, dtype=float) - c
    r = np.hypot(x[:, 0], x[:, 1])
    u = x * np.where(r > 1e-9, F(np.maximum(r, 1e-9)) / np.maximum(r, 1e-9), 1.0)[:, None]
    gi = u / spacing - np.asarray(phase)
    k = np.rint(gi)
    d = np.abs(gi - k) * spacing
    vert = d[:, 0] <= d[:, 1]
    label = np.where(vert, 2 * k[:, 0], 2 * k[:, 1] + 1).astype(int)
    return label, np.where(vert, d[:, 0], d[:, 1])


def render_checkerboard(family, strength, size=(640, 480), *, square=40.0, blur=0.7, noise=2.0, seed=0,
                        supersample=4, phase=(0.31, 0.43), dark=30.0, light=210.0, center_offset=(0.0, 0.0)):
    """A checkerboard (straight edges, no lines) through the lens, by the same inverse mapping."""
    from scipy import ndimage as ndi

    w, h = size
    n = supersample
    X, Y, _, s, F, Rc = _subsamples(family, strength, size, n, center_offset)
    i = np.floor(s * X / square - phase[0])
    j = np.floor(s * Y / square - phase[1])
    v = np.where((i + j) % 2 == 0, dark, light).reshape(h, n, w, n).mean(axis=(1, 3))
    if blur > 0:
        v = ndi.gaussian_filter(v, blur, mode="nearest")
    v = v + np.random.default_rng(seed).normal(0.0, noise, v.shape)
    return np.clip(np.rint(v), 0, 255).astype(np.uint8), F, Rc


def exact_lines(family, strength, size=(640, 480), *, spacing=40.0, phase=(0.31, 0.43), step=2.0, margin=3.0,
                r_max=None):
    """Exact distorted points (no image) of the grid lines: each undistorted line sampled every
    ``step`` px, sent through the inverse of ``F``; points within ``margin`` of the border, or beyond
    ``r_max`` from the centre, dropped.  Returns (lines, F, Rc)."""
    w, h = size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    Rc = float(np.hypot(*(c + 0.5)))
    F = true_mapping(family, strength, Rc)
    rd = np.linspace(0.0, 1.05 * Rc, 200001)
    ru = F(rd)
    top = float(ru[-1])
    lines = []
    for axis in (0, 1):
        for k in range(-int(top / spacing) - 2, int(top / spacing) + 3):
            x0 = (k + phase[axis]) * spacing
            t = np.arange(-top, top, step)
            U = np.stack([np.full_like(t, x0), t], -1) if axis == 0 else np.stack([t, np.full_like(t, x0)], -1)
            r = np.hypot(U[:, 0], U[:, 1])
            keep = r < top
            D = U[keep] * (np.interp(r[keep], ru, rd) / np.maximum(r[keep], 1e-12))[:, None] + c
            ok = (D[:, 0] >= margin) & (D[:, 0] <= w - 1 - margin) & (D[:, 1] >= margin) & (D[:, 1] <= h - 1 - margin)
            if r_max is not None:
                ok &= np.hypot(*(D - c).T) <= r_max
            if ok.sum() >= 20:
                lines.append(D[ok])
    return lines, F, Rc
