"""What calibration returns: :class:`CameraCalibration` and :class:`RigCalibration`, with the
covariances (stated and formal), per-view residuals, rejected views and provenance."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..camera import CameraModel
from ..rig import StereoRig
from .options import GAUGE
from .problem import WARP_MODEL, Layout, State
from .uncertainty import Uncertainty


@dataclass
class CameraCalibration:
    """Result of :func:`calibrate_camera` (and one side of :func:`calibrate_rig`).

    Attributes
    ----------
    camera : CameraModel
        The calibrated camera, with ``covariance`` set and provenance in ``meta``.
    rms : float
        Pixels: root mean square of each inlier point's reprojection-error length,
        ``sqrt(mean(|e|^2))`` as ``cv2.fisheye.calibrate`` reports it.
    per_view : list of dict
        One entry per view that was used: ``view`` (name), ``index``, ``n`` (points), ``rms``,
        ``max`` (px).
    covariance : (P, P) ndarray
        Stated covariance of ``camera.params`` (the gauge ``mu`` and fixed parameters have zero
        rows): the formal one, enlarged along the directions where the views disagree with each
        other more than independent pixel noise predicts (view-clustered estimate, see
        :func:`stereo_fisheye.calib_core.uncertainty`); never smaller than ``covariance_formal``.
        This is ``camera.covariance``.
    param_std : (P,) ndarray
        Standard deviations, ``sqrt(diag(covariance))``.
    covariance_formal : (P, P) ndarray
        The textbook ``s2 (J^T J)^-1`` (poses marginalised): right only when every residual is
        independent.  ``info["uncertainty"]`` says how much the stated one exceeds it.
    rejected : list of dict
        Views and points dropped, each ``{"view", "index", "reason", "ids"}`` (``ids`` None when
        the whole view was dropped).
    poses : list
        Board pose ``(R, t)`` in the camera frame (``X_cam = R X_board + t``) per input view,
        None for views not used.
    sigma : float
        Robust estimate of the detection noise per image axis (px).
    """

    camera: CameraModel
    rms: float
    per_view: list[dict]
    covariance: np.ndarray
    param_std: np.ndarray
    rejected: list[dict]
    poses: list
    names: list[str]
    sigma: float
    detections: list = field(default_factory=list, repr=False)
    residuals: list = field(default_factory=list, repr=False)  # per view (ids, (n, 2) px) or None
    info: dict = field(default_factory=dict)
    covariance_formal: np.ndarray | None = None

    @property
    def param_names(self) -> tuple[str, ...]:
        return self.camera.param_names

    @property
    def param_std_formal(self) -> np.ndarray:
        """(P,) standard deviations from the formal covariance (independent residuals)."""
        c = self.covariance if self.covariance_formal is None else self.covariance_formal
        return np.sqrt(np.clip(np.diag(c), 0, None))

    @property
    def n_views(self) -> int:
        return len(self.per_view)

    def residual_field(self, cells: tuple[int, int] = (8, 6), min_points: int = 10):
        """The inlier residuals binned over the image with their standard errors, split into radial and
        tangential parts, and a chi-square test of "no structure"
        (:class:`stereo_fisheye.calibrate.diagnostics.ResidualField`; ``.png()`` draws it)."""
        from .diagnostics import residual_field

        pp = tuple(self.camera.project([[0.0, 0.0, 1.0]])[0])
        return residual_field(self.detections, self.residuals, self.camera.image_size, pp, cells, min_points)

    def worst_view(self) -> dict | None:
        return max(self.per_view, key=lambda v: v["rms"]) if self.per_view else None

    def summary(self) -> dict:
        """A JSON-friendly digest (what goes into the camera's ``meta``)."""
        return {
            "rms_px": self.rms,
            "sigma_px": self.sigma,
            "n_views": self.n_views,
            "n_points": int(sum(v["n"] for v in self.per_view)),
            "per_view": self.per_view,
            "rejected": self.rejected,
            "param_std": {n: float(s) for n, s in zip(self.param_names, self.param_std)},
            "param_std_formal": {n: float(s) for n, s in zip(self.param_names, self.param_std_formal)},
            "gauge": f"{GAUGE} held fixed (only k_i * mu is observable)",
            **{k: v for k, v in self.info.items() if k in ("seed_fov_deg", "theta_max_observed_deg",
                                                               "redetect_rounds", "model_choice", "uncertainty",
                                                               "board_deflection", "convergence")},
        }


@dataclass
class RigCalibration:
    """Result of :func:`calibrate_rig`.

    Attributes
    ----------
    rig : StereoRig
        ``X_right = R @ X_left + t`` (metres) with its 6x6 ``covariance`` (rotation vector of a
        small left-multiplied rotation, then t), its ``joint_covariance`` (this
        ``joint_covariance``) and provenance in ``meta``.
    rms : float
        Pixels, over the inlier points of both cameras (as cv2.fisheye.stereoCalibrate).
    left, right : CameraCalibration
        Per-camera results from the joint adjustment (covariances are blocks of the joint one).
    covariance : (6, 6) ndarray
        Stated covariance of the rig transform (as the cameras': never smaller than the formal
        one, enlarged where the pairs disagree more than pixel noise predicts); ``rig.covariance``.
    covariance_formal : (6, 6) ndarray
        The formal one (independent residuals).
    per_view : list of dict
        Per pair: ``view``, ``index``, ``rms_left``, ``rms_right``, ``n_left``, ``n_right``.
    rejected : list of dict
        Views, points and pair constraints dropped, with ``side`` and the reason.
    poses : list
        Board pose in the left frame per pair (None when unused).
    joint_covariance : (P, P) ndarray
        Stated covariance of everything calibrated at once, over ``joint_names`` (=
        ``rig.calibration_names``: ``left.<param>`` for every left parameter, fixed ones such as
        the gauge ``mu`` with zero rows, then ``right.<param>``, then ``rig.w_x, w_y, w_z, t_x,
        t_y, t_z``), board poses marginalised: with the cross-terms between the two cameras and
        the rig transform (e.g. the right principal point against the rig rotation) that
        triangulation needs.  Its diagonal blocks are ``left.covariance``, ``right.covariance``
        and ``covariance``.  The rig-rotation part is over ``w`` with ``R_true = exp([w]x) R``:
        the adjustment's own update ``R <- exp(dw) R`` and the convention of
        :func:`stereo_fisheye.triangulate`.
    joint_covariance_formal : (P, P) ndarray
        The same from the formal covariance (independent residuals).
    """

    rig: StereoRig
    rms: float
    left: CameraCalibration
    right: CameraCalibration
    covariance: np.ndarray
    per_view: list[dict]
    rejected: list[dict]
    poses: list
    names: list[str]
    info: dict = field(default_factory=dict)
    covariance_formal: np.ndarray | None = None
    joint_covariance: np.ndarray | None = None
    joint_covariance_formal: np.ndarray | None = None

    @property
    def joint_names(self) -> list[str]:
        """Names of the rows of :attr:`joint_covariance` (``rig.calibration_names``)."""
        return self.rig.calibration_names

    @property
    def rig_std(self) -> np.ndarray:
        """(6,) standard deviations of (rotation vector (rad), t (m))."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))


UNCERTAINTY_METHOD = ("formal covariance enlarged where the views disagree more than it predicts: view-clustered "
                      "sandwich (CR2 leverage correction, poses marginalised), Ledoit-Wolf shrinkage, never below "
                      "the formal one")


def _block(cov_full: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """A camera's (P, P) block of a camera-block covariance; zero rows for fixed parameters."""
    P = cols.size
    cov = np.zeros((P, P))
    f = np.flatnonzero(cols >= 0)
    cov[np.ix_(f, f)] = cov_full[np.ix_(cols[f], cols[f])]
    return 0.5 * (cov + cov.T)


def _joint_columns(layout: Layout) -> np.ndarray:
    """Columns of a two-camera rig problem's camera block in the order of
    ``StereoRig.calibration_names``: every left parameter (-1 where fixed), every right one, the
    rig rotation increment and translation.  The layout's rotation increment is the LM's
    ``R_rig <- exp([dw]x) R_rig`` (:func:`calib_core.apply_step`), the left-multiplied ``w`` that
    triangulation's ``rig.w_*`` means, so no conversion is needed."""
    return np.concatenate([layout.intr_cols[0], layout.intr_cols[1], layout.rig_col + np.arange(6)])


def _inflation(formal: np.ndarray, stated: np.ndarray, names: Sequence[str], unc: Uncertainty) -> dict:
    """How much the stated covariance exceeds the formal one (JSON-friendly).

    ``max_variance_ratio``: the largest generalised eigenvalue of (stated, formal) over the free
    parameters (1 when they agree); ``std_ratio``: per free parameter, stated / formal standard
    deviation.
    """
    free = np.flatnonzero((np.diag(formal) > 0) & np.isfinite(np.diag(formal)))
    out: dict = {"method": UNCERTAINTY_METHOD, "n_views": unc.n_clusters, "shrinkage": float(unc.shrinkage)}
    ratio = 1.0
    if free.size and unc.clustered is not None:
        d = 1.0 / np.sqrt(np.diag(formal)[free])
        try:
            L = np.linalg.cholesky(formal[np.ix_(free, free)] * d[:, None] * d[None, :])
            Li = np.linalg.inv(L)
            ratio = float(np.linalg.eigvalsh(Li @ (stated[np.ix_(free, free)] * d[:, None] * d[None, :]) @ Li.T)[-1])
        except np.linalg.LinAlgError:  # pragma: no cover - the formal covariance is positive definite
            ratio = float("nan")
    out["max_variance_ratio"] = max(ratio, 1.0) if np.isfinite(ratio) else ratio
    out["std_ratio"] = {names[j]: float(np.sqrt(stated[j, j] / formal[j, j])) for j in free}
    if unc.note:
        out["note"] = unc.note
    return out


def _deflection_info(st: State, unc: Uncertainty) -> dict:
    """The fitted board deflection (JSON-friendly): ``model`` (:data:`calib_core.WARP_MODEL`),
    ``c_mm`` = (c_x, c_y) in mm, ``frame_m`` (the [-1, 1] box, :func:`calib_core.warp_basis`) and,
    when the covariance is finite, ``std_mm`` (stated) and ``std_formal_mm`` (formal)."""
    out = {"model": WARP_MODEL, "c_mm": (1000 * st.warp).tolist(),
           "frame_m": np.asarray(st.warp_frame, float).tolist()}
    k = unc.layout.warp_col
    if k >= 0 and np.all(np.isfinite(unc.stated)):
        out["std_mm"] = (1000 * np.sqrt(np.diag(unc.stated)[k:k + 2])).tolist()
        out["std_formal_mm"] = (1000 * np.sqrt(np.diag(unc.formal)[k:k + 2])).tolist()
    return out


def _with_covariance(cam: CameraModel, cov: np.ndarray | None) -> CameraModel:
    """The same camera carrying another covariance (e.g. the formal one)."""
    return cam.with_params(cam.params, covariance=cov)
