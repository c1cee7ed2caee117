"""Synthetic distorted line-grid images with a known true undistortion (Yang et al. 2012, section 3).

The paper tests its line-based correction on grid images seen through two kinds of lens:

``"polynomial"``
    The radial correction of the paper's own model family (its eq 2) is the truth:
    ``r_u = C(r_d) r_d`` with ``C(r_d) = 1 + c2 rho^2 + c4 rho^4``, ``rho = r_d / R`` and ``R`` the
    half-diagonal of the image.  We take ``c4 = c2 / 2``.
``"equidistant"``
    An equidistant fisheye ``r_d = f theta`` whose true undistortion is the central (perspective)
    projection with the same focal length, ``r_u = f tan(theta)``; computed with the lens-model
    registry (``CameraModel('equidistant')`` unprojects, ``CameraModel('perspective')`` projects).

Each comes at three strengths, fixed by the incidence angle ``theta_c`` at the image corner
(40, 55 and 70 degrees for mild, medium and strong).  The equidistant ``f`` puts the corner at
``theta_c``; the polynomial lens has the same corner magnification ``C(R) = tan(theta_c) / theta_c``
(1.20, 1.49 and 2.25).  The paper does not publish its distortion parameters; these are ours.

The grid is straight in the corrected (undistorted) plane, with ``C(0) = 1`` so that its spacing
near the centre is ``spacing`` pixels in both images.  Lines are drawn dark on a light background
with a constant width in the *distorted* image (a pen of ``line_width`` pixels following the
distorted lines), anti-aliased analytically: the grey level of a pixel is the area of a bar of
that width convolved with the pixel box and a Gaussian blur of ``blur`` pixels, at the pixel's
first-order distance from the distorted line.

Pure maths, no file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..lines.model import LineCorrection, _check_center, _half_diagonal, _image_size
from ..models.base import as_pixels

KINDS = ("polynomial", "equidistant")


LEVELS = ("mild", "medium", "strong")


CORNER_ANGLE_DEG = {"mild": 40.0, "medium": 55.0, "strong": 70.0}


# Yang, Chen & Yin (2012), Table 2 (polynomial) and Table 3 (equidistant): for each row (method and
# the paper's number of correction parameters = the polynomial's order) the (D, EA, EM) of the
# paper's column groups A and B.
def corner_magnification(level: str) -> float:
    """``tan(theta_c) / theta_c`` of a level: the true ``C`` at the image corner."""
    t = np.radians(CORNER_ANGLE_DEG[_level(level)])
    return float(np.tan(t) / t)


def _level(level: str) -> str:
    if level not in CORNER_ANGLE_DEG:
        raise InputError(f"level must be one of {LEVELS}, got {level!r}")
    return level


@dataclass(frozen=True)
class LineGridTruth:
    """The true undistortion of a synthetic line-grid image.

    Attributes
    ----------
    kind, level : str
        ``"polynomial"`` / ``"equidistant"``; ``"mild"`` / ``"medium"`` / ``"strong"``.
    image_size : (width, height)
    center : (2,) ndarray
        Distortion centre (pixels).
    params : dict
        The lens: ``c2, c4`` (polynomial, in the normalised radius ``r / R``) or ``f_px``
        (equidistant), plus ``theta_corner_deg`` and ``R`` (half-diagonal, pixels).
    lines : list of (N_i, 2) ndarray
        Densely sampled true distorted grid lines (pixels, inside the image), one array per line.
    lines_undistorted : list of (N_i, 2) ndarray
        The same points in the true corrected plane (collinear by construction).
    """

    kind: str
    level: str
    image_size: tuple[int, int]
    center: np.ndarray
    params: dict
    lines: list = field(repr=False)
    lines_undistorted: list = field(repr=False)

    def correction_factor(self, r_d) -> np.ndarray:
        """True ``C(r_d) = r_u / r_d`` (normalised so that ``C(0) = 1``); NaN where undefined."""
        r = np.asarray(r_d, dtype=np.float64)
        flat = r.reshape(-1)
        p = np.stack([self.center[0] + flat, np.full_like(flat, self.center[1])], -1)
        q = self.undistort_points(p)
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.where(flat > 1e-9, (q[:, 0] - self.center[0]) / np.where(flat > 1e-9, flat, 1.0), 1.0)
        return c.reshape(r.shape)

    def undistort_points(self, pixels) -> np.ndarray:
        """True corrected positions (N, 2) of distorted pixels; NaN where undefined."""
        return _undistort(self.kind, self.params, self.center, self.image_size, pixels)

    def distort_points(self, pixels) -> np.ndarray:
        """True distorted positions (N, 2) of corrected pixels; NaN where undefined."""
        return _distort(self.kind, self.params, self.center, self.image_size, pixels)


def lens_params(
    kind: str, level: str, image_size: tuple[int, int], corner_angle: float | None = None
) -> dict:
    """The synthetic lens of a kind and level for an image size (see the module docstring).

    ``corner_angle`` (degrees, in (0, 85]) overrides the level's incidence angle at the corner.
    """
    size = _image_size(image_size)
    R = _half_diagonal(size)
    if corner_angle is None:
        deg = CORNER_ANGLE_DEG[_level(level)]
    else:
        deg = float(corner_angle)
        if not (0 < deg <= 85):
            raise InputError(f"corner_angle must be in (0, 85] degrees, got {corner_angle!r}")
    tc = np.radians(deg)
    if kind == "polynomial":
        m = float(np.tan(tc) / tc)
        c2 = (m - 1.0) / 1.5
        return {"c2": c2, "c4": c2 / 2.0, "R": R, "theta_corner_deg": deg}
    if kind == "equidistant":
        return {"f_px": float(R / tc), "R": R, "theta_corner_deg": deg}
    raise InputError(f"kind must be one of {KINDS}, got {kind!r}")


def _poly_correction(params: dict, center, image_size) -> LineCorrection:
    R = params["R"]
    return LineCorrection([1.0, params["c2"] / R**2, params["c4"] / R**4], center, image_size)


def _cameras(params: dict, center, image_size):
    from ..camera import CameraModel

    f = params["f_px"]
    p = [1.0, f, f, float(center[0]), float(center[1])]
    return CameraModel("equidistant", p, image_size), CameraModel("perspective", p, image_size)


def _undistort(kind, params, center, image_size, pixels) -> np.ndarray:
    d = as_pixels(pixels, nan_ok=True).astype(np.float64)
    if kind == "polynomial":
        return _poly_correction(params, center, image_size).undistort_points(d)
    fish, persp = _cameras(params, center, image_size)
    return persp.project(fish.unproject(d, nan_ok=True), nan_ok=True)


def _distort(kind, params, center, image_size, pixels) -> np.ndarray:
    u = as_pixels(pixels, nan_ok=True).astype(np.float64)
    if kind == "polynomial":
        return _poly_correction(params, center, image_size).distort_points(u)
    fish, persp = _cameras(params, center, image_size)
    return fish.project(persp.unproject(u, nan_ok=True), nan_ok=True)


def render_line_grid(
    kind: str = "polynomial",
    level: str = "medium",
    image_size: tuple[int, int] = (640, 480),
    *,
    spacing: float = 40.0,
    phase: tuple[float, float] = (0.3, 0.4),
    line_width: float = 2.0,
    blur: float = 0.5,
    background: float = 230.0,
    foreground: float = 0.0,
    noise: float = 0.0,
    seed: int = 0,
    center=None,
    orientations: str = "both",
    corner_angle: float | None = None,
    min_spacing: float = 8.0,
) -> tuple[np.ndarray, LineGridTruth]:
    """A distorted grid of straight lines and its true undistortion.

    Parameters
    ----------
    kind : {"polynomial", "equidistant"}
    level : {"mild", "medium", "strong"}
    image_size : (width, height)
    spacing : float
        Grid spacing in the corrected plane (pixels; equal to the distorted spacing at the centre).
    phase : (float, float)
        Offset of the vertical / horizontal lines from the centre, in units of ``spacing`` (0.5
        puts the centre in the middle of a cell; 0 puts a line through it).
    line_width, blur : float
        Width of the dark lines and the Gaussian blur sigma, distorted-image pixels.
    background, foreground : float
        Grey levels of the paper and the ink (8-bit scale).
    noise : float
        Standard deviation of added Gaussian noise (grey levels), from ``seed``.
    center : (2,) array_like, optional
        Distortion centre (default the image centre).
    orientations : {"both", "vertical", "horizontal"}
        Which family of grid lines to draw.
    corner_angle : float, optional
        Incidence angle (degrees) at the image corner, instead of the level's.
    min_spacing : float
        The grid ends where neighbouring lines of a family would come closer than this in the
        distorted image (pixels): a finite board, so that strong distortion does not crowd lines
        into an unresolvable texture near the corners.

    Returns
    -------
    image : (H, W) uint8 ndarray
    truth : LineGridTruth
    """
    from scipy.special import erf as verf

    size = _image_size(image_size)
    if orientations not in ("both", "vertical", "horizontal"):
        raise InputError(f"orientations must be 'both', 'vertical' or 'horizontal', got {orientations!r}")
    if not (spacing > 2 * line_width + 2 and np.isfinite(spacing)):
        raise InputError(f"spacing must exceed 2 * line_width + 2 pixels, got {spacing}")
    if not (line_width > 0 and blur >= 0 and noise >= 0):
        raise InputError("line_width must be > 0, blur and noise >= 0")
    params = lens_params(kind, level, size, corner_angle)
    c = _check_center(center, size)
    w, h = size
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([uu.ravel(), vv.ravel()], -1)

    def und(p):
        return _undistort(kind, params, c, size, p)

    q = und(pix)
    eps = 0.25  # central differences of the true correction, for the first-order distance
    qxp, qxm = und(pix + [eps, 0.0]), und(pix - [eps, 0.0])
    qyp, qym = und(pix + [0.0, eps]), und(pix - [0.0, eps])
    jac_u = (qxp - qxm) / (2 * eps)  # d q / d u  (2,)
    jac_v = (qyp - qym) / (2 * eps)  # d q / d v
    sig = np.sqrt(blur**2 + 1.0 / 12.0)  # Gaussian blur + pixel box (as a Gaussian of equal variance)
    half = line_width / 2.0

    def coverage(axis: int, ph: float) -> np.ndarray:
        g = (q[:, axis] - c[axis]) / spacing - ph
        du = (g - np.rint(g)) * spacing  # signed distance to the nearest line, corrected plane
        grad = np.hypot(jac_u[:, axis], jac_v[:, axis])  # |d(q_axis)/d pixel|
        with np.errstate(invalid="ignore", divide="ignore"):
            dd = du / grad  # first-order distance in the distorted image
        prof = 0.5 * (verf((dd + half) / (np.sqrt(2) * sig)) - verf((dd - half) / (np.sqrt(2) * sig)))
        with np.errstate(invalid="ignore", divide="ignore"):
            on_board = spacing / grad >= min_spacing
        return np.where(np.isfinite(prof) & on_board, prof, 0.0)

    cov = np.zeros(len(pix))
    if orientations in ("both", "vertical"):
        cov = coverage(0, phase[0])
    if orientations in ("both", "horizontal"):
        ch = coverage(1, phase[1])
        cov = 1.0 - (1.0 - cov) * (1.0 - ch)
    img = background - (background - foreground) * cov
    if noise > 0:
        img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    image = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(h, w)

    lines, lines_u = _truth_lines(kind, params, c, size, q, spacing, phase, orientations, min_spacing)
    name = level if corner_angle is None else f"{params['theta_corner_deg']:g}deg"
    truth = LineGridTruth(kind, name, size, c.copy(), params, lines, lines_u)
    return image, truth


def _truth_lines(kind, params, c, size, q, spacing, phase, orientations, min_spacing):
    """Dense true distorted points of every grid line that crosses the image."""
    w, h = size
    finite = np.all(np.isfinite(q), axis=1)
    lo = q[finite].min(axis=0)
    hi = q[finite].max(axis=0)
    lines, lines_u = [], []
    families = []
    if orientations in ("both", "vertical"):
        families.append(0)
    if orientations in ("both", "horizontal"):
        families.append(1)
    for axis in families:
        other = 1 - axis
        i0 = int(np.floor((lo[axis] - c[axis]) / spacing - phase[axis])) - 1
        i1 = int(np.ceil((hi[axis] - c[axis]) / spacing - phase[axis])) + 1
        t = np.arange(lo[other] - 2.0, hi[other] + 2.0, 0.5)
        for i in range(i0, i1 + 1):
            x = c[axis] + (i + phase[axis]) * spacing
            pu = np.empty((t.size, 2))
            pu[:, axis] = x
            pu[:, other] = t
            pd = _distort(kind, params, c, size, pu)
            inside = (
                np.all(np.isfinite(pd), axis=1)
                & (pd[:, 0] >= 0) & (pd[:, 0] <= w - 1) & (pd[:, 1] >= 0) & (pd[:, 1] <= h - 1)
            )
            if inside.any():  # the finite board: local distorted spacing of this family
                eps = 0.25
                pdi = pd[inside]
                gu = (_undistort(kind, params, c, size, pdi + [eps, 0.0]) - _undistort(kind, params, c, size, pdi - [eps, 0.0]))
                gv = (_undistort(kind, params, c, size, pdi + [0.0, eps]) - _undistort(kind, params, c, size, pdi - [0.0, eps]))
                grad = np.hypot(gu[:, axis], gv[:, axis]) / (2 * eps)
                with np.errstate(invalid="ignore", divide="ignore"):
                    board = spacing / grad >= min_spacing
                inside[np.nonzero(inside)[0][~board]] = False
            if inside.sum() < 20:
                continue
            lines.append(pd[inside])
            lines_u.append(pu[inside])
    return lines, lines_u


def sample_lines(
    truth: LineGridTruth, step: float = 4.0, noise: float = 0.0, seed: int = 0, min_length: float = 60.0
) -> list[np.ndarray]:
    """Point lists of the true distorted lines, about ``step`` pixels apart, with optional noise.

    ``noise`` is the standard deviation (pixels) of isotropic Gaussian noise on each point.
    Lines shorter than ``min_length`` pixels are left out.
    """
    rng = np.random.default_rng(seed)
    out = []
    for p in truth.lines:
        seg = np.hypot(*np.diff(p, axis=0).T)
        cuts = np.nonzero(seg > 3.0)[0] + 1  # a line can leave the image and come back
        parts = []
        for q in np.split(p, cuts):
            if len(q) < 2:
                continue
            s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(q, axis=0).T))])
            ts = np.arange(0.0, s[-1], step)
            parts.append(np.stack([np.interp(ts, s, q[:, 0]), np.interp(ts, s, q[:, 1])], -1))
        if not parts:
            continue
        pts = np.concatenate(parts)
        if np.hypot(*(pts.max(axis=0) - pts.min(axis=0))) < min_length:
            continue
        if noise > 0:
            pts = pts + rng.normal(0.0, noise, pts.shape)
        out.append(pts)
    return out
