"""Cross-validation of calibrations: :func:`split_halves` calibrates the even and the odd views apart
and compares the two cameras with :func:`compare_cameras` (the projection difference over the image,
with the difference their stated uncertainty predicts; it lives in :mod:`stereo_fisheye.calibrate.compare`,
where calibration's own model choice uses it, and is re-exported here)."""

from __future__ import annotations

from typing import Any, Sequence

from .calibrate.camera import calibrate_camera
from .calibrate.compare import (  # noqa: F401  (the public names, and the helpers the benchmarks use)
    CHI2_2DOF_95,
    CameraComparison,
    _difference_jacobians,
    _fit_rotation,
    _observed_deg,
    compare_cameras,
)
from .calibrate.results import _with_covariance
from .calibrate.views import _view_name
from .errors import InputError
from .targets import PlanarTarget


def split_halves(views: Sequence, target: PlanarTarget, **kw: Any) -> dict:
    """Cross-validation: calibrate the even and the odd views apart and compare the two cameras.

    Returns ``{"a": CameraCalibration, "b": CameraCalibration, "difference": {...}}``: the
    projection difference (px: ``rms``, ``max``, ``p95``, ``n``) over rays up to the smaller of the
    two calibrations' largest observed incidence angles (beyond it both extrapolate), by
    :func:`stereo_fisheye.compare_cameras` with the rotation between the two camera frames fitted
    (as mrcal does: the frame is only defined up to what the board poses absorb), plus the
    difference the two stated covariances predict (``expected_median_px``, ``mean_chi2``: 2 when
    the covariances are right, ``frac_within_95``: 0.95, ``within_uncertainty``) and the same
    with the formal covariances (``..._formal``), and how much each half's stated covariance
    exceeds its formal one (``inflation``: largest variance ratio per half).  Keyword arguments
    go to :func:`calibrate_camera`.
    """
    views = list(views)
    if len(views) < 6:
        raise InputError(f"split halves needs at least 6 views (3 per half), got {len(views)}")
    names = kw.pop("names", None)
    names = list(names) if names is not None else [_view_name(v, i, None) for i, v in enumerate(views)]
    a = calibrate_camera(views[0::2], target, names=names[0::2], **kw)
    b = calibrate_camera(views[1::2], target, names=names[1::2], **kw)
    tmax = min(a.info["theta_max_observed_deg"], b.info["theta_max_observed_deg"])
    c = compare_cameras(a.camera, b.camera, fit_rotation=True, theta_max_deg=tmax)
    cf = compare_cameras(_with_covariance(a.camera, a.covariance_formal),
                         _with_covariance(b.camera, b.covariance_formal), fit_rotation=True, theta_max_deg=tmax)
    diff = {"rms": c.rms, "max": c.max, "p95": c.p95, "n": c.n, "theta_max_deg": c.theta_max_deg,
            "rotation_deg": c.rotation_deg,
            "expected_median_px": c.consistency.get("median_sigma_px"),
            "mean_chi2": c.consistency.get("mean_chi2"),
            "frac_within_95": c.consistency.get("frac_within_95"),
            "within_uncertainty": c.within_uncertainty(),
            "expected_median_px_formal": cf.consistency.get("median_sigma_px"),
            "mean_chi2_formal": cf.consistency.get("mean_chi2"),
            "frac_within_95_formal": cf.consistency.get("frac_within_95"),
            "inflation": {"a": a.info["uncertainty"]["max_variance_ratio"],
                          "b": b.info["uncertainty"]["max_variance_ratio"]}}
    return {"a": a, "b": b, "difference": diff}
