"""The collinearity check of Zhao (2019) §4.6: the straightness of each row and column of a corrected
circle grid, pooled, with the image-space fit of each line."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import CameraModel
from ..errors import InputError
from .cameras import _centre_focal, _centre_pixel, _check_camera


@dataclass
class Collinearity:
    """Straightness of grid rows and columns after correction to the central projection.

    Each line's standard deviation is ``sqrt(sum d_i^2 / (n - 2))`` with ``d_i`` the orthogonal
    distances (px, in the corrected image) to the total-least-squares line through its ``n``
    points (a line has two parameters); pooled figures pool the sums and the degrees of freedom.

    Attributes
    ----------
    row_std : (rows,) px, NaN for rows with fewer than 3 usable points
    col_std : (cols,) px
    rows : float
        Pooled over the rows -- the paper's figure (0.4157 px on its real data).
    cols : float
        Pooled over the columns.
    overall : float
        Pooled over rows and columns.
    max_distance : float
        Largest |d_i| over all lines (px).
    n_points : int
        Detected points used.
    n_excluded : int
        Detected points that have no central projection (90 degrees or more off the axis).
    output_camera : CameraModel
        The central projection the points were corrected to.
    """

    row_std: np.ndarray
    col_std: np.ndarray
    rows: float
    cols: float
    overall: float
    max_distance: float
    n_points: int
    n_excluded: int
    output_camera: CameraModel

    @property
    def std(self) -> float:
        return self.rows


def _line_fit(p: np.ndarray) -> tuple[float, int, float]:
    """(sum of squared orthogonal distances, degrees of freedom, max distance) of a TLS line."""
    c = p - p.mean(axis=0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    d = c @ vt[-1]
    return float(np.sum(d * d)), len(p) - 2, float(np.max(np.abs(d)))


def collinearity(camera: CameraModel, detection, target, output_camera: CameraModel | None = None) -> Collinearity:
    """The paper's collinearity check (Zhao §5): grid rows corrected to the central projection.

    Every detected centre is unprojected by ``camera`` and projected by a perspective camera with
    the source's focal length in pixels and principal point (the paper's corrected image,
    §4.5.1), or by ``output_camera``; then a straight line is fitted to each row and each column
    of the grid.

    Parameters
    ----------
    camera : CameraModel
        The (calibrated) camera that took the image.
    detection : Detection
        Detected centres with grid ids (``row * cols + col``).
    target : grid target (``.rows``, ``.cols``, ``.lines()``)
    output_camera : CameraModel, optional
        Another central projection to correct to.

    Returns
    -------
    Collinearity
        Per row / column standard deviations and pooled figures (px).

    Raises
    ------
    InputError
        Not a camera / detection / grid target, a detection from an image of another size, or no
        row or column with 3 or more usable points.
    """
    from ..detect.detection import Detection

    camera = _check_camera(camera)
    if not isinstance(detection, Detection):
        raise InputError(f"detection must be a Detection, got {type(detection).__name__}")
    if not all(hasattr(target, a) for a in ("lines", "rows", "cols")):
        raise InputError(f"target must be a grid target (rows, cols, lines()), got {type(target).__name__}")
    if tuple(detection.image_size) != tuple(camera.image_size):
        raise InputError(
            f"the detection is from a {detection.image_size[0]}x{detection.image_size[1]} image but the camera is "
            f"{camera.image_size[0]}x{camera.image_size[1]}"
        )
    if output_camera is None:
        fx, fy = _centre_focal(camera)
        c = _centre_pixel(camera)
        output_camera = CameraModel("perspective", [1.0, fx, fy, c[0], c[1]], camera.image_size)
    else:
        _check_camera(output_camera, "output_camera")
    rays = camera.unproject(detection.points, nan_ok=True) if len(detection) else np.zeros((0, 3))
    qc = output_camera.project(rays, nan_ok=True) if len(detection) else np.zeros((0, 2))
    usable = np.all(np.isfinite(qc), axis=1)
    corrected = {int(i): q for i, q, ok in zip(detection.ids, qc, usable) if ok}
    lines = target.lines()
    n_rows = int(target.rows)

    def fit(group):
        stds, ss_all, dof_all, dmax = [], 0.0, 0, 0.0
        for ids in group:
            pts = np.array([corrected[int(i)] for i in ids if int(i) in corrected]).reshape(-1, 2)
            if len(pts) < 3:
                stds.append(np.nan)
                continue
            ss, dof, dm = _line_fit(pts)
            stds.append(np.sqrt(ss / dof))
            ss_all += ss
            dof_all += dof
            dmax = max(dmax, dm)
        return np.array(stds), ss_all, dof_all, dmax

    rs, rss, rdof, rmax = fit(lines[:n_rows])
    cs, css, cdof, cmax = fit(lines[n_rows:])
    if rdof + cdof == 0:
        raise InputError("no grid row or column has 3 or more usable detected points")
    pooled = lambda ss, dof: float(np.sqrt(ss / dof)) if dof else float("nan")  # noqa: E731
    return Collinearity(
        row_std=rs, col_std=cs, rows=pooled(rss, rdof), cols=pooled(css, cdof), overall=pooled(rss + css, rdof + cdof),
        max_distance=max(rmax, cmax), n_points=int(usable.sum()), n_excluded=int((~usable).sum()),
        output_camera=output_camera,
    )
