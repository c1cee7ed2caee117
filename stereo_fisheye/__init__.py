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

from ._version import __version__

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
    "get_model": "models.registry",
    "list_models": "models.registry",
    "model_variants": "models.registry",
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
    "Detection": "detect.detection",
    # detection
    "detect_circle_grid": "detect.circles.detector",
    "detect_circle_grid_pair": "detect.labels",
    "draw_detection": "detect.draw",
    "detect_checkerboard": "detect.checkerboard.detector",
    "detect_checkerboard_verbose": "detect.checkerboard.detector",
    "detect_verbose": "detect",
    "align_pair_labels": "detect.labels",
    # calibration
    "calibrate_camera": "calibrate.camera",
    "calibrate_rig": "calibrate.rig",
    "CameraCalibration": "calibrate.results",
    "RigCalibration": "calibrate.results",
    "fit_projections": "calibrate.camera",
    "split_halves": "compare",
    # rectification
    "correct_image": "rectify.correct",
    "rectify_rig": "rectify.rig",
    "calibrated_fov_deg": "rectify.cameras",
    "field_choice": "rectify.cameras",
    "RectifiedRig": "rectify.rig",
    "collinearity": "rectify.collinearity",
    # measurement
    "triangulate": "measure.triangulate",
    "Triangulation": "measure.triangulate",
    "measure_pair": "measure.pair",
    "Measurement": "measure.pair",
    "accuracy_report": "measure.report.build",
    "Report": "measure.report.build",
    "measure_batch": "measure.batch.run",
    "measure_points": "measure.scene.points",
    "PointMeasurement": "measure.scene.points",
    "dense_depth": "measure.scene.depth",
    "DepthMap": "measure.scene.depth",
    # target-free line correction
    "estimate_line_correction": "lines.estimators",
    "line_correction_metrics": "lines.metrics",
    "LineCorrection": "lines.model",
    # real rigs and interoperability
    "compare_cameras": "compare",
    "CameraComparison": "compare",
    "ExportResult": "interop.exchange",
    "fit_opencv_fisheye": "interop.native",
    "export_camera": "interop.exchange",
    "import_camera": "interop.exchange",
    # files and images (the package's own safe readers and atomic writers)
    "read_image": "imaging.read",
    "write_image": "imaging.read",
    "check_image_format": "imaging.read",
    "max_image_pixels": "imaging.read",
    "to_grey": "imaging.read",
    "list_images": "io.files",
    "pair_files": "io.pairs",
    "check_output": "io.guard",
    "OutputGuard": "io.guard",
    "read_json": "io.files",
    "write_json": "io.files",
    "write_text": "io.files",
    "write_bytes": "io.files",
    "to_json": "io.files",
    "provenance": "camera",
    # geometry
    "rodrigues": "geometry.so3",
    "rotation_vector": "geometry.so3",
    # further detection, rectification and batch names
    "detect_circle_grid_explain": "detect.circles.detector",
    "check_image": "rectify.maps",
    "BatchProgress": "measure.batch.run",
    "read_batch_result": "measure.batch.records",
}

# subpackages reachable as attributes (``sf.synthetic``, ``sf.lines`` are public namespaces)
_SUBPACKAGES = ("lines", "synthetic", "models", "io", "imaging", "geometry", "detect", "calibrate", "rectify",
                "measure", "interop")

__all__ = sorted(_API) + ["lines", "synthetic", "__version__"]


def __getattr__(name: str) -> Any:
    if name in _SUBPACKAGES:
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
