"""Rigid fits: the weighted Kabsch / Umeyama solution (no scale), in 2-D or 3-D."""

from __future__ import annotations

import numpy as np


def rigid_fit(A: np.ndarray, B: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` minimising ``sum_i w_i |R A_i + t - B_i|^2`` over rotations R (det +1).

    ``A``, ``B``: (N, d) corresponding points, d = 2 or 3; ``weights``: (N,) non-negative (default 1).
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    w = np.ones(len(A)) if weights is None else np.asarray(weights, dtype=np.float64)
    ws = w / w.sum()
    ca = ws @ A
    cb = ws @ B
    H = ((A - ca) * ws[:, None]).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(A.shape[1])
    D[-1, -1] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca
