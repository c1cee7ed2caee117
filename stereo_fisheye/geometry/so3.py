"""Rotations, one copy each: Rodrigues' formula and its inverse, the cross-product matrix, the
nearest rotation to a matrix and the rotation between two directions.  All vectorised over leading
axes; angles in radians."""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle, rad); vectorised over (..., 3)."""
    r = np.asarray(rvec, dtype=np.float64)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    th2 = x * x + y * y + z * z
    th = np.sqrt(th2)
    small = th < 1e-6  # series: the next terms are below 1e-24
    th_s = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6, np.sin(th_s) / th_s)
    b = np.where(small, 0.5 - th2 / 24, (1 - np.cos(th_s)) / (th_s * th_s))
    # R = I + a [r]x + b [r]x^2, with [r]x^2 = r r^T - |r|^2 I, written out
    R = np.empty(r.shape[:-1] + (3, 3))
    bx, by, bz = b * x, b * y, b * z
    ax, ay, az = a * x, a * y, a * z
    R[..., 0, 0] = 1 - by * y - bz * z
    R[..., 1, 1] = 1 - bx * x - bz * z
    R[..., 2, 2] = 1 - bx * x - by * y
    R[..., 0, 1], R[..., 1, 0] = bx * y - az, bx * y + az
    R[..., 0, 2], R[..., 2, 0] = bx * z + ay, bx * z - ay
    R[..., 1, 2], R[..., 2, 1] = by * z - ax, by * z + ax
    return R


def skew(r: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[r]x`` (..., 3, 3) of vectors (..., 3): ``[r]x @ v = r x v``."""
    r = np.asarray(r, dtype=np.float64)
    z = np.zeros(r.shape[:-1])
    return np.stack(
        [np.stack([z, -r[..., 2], r[..., 1]], -1), np.stack([r[..., 2], z, -r[..., 0]], -1),
         np.stack([-r[..., 1], r[..., 0], z], -1)], -2)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi]) of rotation matrices (..., 3, 3): the
    inverse of :func:`rodrigues`.  Closed form (a calibration calls it hundreds of times):
    ``2 sin(theta) axis`` from the antisymmetric part, and near a half turn, where that vanishes,
    the axis from the symmetric part ``(R + R^T) / 2 = cos(theta) I + (1 - cos(theta)) a a^T``."""
    R = np.asarray(R, dtype=np.float64)
    c = np.clip(0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0), -1.0, 1.0)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = 0.5 * np.linalg.norm(v, axis=-1)
    th = np.arctan2(s, c)  # well conditioned at 0 and pi, where arccos(c) is not
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(th > 1e-6, th / (2.0 * np.where(s > 0, s, 1.0)), 0.5 + th * th / 12.0)
    w = v * f[..., None]
    near_pi = c < -0.99  # theta > ~172 degrees: sin(theta) too small to carry the axis
    if np.any(near_pi):
        Rn, cn, vn, tn = R[near_pi], c[near_pi], v[near_pi], th[near_pi]
        A = (0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn[:, None, None] * np.eye(3)) / (1.0 - cn)[:, None, None]
        k = np.argmax(np.diagonal(A, axis1=-2, axis2=-1), axis=-1)
        a = A[np.arange(len(k)), :, k]
        a /= np.linalg.norm(a, axis=-1, keepdims=True)
        a *= np.where(np.sum(a * vn, axis=-1) < 0, -1.0, 1.0)[:, None]
        w[near_pi] = a * tn[:, None]
    return w


def check_rotation(R, what: str = "R") -> np.ndarray:
    try:
        R = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a 3x3 rotation matrix of numbers") from None
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"{what} must be a finite 3x3 rotation matrix, got shape {R.shape}")
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > 1e-6 or np.linalg.det(R) < 0:
        raise InputError(f"{what} is not a rotation (|R R^T - I| = {err:.2g}, det = {np.linalg.det(R):.3g})")
    return nearest_rotation(R)  # re-orthonormalise round-off


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``M`` (..., 3, 3) in the Frobenius norm (polar factor, det = +1)."""
    u, _, vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(u.shape[:-2] + (3,))
    D[..., 0] = 1.0
    D[..., 1] = 1.0
    D[..., 2] = d
    return (u * D[..., None, :]) @ vt


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotations (..., 3, 3) taking unit vectors ``a`` to ``b`` (..., 3).

    Opposite vectors have no unique smallest rotation: a half turn about an axis normal to ``a``
    is returned (about x when ``a`` is along z)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.broadcast_to(np.asarray(b, dtype=np.float64), a.shape)
    v = np.cross(a, b)
    s = np.linalg.norm(v, axis=-1)
    c = np.sum(a * b, axis=-1)
    ang = np.arctan2(s, c)
    axis = v / np.where(s > 1e-12, s, 1.0)[..., None]
    R = rodrigues(axis * ang[..., None])
    flip = (s <= 1e-12) & (c < 0)
    if np.any(flip):
        af = a[flip]
        n = np.cross(af, np.where(np.abs(af[..., 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]]))
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        R[flip] = rodrigues(np.pi * n)
    return R
