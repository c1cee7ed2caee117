"""Target-free correction of radial distortion from straight lines (Yang, Chen & Yin 2012).

Without a calibration target, an image of straight things (a building, a corridor, a grid) still
fixes the radial distortion: every straight line of the scene must be straight again after the
correction.  This module estimates the correction model of the paper (its eqs 1-3)::

    u - c = C(r_d) * (d - c),     C(r_d) = k0 + k2 r_d^2 + k4 r_d^4 (+ k6 r_d^6 ...)

about the distortion centre ``c`` (the image centre unless told otherwise), where ``d`` is a
distorted pixel, ``u`` its corrected position in the output image and ``r_d = ||d - c||`` in pixels.

The default estimator, ``"refined"`` (:mod:`.refine`), is not the paper's: it takes sub-pixel,
weighted samples (ridge or edge detector of :func:`extract_lines`), starts from the three estimates
below, minimises the distances of the samples from their straight lines in pixels of the distorted
image, and chooses the model (this polynomial or the division model ``C = k0 / (1 + k2 r^2 + ...)``,
1 to 4 terms) by the straightness of held-out lines; it can also fit the centre.  The paper's
three estimators are offered as they were, all with ``k0 = 1`` during the estimation (the *temporary*
coefficients ``tk`` of the paper) and a zoom factor ``Z`` applied afterwards (``k = Z * tk``):

``"slope"`` (the paper, section 2.2.1)
    On a distorted line, two points at the same distance from the centre are moved by the same
    factor ``C``, so the chord between them keeps the direction of the true straight line.  Many
    such *equidistant pairs* (radii differing by less than ``pair_tolerance`` = 0.3 px) are summed
    into one direction per line (eq 5: ``K = sum dy / sum dx``, written with vectors so that
    vertical lines work).  The corrected nearest and farthest points of each line must then lie on
    a line of that direction (eq 4), which is linear in ``(tk2, tk4)``: with two lines that is the
    paper's 2x2 system; with more lines the same equations are solved in the least-squares sense
    (their normal equations are still one 2x2 solve).  No iteration.
``"gradient"`` (Devernay & Faugeras 2001, the paper's iterative baseline)
    Levenberg-Marquardt minimisation of the perpendicular distances of the corrected points to
    their best-fitting (total least squares) line, over ``tk2, tk4, ...``.
``"algebraic"`` (Alvarez, Gomez & Sendra 2009, the paper's second baseline)
    The energy ``E(tk) = sum over lines of det(covariance of the corrected points)`` (the product of
    the two principal variances, zero exactly when the points are collinear) is a polynomial of
    total degree 4 in the coefficients.  Its critical points are found algebraically: one cubic
    for one coefficient; for two coefficients the resultant of the two cubic gradient equations,
    solved as a polynomial eigenvalue problem.  The critical point of least energy whose model is
    one-to-one on the image is kept.  One step, no iteration.

The zoom factor (section 2.2.2, after Alvarez et al.) is the ``Z`` that minimises the sum over
all pixels of the distance between each pixel and its corrected position,
``sum_p r_p |Z tC(r_p) - 1|``, a weighted median with a closed form.

The number of coefficients: ``n_terms = 1`` estimates ``k2`` (the paper's "2" rows: a
2nd-order correction polynomial), ``n_terms = 2`` estimates ``(k2, k4)`` (the paper's "4" rows:
the 4th-order polynomial of eq 2, the paper's own method), ``n_terms = 3, 4`` add ``k6, k8`` (slope
and gradient methods only).

Lines can be given as point lists or found in an image (:func:`extract_lines`): the samples are
the paper's *local grey minima* (darkest of their 8-neighbourhood and darker than ``threshold`` =
40 on an 8-bit scale), linked into pieces along their local direction (structure tensor), the
pieces joined across crossings and gaps where one smooth curve fits both, and anything that is
not one smooth curve dropped.

The paper's metrics D, EA and EM are computed against a known truth by
:func:`line_correction_metrics` (definitions in its docstring); ``apps/reproduce_yang2012.py``
reproduces the paper's Tables 2 and 3 with them.

Conventions: pixels ``(u, v)`` with the centre of the top-left pixel at (0, 0) (see
:mod:`stereo_fisheye`); radii and coefficients are in pixels of the input image.  This module does
no file I/O and prints nothing.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .algebraic import _critical_points_2d, _fit_algebraic, _model_ok  # noqa: F401 (re-exported)
from .extraction import _grey_float, extract_lines
from .model import (
    GREY_THRESHOLD,
    MAX_TERMS,
    METHODS,
    PAIR_TOLERANCE,
    MODELS,
    LineCorrection,
    _check_center,
    _default_center,
    _even_poly,
    _half_diagonal,
    _image_size,
    factor_px,
    radius_powers,
)


def _as_lines(lines) -> list[np.ndarray]:
    if isinstance(lines, np.ndarray) or not isinstance(lines, (list, tuple)):
        raise InputError(
            "lines must be a list of (N_i, 2) point arrays, one per line (an ndarray is taken as an image)"
        )
    out = []
    for i, ln in enumerate(lines):
        try:
            a = np.asarray(ln, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"line {i}: not numeric point coordinates") from None
        if a.ndim != 2 or a.shape[1] != 2:
            raise InputError(f"line {i}: expected an (N, 2) array of pixels (u, v), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"line {i}: contains NaN or infinite coordinates")
        if len(a) < 3:
            raise InputError(f"line {i}: {len(a)} points; a line needs at least 3 to show its curvature")
        out.append(a)
    return out


def _line_offset_from_center(p: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    """Distance (px) of the centre from the total-least-squares line of ``p``, and its extent."""
    m = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - m, full_matrices=False)
    n = vt[-1]
    return abs(float((c - m) @ n)), float(np.ptp((p - m) @ vt[0]))


def _select_samples(p: np.ndarray, count: int | None) -> np.ndarray:
    """``count`` points spread evenly along an ordered line (all when None)."""
    if count is None or len(p) <= count:
        return p
    idx = np.unique(np.rint(np.linspace(0, len(p) - 1, count)).astype(int))
    return p[idx]


def _equidistant_pairs(x: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Pairs (a, b) on the two sides of the point nearest the centre with |r_a - r_b| < tol.

    ``x``: points relative to the centre, ordered along the line.  Returns the index arrays and
    the index of the nearest point.
    """
    r = np.hypot(x[:, 0], x[:, 1])
    n0 = int(np.argmin(r))
    A = np.arange(0, n0)
    B = np.arange(n0 + 1, len(x))
    if A.size == 0 or B.size == 0:
        return np.zeros(0, int), np.zeros(0, int), n0
    ob = B[np.argsort(r[B], kind="stable")]
    rb = r[ob]
    lo = np.searchsorted(rb, r[A] - tol, side="right")
    hi = np.searchsorted(rb, r[A] + tol, side="left")
    cnt = np.maximum(hi - lo, 0)
    ia = np.repeat(A, cnt)
    ib = ob[np.concatenate([np.arange(a, b) for a, b in zip(lo, hi) if b > a])] if cnt.sum() else np.zeros(0, int)
    return ia, ib.astype(int), n0


def _slope_rows(x: np.ndarray, tol: float, n_terms: int, pairs_per_line: int | None):
    """The paper's equations of one line: rows (n_eq, n_terms), right-hand sides, #pairs used.

    ``x``: normalised points relative to the centre, ordered along the line.
    """
    ia, ib, n0 = _equidistant_pairs(x, tol)
    if ia.size == 0:
        return None
    r = np.hypot(x[:, 0], x[:, 1])
    if pairs_per_line is not None and ia.size > pairs_per_line:
        # the paper's sample budget: pairs spread evenly over the radii they cover
        pr = 0.5 * (r[ia] + r[ib])
        o = np.argsort(pr, kind="stable")
        pick = o[np.unique(np.rint(np.linspace(0, o.size - 1, pairs_per_line)).astype(int))]
        ia, ib = ia[pick], ib[pick]
        used = np.concatenate([ia, ib])
        near = used[np.argmin(r[used])]
        fars = [ia[np.argmax(r[ia])], ib[np.argmax(r[ib])]]
    else:
        near = n0
        fars = [int(np.argmax(r[:n0])) if n0 > 0 else None, n0 + 1 + int(np.argmax(r[n0 + 1:])) if n0 + 1 < len(x) else None]
        fars = [f for f in fars if f is not None]
    chord = np.sum(x[ib] - x[ia], axis=0)  # eq 5 with vectors: direction = (sum dx, sum dy)
    nrm = float(np.hypot(*chord))
    if nrm <= 0:
        return None
    t = chord / nrm
    pn = x[near]
    rn2 = r[near] ** 2
    rows, rhs = [], []
    for fi in dict.fromkeys(fars):
        pf = x[fi]
        rf2 = r[fi] ** 2
        if abs(r[fi] - r[near]) < 1e-9:
            continue
        row = [_cross(t, pf * rf2**j - pn * rn2**j) for j in range(1, n_terms + 1)]
        rows.append(row)
        rhs.append(-_cross(t, pf - pn))
    if not rows:
        return None
    return np.array(rows), np.array(rhs), int(ia.size)


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _fit_slope(xs: list[np.ndarray], n_terms: int, tol: float, pairs_per_line: int | None, tol_px: float):
    rows, rhs, used, npairs = [], [], 0, 0
    for x in xs:
        out = _slope_rows(x, tol, n_terms, pairs_per_line)
        if out is None:
            continue
        rows.append(out[0])
        rhs.append(out[1])
        used += 1
        npairs += out[2]
    if used < 2:
        raise InputError(
            f"slope method: only {used} line(s) have point pairs at equal distance from the centre "
            f"(radii within {tol_px:.3g} px of each other on both sides of the point nearest the centre); "
            "at least 2 lines must extend on both sides of their closest approach to the centre"
        )
    A = np.concatenate(rows)
    b = np.concatenate(rhs)
    if np.linalg.matrix_rank(A) < n_terms:
        raise InputError(f"slope method: the lines do not determine {n_terms} coefficients (rank-deficient system)")
    # least squares via the normal equations: for n_terms = 2 the paper's single 2x2 solve
    kappa = np.linalg.solve(A.T @ A, A.T @ b)
    res = A @ kappa - b
    info = {"lines_used": used, "pairs": npairs, "equations": int(len(b)), "rms_equation": float(np.sqrt(np.mean(res**2)))}
    return kappa, info


def _corrected(x: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    r2 = np.sum(x * x, axis=1)
    return x * _even_poly(np.concatenate([[1.0], kappa]), r2)[:, None]


def _tls_residuals(u: np.ndarray) -> np.ndarray:
    m = u.mean(axis=0)
    c = u - m
    sxx, syy, sxy = np.mean(c[:, 0] ** 2), np.mean(c[:, 1] ** 2), np.mean(c[:, 0] * c[:, 1])
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # major axis
    n = np.array([-np.sin(ang), np.cos(ang)])
    return c @ n


def _fit_gradient(xs: list[np.ndarray], n_terms: int):
    from scipy.optimize import least_squares

    def fun(kappa):
        return np.concatenate([_tls_residuals(_corrected(x, kappa)) for x in xs])

    sol = least_squares(fun, np.zeros(n_terms), method="lm", x_scale=1.0, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    kappa = sol.x
    info = {
        "function_evaluations": int(sol.nfev),
        "status": int(sol.status),
        "message": str(sol.message),
        "rms_residual": float(np.sqrt(np.mean(sol.fun**2))),
    }
    return kappa, info


def _zoom_factor(tk: np.ndarray, center: np.ndarray, image_size: tuple[int, int], model: str = "polynomial") -> float:
    """Z minimising sum over pixels of |Z tC(r) r - r| (weighted median of 1 / tC, weights r tC)."""
    w, h = image_size
    xs = np.arange(w) - center[0]
    ys = np.arange(h) - center[1]
    r = np.hypot(xs[None, :], ys[:, None]).ravel()
    r = r[r > 0]
    c = factor_px(model, tk, r * r)
    ok = np.isfinite(c) & (c > 0)
    r, c = r[ok], c[ok]
    ratio = 1.0 / c
    wts = r * c
    o = np.argsort(ratio, kind="stable")
    cw = np.cumsum(wts[o])
    i = int(np.searchsorted(cw, 0.5 * cw[-1]))
    return float(ratio[o][min(i, len(o) - 1)])


def estimate_line_correction(
    image_or_lines,
    method: str | None = None,
    center=None,
    n_terms: int | None = None,
    *,
    model: str = "auto",
    image_size: tuple[int, int] | None = None,
    weights=None,
    threshold: float = GREY_THRESHOLD,
    pair_tolerance: float = PAIR_TOLERANCE,
    samples_per_line: int | None = None,
    subpixel: bool = False,
    detector: str | None = None,
    center_tolerance: float = 2.0,
    reject_outliers: bool = False,
    folds: int = 5,
    progress=None,
) -> LineCorrection:
    """Estimate a radial correction ``C(r)`` about a centre from distorted straight lines.

    Parameters
    ----------
    image_or_lines : ndarray or list of (N_i, 2) array_like
        An image (``(H, W)`` or ``(H, W, 3|4)``, dark lines on a lighter background; lines are
        found with :func:`extract_lines`) or a list of point lists, one per distorted straight
        line, in pixels ``(u, v)``.
    method : {"refined", "slope", "gradient", "algebraic"}, optional
        ``"refined"`` (default): the lines made straight in the distorted image's pixels, started
        from the three others, with the model chosen by held-out lines (:mod:`.refine`).  The
        paper's method (``"slope"``) and its baselines (``"gradient"``, Devernay & Faugeras;
        ``"algebraic"``, Alvarez et al.) fit the paper's polynomial only (module docstring).
    center : (2,) array_like or "estimate", optional
        Distortion centre (pixels); default the image centre ``((w-1)/2, (h-1)/2)`` (the paper's).
        ``"estimate"`` ("refined" only): fitted with the coefficients, from the image centre.
    n_terms : int, optional
        Number of estimated coefficients after ``k0`` (1 to 4; "algebraic" 1 or 2).  Default: 2 (the
        paper's 4th-order model) for the paper's methods; chosen by held-out lines for "refined".
    model : {"auto", "polynomial", "division", "fisheye"}
        The family of "refined" (:class:`LineCorrection`); "auto" (default) picks it, and the
        number of terms unless ``n_terms`` is given, by the straightness of held-out lines.  The
        paper's methods take "auto" or "polynomial" (both mean the polynomial).
    image_size : (width, height), optional
        Required with point lists (the centre default, its check and the zoom factor use it).
    weights : list of (N_i,) array_like, optional
        Point lists only: a positive weight per point (inverse variance up to a common factor),
        used by "refined".  Images: the ridge detector's weights.
    threshold : float
        Grey level of a line sample (8-bit scale; the paper's 40); "minima" detector only.
    pair_tolerance : float
        Largest difference of the radii of an equidistant pair (pixels; the paper's 0.3).
    samples_per_line : int, optional
        Use only this many samples per line (the paper used 8; the paper's methods only): evenly
        spread for "gradient" and "algebraic", ``samples_per_line // 2`` equidistant pairs spread
        over their radii for "slope".  Default: all.
    subpixel : bool
        "minima" detector: refine the samples across the line by a parabola (not in the paper).
    detector : {"ridge", "edge", "minima"}, optional
        How lines are found in an image (:func:`extract_lines`): default "ridge" (dark lines,
        sub-pixel, weighted) for "refined", "minima" (the paper's grey minima) for the paper's
        methods; "edge" for straight grey steps (a checkerboard, a building).
    center_tolerance : float
        A line whose straight-line fit passes within this many pixels of the centre carries no
        information about radial distortion and is left out.
    reject_outliers : bool
        After the fit, lines whose corrected samples stay farther than max(1 px, 3 x the median)
        (RMS) from a straight line are taken for curves that are not straight in the scene, left
        out and the fit repeated (up to 3 rounds).  Off by default: wrong for a model too short for
        the lens, whose outer lines stay bent for lack of terms.
    folds : int
        Folds of held-out lines for the model choice of "refined" (2 to 20).
    progress : callable, optional
        ``progress(done, total)`` during the model choice.

    Returns
    -------
    LineCorrection
        ``info`` records the lines used and rejected, the straightness of the lines before and
        after (``line_rms_before_px``, ``line_rms_after_px``, medians over lines; RMS over length
        ``line_bow_before``, ``line_bow_after``), for "refined" the chosen ``model`` and its
        ``held_out_rms_px`` (RMS distance of held-out lines' samples from their straight line,
        pixels of the distorted image) with every candidate's, and a ``warning`` when the
        correction is not one-to-one over the image or does not make the lines straighter.

    Raises
    ------
    InputError
        Unknown method, model or n_terms; an image without lines; fewer than two lines; lines that
        all pass through the centre; a centre outside the image; point lists without
        ``image_size``; malformed points or weights; lines that do not determine the coefficients.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> from stereo_fisheye.synthetic import render_line_grid
    >>> img, truth = render_line_grid("polynomial", "medium", (320, 240), spacing=24)
    >>> corr = sf.estimate_line_correction(img, method="slope")
    >>> m = sf.line_correction_metrics(corr, truth)
    >>> bool(m.EA < 0.005 and m.D < 0.5)
    True
    """
    from . import refine as rf

    method = "refined" if method is None else method
    if method not in METHODS:
        raise InputError(f"method must be one of {METHODS}, got {method!r}")
    if model not in ("auto",) + MODELS:
        raise InputError(f"model must be 'auto' or one of {MODELS}, got {model!r}")
    if method != "refined" and model in ("division", "fisheye"):
        raise InputError(f"the {method} method fits the paper's polynomial only; the {model} model needs method='refined'")
    if n_terms is not None and (
        isinstance(n_terms, bool) or not isinstance(n_terms, (int, np.integer)) or not (1 <= n_terms <= MAX_TERMS)
    ):
        raise InputError(f"n_terms must be an integer 1..{MAX_TERMS}, got {n_terms!r}")
    if method == "algebraic" and n_terms is not None and n_terms > 2:
        raise InputError("the algebraic method estimates 1 or 2 coefficients (n_terms=1 or 2)")
    if samples_per_line is not None and (int(samples_per_line) != samples_per_line or samples_per_line < 3):
        raise InputError(f"samples_per_line must be an integer >= 3 or None, got {samples_per_line!r}")
    if not (pair_tolerance > 0 and np.isfinite(pair_tolerance)):
        raise InputError(f"pair_tolerance must be a positive number of pixels, got {pair_tolerance!r}")
    if isinstance(folds, bool) or not isinstance(folds, (int, np.integer)) or not (2 <= folds <= 20):
        raise InputError(f"folds must be an integer 2..20, got {folds!r}")
    detector = detector if detector is not None else ("ridge" if method == "refined" else "minima")
    estimate_center = isinstance(center, str) and center == "estimate"
    if isinstance(center, str) and not estimate_center:
        raise InputError(f"center must be two numbers (u, v), None or 'estimate', got {center!r}")
    if estimate_center:
        if method != "refined":
            raise InputError(f"center='estimate' needs method='refined'; the {method} method assumes a known centre")
        center = None
    source = "lines"
    if isinstance(image_or_lines, np.ndarray):
        if weights is not None:
            raise InputError("weights are for point lists; an image's samples are weighted by the ridge detector")
        g = _grey_float(image_or_lines)
        size = (g.shape[1], g.shape[0])
        if image_size is not None and _image_size(image_size) != size:
            raise InputError(f"image_size {image_size} does not match the image ({size[0]}x{size[1]})")
        c = _check_center(center, size)
        lines, wts = extract_lines(g, threshold, subpixel=subpixel, detector=detector, return_weights=True)
        source = "image"
        if not lines:
            what = ("dark ridges standing out of the image noise" if detector == "ridge" else
                    f"chains of pixels that are local grey minima darker than threshold={threshold:g} (8-bit scale)")
            raise InputError(f"no lines found in the image: no {what}; the method needs dark straight lines on a light background")
    else:
        lines = _as_lines(image_or_lines)
        wts = _as_weights(weights, lines)
        if image_size is None:
            raise InputError("image_size=(width, height) is required when lines are given as point lists")
        size = _image_size(image_size)
        c = _check_center(center, size)
        if not lines:
            raise InputError("no lines given: the correction needs at least 2 distorted straight lines")
    if len(lines) < 2:
        raise InputError(
            f"only 1 line {'found' if source == 'image' else 'given'}: one line leaves the radial distortion "
            "underdetermined; at least 2 lines are needed"
        )
    R = _half_diagonal(size)
    informative, inf_w, through = [], [], 0
    for p, w in zip(lines, wts):
        off, _ = _line_offset_from_center(p, c)
        if off < center_tolerance:
            through += 1
        else:
            informative.append(p)
            inf_w.append(w)
    if len(informative) < 2:
        raise InputError(
            f"{through} of the {len(lines)} lines pass within {center_tolerance:g} px of the distortion centre; "
            "lines through the centre stay straight under radial distortion and carry no information - "
            f"{len(informative)} line(s) remain, at least 2 are needed"
        )
    xs = [(p - c) / R for p in informative]
    rho_max = float(np.hypot(max(c[0] + 0.5, size[0] - 0.5 - c[0]), max(c[1] + 0.5, size[1] - 0.5 - c[1]))) / R

    def paper_fit(meth: str, n: int, xs_fit: list[np.ndarray]):
        if meth == "slope":
            ppl = None if samples_per_line is None else int(samples_per_line) // 2
            return _fit_slope(xs_fit, n, pair_tolerance / R, ppl, pair_tolerance)
        xs_s = [_select_samples(x, samples_per_line) for x in xs_fit]
        if meth == "gradient":
            return _fit_gradient(xs_s, n)
        return _fit_algebraic(xs_s, n, rho_max)

    def fit(keep: np.ndarray):
        xs_fit = [x for x, k in zip(xs, keep) if k]
        if method != "refined":
            n = 2 if n_terms is None else int(n_terms)
            kappa, inf = paper_fit(method, n, xs_fit)
            return "polynomial", n, kappa, inf
        starts, start_info = [], {}
        for meth in ("slope", "algebraic", "gradient"):
            try:
                k0, _ = paper_fit(meth, 2, xs_fit)
            except InputError as exc:
                start_info[meth] = f"failed: {exc}"
                continue
            starts.append(k0)
            start_info[meth] = [float(v) for v in k0]
        fam, n, kappa, shift, inf = rf.refine(
            xs_fit, [w for w, k in zip(inf_w, keep) if k], starts, model, n_terms, rho_max, folds, progress,
            estimate_center, 1.0 / R,
        )
        inf["starts_normalised_k"] = start_info
        inf["center_shift"] = shift
        return fam, n, kappa, inf

    def corrected(fam: str, kappa: np.ndarray, x: np.ndarray) -> np.ndarray:
        return x * rf.factor_and_slope(fam, kappa, np.sum(x * x, axis=1))[0][:, None]

    def line_rms(fam: str, kappa: np.ndarray) -> np.ndarray:  # px, after the temporary correction
        return np.array([np.sqrt(np.mean(_tls_residuals(corrected(fam, kappa, x)) ** 2)) * R for x in xs])

    def bow(fam: str, kappa: np.ndarray) -> float:  # median RMS / length: straightness free of the scale
        out = []
        for x in xs:
            u = corrected(fam, kappa, x)
            length = float(np.hypot(*(u.max(axis=0) - u.min(axis=0))))
            out.append(np.sqrt(np.mean(_tls_residuals(u) ** 2)) / max(length, 1e-12))
        return float(np.median(out))

    keep = np.ones(len(xs), dtype=bool)
    fam, n, kappa, info = fit(keep)
    rms_before = line_rms("polynomial", np.zeros(1))
    shift = np.asarray(info.pop("center_shift", np.zeros(2)), dtype=float)
    if estimate_center:
        c_est = c + shift * R
        w_, h_ = size
        if not (-0.5 <= c_est[0] <= w_ - 0.5 and -0.5 <= c_est[1] <= h_ - 0.5):
            raise InputError(
                f"the estimated distortion centre ({c_est[0]:.1f}, {c_est[1]:.1f}) lies outside the {w_}x{h_} image: "
                "the lines do not fix the centre; give center=(u, v) or leave it at the image centre"
            )
        info["center_initial"] = [float(v) for v in c]
        c = c_est
        xs = [(p - c) / R for p in informative]
    rejected = 0
    if reject_outliers:
        # lines that stay far from straight after the correction are not straight in the scene
        # (edges of curved things in a real image): drop them and fit again
        for _ in range(3):
            rms = line_rms(fam, kappa)
            bad = keep & (rms > max(1.0, 3.0 * float(np.median(rms[keep]))))
            if not bad.any() or (keep & ~bad).sum() < 2:
                break
            keep &= ~bad
            fam, n, kappa, info = fit(keep)
            sh = np.asarray(info.pop("center_shift", np.zeros(2)), dtype=float)
            if estimate_center:  # the refit moved the centre again, from where it was
                info["center_initial"] = [float(v) for v in _default_center(size)]
                c = c + sh * R
                xs = [(p - c) / R for p in informative]
        rejected = int((~keep).sum())
    rms_after = line_rms(fam, kappa)
    tk = np.concatenate([[1.0], kappa / R ** (2.0 * radius_powers(fam, n))])
    warnings = []
    if not rf.one_to_one(fam, kappa, rho_max):
        warnings.append("the estimated correction is not one-to-one over the whole image")
    bow_before, bow_after = bow("polynomial", np.zeros(1)), bow(fam, kappa)
    if bow_after > 0.98 * bow_before:
        warnings.append(
            "the correction does not make the lines straighter (median RMS / length "
            f"{bow_before:.3g} before, {bow_after:.3g} after): the image may hold no straight lines, "
            "or the distortion centre is wrong"
        )
    if warnings:
        info["warning"] = "; ".join(warnings)
    zoom = _zoom_factor(tk, c, size, fam)
    held = info.pop("held_out", None)
    if method == "refined":
        info["model"] = fam
        info["held_out_rms_px"] = None if held is None else float(np.sqrt(held) * R)
        for t in info.get("candidates", []):
            t["held_out_rms_px"] = float(np.sqrt(t.pop("held_out_ms")) * R)
    info.update(
        {
            "source": source,
            "detector": detector if source == "image" else None,
            "lines": len(lines),
            "lines_through_center": through,
            "lines_rejected": rejected,
            "line_rms_before_px": float(np.median(rms_before[keep])),
            "line_rms_after_px": float(np.median(rms_after[keep])),
            "line_bow_before": bow_before,
            "line_bow_after": bow_after,
            "samples": int(sum(len(p) for p in informative)),
            # beyond this radius the correction is extrapolated: no line sample constrains it there
            "max_sample_radius_px": float(max(np.hypot(*(p - c).T).max() for p in informative)),
            "normalised_k": [float(x) for x in kappa],
            "normalising_radius_px": R,
        }
    )
    k = zoom * tk if fam == "polynomial" else np.concatenate([[zoom], tk[1:]])
    return LineCorrection(k, c, size, method=method, n_terms=n, info=info, model=fam)


def _as_weights(weights, lines: list[np.ndarray]) -> list[np.ndarray]:
    if weights is None:
        return [np.ones(len(p)) for p in lines]
    if isinstance(weights, np.ndarray) or not isinstance(weights, (list, tuple)) or len(weights) != len(lines):
        raise InputError(f"weights must be a list of {len(lines)} arrays, one per line")
    out = []
    for i, (w, p) in enumerate(zip(weights, lines)):
        try:
            a = np.asarray(w, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(f"weights of line {i}: not numbers") from None
        if a.shape != (len(p),) or not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise InputError(f"weights of line {i}: expected {len(p)} positive finite numbers")
        out.append(a)
    return out
