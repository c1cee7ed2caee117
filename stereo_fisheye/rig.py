"""A stereo rig: two cameras and the transform between them.

Frames: ``X_right = R_right_left @ X_left + t_right_left`` (metres).  The rig's own frame is the
left camera's; board poses and triangulated points are given in it.
"""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np

from .camera import CameraModel, load_artefact, save_artefact
from .errors import FileFormatError, InputError

RIG_FORMAT = "stereo-fisheye/rig"


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle, rad); vectorised over (..., 3)."""
    r = np.asarray(rvec, dtype=np.float64)
    th = np.linalg.norm(r, axis=-1)[..., None, None]
    K = skew(r)
    th_s = np.where(th > 1e-12, th, 1.0)
    a = np.where(th > 1e-12, np.sin(th_s) / th_s, 1.0 - th**2 / 6)
    b = np.where(th > 1e-12, (1 - np.cos(th_s)) / th_s**2, 0.5 - th**2 / 24)
    return np.eye(3) + a * K + b * (K @ K)


def skew(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    z = np.zeros(r.shape[:-1])
    return np.stack(
        [np.stack([z, -r[..., 2], r[..., 1]], -1), np.stack([r[..., 2], z, -r[..., 0]], -1),
         np.stack([-r[..., 1], r[..., 0], z], -1)], -2)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (inverse of :func:`rodrigues`)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, float)).as_rotvec()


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
    u, _, vt = np.linalg.svd(R)  # re-orthonormalise round-off
    return u @ vt


class StereoRig:
    """Two cameras with ``X_right = R @ X_left + t`` (metres).

    Parameters
    ----------
    left, right : CameraModel
    R : (3, 3) rotation, ``R_right_left``
    t : (3,) translation in metres, ``t_right_left``
    covariance : (6, 6), optional
        Covariance of (rotation vector of a small left-multiplied rotation, t) — the uncertainty of
        the rig transform from calibration.
    meta : dict, optional
        Provenance.
    """

    def __init__(self, left: CameraModel, right: CameraModel, R, t, *, covariance=None, meta: dict | None = None):
        for name, cam in (("left", left), ("right", right)):
            if not isinstance(cam, CameraModel):
                raise InputError(f"{name} must be a CameraModel, got {type(cam).__name__}")
        self.left = left
        self.right = right
        self.R = check_rotation(R, "R (R_right_left)")
        try:
            t = np.asarray(t, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise InputError("t must be 3 numbers (metres)") from None
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise InputError(f"t must be 3 finite numbers (metres), got {t}")
        if np.linalg.norm(t) <= 0:
            raise InputError("t is zero: a stereo rig needs a baseline")
        self.t = t
        self.covariance = None
        if covariance is not None:
            c = np.asarray(covariance, dtype=np.float64)
            if c.shape != (6, 6) or not np.all(np.isfinite(c)):
                raise InputError(f"rig covariance must be a finite 6x6 array, got shape {c.shape}")
            self.covariance = c
        self.meta = dict(meta or {})

    @property
    def R_right_left(self) -> np.ndarray:
        return self.R

    @property
    def t_right_left(self) -> np.ndarray:
        return self.t

    @property
    def baseline(self) -> float:
        """Distance between the two centres of projection (m)."""
        return float(np.linalg.norm(self.t))

    @property
    def right_center_in_left(self) -> np.ndarray:
        return -self.R.T @ self.t

    def to_right(self, p_left) -> np.ndarray:
        return np.asarray(p_left, float) @ self.R.T + self.t

    def to_left(self, p_right) -> np.ndarray:
        return (np.asarray(p_right, float) - self.t) @ self.R

    def to_dict(self) -> dict:
        d = {
            "format": RIG_FORMAT,
            "version": 1,
            "convention": "X_right = R @ X_left + t, metres",
            "left": self.left.to_dict(),
            "right": self.right.to_dict(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
        }
        if self.covariance is not None:
            d["covariance"] = self.covariance.tolist()
        if self.meta:
            d["meta"] = self.meta
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "StereoRig":
        if not isinstance(d, Mapping):
            raise FileFormatError(f"a rig must be a mapping, got {type(d).__name__}")
        if d.get("format", RIG_FORMAT) != RIG_FORMAT:
            raise FileFormatError(f"not a rig (format {d.get('format')!r}, expected {RIG_FORMAT!r})")
        for key in ("left", "right", "R", "t"):
            if key not in d:
                raise FileFormatError(f"rig is missing {key!r}")
        try:
            return cls(
                CameraModel.from_dict(d["left"]), CameraModel.from_dict(d["right"]), d["R"], d["t"],
                covariance=d.get("covariance"), meta=d.get("meta") if isinstance(d.get("meta"), dict) else None,
            )
        except InputError as exc:
            raise FileFormatError(f"invalid rig: {exc}") from exc

    def __repr__(self) -> str:
        return f"StereoRig(baseline={self.baseline:.4f} m, left={self.left.model}, right={self.right.model})"


def save_rig(rig: StereoRig, path: str | os.PathLike, **provenance_extra) -> None:
    """Write the rig (both cameras, the transform, provenance) to one JSON file, atomically."""
    save_artefact(rig, StereoRig, path, provenance_extra)


def load_rig(path: str | os.PathLike) -> StereoRig:
    """Read a rig file written by :func:`save_rig`."""
    return load_artefact(StereoRig, path, "rig file")
