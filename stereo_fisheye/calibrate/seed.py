"""Automatic starting values of a calibration, as in Zhao 2019 §4.2-4.3 (internal module).

Intrinsics (§4.2)
    principal point at the image centre (eq 17; in this package's pixel convention the centre of
    a w x h image is ((w - 1) / 2, (h - 1) / 2)); the pixel scale from the image size and a field
    of view guess (eq 18); k1, k2 from a least-squares fit of r = k1 theta + k2 theta^3 to the
    equidistant curve r = f theta sampled over 0-75 degrees, k3..k5 = 0.

    Eq 18 divides the half width by the half field of view for ``mu`` and the half height for
    ``mv``; for a circular fisheye image both are the image-circle radius, so here both scales are
    ``min(w, h) / 2 / (f * fov / 2)`` (square pixels; the aspect is refined later).  The focal
    length ``f`` is the unit of r (f = 1): only k_i * mu is observable and ``mu`` stays fixed at
    its seed value (the scale gauge).

Board poses (§4.3)
    a 2-D DLT (homography, eq 19) from the ~9 centres nearest the principal point, each lifted to
    a ray through the seed model, decomposed to rotation and translation (eqs 20-27).  The rays
    are first turned so that their mean is the optical axis of a virtual camera (boards far off
    axis, even beyond 90 degrees, stay well conditioned); the decomposition is the orthonormal
    (polar) one of ``[h1 h2 h1 x h2]``, robust to noise, instead of the paper's angle formulas.
"""

from __future__ import annotations

import numpy as np

from ..geometry.homography import homography, pose_from_homography
from ..geometry.so3 import rodrigues, rotation_between
from ..models.base import LensModel
from ..models.registry import get_model

SEED_FOVS = (100.0, 130.0, 160.0, 190.0, 220.0)  # degrees: guesses tried, best residual wins


N_CENTRAL = 9
_Z = np.array([0.0, 0.0, 1.0])  # the optical axis


def seed_kannala_brandt(image_size: tuple[int, int], fov_deg: float, n_terms: int = 5,
                        f: float = 1.0) -> tuple[LensModel, np.ndarray]:
    """The paper's seed camera: kannala_brandt with ``n_terms`` terms (eq 17, 18, §4.2 fit)."""
    w, h = image_size
    half = np.radians(fov_deg) / 2
    m = (min(w, h) / 2) / (f * half)  # eq 18, image circle inscribed in the shorter side
    th = np.radians(np.linspace(0.0, 75.0, 76))
    A = np.stack([th, th**3], axis=1)
    k12 = np.linalg.lstsq(A, f * th, rcond=None)[0]  # r = k1 t + k2 t^3 fitted to r = f t
    k = np.zeros(n_terms)
    k[: min(2, n_terms)] = k12[: min(2, n_terms)]
    lens = get_model("kannala_brandt", n_terms=n_terms)
    return lens, np.concatenate([k, [m, m, (w - 1) / 2.0, (h - 1) / 2.0]])


def _principal_point(lens: LensModel, params: np.ndarray) -> np.ndarray:
    """(u0, v0) by name (not every model ends with them: the spline's control values follow)."""
    names = lens.param_names
    return np.array([params[names.index("u0")], params[names.index("v0")]]) if "u0" in names else params[-2:]


def seed_pose(q: np.ndarray, X: np.ndarray, lens: LensModel, params: np.ndarray,
              n_central: int = N_CENTRAL, principal_point: np.ndarray | None = None):
    """Pose of one view from its ~9 centres nearest the principal point (§4.3).

    Returns ``(R, t)`` or None when the points cannot give a pose (fewer than 4 that unproject,
    collinear, or rays spread over more than a hemisphere).
    """
    pp = principal_point if principal_point is not None else _principal_point(lens, params)
    order = np.argsort(np.hypot(q[:, 0] - pp[0], q[:, 1] - pp[1]))
    for subset in (order[:n_central], order):
        v, ok = lens.unproject(q[subset], params)
        if ok.sum() < 4:
            continue
        v, Xs = v[ok], X[subset][ok]
        m = v.mean(axis=0)
        if np.linalg.norm(m) < 1e-6:
            continue
        Rv = rotation_between(m / np.linalg.norm(m), _Z)
        w = v @ Rv.T
        if np.any(w[:, 2] <= 0.05):
            continue
        H = homography(Xs[:, :2], w[:, :2] / w[:, 2:])
        if H is None:
            continue
        R, t = pose_from_homography(H)
        return Rv.T @ R, Rv.T @ t
    return None


def seed_poses(qs: list[np.ndarray], Xs: list[np.ndarray], lens: LensModel, params: np.ndarray,
               n_central: int = N_CENTRAL) -> list:
    """:func:`seed_pose` for many views at once (one unprojection, batched DLT and decomposition).

    Views with fewer than ``n_central`` points, or whose central points are degenerate, go through
    :func:`seed_pose` one by one.  Returns ``(R, t)`` or None per view.
    """
    return seed_poses_many(qs, Xs, [(lens, params)], n_central)[0]


def seed_poses_many(qs: list[np.ndarray], Xs: list[np.ndarray], cameras: list, n_central: int = N_CENTRAL) -> list:
    """:func:`seed_poses` of the same views through each of several seed cameras ``(lens, params)``
    (e.g. the field-of-view guesses), every camera's views in one batched DLT and decomposition.
    Returns one list of ``(R, t)`` or None per view, per camera."""
    outs: list = [[None] * len(qs) for _ in cameras]
    batch = [i for i, q in enumerate(qs) if q.shape[0] >= n_central]
    singles: list = [[i for i, q in enumerate(qs) if q.shape[0] < n_central] for _ in cameras]
    if batch:
        near: dict = {}  # the central points of each view, per principal point
        rays, oks, sel_X = [], [], []
        for lens, params in cameras:
            pp = _principal_point(lens, params)
            key = tuple(pp)
            if key not in near:
                idx = [np.argsort(np.hypot(*(qs[i] - pp).T))[:n_central] for i in batch]
                near[key] = (np.stack([qs[i][j] for i, j in zip(batch, idx)]),
                             np.stack([Xs[i][j] for i, j in zip(batch, idx)]))
            sel_q, sX = near[key]
            v, ok = lens.unproject(sel_q.reshape(-1, 2), params)
            rays.append(v.reshape(len(batch), n_central, 3))
            oks.append(ok.reshape(len(batch), n_central).all(axis=1))
            sel_X.append(sX)
        Rc, tc, ok = _dlt_poses(np.concatenate(rays), np.concatenate(sel_X), np.concatenate(oks), n_central)
        for c in range(len(cameras)):
            for j, i in enumerate(batch):
                k = c * len(batch) + j
                if ok[k]:
                    outs[c][i] = (Rc[k], tc[k])
                else:
                    singles[c].append(i)
    for c, (lens, params) in enumerate(cameras):
        for i in singles[c]:
            outs[c][i] = seed_pose(qs[i], Xs[i], lens, params, n_central)
    return outs


def _dlt_poses(v: np.ndarray, sel_X: np.ndarray, ok: np.ndarray, n_central: int):
    """Board poses ``(R (V, 3, 3), t (V, 3), ok (V,))`` of V views from their central rays v (V, n, 3)
    and board points (V, n, 3): rays turned onto a virtual axis, Hartley-normalised DLT, polar
    decomposition (:func:`seed_pose`'s steps, batched)."""
    V = v.shape[0]
    m = np.nanmean(v, axis=1)
    nm = np.linalg.norm(m, axis=1)
    ok = ok & np.isfinite(nm) & (nm > 1e-6)
    Rv = rotation_between(np.where(ok[:, None], m / np.where(ok, nm, 1.0)[:, None], _Z), _Z)
    w = np.einsum("vij,vnj->vni", Rv, np.where(ok[:, None, None], v, [0.0, 0.0, 1.0]))
    ok &= np.all(w[:, :, 2] > 0.05, axis=1)
    xy = w[:, :, :2] / w[:, :, 2:]
    src = sel_X[:, :, :2]
    # Hartley normalisation per view
    cs, cd = src.mean(1, keepdims=True), xy.mean(1, keepdims=True)
    ss = np.sqrt(2) / np.maximum(np.sqrt(np.mean(np.sum((src - cs) ** 2, -1), 1)), 1e-300)[:, None, None]
    sd = np.sqrt(2) / np.maximum(np.sqrt(np.mean(np.sum((xy - cd) ** 2, -1), 1)), 1e-300)[:, None, None]
    a, b = (src - cs) * ss, (xy - cd) * sd
    M = np.zeros((V, 2 * n_central, 9))
    M[:, 0::2, 0:2] = a
    M[:, 0::2, 2] = 1
    M[:, 0::2, 6:8] = -b[:, :, :1] * a
    M[:, 0::2, 8] = -b[:, :, 0]
    M[:, 1::2, 3:5] = a
    M[:, 1::2, 5] = 1
    M[:, 1::2, 6:8] = -b[:, :, 1:] * a
    M[:, 1::2, 8] = -b[:, :, 1]
    _, sv, vt = np.linalg.svd(M, full_matrices=False)
    ok &= sv[:, 7] > 1e-9 * sv[:, 0]
    Hn = vt[:, -1].reshape(V, 3, 3)

    def T(c, s):
        t = np.zeros((V, 3, 3))
        t[:, 0, 0] = t[:, 1, 1] = s[:, 0, 0]
        t[:, 0, 2], t[:, 1, 2] = -s[:, 0, 0] * c[:, 0, 0], -s[:, 0, 0] * c[:, 0, 1]
        t[:, 2, 2] = 1
        return t

    H = np.linalg.inv(T(cd, sd)) @ Hn @ T(cs, ss)
    h1, h2, h3 = H[:, :, 0], H[:, :, 1], H[:, :, 2]
    lam = 2.0 / (np.linalg.norm(h1, axis=1) + np.linalg.norm(h2, axis=1))
    lam = np.where(h3[:, 2] * lam < 0, -lam, lam)
    r1, r2 = lam[:, None] * h1, lam[:, None] * h2
    Mr = np.stack([r1, r2, np.cross(r1, r2)], axis=2)
    u, _, wt = np.linalg.svd(Mr)
    R = u @ wt
    t = lam[:, None] * h3
    Rc = np.swapaxes(Rv, 1, 2) @ R
    tc = np.einsum("vji,vj->vi", Rv, t)
    ok &= np.all(np.isfinite(Rc), axis=(1, 2)) & (np.linalg.det(R) > 0)
    return Rc, tc, ok


def pose_candidates(q: np.ndarray, X: np.ndarray, lens: LensModel, params: np.ndarray,
                    board_centre: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Alternative seeds for a view whose first seed fits badly (a robust decomposition).

    The homography of a small, tilted patch leaves the sign of the tilt nearly undetermined (the
    planar pose ambiguity).  Candidates: the ~9-centre seed and the all-points seed, each with its
    twin whose board normal is mirrored about the line of sight to the board centre.
    """
    out = []
    for n in (N_CENTRAL, q.shape[0]):
        p = seed_pose(q, X, lens, params, n_central=n)
        if p is None:
            continue
        R, t = p
        out.append((R, t))
        c = R @ board_centre + t
        d = c / max(np.linalg.norm(c), 1e-300)
        nrm = R[:, 2]
        n2 = 2 * (nrm @ d) * d - nrm  # the normal mirrored about the line of sight
        axis = np.cross(nrm, n2)
        s = np.linalg.norm(axis)
        if s < 1e-9:
            continue
        ang = np.arctan2(s, nrm @ n2)
        k = axis / s
        Q = rodrigues(k * ang)
        R2 = Q @ R
        out.append((R2, c - R2 @ board_centre))  # turned about the board centre
    return out
