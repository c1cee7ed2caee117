"""Points of the scene measured with a calibrated rig: :func:`measure_points`.

A point is named by its pixel in the left image.  Its match in the right image is searched for
along its epipolar curve -- a row of the lat-lon rectified pair (:func:`~stereo_fisheye.rectify_rig`,
``kind='latlon'``, over the calibrated field) -- by normalised cross-correlation with a sub-pixel peak
(:func:`.match.match_points`), or given.  The matched pixels are triangulated by
:func:`~stereo_fisheye.triangulate` (optimal method) with

* the pixel noise of the match: the left pixel defines the point (a tiny variance), the right one
  is uncertain along the rectified row by the match's ``sigma`` (px: the larger of the image-noise
  formula's and the scatter of the neighbours' matches about their plane, see :mod:`.match`),
  mapped to the fisheye image
  through the rectification (so the triangulation's first-order covariance moves the point along
  the left ray, as a disparity error does);
* the rig's calibration covariance (joint, or per camera and rig transform), which correlates
  every point of the pair -- :meth:`PointMeasurement.distance` uses the joint covariance.

A match that is weak (``score < min_score``: ``"no_match"``), not unique (a second NCC peak within
``margin`` of the best, or a right window that finds another left pixel: ``"ambiguous"``) or a left
pixel outside the field (``"out_of_view"``) gives NaN, never a silent wrong point.

Frames and units: points in the left camera frame, metres; pixels follow the package convention.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import InputError, MeasurementError
from ...io.files import write_bytes, write_json, write_text
from ...io.guard import guard_write
from ...models.base import as_pixels
from ..triangulate import Triangulation, triangulate
from .match import SIGMA_FLOOR, match_points
from .rectified import max_disparity, rectified_pair

POINTS_FORMAT = "stereo-fisheye/scene-points"
STATUSES = ("ok", "ambiguous", "no_match", "out_of_view")
LEFT_SIGMA = 1e-3  # px: the left pixel defines the point (a variance the triangulation needs > 0)
GIVEN_SIGMA = 0.5  # px: default noise of given right pixels (a careful click)
CSV_COLUMNS = ("name", "u", "v", "u_right", "v_right", "X", "Y", "Z", "sigma_X", "sigma_Y", "sigma_Z",
               "range", "sigma_range", "score", "status")


@dataclass
class PointMeasurement:
    """Points of a scene measured with a rig (:func:`measure_points`).

    Attributes
    ----------
    names : list of str, (N,)
    points_left : (N, 2) left pixels (as given)
    points : (N, 3) left camera frame, metres; NaN rows unless ``status == "ok"``
    covariance : (N, 3, 3) m^2, pixel noise + calibration; NaN unless ok
    range, range_std : (N,) metres from the left camera centre and its standard deviation
    points_right : (N, 2) the matched (or given) right pixels; NaN where none
    score : (N,) NCC of the match (NaN for given right pixels)
    status : (N,) str, one of ``"ok"``, ``"ambiguous"``, ``"no_match"``, ``"out_of_view"``
    sigma_match : (N,) px, the standard deviation of the match along the epipolar curve (given
        right pixels: their ``pixel_sigma``)
    info : dict, how it was measured
    """

    names: list
    points_left: np.ndarray
    points: np.ndarray
    covariance: np.ndarray
    range: np.ndarray
    range_std: np.ndarray
    points_right: np.ndarray
    score: np.ndarray
    status: np.ndarray
    sigma_match: np.ndarray
    info: dict = field(default_factory=dict)
    sources: tuple = ()
    triangulation: Triangulation | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        c = self.status_counts()
        return f"PointMeasurement({len(self)} points, " + ", ".join(f"{k} {v}" for k, v in c.items()) + ")"

    @property
    def ok(self) -> np.ndarray:
        return self.status == "ok"

    def status_counts(self) -> dict:
        return {s: int(np.sum(self.status == s)) for s in STATUSES if np.any(self.status == s)}

    def std(self) -> np.ndarray:
        """(N, 3) standard deviations of X, Y, Z (m)."""
        return np.sqrt(np.clip(np.diagonal(self.covariance, axis1=1, axis2=2), 0, None))

    def _index(self, a) -> int:
        if isinstance(a, (int, np.integer)) and not isinstance(a, bool):
            if not 0 <= a < len(self):
                raise InputError(f"point index {a} out of range (0..{len(self) - 1})")
            return int(a)
        if a in self.names:
            return self.names.index(a)
        raise InputError(f"no point named {a!r} (names: {', '.join(map(str, self.names[:8]))}"
                         f"{', ...' if len(self) > 8 else ''})")

    def distance(self, a, b) -> tuple[float, float]:
        """``(distance, sigma)`` in metres between two points (names or indices), with the joint
        covariance (the calibration error is shared by both points).  NaN unless both are ok."""
        i, j = self._index(a), self._index(b)
        if not (self.ok[i] and self.ok[j]) or self.triangulation is None:
            return float("nan"), float("nan")
        dvec = self.points[i] - self.points[j]
        dist = float(np.linalg.norm(dvec))
        e = dvec / dist if dist > 0 else np.zeros(3)
        C = self.triangulation.joint_covariance([i, j])
        J = np.concatenate([e, -e])
        return dist, float(np.sqrt(max(J @ C @ J, 0.0)))

    def distances(self) -> list[dict]:
        """Every pair of ok points: ``{"a", "b", "distance_m", "sigma_m"}``."""
        idx = np.flatnonzero(self.ok)
        out = []
        for k, i in enumerate(idx):
            for j in idx[k + 1:]:
                d, s = self.distance(int(i), int(j))
                out.append({"a": self.names[i], "b": self.names[j], "distance_m": d, "sigma_m": s})
        return out

    # -- exports -----------------------------------------------------------------------------------
    def rows(self) -> list[list]:
        """One row per point in the order of :data:`CSV_COLUMNS`."""
        s = self.std()
        return [[self.names[i], *self.points_left[i], *self.points_right[i], *self.points[i], *s[i],
                 self.range[i], self.range_std[i], self.score[i], self.status[i]] for i in range(len(self))]

    def to_dict(self) -> dict:
        """JSON-friendly values (NaN becomes null when written)."""
        from ...camera import provenance

        return {
            "format": POINTS_FORMAT,
            "version": 1,
            "meta": provenance(),
            "frame": "left camera, metres",
            "points": [
                {"name": self.names[i], "pixel_left": self.points_left[i].tolist(),
                 "pixel_right": self.points_right[i].tolist(), "xyz_m": self.points[i].tolist(),
                 "std_m": self.std()[i].tolist(), "covariance_m2": self.covariance[i].tolist(),
                 "range_m": float(self.range[i]), "range_std_m": float(self.range_std[i]),
                 "score": float(self.score[i]), "sigma_match_px": float(self.sigma_match[i]),
                 "status": str(self.status[i])}
                for i in range(len(self))
            ],
            "distances": self.distances(),
            "status_counts": self.status_counts(),
            "info": self.info,
        }

    def save_json(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_dict` as JSON (atomically), never over the measured images."""
        return write_json(guard_write(path, self.sources), self.to_dict())

    def csv_text(self) -> str:
        def cell(x):
            if isinstance(x, str):
                return x if not any(c in x for c in ',"\n') else '"' + x.replace('"', '""') + '"'
            return "" if not np.isfinite(x) else f"{float(x):.9g}"

        return "\n".join([",".join(CSV_COLUMNS)] + [",".join(cell(c) for c in r) for r in self.rows()]) + "\n"

    def save_csv(self, path: str | os.PathLike) -> Path:
        """Write one row per point (:data:`CSV_COLUMNS`; metres, empty cells for NaN), atomically."""
        return write_text(guard_write(path, self.sources), self.csv_text())

    def ply_bytes(self) -> bytes:
        """Binary little-endian PLY of the ok points: x y z (float64, m), red green blue (uchar: the
        range sigma on viridis up to its largest), ``range_std_mm`` and ``score`` (float32)."""
        from matplotlib import colormaps

        m = self.ok
        n = int(m.sum())
        s = self.range_std[m]
        top = float(np.max(s)) if n and np.max(s) > 0 else 1.0
        rgb = np.round(np.asarray(colormaps["viridis"](s / top))[:, :3] * 255).astype(np.uint8).reshape(n, 3)
        dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                       ("range_std_mm", "<f4"), ("score", "<f4")])
        rec = np.empty(n, dt)
        rec["x"], rec["y"], rec["z"] = self.points[m].T
        rec["red"], rec["green"], rec["blue"] = rgb.T
        rec["range_std_mm"] = 1e3 * s
        rec["score"] = np.nan_to_num(self.score[m], nan=-2.0)
        header = "\n".join([
            "ply", "format binary_little_endian 1.0",
            "comment stereo-fisheye scene points; metres, left camera frame",
            f"element vertex {n}", "property double x", "property double y", "property double z",
            "property uchar red", "property uchar green", "property uchar blue",
            "property float range_std_mm", "property float score", "end_header", "",
        ])
        return header.encode("ascii") + rec.tobytes()

    def save_ply(self, path: str | os.PathLike) -> Path:
        """Write the ok points as PLY (atomically); open3d, MeshLab and CloudCompare read it."""
        return write_bytes(guard_write(path, self.sources), self.ply_bytes())


def _names(names, n: int) -> list[str]:
    if names is None:
        return [f"p{i}" for i in range(n)]
    out = [str(x) for x in names]
    if len(out) != n:
        raise InputError(f"names must have one entry per point ({n}), got {len(out)}")
    if len(set(out)) != n:
        dup = sorted({x for x in out if out.count(x) > 1})
        raise InputError(f"point names must be unique; repeated: {', '.join(dup[:5])}")
    return out


def measure_points(rig, left_image, right_image, points_left, points_right=None, *, names=None,
                   min_range: float = 0.2, window: int = 11, min_score: float = 0.8, margin: float = 0.1,
                   pixel_sigma: float = GIVEN_SIGMA, sigma_floor: float = SIGMA_FLOOR,
                   rectified=None) -> PointMeasurement:
    """Measure points of the scene: 3-D positions with uncertainty of left-image pixels.

    Parameters
    ----------
    rig : StereoRig
    left_image, right_image : image arrays (H, W[, C]) of the rig's image size, or file paths
    points_left : (N, 2) left pixels (u, v)
    points_right : (N, 2), optional
        The matching right pixels; without them each point is searched for along its epipolar
        curve (module docstring).  NaN rows are searched for.
    names : N strings, optional (default ``p0, p1, ...``)
    min_range : metres; the search covers points at least this far from the left camera
    window : odd number of pixels, the side of the NCC window in the rectified images
    min_score, margin : float
        A match needs NCC >= ``min_score`` and no other peak within ``margin`` of its score.
    pixel_sigma : px, the noise of given right pixels (and of the left ones when right ones are given)
    sigma_floor : px added in quadrature to every match's sigma (default none)
    rectified : RectifiedRig, optional
        ``sf.rectify_rig(rig, 'latlon')`` made once for many pairs of this rig.

    Returns
    -------
    PointMeasurement

    Raises
    ------
    InputError
        Not a rig, images of the wrong size or identical, points not (N, 2), bad names or options.
    MeasurementError
        No point at all could be measured (every status other than "ok").

    Examples
    --------
    >>> import numpy as np, stereo_fisheye as sf
    >>> from stereo_fisheye.synthetic.scene import room_scene
    >>> rig = sf.synthetic.make_rig("equisolid", 185, (480, 360))
    >>> left, right = room_scene().render_pair(rig)
    >>> m = sf.measure_points(rig, left, right, [[240.0, 180.0], [300.0, 150.0]], names=["a", "b"])
    >>> m.status.tolist()
    ['ok', 'ok']
    """
    ql = as_pixels(points_left, "points_left").reshape(-1, 2)
    n = len(ql)
    if n == 0:
        raise InputError("points_left is empty: give at least one (u, v) pixel")
    nm = _names(names, n)
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 5 or window % 2 == 0:
        raise InputError(f"window must be an odd number of pixels >= 5, got {window!r}")
    if not (-1 < min_score < 1) or not (0 <= margin < 1):
        raise InputError("min_score must lie in (-1, 1) and margin in [0, 1)")
    if not (np.isfinite(pixel_sigma) and pixel_sigma > 0) or not (np.isfinite(sigma_floor) and sigma_floor >= 0):
        raise InputError("pixel_sigma must be > 0 and sigma_floor >= 0 (pixels)")
    given = None
    if points_right is not None:
        given = as_pixels(points_right, "points_right", nan_ok=True).reshape(-1, 2)
        if given.shape != ql.shape:
            raise InputError(f"points_right must have the shape of points_left {ql.shape}, got {given.shape}")
    pair = rectified_pair(rig, left_image, right_image, "latlon", rectified=rectified)
    rect = pair.rect
    w, h = rig.left.image_size
    with np.errstate(invalid="ignore"):
        in_img = (ql[:, 0] >= -0.5) & (ql[:, 0] <= w - 0.5) & (ql[:, 1] >= -0.5) & (ql[:, 1] <= h - 0.5)
    q_rect = rect.rectify_points("left", ql)
    q_rect[~in_img] = np.nan
    status = np.full(n, "ok", dtype=object)
    score = np.full(n, np.nan)
    sigma = np.full(n, np.nan)
    qr = np.full((n, 2), np.nan)
    search = np.ones(n, bool) if given is None else ~np.all(np.isfinite(given), axis=1)
    if given is not None:
        qr[~search] = given[~search]
        sigma[~search] = pixel_sigma
    d_max = max_disparity(rect, min_range)
    if search.any():
        m = match_points(pair.left, pair.right, q_rect[search], d_max, half=window // 2, min_score=min_score,
                         margin=margin, noise=pair.noise, sigma_floor=sigma_floor)
        status[search] = m["status"]
        score[search] = m["score"]
        sigma[search] = m["sigma"]
        d = m["disparity"]
        qr_rect = np.stack([q_rect[search, 0] - d, q_rect[search, 1]], -1)
        qr[search] = rect.unrectify_points("right", qr_rect)
    # pixel covariances: left pinned, right along the rectified row (searched) or isotropic (given)
    pcov = np.zeros((n, 2, 2, 2))
    pcov[:, 0] = np.eye(2) * LEFT_SIGMA**2
    pcov[~search, 0] = np.eye(2) * pixel_sigma**2
    pcov[~search, 1] = np.eye(2) * pixel_sigma**2
    if search.any():
        si = np.flatnonzero(search)
        hstep = 0.05
        qa = np.stack([q_rect[si, 0] - m["disparity"] + hstep, q_rect[si, 1]], -1)
        jac = (rect.unrectify_points("right", qa) - qr[si]) / hstep  # d(fisheye right) / d(rectified u)
        cr = sigma[si, None, None] ** 2 * jac[:, :, None] * jac[:, None, :] + np.eye(2) * LEFT_SIGMA**2
        pcov[si, 1] = np.nan_to_num(cr, nan=1.0)
        pcov[si[~np.all(np.isfinite(cr), axis=(1, 2))], 1] = np.eye(2)
    status[~in_img | ~np.all(np.isfinite(q_rect), axis=1)] = "out_of_view"
    good = (status == "ok") & np.all(np.isfinite(qr), axis=1)
    status[(status == "ok") & ~good] = "out_of_view"
    if not good.any():
        c = {s: int(np.sum(status == s)) for s in STATUSES if np.any(status == s)}
        raise MeasurementError("no point could be measured (" + ", ".join(f"{k}: {v}" for k, v in c.items()) +
                               "); check that the points lie on textured surfaces seen by both cameras")
    tri = triangulate(rig, np.where(good[:, None], ql, np.nan), np.where(good[:, None], qr, np.nan), "optimal",
                      return_covariance=True, full_output=True, pixel_covariance=pcov)
    status[good & ~tri.valid] = "out_of_view"
    X = tri.points.copy()
    C = tri.covariance.copy()
    ok = status == "ok"
    X[~ok] = np.nan
    C[~ok] = np.nan
    rng = np.linalg.norm(X, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = X / rng[:, None]
        rstd = np.sqrt(np.einsum("ni,nij,nj->n", e, C, e))
    qr[~ok & search] = np.nan
    info = {"rectification": {"kind": rect.kind, "size": list(rect.output_camera.image_size),
                              "baseline_m": rect.baseline},
            "noise_grey": pair.noise, "window_px": int(window), "min_score": min_score, "margin": margin,
            "min_range_m": min_range, "max_disparity_px": d_max, "sigma_floor_px": sigma_floor,
            "calibration_covariance": tri.covariance_calibration is not None,
            "given_right": int((~search).sum())}
    return PointMeasurement(nm, ql, X, C, rng, rstd, qr, score, status.astype(str), sigma, info,
                            pair.names, tri)
