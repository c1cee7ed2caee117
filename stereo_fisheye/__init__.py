"""stereo-fisheye: a calibrated pair of fisheye cameras as a measuring instrument.

The public API is this module's namespace, used as ``import stereo_fisheye as sf``.  Names are
resolved lazily (the map below says which module holds each), so ``import stereo_fisheye`` stays
fast and optional dependencies (open3d, torch, dask) are imported only by the functions that
need them.

Conventions (the one place they are stated)
-------------------------------------------
* Pixels ``q = (u, v)``: u to the right, v down; the centre of the top-left pixel is (0, 0), so an
  image of width w spans u in [-0.5, w - 0.5] (the OpenCV convention).
* Camera frame: x right, y down, z forward along the optical axis.  Rays ``v`` are unit vectors;
  the incidence angle is ``theta = atan2(||(x, y)||, z)``, so rays beyond 90 degrees are fine.
* Rig: ``X_right = R @ X_left + t`` (``R_right_left``, ``t_right_left``), metres.
* Board poses ``board_in_cam``: ``X_cam = R @ X_board + t``; board points have z = 0.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> submodule that defines it
_API: dict[str, str] = {
    # errors
    "StereoFisheyeError": "errors",
    "InputError": "errors",
    "ModelError": "errors",
    "FileFormatError": "errors",
    "DetectionError": "errors",
    "CalibrationError": "errors",
    "MeasurementError": "errors",
    # lens models, cameras, rigs, targets
    "get_model": "models",
    "list_models": "models",
    "model_variants": "models",
    "CameraModel": "camera",
    "save_camera": "camera",
    "load_camera": "camera",
    "StereoRig": "rig",
    "save_rig": "rig",
    "load_rig": "rig",
    "CircleGridTarget": "targets",
    "CheckerboardTarget": "targets",
    "load_target": "targets",
    "save_target": "targets",
    "Detection": "detection",
    # detection
    "detect_circle_grid": "detect",
    "detect_circle_grid_pair": "detect",
    "draw_detection": "detect",
    "detect_checkerboard": "checkerboard",
    "detect_checkerboard_verbose": "checkerboard",
    "align_pair_labels": "checkerboard",
    # calibration
    "calibrate_camera": "calibrate",
    "calibrate_rig": "calibrate",
    "CameraCalibration": "calibrate",
    "RigCalibration": "calibrate",
    "fit_projections": "calibrate",
    "split_halves": "calibrate",
    # rectification
    "correct_image": "rectify",
    "rectify_rig": "rectify",
    "RectifiedRig": "rectify",
    "collinearity": "rectify",
    # measurement
    "triangulate": "triangulation",
    "Triangulation": "triangulation",
    "measure_pair": "measure",
    "Measurement": "measure",
    "accuracy_report": "report",
    "Report": "report",
    "measure_batch": "batch",
    # target-free line correction
    "estimate_line_correction": "lines",
    "line_correction_metrics": "lines",
    "LineCorrection": "lines",
    # real rigs and interoperability
    "compare_cameras": "compare",
    "CameraComparison": "compare",
    "ExportResult": "interop",
    "fit_opencv_fisheye": "interop",
    "export_camera": "interop",
    "import_camera": "interop",
}

__all__ = sorted(_API) + ["lines", "synthetic", "__version__"]


def __getattr__(name: str) -> Any:
    if name in ("lines", "synthetic", "models", "io"):
        return importlib.import_module(f".{name}", __name__)
    try:
        module = _API[name]
    except KeyError:
        raise AttributeError(f"module 'stereo_fisheye' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
