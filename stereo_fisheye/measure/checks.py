"""Geometric checks of a measured target: distances between all pairs of points, straightness of rows,
planarity, rigid shape, and the paper's image-space collinearity (Zhao §4.6), each with its
uncertainty."""

from __future__ import annotations

import numpy as np

from ..detect.detection import Detection
from ..errors import StereoFisheyeError
from ..geometry.rigid import rigid_fit
from ..rig import StereoRig
from ..targets import PlanarTarget
from .triangulate import Triangulation

MAX_PAIRS = 200_000  # distances computed per pair; beyond it a seeded random subset of pairs


Z95 = 1.959963984540054  # two-sided 95 % quantile of the normal distribution


CHI2_1_MEDIAN = 0.454936423119572  # median of chi-square with 1 degree of freedom


CHI2_1_REJECT = 15.136705226623606  # chi-square(1) quantile 0.9999: outlier threshold


class _Cov:
    """The joint covariance of the measured points in factored form.

    ``Cov(X_i, X_j) = delta_ij P_i + S_i Sigma S_j^T``: block-diagonal pixel noise ``P`` (n, 3, 3)
    plus the shared calibration part (``S`` (n, 3, K), ``Sigma`` (K, K)), never formed as a
    (3n, 3n) matrix.
    """

    def __init__(self, tri: Triangulation, index: np.ndarray):
        self.P = tri.covariance_pixel[index]  # type: ignore[index]
        if tri.calibration_jacobian is not None:
            Sig = tri.calibration_param_covariance
            # Sigma = L L^T (eigen-decomposition: Sigma may be singular, e.g. fixed parameters)
            w, V = np.linalg.eigh(0.5 * (Sig + Sig.T))  # type: ignore[operator]
            keep = w > 1e-300
            L = V[:, keep] * np.sqrt(w[keep])
            self.F = tri.calibration_jacobian[index] @ L  # (n, 3, r):  S_i L
        else:
            self.F = np.zeros((len(index), 3, 0))

    def scalar(self, a: np.ndarray, idx: np.ndarray):
        """Covariance of scalars ``y_k = a_k . X_{idx_k}``: (diagonal-by-point part, factor F).

        Returns ``(D, F)`` with ``Cov(y) = D + F F^T``; ``D`` (m, m) is non-zero only between
        scalars of the same point.
        """
        pa = np.einsum("ki,kij,kj->k", a, self.P[idx], a)
        m = len(idx)
        D = np.zeros((m, m))
        same = idx[:, None] == idx[None, :]
        if np.any(same & ~np.eye(m, dtype=bool)):
            D = np.where(same, np.einsum("ki,kij,lj->kl", a, self.P[idx], a) * same, 0.0)
        else:
            D[np.arange(m), np.arange(m)] = pa
        F = np.einsum("ki,kir->kr", a, self.F[idx])
        return D, F

    def expected_ssq(self, a: np.ndarray, idx: np.ndarray, design: np.ndarray) -> float:
        """Expected sum of squared residuals of a least-squares fit of scalars ``y = a . X`` to
        ``design`` (m, p), under this covariance alone: ``tr((I - H) Cov(y))``."""
        D, F = self.scalar(a, idx)
        Q, _ = np.linalg.qr(design)
        tr = np.trace(D) + np.sum(F * F)
        QF = Q.T @ F
        tr_h = np.trace(Q.T @ D @ Q) + np.sum(QF * QF)
        return float(max(tr - tr_h, 0.0))


def _pca(X: np.ndarray):
    c = X.mean(axis=0)
    _, s, vt = np.linalg.svd(X - c, full_matrices=False)
    return c, s, vt


def _line_check(X: np.ndarray, idx: np.ndarray, cov: _Cov | None) -> dict:
    """Straightness of points X[idx] (n >= 3): distances to the total-least-squares line."""
    P = X[idx]
    c, _, vt = _pca(P)
    d = vt[0]
    rel = P - c
    perp = rel - np.outer(rel @ d, d)
    dist = np.linalg.norm(perp, axis=1)
    out = {"n": int(len(idx)), "rms_mm": 1e3 * float(np.sqrt(np.mean(dist**2))), "max_mm": 1e3 * float(dist.max())}
    if cov is not None:
        s = rel @ d
        design = np.stack([np.ones_like(s), s], 1)
        e = 0.0
        for nrm in (vt[1], vt[2]):
            e += cov.expected_ssq(np.broadcast_to(nrm, P.shape), idx, design)
        out["expected_rms_mm"] = 1e3 * float(np.sqrt(e / len(idx)))
    return out


def _plane_check(X: np.ndarray, idx: np.ndarray, cov: _Cov | None) -> dict:
    P = X[idx]
    c, _, vt = _pca(P)
    nrm = vt[2]
    h = (P - c) @ nrm
    out = {"n": int(len(idx)), "rms_mm": 1e3 * float(np.sqrt(np.mean(h**2))), "max_mm": 1e3 * float(np.abs(h).max()),
           "normal": nrm.tolist()}
    if cov is not None:
        design = np.stack([np.ones(len(idx)), (P - c) @ vt[0], (P - c) @ vt[1]], 1)
        e = cov.expected_ssq(np.broadcast_to(nrm, P.shape), idx, design)
        out["expected_rms_mm"] = 1e3 * float(np.sqrt(e / len(idx)))
    return out


def _shape_check(X: np.ndarray, P_board: np.ndarray, cov: _Cov | None):
    """Per-point distance (m) from the target after the best rigid fit, and its summary."""
    R, t = rigid_fit(P_board, X)
    fitted = P_board @ R.T + t
    e = X - fitted
    dist = np.linalg.norm(e, axis=1)
    n = len(X)
    out = {"rms_mm": 1e3 * float(np.sqrt(np.mean(dist**2))), "max_mm": 1e3 * float(dist.max()),
           "board_in_left": {"R": R.tolist(), "t": t.tolist()}}
    if cov is not None:
        # residual of a 6-parameter rigid fit, linearised: design columns [I, -[p]x] per point
        idx = np.repeat(np.arange(n), 3)
        a = np.tile(np.eye(3), (n, 1))
        p = fitted - fitted.mean(axis=0)
        design = np.zeros((3 * n, 6))
        design[:, :3] = a
        for k in range(n):
            px, py, pz = p[k]
            design[3 * k : 3 * k + 3, 3:] = -np.array([[0.0, -pz, py], [pz, 0.0, -px], [-py, px, 0.0]])
        out["expected_rms_mm"] = 1e3 * float(np.sqrt(cov.expected_ssq(a, idx, design) / n))
    return dist, out


def _distance_table(X: np.ndarray, P_board: np.ndarray, ids: np.ndarray, tri: Triangulation | None,
                    index: np.ndarray, max_pairs: int, seed: int = 0) -> dict:
    n = len(X)
    i, j = np.triu_indices(n, 1)
    if i.size > max_pairs:
        sel = np.sort(np.random.default_rng(seed).choice(i.size, max_pairs, replace=False))
        i, j = i[sel], j[sel]
    dv = X[i] - X[j]
    dm = np.linalg.norm(dv, axis=1)
    dt = np.linalg.norm(P_board[i] - P_board[j], axis=1)
    err = dm - dt
    out = {"id_a": ids[i], "id_b": ids[j], "measured_m": dm, "true_m": dt, "error_m": err}
    if tri is not None and tri.covariance_pixel is not None:
        g = dv / dm[:, None]
        Cp = tri.covariance_pixel[index]
        var = np.einsum("ki,kij,kj->k", g, Cp[i], g) + np.einsum("ki,kij,kj->k", g, Cp[j], g)
        if tri.calibration_jacobian is not None:
            S = tri.calibration_jacobian[index]
            h = np.einsum("ki,kip->kp", g, S[i] - S[j])
            var = var + np.einsum("kp,pq,kq->k", h, tri.calibration_param_covariance, h)
        out["sigma_m"] = np.sqrt(np.clip(var, 0, None))
    return out


def _distance_summary(tab: dict) -> dict:
    e = tab["error_m"]
    if e.size == 0:
        return {"n": 0}
    a = np.abs(e)
    rel = 100.0 * e / tab["true_m"]
    s = {
        "n": int(e.size),
        "mean_abs_mm": 1e3 * float(a.mean()),
        "rms_mm": 1e3 * float(np.sqrt(np.mean(e**2))),
        "p95_abs_mm": 1e3 * float(np.percentile(a, 95)),
        "max_abs_mm": 1e3 * float(a.max()),
        "mean_mm": 1e3 * float(e.mean()),
        "mean_abs_pct": float(np.abs(rel).mean()),
        "max_abs_pct": float(np.abs(rel).max()),
    }
    # scale error: measured = (1 + k) * true, least squares
    dt = tab["true_m"]
    k = float(np.sum(e * dt) / np.sum(dt * dt))
    s["scale_error_ppm"] = 1e6 * k
    if "sigma_m" in tab:
        sg = tab["sigma_m"]
        s["predicted_rms_mm"] = 1e3 * float(np.sqrt(np.mean(sg**2)))
        s["median_sigma_mm"] = 1e3 * float(np.median(sg))
        with np.errstate(divide="ignore", invalid="ignore"):
            z = e / sg
        s["coverage_95"] = float(np.mean(a <= Z95 * sg))
        s["z_rms"] = float(np.sqrt(np.mean(z[np.isfinite(z)] ** 2))) if np.isfinite(z).any() else float("nan")
    return s


def _collinearity(rig: StereoRig, dets: tuple, target: PlanarTarget, cov: dict) -> dict:
    """The paper's image-space collinearity on both sides (when rectify.py provides it)."""
    try:
        from ..rectify.collinearity import collinearity
    except ImportError:
        return {"available": False}
    out: dict = {}
    for side, cam, det in (("left", rig.left, dets[0]), ("right", rig.right, dets[1])):
        try:
            c = collinearity(cam, det, target)
        except StereoFisheyeError as exc:
            out[side] = {"error": str(exc)}
            continue
        out[side] = {
            "rows_px": float(c.rows), "cols_px": float(c.cols), "overall_px": float(c.overall),
            "max_px": float(c.max_distance), "n_points": int(c.n_points), "n_excluded": int(c.n_excluded),
            "row_std_px": np.asarray(c.row_std).tolist(), "col_std_px": np.asarray(c.col_std).tolist(),
        }
        C = cov.get(side)
        if C is not None and np.all(np.isfinite(C)):
            exp = _collinearity_expected(cam, c.output_camera, det, target, np.asarray(C, float))
            out[side].update({"expected_rows_px": exp[0], "expected_cols_px": exp[1], "expected_px": exp[2]})
    return out


def _collinearity_expected(cam, out_cam, det: Detection, target: PlanarTarget, cov):
    """What the pooled line-fit standard deviations of :func:`stereo_fisheye.collinearity` would
    be from detection noise alone, by linear propagation: each centre's own noise (``cov``: (N, 2, 2)
    px^2 in the order of ``det``'s points, or one sigma in px per axis for all) carried into the
    corrected image (central-difference Jacobian of the correction), its component across the fitted
    line, and the line fit's own two parameters.

    Returns (rows, cols, overall) in corrected-image pixels.
    """
    def correct(q):
        return out_cam.project(cam.unproject(q, nan_ok=True), nan_ok=True)

    q = det.points
    C = np.asarray(cov, float)
    if C.ndim == 0:
        C = np.broadcast_to(float(C) ** 2 * np.eye(2), (len(q), 2, 2))
    c = correct(q)
    h = 0.25
    Ju = (correct(q + [h, 0.0]) - correct(q - [h, 0.0])) / (2 * h)
    Jv = (correct(q + [0.0, h]) - correct(q - [0.0, h])) / (2 * h)
    pos = {int(i): k for k, i in enumerate(det.ids)}
    lines = target.lines()
    res = []
    for group in (lines[: target.rows], lines[target.rows :]):
        e_all, dof_all = 0.0, 0
        for line in group:
            k = np.array([pos[int(i)] for i in line if int(i) in pos], dtype=int)
            k = k[np.all(np.isfinite(c[k]), axis=1) & np.all(np.isfinite(Ju[k]), axis=1) & np.all(np.isfinite(Jv[k]), axis=1)]
            if k.size < 3:
                continue
            ck = c[k] - c[k].mean(axis=0)
            _, _, vt = np.linalg.svd(ck, full_matrices=False)
            d, nrm = vt[0], vt[1]
            a = np.stack([Ju[k] @ nrm, Jv[k] @ nrm], axis=1)  # d(across-line offset) / d(u, v)
            var = np.einsum("ki,kij,kj->k", a, C[k], a)
            design = np.stack([np.ones(k.size), ck @ d], 1)
            Q, _ = np.linalg.qr(design)
            lev = np.sum(Q * Q, axis=1)
            e_all += float(np.sum(var * (1 - lev)))
            dof_all += k.size - 2
        res.append((e_all, dof_all))
    pooled = [float(np.sqrt(e / n)) if n else float("nan") for e, n in res]
    e_t, n_t = res[0][0] + res[1][0], res[0][1] + res[1][1]
    return pooled[0], pooled[1], float(np.sqrt(e_t / n_t)) if n_t else float("nan")
