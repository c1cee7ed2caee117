"""Stereo measurement of a known target: 3-D centres, checked against the target's geometry.

:func:`measure_pair` detects the target in both images of a pair (labels that agree between the
two sides), triangulates every centre seen in both (:func:`stereo_fisheye.triangulate`, optimal
method, with covariance), and compares the result with what the target is known to be:

* **distances** between all pairs of centres (error in mm and in %), each with its standard
  deviation from the pixel noise and the calibration covariance (points of one pair share the
  calibration, so their errors are correlated and the propagation uses the joint covariance);
* **straightness** of every row and column in 3-D (RMS and largest distance to the fitted line);
* **planarity** (RMS and largest distance to the fitted plane);
* **shape**: the distance of every point from the target after the best rigid fit (the colour of
  the point cloud);
* the paper's **image-space collinearity** (:func:`stereo_fisheye.collinearity`, both images).

The pixel noise: given, or estimated from the pair's own reprojection residuals.  Circle centres
are not equally certain -- a small circle less than a large one, a foreshortened one least along
its major axis (the detector's errors on rendered fisheye images follow this: normalised by it,
radial and tangential errors agree, and the spread between images drops from 41 % to 14 %) -- so
circle detections give each centre its own 2 x 2 covariance shape from its ellipse
(:meth:`Detection.centre_covariance`), whose common scale the residuals estimate.

Every figure carries its uncertainty: distances a standard deviation each (and the share of errors
inside the 95 % interval), straightness, planarity and shape the RMS that noise alone would give
(``expected_rms``, from the same covariances) -- a straight row measured with noise is not
perfectly straight, and the comparison says whether the measured deviation is more than noise.

Frames and units: points in the left camera frame (metres); reported lengths in millimetres where
the key says ``_mm``; pixels follow the package convention.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..calibrate.pairs import pair_pose_test
from ..detect.detection import Detection
from ..errors import DetectionError, InputError, MeasurementError
from ..imaging.read import read_image
from ..io.files import to_json, write_bytes, write_json
from ..io.guard import guard_write
from ..rig import StereoRig
from ..targets import CircleGridTarget, PlanarTarget
from .checks import (
    CHI2_1_MEDIAN,
    CHI2_1_REJECT,
    MAX_PAIRS,
    _collinearity,
    _Cov,
    _distance_summary,
    _distance_table,
    _line_check,
    _plane_check,
    _shape_check,
)
from .plausibility import (
    SWAPPED_HINT,
    count_other_boards,
    looks_swapped,
    model_sigma,
    pair_check,
    refuse_identical_pixels,
    refuse_same_image,
    refuse_two_boards,
    with_model_floor,
)
from .triangulate import Triangulation, triangulate

MEASUREMENT_FORMAT = "stereo-fisheye/measurement"


MIN_COMMON = 6


Detector = Callable[[Any, Any, PlanarTarget, StereoRig], tuple]


@dataclass
class Measurement:
    """The stereo measurement of one image pair of a known target.

    Attributes
    ----------
    ids : (N,) int
        Target feature ids (``row * cols + col``) measured (seen in both images, not rejected).
    points : (N, 3) float
        Triangulated centres in the left camera frame (m).
    covariance : (N, 3, 3) float
        Their covariance (m^2): pixel noise and calibration.
    pixels_left, pixels_right : (N, 2) float
        The matched centres (px).
    reprojection_error : (N, 2) float
        Distance between detected and reprojected centre, left and right (px).
    point_error : (N,) float
        Distance of each point from the target after the best rigid fit (m): the colour of the
        point cloud.
    distances : dict of (M,) arrays
        ``id_a``, ``id_b``, ``measured_m``, ``true_m``, ``error_m`` and ``sigma_m`` (one standard
        deviation) for every pair of measured centres (or ``MAX_PAIRS`` of them).
    lines : list of dict
        One per row and column with 3 or more points: ``kind`` (row/col), ``index``, ``n``,
        ``rms_mm``, ``max_mm``, ``expected_rms_mm`` (what noise alone gives).
    planarity, shape : dict
        ``rms_mm``, ``max_mm``, ``expected_rms_mm`` (and the plane normal / the fitted pose).
    collinearity : dict
        The paper's image-space check per side (px), when :mod:`stereo_fisheye.rectify` is present.
    summary : dict
        The headline figures (see :meth:`summary_rows`).
    rejected : list of dict
        Centres dropped before the checks, each with its id and the reason.
    names : (str, str)
        What the two images were (file names when read from files).
    """

    target: PlanarTarget
    ids: np.ndarray
    points: np.ndarray
    covariance: np.ndarray
    pixels_left: np.ndarray
    pixels_right: np.ndarray
    reprojection_error: np.ndarray
    point_error: np.ndarray
    distances: dict
    lines: list[dict]
    planarity: dict
    shape: dict
    collinearity: dict
    summary: dict
    rejected: list[dict] = field(default_factory=list)
    names: tuple[str, str] = ("left", "right")
    info: dict = field(default_factory=dict)
    triangulation: Triangulation | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.ids.size)

    def __repr__(self) -> str:
        d = self.summary.get("distances", {})
        return (f"Measurement({len(self)} points, {d.get('n', 0)} distances, mean |error| "
                f"{d.get('mean_abs_mm', float('nan')):.3f} mm, names={self.names})")

    # -- exports -------------------------------------------------------------------------------
    def point_std(self) -> np.ndarray:
        """(N, 3) standard deviations of x, y, z (m)."""
        return np.sqrt(np.clip(np.diagonal(self.covariance, axis1=1, axis2=2), 0, None))

    def colors(self, vmax: float | None = None, cmap: str = "viridis") -> np.ndarray:
        """(N, 3) RGB in [0, 1] of :attr:`point_error` on ``cmap`` from 0 to ``vmax`` metres
        (default: the largest error)."""
        from matplotlib import colormaps

        e = np.asarray(self.point_error, float)
        top = float(vmax) if vmax is not None else (float(np.nanmax(e)) if e.size and np.nanmax(e) > 0 else 1.0)
        if not (np.isfinite(top) and top > 0):
            raise InputError(f"vmax must be a positive length in metres, got {vmax!r}")
        return np.asarray(colormaps[cmap](np.clip(e / top, 0, 1))[:, :3], dtype=np.float64)

    def to_point_cloud(self, vmax: float | None = None, cmap: str = "viridis"):
        """An ``open3d.geometry.PointCloud`` of the centres (m, left frame), coloured by
        :attr:`point_error` (see :meth:`colors`)."""
        try:
            import open3d as o3d
        except ImportError as exc:  # pragma: no cover - optional dependency
            raise MeasurementError("point clouds need open3d (pip install 'stereo-fisheye[pointcloud]')") from exc
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(np.ascontiguousarray(self.points, dtype=np.float64))
        pc.colors = o3d.utility.Vector3dVector(self.colors(vmax, cmap))
        return pc

    def ply_bytes(self, vmax: float | None = None, cmap: str = "viridis") -> bytes:
        """A binary little-endian PLY: x y z (float64, m), red green blue (uchar), and per point
        ``id`` (int32), ``error_mm`` and ``sigma_mm`` (float32: rigid-fit error and the RMS of the
        x, y, z standard deviations)."""
        n = len(self)
        rgb = np.round(self.colors(vmax, cmap) * 255).astype(np.uint8)
        dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                       ("id", "<i4"), ("error_mm", "<f4"), ("sigma_mm", "<f4")])
        rec = np.empty(n, dt)
        rec["x"], rec["y"], rec["z"] = self.points.T
        rec["red"], rec["green"], rec["blue"] = rgb.T
        rec["id"] = self.ids
        rec["error_mm"] = 1e3 * self.point_error
        rec["sigma_mm"] = 1e3 * np.sqrt(np.mean(self.point_std() ** 2, axis=1)) if n else np.zeros(0)
        header = "\n".join([
            "ply", "format binary_little_endian 1.0",
            f"comment stereo-fisheye measurement of {self.names[0]} / {self.names[1]}; metres, left camera frame",
            f"element vertex {n}",
            "property double x", "property double y", "property double z",
            "property uchar red", "property uchar green", "property uchar blue",
            "property int id", "property float error_mm", "property float sigma_mm",
            "end_header", "",
        ])
        return header.encode("ascii") + rec.tobytes()

    def save_ply(self, path: str | os.PathLike, vmax: float | None = None, cmap: str = "viridis") -> Path:
        """Write the point cloud as PLY (atomically); open3d, MeshLab and CloudCompare read it.  Never
        over the measured images."""
        return write_bytes(guard_write(path, self.names), self.ply_bytes(vmax, cmap))

    def to_dict(self) -> dict:
        """Everything as JSON-friendly values (NaN becomes null when written)."""
        from ..camera import provenance

        tab = self.distances
        dist = {k: np.asarray(v).tolist() for k, v in tab.items()}
        d = {
            "format": MEASUREMENT_FORMAT,
            "version": 1,
            "meta": provenance(),
            "names": list(self.names),
            "target": self.target.to_dict(),
            "summary": self.summary,
            "points": {
                "ids": self.ids.tolist(),
                "xyz_m": self.points.tolist(),
                "std_m": self.point_std().tolist(),
                "covariance_m2": self.covariance.tolist(),
                "pixels_left": self.pixels_left.tolist(),
                "pixels_right": self.pixels_right.tolist(),
                "reprojection_error_px": self.reprojection_error.tolist(),
                "rigid_fit_error_m": self.point_error.tolist(),
            },
            "distances": dist,
            "lines": self.lines,
            "planarity": self.planarity,
            "shape": self.shape,
            "collinearity": self.collinearity,
            "rejected": self.rejected,
            "info": self.info,
        }
        return d

    def save_json(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_dict` as JSON (atomically), never over the measured images."""
        return write_json(guard_write(path, self.names), self.to_dict())

    def summary_rows(self) -> list[tuple[str, str, str]]:
        """(figure, value, uncertainty / expected) rows for a printed table."""
        s = self.summary
        d = s.get("distances", {})
        rows = [
            ("points measured", f"{s['n_points']}", f"{len(self.rejected)} rejected"),
            ("reprojection rms", f"{s['reprojection_rms_px']:.3f} px",
             f"sigma {s['pixel_sigma_px']:.3f} px ({'estimated' if s['pixel_sigma_estimated'] else 'given'})"),
            ("point std (median)", f"{s['point_std_median_mm']:.3f} mm", "x, y, z RMS"),
        ]
        if d.get("n"):
            rows += [
                ("distances", f"{d['n']}", ""),
                ("  mean |error|", f"{d['mean_abs_mm']:.3f} mm", f"predicted rms {d.get('predicted_rms_mm', np.nan):.3f} mm"),
                ("  rms error", f"{d['rms_mm']:.3f} mm", f"z rms {d.get('z_rms', np.nan):.2f} (1 = as predicted)"),
                ("  95th pct |error|", f"{d['p95_abs_mm']:.3f} mm", f"in 95% interval: {100 * d.get('coverage_95', np.nan):.1f}%"),
                ("  max |error|", f"{d['max_abs_mm']:.3f} mm", f"{d['max_abs_pct']:.3f} %"),
                ("  mean |error| %", f"{d['mean_abs_pct']:.4f} %", f"scale {d['scale_error_ppm']:+.0f} ppm"),
            ]
        st = s.get("straightness", {})
        if st.get("n_lines"):
            rows.append(("straightness rms (worst line)", f"{st['rms_mm']:.3f} mm ({st['worst_mm']:.3f})",
                         f"noise alone {st.get('expected_rms_mm', np.nan):.3f} mm"))
        pl = self.planarity
        if pl:
            rows.append(("planarity rms / max", f"{pl['rms_mm']:.3f} / {pl['max_mm']:.3f} mm",
                         f"noise alone {pl.get('expected_rms_mm', np.nan):.3f} mm"))
        sh = self.shape
        if sh:
            rows.append(("rigid-fit rms / max", f"{sh['rms_mm']:.3f} / {sh['max_mm']:.3f} mm",
                         f"noise alone {sh.get('expected_rms_mm', np.nan):.3f} mm"))
        for side in ("left", "right"):
            c = self.collinearity.get(side)
            if isinstance(c, dict) and "rows_px" in c:
                rows.append((f"collinearity {side} (rows / cols)", f"{c['rows_px']:.4f} / {c['cols_px']:.4f} px",
                             f"noise alone {c.get('expected_rows_px', np.nan):.4f} / "
                             f"{c.get('expected_cols_px', np.nan):.4f} px"))
        pc = s.get("pair_check") or {}
        if pc:
            ratio = pc.get("noise_ratio")
            rows.append(("pair fits the rig", "yes" if pc.get("fits_rig") else "NO",
                         "-" if ratio is None else f"noise {ratio:.1f}x the calibration's (limit "
                                                   f"{pc.get('noise_ratio_limit', np.nan):g}x)"))
            pt = pc.get("pose_test")
            rows.append(("board poses agree with the rig", "-" if pt is None else "yes" if pt["fits"] else "NO",
                         "not recorded in the rig file" if pt is None else
                         f"{pt['sigmas']:.1f} sigmas (limit {pt['threshold_sigmas']:.1f})"))
            ang = pc.get("view_angle_deg") or {}
            if ang:
                rows.append(("uncertainty backed", "yes" if pc.get("uncertainty_holds") else "NO",
                             f"view angle {max(ang.values()):.0f} deg (limit {pc.get('grazing_limit_deg', np.nan):g})"))
        return rows

    @property
    def warnings(self) -> list[str]:
        """Why this pair does not fit the rig or why its uncertainty is not backed (empty when all is well)."""
        return list((self.summary.get("pair_check") or {}).get("reasons") or [])


def _name(x, default: str) -> str:
    if isinstance(x, (str, os.PathLike)):
        return str(x)
    return default


def _load(x, name: str):
    """An image array, a Detection (kept) or a path (read through io)."""
    if isinstance(x, Detection):
        return x
    if isinstance(x, (str, os.PathLike)):
        return read_image(x)
    if isinstance(x, np.ndarray):
        return x
    raise InputError(f"{name}: expected an image array, a file path or a Detection, got {type(x).__name__}")


def _check_size(x, cam, name: str, side: str) -> None:
    if isinstance(x, Detection):
        size = tuple(x.image_size)
    else:
        if x.ndim not in (2, 3) or x.size == 0:
            raise InputError(f"{name}: not an image (array of shape {x.shape})")
        size = (x.shape[1], x.shape[0])
    if size != tuple(cam.image_size):
        raise InputError(
            f"{name}: the image is {size[0]}x{size[1]} but the rig's {side} camera was calibrated at "
            f"{cam.image_size[0]}x{cam.image_size[1]}; measure with images of the calibrated size"
        )


def default_detector(left, right, target: PlanarTarget, rig: StereoRig):
    """Detect ``target`` in both images with labels that agree.

    Circle grids go through :func:`stereo_fisheye.detect_circle_grid_pair` (bias-corrected with the rig's
    cameras, right labels matched to the left's); other targets through :func:`stereo_fisheye.detection.detect`
    on each image, a second board in view noted (:func:`.plausibility.count_other_boards`).
    Returns ``(Detection | None, Detection | None)``."""
    if isinstance(target, CircleGridTarget):
        from ..detect.labels import detect_circle_grid_pair

        return detect_circle_grid_pair(left, right, target, rig=rig)
    from ..detect import detect

    dl, dr = detect(left, target, camera=rig.left), detect(right, target, camera=rig.right)
    count_other_boards((dl, dr), (left, right), target)
    if dl is not None and dr is not None:
        try:
            from ..detect.labels import align_pair_labels

            dr, _ = align_pair_labels(dl, dr, target)
        except (ImportError, InputError):
            pass  # measure_pair's epipolar check still matches the labels
    return dl, dr


def match_labels(rig: StereoRig, dl: Detection, dr: Detection, target: PlanarTarget) -> tuple[Detection, dict]:
    """Relabel the right detection by the grid symmetry that agrees with the rig's epipolar geometry.

    A grid that looks the same turned by 180 degrees (90 for square grids) can be labelled
    differently in the two images.  Each symmetric relabelling of the right detection is
    triangulated against the left one; the labelling whose median reprojection residual is
    smallest wins if it is clearly (4x) better than the given one.  Returns the (possibly
    relabelled) right detection and what was found.
    """
    from ..detect.labels import _relabel, grid_symmetries

    scores = []
    for perm in grid_symmetries(target):
        ids_r = perm[dr.ids]
        common = np.intersect1d(dl.ids, ids_r)
        if common.size < 3:
            scores.append(np.inf)
            continue
        order = np.argsort(ids_r)
        pos = np.searchsorted(ids_r[order], common)
        qr = dr.points[order][pos]
        tri = triangulate(rig, dl.lookup(common), qr, method="midpoint", full_output=True)
        r = np.hypot(tri.reprojection_error[:, 0], tri.reprojection_error[:, 1])
        r = np.where(tri.valid, r, np.inf)
        scores.append(float(np.median(r)))
    k = int(np.argmin(scores)) if scores else 0
    info = {"median_residual_px": scores, "right_relabelled": False}
    if k != 0 and np.isfinite(scores[k]) and not (scores[0] <= 4 * scores[k]):
        dr = _relabel(dr, grid_symmetries(target)[k])
        info["right_relabelled"] = True
    return dr, info


def _outliers(tri: Triangulation, keep: np.ndarray, sigma_given: bool, rounds: int = 5) -> np.ndarray:
    """Points whose reprojection residual is beyond the 99.99 % point of chi-square(1) times the
    noise variance: estimated robustly (median) from the points themselves, and never below the
    given ``pixel_sigma`` (residuals also carry calibration errors, so a given sigma alone would
    reject good points).  A boolean mask."""
    r2 = np.sum(tri.reprojection_error**2, axis=1)
    if tri.residual_variance is not None:
        # anisotropic centre covariances known up to a scale: residuals in units of their own spread
        r2 = r2 / tri.residual_variance
    floor = np.max(tri.pixel_sigma, axis=1) ** 2 if sigma_given else np.zeros(r2.size)
    good = keep.copy()
    for _ in range(rounds):
        if good.sum() < 3:
            break
        s2 = np.maximum(np.median(r2[good]) / CHI2_1_MEDIAN, floor)
        bad = good & ~(r2 <= CHI2_1_REJECT * s2)
        if not bad.any():
            break
        good &= ~bad
    return keep & ~good


def _subset_sigma(pixel_sigma, keep: np.ndarray):
    s = np.asarray(pixel_sigma, float)
    if s.ndim >= 1 and s.shape[0] == keep.size and keep.size != 2:
        return s[keep]
    return pixel_sigma


def measure_pair(
    rig: StereoRig,
    left_image,
    right_image,
    target: PlanarTarget,
    *,
    detector: Detector | None = None,
    method: str = "optimal",
    pixel_sigma: float | Sequence[float] | None = None,
    calibration_covariance=None,
    min_common: int = MIN_COMMON,
    reject_outliers: bool = True,
    max_pairs: int = MAX_PAIRS,
    collinearity: bool = True,
    check_labels: bool = True,
    names: tuple[str, str] | None = None,
    model_error: bool = True,
) -> Measurement:
    """Measure a known target with a calibrated rig from one image pair.

    Parameters
    ----------
    rig : StereoRig
        The calibrated rig (``X_right = R @ X_left + t``); its cameras' ``image_size`` must match
        the images.
    left_image, right_image : array, path or Detection
        Images (grey/BGR arrays), image files (read with :func:`stereo_fisheye.io.read_image`), or
        ready detections (labels must agree between the two sides) -- then nothing is detected.
    target : CircleGridTarget or CheckerboardTarget
        The known geometry the measurement is checked against.
    detector : callable, optional
        ``detector(left, right, target, rig) -> (Detection | None, Detection | None)`` with
        pair-consistent labels; default :func:`default_detector`.
    method : {"optimal", "midpoint"}
        Triangulation method (:func:`stereo_fisheye.triangulate`).
    pixel_sigma : float or (2,), optional
        Detection noise (px per axis, or (left, right)).  Default: estimated from the pair's own
        reprojection residuals (one degree of freedom per point).  Circle detections (with fitted
        ellipses) then get one anisotropic covariance per centre --
        :meth:`Detection.centre_covariance`: small circles noisier, foreshortened ones least
        certain along their major axis -- whose common scale the residuals estimate; other
        detections one isotropic sigma.
    calibration_covariance : (P, P), optional
        Full calibration covariance (see :func:`stereo_fisheye.triangulate`); default: the blocks
        the rig and its cameras carry.
    min_common : int
        Fewest centres seen in both images (after outlier rejection) to measure at all.
    reject_outliers : bool
        Drop centres whose reprojection residual is beyond the 99.99 % point of what the (robustly
        estimated) noise allows -- a mislabelled or badly located centre; listed in ``rejected``.
    max_pairs : int
        Most centre pairs used for the distance check (a seeded random subset beyond).
    collinearity : bool
        Also run the paper's image-space collinearity check on both images.
    check_labels : bool
        Make sure both sides label a symmetric grid alike (:func:`match_labels`: the relabelling
        that fits the rig's epipolar geometry), whatever the detector did.
    names : (str, str), optional
        How to call the two images in messages (default: their paths, or "left image" /
        "right image").
    model_error : bool
        With an estimated pixel noise (no ``pixel_sigma``) and a rig file that records its
        calibration residuals: no point is taken as known better, in pixels, than each camera's
        calibration showed its model reproduces real features (residual RMS / sqrt 2 per axis) —
        the model's own error, the board's flatness and blur, which a pair's epipolar residuals do
        not show.  Where a pair's noise is below that, isotropic variance is added to reach it
        (``summary["model_sigma_px"]``, ``summary["pixel_sigma_used_px"]``).  Default True.

    Returns
    -------
    Measurement

    Raises
    ------
    MeasurementError
        An image of another size than the rig's camera, the target not found in one image, labels
        that cannot be matched between the images, fewer than ``min_common`` common centres.  The
        message names the image.
    FileFormatError
        An image file that cannot be read (named).
    InputError
        Not a rig / target, a bad option.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> rig = sf.load_rig("calibration/rigs/sample_rig.json")            # doctest: +SKIP
    >>> target = sf.load_target("calibration/targets/circle_grid_9x7_40mm.yaml")  # doctest: +SKIP
    >>> m = sf.measure_pair(rig, "data/sample/left/0000.png", "data/sample/right/0000.png", target)  # doctest: +SKIP
    >>> m.summary["distances"]["mean_abs_mm"]                             # doctest: +SKIP
    """
    if not isinstance(rig, StereoRig):
        raise InputError(f"measure_pair needs a StereoRig, got {type(rig).__name__}")
    if not isinstance(target, PlanarTarget):
        raise InputError(f"target must be a CircleGridTarget or CheckerboardTarget, got {type(target).__name__}")
    if isinstance(min_common, bool) or not isinstance(min_common, (int, np.integer)) or min_common < 3:
        raise InputError(f"min_common must be an integer >= 3, got {min_common!r}")
    if isinstance(max_pairs, bool) or not isinstance(max_pairs, (int, np.integer)) or max_pairs < 1:
        raise InputError(f"max_pairs must be a positive integer, got {max_pairs!r}")
    if names is None:
        names = (_name(left_image, "left image"), _name(right_image, "right image"))
    else:
        names = (str(names[0]), str(names[1]))
    left = _load(left_image, names[0])
    right = _load(right_image, names[1])
    _check_size(left, rig.left, names[0], "left")
    _check_size(right, rig.right, names[1], "right")
    refuse_same_image(left_image, right_image, names)
    refuse_identical_pixels(left, right, names)

    # -- detection ------------------------------------------------------------------------------
    if isinstance(left, Detection) and isinstance(right, Detection):
        dl, dr = left, right
        how = "given"
    else:
        if isinstance(left, Detection) or isinstance(right, Detection):
            raise InputError("give both sides as images or both as Detections")
        det = detector or default_detector
        try:
            dl, dr = det(left, right, target, rig)
        except DetectionError as exc:
            raise MeasurementError(f"{names[0]} / {names[1]}: {exc}") from exc
        how = getattr(det, "__name__", "detector")
        if dl is None:
            raise MeasurementError(f"{names[0]}: the target is not in view (no {target.kind} found in the left image)")
        if dr is None:
            why = dl.info.get("pair") if isinstance(dl.info.get("pair"), str) else "no target found in the right image"
            raise MeasurementError(f"{names[1]}: the target is not in view or not matched ({why})")
    for d_, nm in ((dl, names[0]), (dr, names[1])):
        if not isinstance(d_, Detection):
            raise InputError(f"{nm}: the detector returned {type(d_).__name__}, not a Detection")
        if d_.ids.size and d_.ids.max() >= target.n_points:
            raise MeasurementError(f"{nm}: detected ids up to {d_.ids.max()} but the target has {target.n_points} features")
    refuse_two_boards((dl, dr), names, target.kind)
    label_info: dict = {}
    if check_labels:
        dr, label_info = match_labels(rig, dl, dr, target)
    ids, ql, qr = dl.common(dr)
    if ids.size < min_common:
        raise MeasurementError(
            f"{names[0]} / {names[1]}: only {ids.size} target features are seen in both images "
            f"(left {len(dl)}, right {len(dr)}); at least {min_common} are needed"
        )

    # -- triangulation, outliers ---------------------------------------------------------------
    from .solve import TriangulationStatus

    n_common = int(ids.size)
    rejected: list[dict] = []
    pcov = None
    if pixel_sigma is None and dl.ellipses is not None and dr.ellipses is not None:
        pcov = np.stack([dl.centre_covariance(ids), dr.centre_covariance(ids)], axis=1)
        if not np.all(np.isfinite(pcov)):
            pcov = None
    tri = triangulate(rig, ql, qr, method=method, return_covariance=True, full_output=True,
                      pixel_sigma=pixel_sigma, pixel_covariance=pcov, calibration_covariance=calibration_covariance)
    for k in np.flatnonzero(~tri.valid):
        rejected.append({"id": int(ids[k]), "reason": f"not triangulated ({TriangulationStatus(tri.status[k]).name})"})
    keep = tri.valid.copy()
    if reject_outliers:
        out = _outliers(tri, keep, pixel_sigma is not None)
        for k in np.flatnonzero(out):
            rejected.append({"id": int(ids[k]), "reason": f"outlier: reprojection residual "
                             f"{np.hypot(*tri.reprojection_error[k]):.3g} px"})
        if out.any():
            # re-triangulate the inliers so that the noise estimate reflects them alone
            keep &= ~out
            ids, ql, qr = ids[keep], ql[keep], qr[keep]
            pcov = None if pcov is None else pcov[keep]
            tri = triangulate(rig, ql, qr, method=method, return_covariance=True, full_output=True,
                              pixel_sigma=None if pixel_sigma is None else _subset_sigma(pixel_sigma, keep),
                              pixel_covariance=pcov, calibration_covariance=calibration_covariance)
            keep = tri.valid.copy()
    pscale = 1.0
    if pcov is not None and keep.sum() >= 2:
        # the centres' covariance shapes are known, their common scale (edge noise) is not
        pscale = tri.residual_scale()
        tri = tri.with_pixel_scale(pscale)
    pair_sigma = tri.pixel_sigma.copy()  # the pair's own noise (the pair check compares it with the rig's)
    # each centre's detection covariance (px^2): the ellipse-fit shape times the pair's scale, or sigma^2 I
    C_detect = pcov * pscale if pcov is not None else pair_sigma[:, :, None, None] ** 2 * np.eye(2)
    floor = model_sigma(rig) if (pixel_sigma is None and model_error) else None
    if floor is not None and keep.any():
        # model error, board flatness, blur: what the calibration's residual shows the model reproduces
        tri = triangulate(rig, ql, qr, method=method, return_covariance=True, full_output=True,
                          pixel_covariance=with_model_floor(C_detect, floor),
                          calibration_covariance=calibration_covariance)
        keep &= tri.valid
    n_ok = int(keep.sum())
    if n_ok < min_common:
        raise MeasurementError(
            f"{names[0]} / {names[1]}: only {n_ok} centres could be triangulated reliably "
            f"({len(rejected)} rejected); at least {min_common} are needed"
            + (f"; {SWAPPED_HINT}" if looks_swapped(rig, ql, qr) else
               "; the images do not fit the rig's epipolar geometry: are they one pair of this rig?"
               if n_ok == 0 and len(rejected) >= min_common else "")
        )
    index = np.flatnonzero(keep)
    ids_m = ids[index]
    X = tri.points[index]
    P_board = target.points()[ids_m]

    # -- checks ------------------------------------------------------------------------------------
    cov = _Cov(tri, index)
    tab = _distance_table(X, P_board, ids_m, tri, index, int(max_pairs))
    dsum = _distance_summary(tab)
    lines = []
    pos = {int(i): k for k, i in enumerate(ids_m)}
    n_rows = target.rows
    for li, line in enumerate(target.lines()):
        sel = np.array([pos[int(i)] for i in line if int(i) in pos], dtype=int)
        if sel.size < 3:
            continue
        entry = {"kind": "row" if li < n_rows else "col", "index": int(li if li < n_rows else li - n_rows)}
        entry.update(_line_check(X, sel, cov))
        lines.append(entry)
    planarity = _plane_check(X, np.arange(len(X)), cov) if len(X) >= 4 else {}
    point_error, shape = _shape_check(X, P_board, cov)
    if len(lines):
        rms = np.array([ln["rms_mm"] for ln in lines])
        exp = np.array([ln.get("expected_rms_mm", np.nan) for ln in lines])
        ns = np.array([ln["n"] for ln in lines])
        straight = {"n_lines": len(lines), "rms_mm": float(np.sqrt(np.sum(ns * rms**2) / ns.sum())),
                    "worst_mm": float(rms.max()), "expected_rms_mm": float(np.sqrt(np.sum(ns * exp**2) / ns.sum()))}
    else:
        straight = {"n_lines": 0}
    sig = pair_sigma
    coll = {}
    if collinearity:
        dets = (Detection(ql[index], ids_m, dl.image_size), Detection(qr[index], ids_m, dr.image_size))
        # the reference is detection noise alone: each centre's own covariance
        coll = _collinearity(rig, dets, target, {"left": C_detect[index, 0], "right": C_detect[index, 1]})
    rep = tri.reprojection_error[index]
    std = np.sqrt(np.clip(np.diagonal(tri.covariance[index], axis1=1, axis2=2), 0, None))  # type: ignore[index]
    summary = {
        "n_points": int(len(X)),
        "n_left": len(dl), "n_right": len(dr), "n_common": n_common,
        "reprojection_rms_px": float(np.sqrt(np.mean(np.sum(rep**2, axis=1)))),
        "pixel_sigma_px": float(sig[0, 0]) if np.allclose(sig, sig[0, 0]) else float(np.sqrt(np.mean(sig**2))),
        "pixel_sigma_estimated": bool(pixel_sigma is None),
        "model_sigma_px": None if floor is None else [float(floor[0]), float(floor[1])],
        "pixel_sigma_used_px": float(np.sqrt(np.mean(tri.pixel_sigma[index] ** 2))),
        "calibration_covariance": tri.calibration_jacobian is not None,
        "point_std_median_mm": 1e3 * float(np.median(np.sqrt(np.mean(std**2, axis=1)))),
        "range_m": [float(np.linalg.norm(X, axis=1).min()), float(np.linalg.norm(X, axis=1).max())],
        "distances": dsum,
        "straightness": straight,
        "planarity": {k: v for k, v in planarity.items() if k != "normal"},
        "shape": {k: v for k, v in shape.items() if k != "board_in_left"},
        "collinearity": {s: {k: v for k, v in c.items() if not isinstance(v, list)} for s, c in coll.items()
                         if isinstance(c, dict)},
    }
    board = shape["board_in_left"]
    pose = pair_pose_test(rig, P_board, ql[index], qr[index], (np.array(board["R"]), np.array(board["t"])))
    summary["pair_check"] = pair_check(rig, summary, X, planarity.get("normal"), pose)
    if not summary["pair_check"]["fits_rig"] and looks_swapped(rig, ql[index], qr[index]):
        summary["pair_check"]["reasons"].append(SWAPPED_HINT)
    info = {"method": method, "detection": how, "rig": {"baseline_m": rig.baseline, "left_model": rig.left.model,
                                                        "right_model": rig.right.model, "meta": rig.meta},
            "status": tri.status_counts(), "labels": label_info, "left_info": _jsonable(dl.info),
            "right_info": _jsonable(dr.info)}
    return Measurement(
        target=target, ids=ids_m, points=X, covariance=tri.covariance[index],  # type: ignore[index]
        pixels_left=ql[index], pixels_right=qr[index], reprojection_error=rep, point_error=point_error,
        distances=tab, lines=lines, planarity=planarity, shape=shape, collinearity=coll, summary=summary,
        rejected=rejected, names=names, info=info, triangulation=tri,
    )


def _jsonable(d: dict) -> dict:
    """The JSON-friendly part of a detector's info."""
    out = {}
    for k, v in d.items():
        if isinstance(v, (str, int, float, bool)) or v is None:
            out[k] = v
        elif isinstance(v, (dict, list)):
            try:
                to_json(v)
                out[k] = v
            except (TypeError, ValueError):
                pass
    return out
