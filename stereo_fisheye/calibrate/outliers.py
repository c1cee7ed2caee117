"""Robust statistics of residuals: norms, a robust sigma (Rayleigh median) and IRLS weights for the
supported losses."""

from __future__ import annotations

import numpy as np

from .problem import Observations, State, evaluate

RAYLEIGH_MEDIAN = float(np.sqrt(2 * np.log(2)))  # median of |e| / sigma for isotropic 2-D noise


def residual_norms(st: State, obs: Observations) -> tuple[np.ndarray, np.ndarray]:
    """``(|e| (N,), valid (N,))``: reprojection-error length of every observation (px)."""
    _, norms, valid = residuals(st, obs)
    return norms, valid


def residuals(st: State, obs: Observations) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(e (N, 2), |e| (N,), valid (N,))``: the residuals and their lengths (NaN where invalid)."""
    e, valid, _ = evaluate(st, obs, False)
    return e, residual_lengths(e, valid)[0], valid


def residual_lengths(e: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(|e| (N,), valid)`` of residuals ``e`` (N, 2) at hand (NaN where invalid)."""
    return np.where(valid, np.hypot(e[:, 0], e[:, 1]), np.nan), valid


def robust_sigma(norms: np.ndarray) -> float:
    """Noise sigma per image axis from error lengths, by the Rayleigh median (robust to outliers)."""
    n = norms[np.isfinite(norms)]
    if n.size == 0:
        return float("nan")
    return float(np.median(n) / RAYLEIGH_MEDIAN)


def irls_weights(norms: np.ndarray, scale: float, loss: str) -> np.ndarray:
    """IRLS weights of a robust loss on error lengths, ``scale`` in pixels."""
    n = np.nan_to_num(norms, nan=np.inf)
    if loss == "linear":
        return np.where(np.isfinite(n), 1.0, 0.0)
    z = n / max(scale, 1e-12)
    if loss == "huber":
        return np.where(z <= 1, 1.0, 1.0 / np.maximum(z, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + z * z)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z * z)
    raise ValueError(loss)  # pragma: no cover - validated by the caller
