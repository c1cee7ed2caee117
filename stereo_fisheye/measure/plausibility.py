"""Is this pair one the rig can measure, and does the stated uncertainty hold for it?

Refused before measuring (:class:`MeasurementError`, naming the image): the same image given for
both sides, a second board in view (the two sides may have picked different boards).

Checked after triangulating, and reported in ``summary["pair_check"]`` (never silently): whether
the pair fits the rig — its pixel noise, estimated from its own reprojection (epipolar) residuals,
against the noise the rig's calibration had (a pair moved between exposures, not synchronised, of
another rig or paired with the wrong image has residuals far above it); whether the board poses each
camera sees alone agree with the rig as the calibration's own pairs did (the calibration's pair test,
:func:`stereo_fisheye.calibrate.pairs.pair_pose_test`: a board moved along the baseline between the
exposures leaves the epipolar residuals small but not the poses); and whether the board is seen at a
grazing angle, where the uncertainty model no longer covers the errors.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..detect.detection import Detection
from ..errors import MeasurementError
from ..rig import StereoRig

# A pair's noise estimate may exceed the calibration's for legitimate reasons (blur, viewing angle,
# exposure: on real captures the good pairs of one rig spread over about 2x); beyond this ratio the
# residuals are not noise of this rig but a pair that does not fit it.
NOISE_RATIO_LIMIT = 3.0

# Median angle between the board's normal and the lines of sight beyond which the stated uncertainty
# is not backed: rendered pairs with the true rig keep 93-97 % of distance errors inside the 95 %
# interval up to a median view angle of ~70 degrees and fall to 77-89 % at ~73 degrees
# (benchmarks/coverage_by_tilt.py).
GRAZING_LIMIT_DEG = 70.0


def refuse_same_image(left, right, names: tuple[str, str]) -> None:
    """The same file, or identical pixels, given as left and right."""
    if isinstance(left, (str, os.PathLike)) and isinstance(right, (str, os.PathLike)):
        try:
            same = Path(left).resolve() == Path(right).resolve() or os.path.samefile(left, right)
        except OSError:
            same = False
        if same:
            raise MeasurementError(f"{names[0]}: given as both the left and the right image; a pair needs "
                                   "one image of each camera")


def refuse_identical_pixels(left, right, names: tuple[str, str]) -> None:
    if isinstance(left, np.ndarray) and isinstance(right, np.ndarray) and left.shape == right.shape \
            and np.array_equal(left, right):
        raise MeasurementError(f"{names[0]} / {names[1]}: the left and right images are identical; a pair needs "
                               "one image of each camera")


def count_other_boards(dets: tuple[Detection | None, Detection | None], images, target) -> None:
    """Checkerboards: note in each detection's ``info["other_boards"]`` whether its image shows a
    second whole board (:func:`stereo_fisheye.detect.checkerboard.detector.other_checkerboards`);
    the circle-grid detector counts them itself."""
    from ..targets import CheckerboardTarget

    if not isinstance(target, CheckerboardTarget):
        return
    from ..detect.checkerboard.detector import other_checkerboards

    for d, img in zip(dets, images):
        if d is not None:
            d.info["other_boards"] = other_checkerboards(img, d, target)


def refuse_two_boards(dets: tuple[Detection, Detection], names: tuple[str, str], kind: str) -> None:
    for d, name in zip(dets, names):
        if int(d.info.get("other_boards", 0) or 0) > 0:
            raise MeasurementError(f"{name}: more than one {kind} is in view, so the two images may show different "
                                   "boards; cover or crop all but one")


def looks_swapped(rig: StereoRig, ql: np.ndarray, qr: np.ndarray) -> bool:
    """Whether the pair fits the rig with left and right exchanged: the median reprojection residual
    of a midpoint triangulation at most a fifth of the given order's and at the level of the rig's
    calibration noise (at most 5x), most points triangulated."""
    from .triangulate import triangulate

    if len(ql) < 3:
        return False

    def median_residual(a, b):
        t = triangulate(rig, a, b, method="midpoint", full_output=True)
        if t.valid.mean() < 0.8:
            return np.inf
        return float(np.median(np.hypot(*t.reprojection_error[t.valid].T)))

    straight, swapped = median_residual(ql, qr), median_residual(qr, ql)
    noise = calibration_sigma(rig) or 0.2  # px; a swapped pair fits at the level of noise, a wrong pair does not
    return bool(np.isfinite(swapped) and swapped < 0.2 * straight and swapped < 5.0 * noise)


SWAPPED_HINT = "left and right look swapped: the pair fits the rig with the two images exchanged"


def calibration_sigma(rig: StereoRig) -> float | None:
    """Per-axis pixel noise of the rig's calibration (its residual RMS / sqrt 2), if the file says."""
    cal = (rig.meta or {}).get("calibration") if isinstance(rig.meta, dict) else None
    if not isinstance(cal, dict):
        return None
    rms = cal.get("rms_px")
    if not isinstance(rms, (int, float)) or not np.isfinite(rms) or rms <= 0:
        return None
    return float(rms) / np.sqrt(2.0)


def model_sigma(rig: StereoRig) -> tuple[float, float] | None:
    """Per-axis pixel accuracy of each camera's model as its calibration measured it (residual RMS /
    sqrt 2 of the left and of the right camera), or None when the rig file does not say."""
    cal = (rig.meta or {}).get("calibration") if isinstance(rig.meta, dict) else None
    if not isinstance(cal, dict):
        return None
    out = []
    for key in ("rms_left_px", "rms_right_px"):
        v = cal.get(key, cal.get("rms_px"))
        if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
            return None
        out.append(float(v) / np.sqrt(2.0))
    return out[0], out[1]


def with_model_floor(C: np.ndarray, floor: tuple[float, float]) -> np.ndarray:
    """Pixel covariances (N, 2, 2, 2: point, side, 2 x 2) raised, where their mean per-axis variance is
    below it, to each camera's model accuracy (isotropic variance added): a point measured with a model
    is not known better than the calibration showed the model reproduces real features."""
    C = np.array(C, float, copy=True)
    for s in (0, 1):
        var = 0.5 * (C[:, s, 0, 0] + C[:, s, 1, 1])
        add = np.clip(floor[s] ** 2 - var, 0.0, None)
        C[:, s] += add[:, None, None] * np.eye(2)
    return C


def view_angles_deg(rig: StereoRig, X: np.ndarray, normal: np.ndarray) -> dict:
    """Median angle (degrees) between the board normal and the lines of sight of each camera."""
    out = {}
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    for side, centre in (("left", np.zeros(3)), ("right", rig.right_center_in_left)):
        v = X - centre
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        out[side] = float(np.degrees(np.median(np.arccos(np.clip(np.abs(v @ n), 0.0, 1.0)))))
    return out


def pair_check(rig: StereoRig, summary: dict, X: np.ndarray, normal: np.ndarray | None,
               pose_test: dict | None = None) -> dict:
    """``{"fits_rig", "uncertainty_holds", "reasons", "noise_ratio", "calibration_sigma_px",
    "view_angle_deg", "pose_test"}`` for one measured pair (``pose_test``: the result of
    :func:`~stereo_fisheye.calibrate.pairs.pair_pose_test`, None where the rig file cannot say)."""
    reasons: list[str] = []
    fits = True
    holds = True
    cal = calibration_sigma(rig)
    sigma = summary.get("pixel_sigma_px")
    ratio = None
    if cal is not None and summary.get("pixel_sigma_estimated") and isinstance(sigma, float) and np.isfinite(sigma):
        ratio = sigma / cal
        if ratio > NOISE_RATIO_LIMIT:
            fits = False
            reasons.append(f"pixel noise {sigma:.3g} px is {ratio:.0f}x the rig's calibration noise ({cal:.3g} px): "
                           "the images do not fit the rig (moved between exposures, not synchronised, another "
                           "rig, or wrongly paired)")
    if pose_test is not None and not pose_test["fits"]:
        fits = False
        reasons.append(f"the board poses the two cameras see alone differ from the rig by {pose_test['rotation_deg']:.2g} "
                       f"deg / {pose_test['translation_mm']:.2g} mm, {pose_test['sigmas']:.1f} sigmas where the "
                       f"calibration's pairs stay within {pose_test['threshold_sigmas']:.1f}: the images do not fit the "
                       "rig (the board moved between the exposures, not synchronised, or another rig)")
    angles = view_angles_deg(rig, X, normal) if normal is not None and len(X) else {}
    if angles and max(angles.values()) > GRAZING_LIMIT_DEG:
        holds = False
        side = max(angles, key=angles.get)
        reasons.append(f"the board is seen at {angles[side]:.0f} degrees from its normal by the {side} camera: beyond "
                       f"{GRAZING_LIMIT_DEG:.0f} degrees the stated uncertainty is not backed (too optimistic)")
    return {"fits_rig": fits, "uncertainty_holds": holds and fits, "reasons": reasons,
            "noise_ratio": ratio, "calibration_sigma_px": cal, "view_angle_deg": angles,
            "noise_ratio_limit": NOISE_RATIO_LIMIT, "grazing_limit_deg": GRAZING_LIMIT_DEG, "pose_test": pose_test}
