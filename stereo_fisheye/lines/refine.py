"""The refined line-based estimate: the corrected lines made as straight as possible, measured in the
distorted image, and the model chosen by the straightness of held-out lines.

The paper's estimators (``estimators``) each solve a proxy: equidistant chords (slope), corrected-plane
distances (gradient), a determinant energy (algebraic).  Here the quantity minimised is the one the
samples' noise lives in: the distance, in pixels of the *distorted* image, of every sample from the
straight line its corrected line defines.  For a correction ``x -> u = tC(rho) x`` (normalised radius
``rho = |x|``, ``x = (d - c) / R``) with Jacobian ``J = tC I + 2 tC'(rho^2) x x^T``, a corrected
sample at signed distance ``delta`` (corrected plane) from its line of normal ``n`` is, to first
order, ``delta / |J n|`` from it in the distorted image.  Each line is fitted by weighted total least
squares with weights ``w / |J n|^2`` (its parameters are eliminated, a variable projection), and
``sum_i w_i (delta_i / |J_i n|)^2`` is minimised over the model's coefficients by Levenberg-Marquardt
with a soft-L1 loss (samples more than ~3 noise sigmas off their line count less).

Models: the polynomial ``tC = 1 + k2 rho^2 + ...`` (the paper's), the division model
``tC = 1 / (1 + k2 rho^2 + ...)`` and the fisheye family ``tC = T(q rho^2 B^2) B`` (``T(z) =
tan(sqrt z) / sqrt z``, ``B = 1 + b2 rho^2 + ...``: the perspective view of a lens whose angle grows
as ``sqrt(q) rho B``), 1 to 4 terms.  With ``model="auto"`` each candidate is fitted
``folds`` times, each time without one fold of the lines (lines dealt to folds in order of their
distance from the centre, so that every fold spans the image), and scored by the weighted mean square
distance of the held-out samples from their own best straight line after the correction (pixels of
the distorted image).  Candidates are taken in order of size (fewest terms first, then polynomial,
fisheye, division at equal size: where the lines cannot tell two models apart, the lens's own
projection is preferred to its approximation); a later one replaces the one taken so far only when its
held-out score is lower by more than 0.5 % and by more than (0.003 px)^2 (a practical gain, not
a fit of what is left of the samples' own systematic error); a model of another family must also
show that gain across the held-out lines: their paired per-line differences sum to more than twice
their standard error (on a stereographic grid, exactly one division term, a three-term fisheye model
was otherwise taken for a 1 % gain that a few lines carried).  Within a family the larger model holds
the smaller one, and the test is not asked (on scene edges, where curved edges make the per-line
differences noisy, it kept the one-term polynomial).  A candidate that is not one-to-one
over the image is never chosen.  Within a family, a term that fails the same test ends the family's
search.  (Both thresholds were set on this project's rendered grids: 1 % kept a
two-term division model on an equisolid lens whose third term was worth 0.004 px; without the
absolute one a four-term model fitted the 0.002 px the extraction leaves on a noise-free image.)

Pure maths: no I/O, nothing printed.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .model import MAX_TERMS, MODELS, fisheye_factor, one_to_one_at

PARSIMONY = 0.995  # a larger model must lower the held-out mean square by more than 0.5 % ...
MIN_GAIN_PX = 0.003  # ... and by more than (0.003 px)^2: straighter by a practical amount, not
# by fitting what is left of the samples' own systematic error


class _Samples:
    """All lines' normalised samples concatenated, with their line index and weights."""

    def __init__(self, xs: list[np.ndarray], ws: list[np.ndarray]):
        self.x = np.concatenate(xs)
        self.w = np.concatenate(ws)
        self.lab = np.concatenate([np.full(len(x), i) for i, x in enumerate(xs)])
        self.n_lines = len(xs)
        self.s = np.sum(self.x * self.x, axis=1)

    def subset(self, keep_lines: np.ndarray, stride: int = 1) -> "_Samples":
        """The samples of the lines ``keep_lines`` (bool per line), every ``stride``-th of them."""
        out = object.__new__(_Samples)
        sel = keep_lines[self.lab]
        if stride > 1:
            sel &= (np.arange(len(sel)) % stride) == 0
        out.x, out.w, out.s = self.x[sel], self.w[sel], self.s[sel]
        _, out.lab = np.unique(self.lab[sel], return_inverse=True)
        out.n_lines = int(keep_lines.sum())
        return out


def factor_and_slope(model: str, coef: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``tC`` and ``d tC / d s`` at ``s = rho^2`` for normalised coefficients ``coef`` (after the 1)."""
    if model == "fisheye":
        return fisheye_factor(coef, s)
    P = np.polynomial.polynomial
    c = np.concatenate([[1.0], coef])
    p = P.polyval(s, c)
    dp = P.polyval(s, P.polyder(c)) if c.size > 1 else np.zeros_like(s)
    if model == "polynomial":
        return p, dp
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 / p, -dp / (p * p)


def _weighted_lines(u: np.ndarray, w: np.ndarray, lab: np.ndarray, n: int):
    """Weighted TLS line of every label: (mean (n, 2), unit normal (n, 2))."""
    sw = np.bincount(lab, w, n)
    sw = np.where(sw > 0, sw, 1.0)
    mx = np.bincount(lab, w * u[:, 0], n) / sw
    my = np.bincount(lab, w * u[:, 1], n) / sw
    dx, dy = u[:, 0] - mx[lab], u[:, 1] - my[lab]
    sxx = np.bincount(lab, w * dx * dx, n)
    syy = np.bincount(lab, w * dy * dy, n)
    sxy = np.bincount(lab, w * dx * dy, n)
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # major axis
    return np.stack([mx, my], -1), np.stack([-np.sin(ang), np.cos(ang)], -1)


def residuals(model: str, coef: np.ndarray, S: _Samples) -> np.ndarray:
    """Signed distances (normalised units of the distorted image) of the samples from their lines,
    times the square root of their weights.  Where the model is undefined (``tC <= 0`` or not
    finite at a sample) every residual is 1e3, so that the solver backs off."""
    tc, dtc = factor_and_slope(model, coef, S.s)
    if not np.all(np.isfinite(tc)) or np.any(tc <= 0):
        return np.full(len(S.s), 1e3)
    u = S.x * tc[:, None]
    # a first fit fixes the normals for the local scales |J n|, a second one uses them
    m, nrm = _weighted_lines(u, S.w, S.lab, S.n_lines)
    nn = nrm[S.lab]
    xn = np.sum(S.x * nn, axis=1)
    jn = tc[:, None] * nn + (2 * dtc * xn)[:, None] * S.x
    g2 = np.maximum(np.sum(jn * jn, axis=1), 1e-12)
    m, nrm = _weighted_lines(u, S.w / g2, S.lab, S.n_lines)
    # orient every normal like the uncorrected line's, so that the residuals are a smooth function of
    # the coefficients (a symmetric line's TLS normal is otherwise defined up to a sign flip)
    ref = getattr(S, "_ref", None)
    if ref is None or len(ref) != S.n_lines:
        ref = _weighted_lines(S.x, S.w, S.lab, S.n_lines)[1]
        S._ref = ref
    nrm = np.where((np.sum(nrm * ref, axis=1) < 0)[:, None], -nrm, nrm)
    nn = nrm[S.lab]
    delta = np.sum((u - m[S.lab]) * nn, axis=1)
    return np.sqrt(S.w / g2) * delta


def shifted(S: _Samples, d: np.ndarray) -> _Samples:
    """The same samples about a centre moved by ``d`` (normalised units)."""
    out = object.__new__(_Samples)
    out.x = S.x - np.asarray(d, dtype=float)
    out.w, out.lab, out.n_lines = S.w, S.lab, S.n_lines
    out.s = np.sum(out.x * out.x, axis=1)
    return out


def fit_center(model: str, n_terms: int, S: _Samples, coef0: np.ndarray, scale: float):
    """The model's coefficients and the distortion centre's shift (normalised) fitted together."""
    from scipy.optimize import least_squares

    def fun(p):
        return residuals(model, p[:n_terms], shifted(S, p[n_terms:]))

    sol = least_squares(fun, np.concatenate([coef0, [0.0, 0.0]]), loss="soft_l1", f_scale=scale,
                        xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=100 * (n_terms + 3))
    return sol.x[:n_terms], sol.x[n_terms:]


def one_to_one(model: str, coef: np.ndarray, rho_max: float) -> bool:
    """``rho tC(rho)`` increasing and ``tC`` positive on ``[0, rho_max]``."""
    s = np.linspace(0.0, rho_max, 257) ** 2
    return bool(np.all(one_to_one_at(*factor_and_slope(model, coef, s), s)))


def fit(model: str, n_terms: int, S: _Samples, starts: list[np.ndarray], scale: float, max_nfev: int | None = None):
    """Least-squares fit of one model from several starts; ``scale``: the soft-L1 knee (normalised)."""
    from scipy.optimize import least_squares

    best = None
    for x0 in starts:
        x0 = np.asarray(x0, dtype=float)
        try:
            sol = least_squares(lambda k: residuals(model, k, S), x0, loss="soft_l1", f_scale=scale,
                                x_scale=1.0, xtol=1e-10, ftol=1e-10, gtol=1e-10,
                                max_nfev=max_nfev or 100 * (n_terms + 1))
        except (ValueError, np.linalg.LinAlgError):
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None:
        raise InputError(f"refined fit of the {model} model with {n_terms} terms failed from every start")
    return best.x, best


def start_points(model: str, n_terms: int, poly_starts: list[np.ndarray]) -> list[np.ndarray]:
    """Starts of a model from polynomial estimates (the paper's methods): the division model's
    ``1 / (1 + l s)`` matches ``1 + k s`` to first order with ``l = -k``."""
    out = [np.zeros(n_terms)]
    for k in poly_starts:
        k = np.asarray(k, dtype=float)
        if model == "division":
            # 1 / (1 + k1 s + k2 s^2) = 1 - k1 s + (k1^2 - k2) s^2 + ...
            k = np.array([-k[0]] + ([k[0] ** 2 - k[1]] if k.size > 1 else []))
        elif model == "fisheye":
            # T(q s) = 1 + q s / 3 + 2 q^2 s^2 / 15 + ...: the lens's angle alone, B = 1
            k = np.array([3.0 * k[0]])
        z = np.zeros(n_terms)
        z[: min(n_terms, k.size)] = k[:n_terms]
        out.append(z)
    return out


def _better(score: float, than: float, pixel: float) -> bool:
    """A held-out mean square worth a larger model (see PARSIMONY, MIN_GAIN_PX)."""
    return score < PARSIMONY * than and than - score > (MIN_GAIN_PX * pixel) ** 2


def _gain_is_significant(current: np.ndarray, candidate: np.ndarray) -> bool:
    """Whether a candidate's held-out gain over the model taken so far holds across the lines: the
    paired per-line differences of their held-out squares sum to more than twice their standard
    error (the rule the camera calibration's model choice applies per view).  A gain a few lines
    carry is the noise of those lines, not a better model."""
    d = np.asarray(current) - np.asarray(candidate)
    if d.size < 3:
        return bool(d.sum() > 0)
    return bool(d.sum() > 2.0 * np.sqrt(d.size) * d.std(ddof=1))


def held_out_score(model: str, coef: np.ndarray, S: _Samples) -> float:
    """Weighted mean square distance (normalised units) of samples from their own lines."""
    r = residuals(model, coef, S)
    return float(np.sum(r * r) / np.sum(S.w))


def choose_model(S: _Samples, candidates, poly_starts, scale: float, rho_max: float, folds: int,
                 progress=None, pixel: float = 1e-3):
    """Fit every candidate on all lines and score it on held-out folds (see the module docstring).

    Returns (model, n_terms, coef, table) with ``table`` a list of per-candidate dicts.
    """
    dist = np.array([float(np.min(np.hypot(*S.x[S.lab == i].T))) for i in range(S.n_lines)])
    fold_of = np.empty(S.n_lines, dtype=int)
    fold_of[np.argsort(dist, kind="stable")] = np.arange(S.n_lines) % folds
    table = []
    stalled: set[str] = set()
    for ci, (model, n) in enumerate(candidates):
        if progress is not None:
            progress(ci, len(candidates))
        if model in stalled:  # a term that did not help: the larger models of the family are not tried
            continue
        starts = start_points(model, n, poly_starts)
        prev = [t for t in table if t["model"] == model]
        if prev:
            starts.append(np.concatenate([prev[-1]["coef"], [0.0]]))
        coef, sol = fit(model, n, S, starts, scale)
        ok = one_to_one(model, coef, rho_max)
        per_line = np.zeros(S.n_lines)  # each line's held-out sum of squares
        den = 0.0
        for f in range(folds):
            train = fold_of != f
            if train.sum() < 2 or (~train).sum() < 1:
                continue
            ck, _ = fit(model, n, S.subset(train), [coef], scale, max_nfev=20 * (n + 1))
            test = S.subset(~train)
            r = residuals(model, ck, test)
            per_line[np.nonzero(~train)[0]] += np.bincount(test.lab, r * r, test.n_lines)
            den += float(np.sum(test.w))
        score = float(per_line.sum()) / den if den > 0 else np.inf
        table.append({"model": model, "n_terms": n, "coef": coef, "held_out_ms": score, "one_to_one": ok,
                      "rms_all": float(np.sqrt(np.sum(sol.fun**2) / np.sum(S.w))),
                      "held_out_lines": per_line / den if den > 0 else per_line})
        best_fam = min((t["held_out_ms"] for t in prev), default=np.inf)
        if prev and not _better(score, best_fam, pixel):
            stalled.add(model)
    # fewest terms first (polynomial, fisheye, division at equal size); a larger model
    # is taken only when its held-out score beats the one taken so far by more than 0.5 % (another
    # family's: across the lines)
    pick = None
    rows = [t for t in table if t["one_to_one"] and np.isfinite(t["held_out_ms"])]
    for t in sorted(rows, key=lambda t: (t["n_terms"], MODELS.index(t["model"]))):
        if pick is None or (_better(t["held_out_ms"], pick["held_out_ms"], pixel)
                            and (t["model"] == pick["model"]
                                 or _gain_is_significant(pick["held_out_lines"], t["held_out_lines"]))):
            pick = t
    if pick is None:
        raise InputError("no candidate model is one-to-one over the image: the lines do not constrain the distortion")
    return pick["model"], pick["n_terms"], pick["coef"], table


def merge_collinear(S: _Samples, model: str, coef: np.ndarray, angle_deg: float = 1.5,
                    offset_px: float = 2.0) -> tuple[_Samples, int]:
    """Join lines that are pieces of one straight line after the correction (a line that leaves the
    image and comes back, or one cut where the extraction lost it).

    Two lines are joined when their corrected lines are parallel within ``angle_deg``, pass within
    ``offset_px`` (in units of the normalising radius / 500, about pixels) of each other's centre,
    and the joined samples' mean square distance from one line is at most 1.6 times the two lines'
    own (pooled) plus (0.05 px)^2 (exact points).  Greedy, most similar pair first.  Returns the samples with new
    line labels and the number of joins.
    """
    r = residuals(model, coef, S)
    own = np.bincount(S.lab, r * r, S.n_lines) / np.maximum(np.bincount(S.lab, S.w, S.n_lines), 1e-300)
    tc, _ = factor_and_slope(model, coef, S.s)
    u = S.x * tc[:, None]
    m, nrm = _weighted_lines(u, S.w, S.lab, S.n_lines)
    tol = offset_px / 500.0
    cosmax = np.cos(np.radians(angle_deg))
    par = np.abs(nrm @ nrm.T) >= cosmax
    off = np.abs(np.einsum("ik,ijk->ij", nrm, m[None, :, :] - m[:, None, :]))
    cand = np.argwhere(np.triu(par & (off <= tol) & (off.T <= tol), 1))
    if not len(cand):
        return S, 0
    order = np.argsort(off[cand[:, 0], cand[:, 1]] + off[cand[:, 1], cand[:, 0]])
    group = np.arange(S.n_lines)

    def root(i):
        while group[i] != i:
            i = group[i]
        return i

    wsum = np.bincount(S.lab, S.w, S.n_lines)
    joins = 0
    for a, b in cand[order]:
        ra, rb = root(a), root(b)
        if ra == rb:
            continue
        members = np.isin(np.array([root(i) for i in range(S.n_lines)]), (ra, rb))
        sel = members[S.lab]
        sub = object.__new__(_Samples)
        sub.x, sub.w, sub.s = S.x[sel], S.w[sel], S.s[sel]
        sub.lab = np.zeros(int(sel.sum()), dtype=int)
        sub.n_lines = 1
        rr = residuals(model, coef, sub)
        joint = float(np.sum(rr * rr) / np.sum(sub.w))
        pooled = float(np.sum(own[members] * wsum[members]) / np.sum(wsum[members]))
        if joint <= 1.6 * pooled + (0.05 / 500.0) ** 2:
            group[rb] = ra
            joins += 1
    if not joins:
        return S, 0
    roots = np.array([root(i) for i in range(S.n_lines)])
    _, new = np.unique(roots, return_inverse=True)
    out = object.__new__(_Samples)
    out.x, out.w, out.s = S.x, S.w, S.s
    out.lab = new[S.lab]
    out.n_lines = int(new.max()) + 1
    return out, joins


def refine(xs: list[np.ndarray], ws: list[np.ndarray], poly_starts: list[np.ndarray], model: str,
           n_terms: int | None, rho_max: float, folds: int = 5, progress=None, estimate_center: bool = False,
           pixel: float = 1e-3):
    """The refined estimate (module docstring).  ``xs``: normalised samples per line, ``ws``: their
    weights, ``poly_starts``: normalised polynomial estimates to start from, ``model``: "auto" or a
    family, ``n_terms``: None (choose) or fixed; ``estimate_center``: also fit the distortion centre
    (the model is chosen at the given centre, the centre and coefficients fitted together, and the
    model chosen once more about the new centre); ``pixel``: one pixel in normalised units.

    Returns (model, n_terms, coef, shift, info); ``shift``: the centre's move (normalised, (2,)).
    """
    S = _Samples(xs, ws)
    # the soft-L1 knee: 3 robust sigmas of the residuals at the best start
    best0 = min((np.resize(np.asarray(k, float), 2) for k in poly_starts), default=np.zeros(2),
                key=lambda k: float(np.sum(residuals("polynomial", k, S) ** 2)))
    r0 = residuals("polynomial", best0, S) / np.sqrt(np.maximum(S.w, 1e-12))
    sigma = 1.4826 * float(np.median(np.abs(r0 - np.median(r0))))
    # at least 0.05 px: on exact points a vanishing knee would make the loss an ill-conditioned L1
    scale = max(3.0 * sigma, 0.05 * pixel)
    families = MODELS if model == "auto" else (model,)
    sizes = range(1, MAX_TERMS + 1) if n_terms is None else (int(n_terms),)
    cands = [(m, n) for m in families for n in sizes]
    info: dict = {"soft_l1_scale_normalised": scale}
    shift = np.zeros(2)
    m, n, coef, table = _choose_and_fit(S, cands, poly_starts, scale, rho_max, folds, progress, info, pixel)
    if estimate_center:
        coef, shift = fit_center(m, n, S, coef, scale)
        if len(cands) > 1:
            m, n, coef, table = _choose_and_fit(shifted(S, shift), cands, [coef] + list(poly_starts) if m == "polynomial"
                                                else poly_starts, scale, rho_max, folds, progress, info, pixel)
            coef, d2 = fit_center(m, n, S, np.asarray(coef), scale)
            shift = d2
    cov = coefficient_covariance(m, np.asarray(coef, float), shifted(S, shift) if estimate_center else S)
    info["covariance_normalised_k"] = None if cov is None else cov.tolist()
    if table:
        info["candidates"] = [
            {"model": t["model"], "n_terms": t["n_terms"], "held_out_ms": t["held_out_ms"], "one_to_one": t["one_to_one"]}
            for t in table
        ]
        info["held_out"] = next(t["held_out_ms"] for t in table if t["model"] == m and t["n_terms"] == n)
    else:
        info["held_out"] = None
    return m, n, coef, shift, info


def _choose_and_fit(S, cands, poly_starts, scale, rho_max, folds, progress, info, pixel):
    """Choose among ``cands`` (when more than one), fit on every sample, join collinear pieces."""
    table: list = []
    if len(cands) == 1:
        m, n = cands[0]
        coef, _ = fit(m, n, S, start_points(m, n, poly_starts), scale)
    else:
        folds = int(min(folds, S.n_lines))
        # the choice on at most ~6000 samples (paired comparisons on the same samples stay precise)
        stride = max(1, int(np.ceil(len(S.s) / 6000)))
        m, n, coef, table = choose_model(S.subset(np.ones(S.n_lines, bool), stride), cands, poly_starts, scale,
                                         rho_max, folds, progress, pixel)
        coef, _ = fit(m, n, S, [coef], scale)  # the chosen model on every sample
        info["folds"] = folds
        info["choice_sample_stride"] = stride
    S2, merged = merge_collinear(S, m, coef)
    info["lines_merged"] = merged
    if merged:
        coef, _ = fit(m, n, S2, [coef], scale)
        S.lab, S.n_lines = S2.lab, S2.n_lines  # later fits (the centre) see the joined lines
    return m, n, coef, table


def coefficient_covariance(model: str, coef: np.ndarray, S: _Samples) -> np.ndarray | None:
    """Covariance of the fitted coefficients (the distortion centre held fixed), or None where the
    lines do not determine them.

    The Gauss-Newton covariance ``s^2 (J^T J)^-1`` (``J`` by central differences of
    :func:`residuals`; ``s^2`` the residuals' mean square with ``n - p - 2 L`` degrees of freedom:
    every line's two parameters are fitted too), inflated where the samples of a line share
    errors: the line-clustered sandwich ``B^-1 M B^-1 L / (L - 1)`` (``B = J^T J``, ``M`` the sum
    over lines of ``(J_l^T r_l)(J_l^T r_l)^T``) measures that, and the covariance is scaled by its
    mean ratio to the plain one where that exceeds 1 (the sandwich alone runs low with a few dozen
    lines: on 14 lines of white noise its 95 % ellipses held 80 % of the errors).
    """
    L = S.n_lines
    r0 = residuals(model, coef, S)
    dof = len(r0) - len(coef) - 2 * L
    if L < 3 or dof < 1:
        return None
    J = np.empty((len(r0), len(coef)))
    for i in range(len(coef)):
        h = 1e-6 * max(1.0, abs(coef[i]))
        e = np.zeros(len(coef))
        e[i] = h
        J[:, i] = (residuals(model, coef + e, S) - residuals(model, coef - e, S)) / (2 * h)
    B = J.T @ J
    if not np.all(np.isfinite(B)) or np.linalg.cond(B) > 1e14:
        return None
    Binv = np.linalg.inv(B)
    plain = Binv * float(r0 @ r0) / dof
    g = np.stack([np.bincount(S.lab, J[:, i] * r0, L) for i in range(len(coef))], 1)  # (L, p)
    clustered = Binv @ (g.T @ g) @ Binv * (L / (L - 1))
    ratio = float(np.trace(np.linalg.solve(plain, clustered))) / len(coef)
    return plain * max(1.0, ratio)
