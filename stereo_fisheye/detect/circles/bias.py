"""Bias-corrected circle centres through a lens model (Zhao 2019 §4.1: the centre of an imaged ellipse is not the image of the circle's centre).

The centre of the ellipse fitted to a circle's image is not the image of the circle's centre:
perspective moves it towards the vanishing line, and a fisheye lens, whose scale changes across
even a small circle, moves it much more.  Here each circle is fitted *in space*: its edge points
are unprojected to rays with ``camera.unproject``, and the circle of the target's known radius,
lying in the board plane, whose rim best explains those rays is found (Gauss-Newton on its 3-D
centre, the plane's normal taken from a pose fit of the whole board).  The corrected image
position is ``camera.project`` of that 3-D centre.  Pure maths; no file I/O.
"""

from __future__ import annotations

import numpy as np

from ...camera import CameraModel
from ...geometry.rigid import rigid_fit
from ...geometry.so3 import rodrigues, skew


def _refine_pose(R, t, B, V, iterations: int = 15):
    """Gauss-Newton on the unit-ray differences ``normalise(R B + t) - V``; ``(None, None)`` on failure."""
    for _ in range(iterations):
        RB = B @ R.T
        P = RB + t
        nP = np.linalg.norm(P, axis=1)
        if not np.all(nP > 0):
            return None, None
        p = P / nP[:, None]
        r = p - V
        # d p / d P = (I - p p^T) / |P|;  d P / d omega = -[R B]_x (left perturbation), d P / d t = I
        Jn = (np.eye(3)[None] - p[:, :, None] * p[:, None, :]) / nP[:, None, None]
        S = -skew(RB)
        J = np.concatenate([Jn @ S, Jn], axis=2).reshape(-1, 6)
        H = J.T @ J
        g = J.T @ r.reshape(-1)
        try:
            dx = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(6), g)
        except np.linalg.LinAlgError:
            return None, None
        R = rodrigues(dx[:3]) @ R
        t = t + dx[3:]
        if np.linalg.norm(dx[:3]) < 1e-10 and np.linalg.norm(dx[3:]) < 1e-10 * max(np.linalg.norm(t), 1e-9):
            break
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return None, None
    return R, t


def edge_rays(camera: CameraModel, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rays (n, K, 3), valid (n, K))``: ``camera.unproject_valid`` of edge points (n, K, 2), the
    one unprojection that :func:`board_pose` and :func:`fit_circles_in_space` share."""
    n, K = edges.shape[:2]
    r, ok = camera.unproject_valid(edges.reshape(-1, 2), nan_ok=True)
    return r.reshape(n, K, 3), ok.reshape(n, K)


def board_pose(camera: CameraModel, board_pts: np.ndarray, centres: np.ndarray, erays: tuple,
               w: np.ndarray, radius: float):
    """Pose ``(R, t)`` of the board (``X_cam = R X_board + t``) from circle centres and edges.

    ``erays``: the edge points' :func:`edge_rays`.  Initial guess: each circle's distance from its
    angular radius (largest over its edge rays), then a rigid fit of the board points to those 3-D
    points; refined by least squares on the angles between the rays of the ellipse centres and of
    the posed board points.  Returns ``(R, t, rms_px)`` or ``None`` when too few rays are valid or
    the fit fails.
    """
    er, eok = erays
    rays, ok = camera.unproject_valid(centres, nan_ok=True)
    n, K = er.shape[:2]
    eok = eok & (w > 0)
    cosang = np.einsum("nkc,nc->nk", np.nan_to_num(er), np.nan_to_num(rays))
    ang = np.arccos(np.clip(cosang, -1, 1))
    ang = np.where(eok, ang, np.nan)
    good = ok & (eok.sum(1) >= K // 3)
    if good.sum() < 4:
        return None
    amax = np.where(eok, ang, -1.0).max(axis=1)
    dist = radius / np.tan(np.clip(amax, 1e-6, 1.5))
    X = rays * dist[:, None]
    R0, t0 = rigid_fit(board_pts[good], X[good])
    B = board_pts[good]
    V = rays[good]

    R, t = _refine_pose(R0, t0, B, V)
    if R is None:
        return None
    q = camera.project(board_pts @ R.T + t, nan_ok=True)
    err = np.linalg.norm(q - centres, axis=1)
    rms = float(np.sqrt(np.nanmean(err[good] ** 2))) if np.isfinite(err[good]).any() else np.inf
    return R, t, rms


def fit_circles_in_space(erays: tuple, w: np.ndarray, C0: np.ndarray, normal: np.ndarray, radius: float,
                         iterations: int = 8):
    """3-D centres (n, 3) of circles of ``radius`` in planes of ``normal`` fitted to edge rays.

    ``erays``: the edge points' :func:`edge_rays`.  Minimises, per circle, the sum over its edge
    points of ``(|X_k - C| - radius)^2`` where ``X_k`` is the intersection of edge ray ``k`` with
    the plane through ``C`` (normal ``normal``), by batched Gauss-Newton from ``C0``.  Returns
    ``(C, ok)``.
    """
    e, eok = erays
    n, K = e.shape[:2]
    e = np.nan_to_num(e)
    wk = w * eok
    nrm = normal / np.linalg.norm(normal)
    ne = e @ nrm  # (n, K)
    wk = np.where(np.abs(ne) > 1e-6, wk, 0.0)
    ne = np.where(np.abs(ne) > 1e-6, ne, 1.0)
    C = C0.astype(np.float64).copy()
    I3 = np.eye(3)
    for _ in range(iterations):
        lam = (C @ nrm)[:, None] / ne  # (n, K)
        X = lam[..., None] * e
        d = X - C[:, None, :]
        dn = np.linalg.norm(d, axis=-1)
        dn_s = np.maximum(dn, 1e-12)
        f = dn - radius
        # d f / d C = (d / |d|)^T (e n^T / (n.e) - I)
        u = d / dn_s[..., None]
        # u^T (e n^T / (n.e) - I) = ((u.e) / (n.e)) n^T - u^T
        J = ((u * e).sum(-1) / ne)[..., None] * nrm - u
        Jw = J * wk[..., None]
        JtJ = np.matmul(Jw.transpose(0, 2, 1), J) + 1e-18 * I3
        Jtf = (Jw * f[..., None]).sum(1)
        try:
            step = np.linalg.solve(JtJ, -Jtf[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return C, np.zeros(n, bool)
        C = C + step
        if np.all(np.abs(step) < 1e-9 * np.maximum(np.linalg.norm(C, axis=1, keepdims=True), 1e-9)):
            break
    ok = np.all(np.isfinite(C), axis=1) & (wk.sum(1) >= 6)
    return C, ok
