"""Homographies of a plane: the normalised DLT fit (Hartley's conditioning) and the plane's pose
from its homography (Zhao 2019, eqs 20-27, with the rotation made orthonormal by its polar factor)."""

from __future__ import annotations

import numpy as np

from .so3 import nearest_rotation


def _normalise(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = p.mean(axis=0)
    d = np.sqrt(np.mean(np.sum((p - c) ** 2, axis=1)))
    s = np.sqrt(2) / max(d, 1e-300)
    T = np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])
    return (p - c) * s, T


def homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """DLT homography (eq 19) mapping ``src`` (n, 2) to ``dst`` (n, 2); None when degenerate."""
    if src.shape[0] < 4:
        return None
    a, Ta = _normalise(src)
    b, Tb = _normalise(dst)
    n = a.shape[0]
    M = np.zeros((2 * n, 9))
    M[0::2, 0:2] = a
    M[0::2, 2] = 1
    M[0::2, 6:8] = -b[:, :1] * a
    M[0::2, 8] = -b[:, 0]
    M[1::2, 3:5] = a
    M[1::2, 5] = 1
    M[1::2, 6:8] = -b[:, 1:] * a
    M[1::2, 8] = -b[:, 1]
    _, s, vt = np.linalg.svd(M, full_matrices=False)
    # 8 constraints are needed: a (near) collinear point set leaves the solution undetermined
    if s[7] <= 1e-9 * s[0]:
        return None
    H = np.linalg.inv(Tb) @ vt[-1].reshape(3, 3) @ Ta
    return H / np.linalg.norm(H)


def pose_from_homography(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Board pose ``X_cam = R X_board + t`` from ``H ~ [r1 r2 t]`` (eqs 20-27, polar form)."""
    h1, h2, h3 = H[:, 0], H[:, 1], H[:, 2]
    lam = 2.0 / (np.linalg.norm(h1) + np.linalg.norm(h2))
    if h3[2] * lam < 0:  # the board is in front of the (virtual) camera
        lam = -lam
    r1, r2 = lam * h1, lam * h2
    R = nearest_rotation(np.stack([r1, r2, np.cross(r1, r2)], axis=1))
    return R, lam * h3
