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
from .geometry.so3 import check_rotation

RIG_FORMAT = "stereo-fisheye/rig"


RIG_PARAM_NAMES = ("w_x", "w_y", "w_z", "t_x", "t_y", "t_z")


JOINT_RTOL = 1e-9  # how closely the joint covariance's diagonal blocks must equal the parts


PLAUSIBLE_BASELINE_M = (1e-3, 100.0)  # baselines a measuring rig has; outside them a file is refused unless told


class StereoRig:
    """Two cameras with ``X_right = R @ X_left + t`` (metres).

    Parameters
    ----------
    left, right : CameraModel
    R : (3, 3) rotation, ``R_right_left``
    t : (3,) translation in metres, ``t_right_left``
    covariance : (6, 6), optional
        Covariance of (rotation vector ``w`` of a small left-multiplied rotation, t):
        ``R_true = exp([w]x) R``, ``t_true = t + dt`` — the uncertainty of the rig transform from
        calibration (radians, metres).
    joint_covariance : (P, P), optional
        The covariance of every calibrated quantity at once, over :attr:`calibration_names`
        (``left.<param>`` for each left parameter, fixed ones included with zero rows, then
        ``right.<param>``, then ``rig.w_x .. rig.t_z`` as in ``covariance``): the cross-terms
        between the cameras and the rig transform that one joint adjustment estimates
        (:func:`stereo_fisheye.calibrate_rig` sets it).  Its diagonal blocks must equal
        ``left.covariance``, ``right.covariance`` and ``covariance`` where those are given (to a
        relative ``1e-9``); parts that are None are taken from it.  :func:`stereo_fisheye.triangulate`
        uses it instead of the block-diagonal assembly of the parts.
    meta : dict, optional
        Provenance.

    Raises
    ------
    InputError
        Not cameras, not a rotation, no baseline, a covariance of the wrong shape, not finite, not
        symmetric positive semi-definite, or a joint covariance whose blocks disagree with the parts.

    Notes
    -----
    The attributes stay assignable.  A joint covariance that no longer matches the parts (a
    camera or ``covariance`` replaced after construction) is dropped: :attr:`joint_covariance`
    reads None, :meth:`to_dict` leaves it out and triangulation falls back to the parts.
    """

    def __init__(self, left: CameraModel, right: CameraModel, R, t, *, covariance=None, joint_covariance=None,
                 meta: dict | None = None):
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
        self._joint: np.ndarray | None = None
        if joint_covariance is not None:
            self._set_joint(joint_covariance)
        self.meta = dict(meta or {})

    # -- the joint calibration covariance --------------------------------------------------------
    @property
    def calibration_names(self) -> list[str]:
        """Names of the calibrated quantities, in the order of :attr:`joint_covariance` (and of
        the calibration sensitivities of :func:`stereo_fisheye.triangulate`)."""
        return [f"left.{p}" for p in self.left.param_names] + [f"right.{p}" for p in self.right.param_names] + \
            [f"rig.{p}" for p in RIG_PARAM_NAMES]

    def _sizes(self) -> tuple[int, int]:
        return len(self.left.param_names), len(self.right.param_names)

    def _parts(self) -> list[tuple[str, np.ndarray | None, slice]]:
        pl, pr = self._sizes()
        return [("left.covariance", self.left.covariance, slice(0, pl)),
                ("right.covariance", self.right.covariance, slice(pl, pl + pr)),
                ("covariance (rig transform)", self.covariance, slice(pl + pr, pl + pr + 6))]

    def _set_joint(self, joint) -> None:
        P = sum(self._sizes()) + 6
        try:
            C = np.array(joint, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError("joint_covariance must be a (P, P) array of numbers") from None
        if C.shape != (P, P) or not np.all(np.isfinite(C)):
            raise InputError(f"joint_covariance must be a finite ({P}, {P}) array over {self.calibration_names}; "
                             f"got shape {C.shape}")
        d = np.sqrt(np.clip(np.diag(C), 0, None))
        tol = JOINT_RTOL * np.outer(d, d) + 1e-300
        if np.any(np.diag(C) < 0) or np.any(np.abs(C - C.T) > tol):
            raise InputError("joint_covariance must be symmetric with a non-negative diagonal")
        C = 0.5 * (C + C.T)
        free = d > 0
        if np.any(C[~free] != 0):
            raise InputError("joint_covariance has a row with zero variance but non-zero covariances")
        if free.any():
            s = 1.0 / d[free]
            ev = np.linalg.eigvalsh(C[np.ix_(free, free)] * s[:, None] * s[None, :])
            if ev[0] < -1e-8 * max(ev[-1], 1.0):
                raise InputError(f"joint_covariance is not positive semi-definite (smallest eigenvalue of its "
                                 f"correlation matrix {ev[0]:.3g})")
        for what, part, sl in self._parts():
            block = C[sl, sl]
            if part is None:
                if what.startswith("left"):
                    self.left = self.left.with_params(self.left.params, covariance=block.copy())
                elif what.startswith("right"):
                    self.right = self.right.with_params(self.right.params, covariance=block.copy())
                else:
                    self.covariance = block.copy()
            elif np.any(np.abs(block - part) > tol[sl, sl]):
                k = np.unravel_index(np.argmax(np.abs(block - part) / tol[sl, sl]), block.shape)
                raise InputError(f"joint_covariance's block of {what} differs from it (entry {tuple(map(int, k))}: "
                                 f"{block[k]:.6g} vs {part[k]:.6g}); the diagonal blocks must equal the parts")
        self._joint = C

    def _joint_matches(self) -> bool:
        """The joint covariance is there and its diagonal blocks still equal the parts (checked on
        every use: parts may be replaced or edited in place after construction)."""
        C = self._joint
        if C is None or C.shape[0] != sum(self._sizes()) + 6:
            return False
        d = np.sqrt(np.diag(C))
        tol = JOINT_RTOL * np.outer(d, d) + 1e-300
        for _, part, sl in self._parts():
            if part is None or part.shape != C[sl, sl].shape or np.any(np.abs(C[sl, sl] - part) > tol[sl, sl]):
                return False
        return True

    @property
    def joint_covariance(self) -> np.ndarray | None:
        """(P, P) joint covariance over :attr:`calibration_names`, or None.

        None as well when it no longer matches the parts (a camera or ``covariance`` was replaced
        after construction): a joint covariance is never used for other cameras than its own.
        """
        return self._joint if self._joint_matches() else None

    @joint_covariance.setter
    def joint_covariance(self, value) -> None:
        if value is None:
            self._joint = None
        else:
            self._set_joint(value)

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
        joint = self.joint_covariance
        if joint is not None:
            d["joint_covariance"] = {"names": self.calibration_names, "matrix": joint.tolist()}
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
        joint = d.get("joint_covariance")
        if joint is not None:
            if not isinstance(joint, Mapping) or "matrix" not in joint or "names" not in joint:
                raise FileFormatError("rig 'joint_covariance' must be a mapping with 'names' and 'matrix'")
        try:
            left, right = CameraModel.from_dict(d["left"]), CameraModel.from_dict(d["right"])
            rig = cls(left, right, d["R"], d["t"], covariance=d.get("covariance"),
                      meta=d.get("meta") if isinstance(d.get("meta"), dict) else None)
            if joint is not None:
                if list(joint["names"]) != rig.calibration_names:
                    raise FileFormatError(f"rig 'joint_covariance' is over {list(joint['names'])}, but the rig's "
                                          f"calibrated quantities are {rig.calibration_names}")
                rig.joint_covariance = joint["matrix"]
            return rig
        except TypeError as exc:
            raise FileFormatError(f"invalid rig: {exc}") from exc
        except InputError as exc:
            raise FileFormatError(f"invalid rig: {exc}") from exc

    def implausible(self) -> str | None:
        """What makes this rig implausible for measuring, or None: a baseline outside
        :data:`PLAUSIBLE_BASELINE_M`."""
        lo, hi = PLAUSIBLE_BASELINE_M
        b = self.baseline
        if b < lo:
            return (f"its baseline is {b:.3g} m, less than {lo * 1e3:g} mm: the two cameras are one (the same images "
                    "calibrated as both sides?)")
        if b > hi:
            return (f"its baseline is {b:.4g} m, more than {hi:g} m: is t in millimetres? (rig files hold metres)")
        return None

    def __repr__(self) -> str:
        return f"StereoRig(baseline={self.baseline:.4f} m, left={self.left.model}, right={self.right.model})"


def save_rig(rig: StereoRig, path: str | os.PathLike, **provenance_extra) -> None:
    """Write the rig (both cameras, the transform, provenance) to one JSON file, atomically."""
    save_artefact(rig, StereoRig, path, provenance_extra)


def load_rig(path: str | os.PathLike, *, check_plausible: bool = True) -> StereoRig:
    """Read a rig file written by :func:`save_rig`.

    With ``check_plausible`` (the default) a rig whose baseline lies outside
    :data:`PLAUSIBLE_BASELINE_M` (1 mm to 100 m: a rig of one camera twice, or one in millimetres) is
    refused with :class:`InputError` naming the file and the cause; ``check_plausible=False`` (CLI:
    ``--allow-implausible``) takes it as it is.
    """
    rig = load_artefact(StereoRig, path, "rig file")
    if check_plausible:
        problem = rig.implausible()
        if problem:
            raise InputError(f"{path}: {problem} (pass --allow-implausible / check_plausible=False if it is meant)")
    return rig
