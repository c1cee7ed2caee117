"""Ground-truth renderer: planar targets seen through any CameraModel, with known answers.

Each pixel integrates the light over its area: a regular grid of samples everywhere, and a dense
stratified, jittered grid in the pixels an edge crosses (``RenderOptions.edge_supersample``).  Each
sample is inverse-mapped to a ray, the ray is intersected with
the board plane and the board's pattern is looked up there; then optical blur, vignetting and
uneven light, noise and quantisation are applied.  A small decentring (tangential) distortion can
be added on top of the camera model so that no test scene is exactly the model being fitted; the
truth records the projections *with* that distortion (what an ideal detector would find).

Main entry points
-----------------
classic_camera      a camera of one of the five classic projections filling the image circle
make_rig            a stereo rig of two such cameras
random_board_poses  board poses visible in one camera or both cameras of a rig
render_view         one image of a target
true_projections    where the feature centres truly land
make_dataset        a set of views (mono) or pairs (stereo), optionally written to a folder
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import CameraModel
from ..errors import InputError
from ..geometry.so3 import rodrigues
from ..models.radial import CLASSIC_MODELS, classic_unit_radius
from ..rig import StereoRig
from ..targets import CheckerboardTarget, CircleGridTarget, PlanarTarget

TRUTH_FORMAT = "stereo-fisheye/synthetic-truth"


def classic_camera(
    kind: str = "equisolid",
    fov: float = 185.0,
    image_size: tuple[int, int] = (1280, 960),
    fill: float = 0.96,
    principal_offset: tuple[float, float] = (0.0, 0.0),
    aspect: float = 1.0,
    f: float = 1.0,
) -> CameraModel:
    """A camera of a classic projection whose image circle (radius at fov/2) fills ``fill`` of the
    shorter image half-side.

    Parameters
    ----------
    kind : one of perspective, stereographic, equidistant, equisolid, orthographic
    fov : full field of view in degrees
    image_size : (width, height) pixels
    fill : image-circle radius as a fraction of min(width, height) / 2
    principal_offset : (du, dv) pixels from the image centre
    aspect : mv / mu
    f : focal length in model units (the gauge; mu = pixels per unit)
    """
    if kind not in CLASSIC_MODELS:
        raise InputError(f"unknown classic projection {kind!r}; one of {sorted(CLASSIC_MODELS)}")
    w, h = image_size
    tmax = np.radians(fov) / 2
    g = float(classic_unit_radius(kind, tmax))
    if not np.isfinite(g) or g <= 0:
        raise InputError(f"a {kind} lens cannot have a {fov} degree field of view")
    r_px = fill * min(w, h) / 2
    mu = r_px / (f * g)
    u0 = (w - 1) / 2 + principal_offset[0]
    v0 = (h - 1) / 2 + principal_offset[1]
    return CameraModel(kind, [f, mu, mu * aspect, u0, v0], image_size, fov=fov)


def make_rig(
    kind: str = "equisolid",
    fov: float = 185.0,
    image_size: tuple[int, int] = (1280, 960),
    baseline: float = 0.12,
    seed: int = 0,
    perturb: bool = True,
) -> StereoRig:
    """A stereo rig of two classic cameras, the right one ``baseline`` metres to the right.

    With ``perturb`` the two cameras differ slightly (principal point, aspect) and the right camera
    is turned by a fraction of a degree, as in a real rig.
    """
    rng = np.random.default_rng(seed)
    cams = []
    for _ in range(2):
        off = tuple(rng.uniform(-6, 6, 2)) if perturb else (0.0, 0.0)
        aspect = 1 + (rng.uniform(-0.003, 0.003) if perturb else 0.0)
        cams.append(classic_camera(kind, fov, image_size, principal_offset=off, aspect=aspect,
                                   fill=0.96 + (rng.uniform(-0.01, 0.01) if perturb else 0.0)))
    rvec = np.radians(rng.uniform(-0.5, 0.5, 3)) if perturb else np.zeros(3)
    R = rodrigues(rvec)
    # right camera centre at (baseline, 0, 0) in the left frame: t = -R c
    c = np.array([baseline, rng.uniform(-0.002, 0.002) if perturb else 0.0, rng.uniform(-0.002, 0.002) if perturb else 0.0])
    t = -R @ c
    return StereoRig(cams[0], cams[1], R, t, meta={"made_by": "synthetic.make_rig", "kind": kind, "fov": fov})


@dataclass
class Decentering:
    """A small tangential (decentring) distortion applied in pixel space after the model.

    ``delta(q)`` uses Brown's tangential terms on ``x = (q - c) / F`` (c: principal point, F: focal
    length in pixels at the centre).  ``p1 = p2 = 0`` is no distortion.
    """

    p1: float = 0.0
    p2: float = 0.0

    def _xy(self, camera: CameraModel, q: np.ndarray):
        fx, fy = camera.focal_pixels()
        c = camera.principal_point
        return (q[..., 0] - c[0]) / fx, (q[..., 1] - c[1]) / fy, fx, fy

    def apply(self, camera: CameraModel, q: np.ndarray) -> np.ndarray:
        if self.p1 == 0 and self.p2 == 0:
            return q
        x, y, fx, fy = self._xy(camera, q)
        r2 = x * x + y * y
        dx = 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        dy = self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return np.stack([q[..., 0] + fx * dx, q[..., 1] + fy * dy], axis=-1)

    def remove(self, camera: CameraModel, q: np.ndarray, iters: int = 8) -> np.ndarray:
        if self.p1 == 0 and self.p2 == 0:
            return q
        p = q.copy()
        for _ in range(iters):
            p = p - (self.apply(camera, p) - q)
        return p

    def to_dict(self) -> dict:
        return {"p1": self.p1, "p2": self.p2}


@dataclass
class Swirl(Decentering):
    """A non-radial distortion no radial polynomial (nor decentring) represents, applied in pixel space
    after the model like :class:`Decentering`: a tangential displacement that changes with the radius,

        q' = q + amplitude_px sin(2 pi r / period_px) (-(y - c_y), x - c_x) / r

    (``r = |q - c|``, c the principal point): counter-clockwise where the sine is positive, clockwise
    where it is negative; zero at the centre.  ``amplitude_px = 0`` is no distortion.
    """

    amplitude_px: float = 0.0
    period_px: float = 600.0

    def apply(self, camera: CameraModel, q: np.ndarray) -> np.ndarray:
        if self.amplitude_px == 0:
            return q
        c = camera.principal_point
        d = q - c
        r = np.hypot(d[..., 0], d[..., 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 0, self.amplitude_px * np.sin(2 * np.pi * r / self.period_px) / np.where(r > 0, r, 1), 0.0)
        return np.stack([q[..., 0] - s * d[..., 1], q[..., 1] + s * d[..., 0]], axis=-1)

    def remove(self, camera: CameraModel, q: np.ndarray, iters: int = 8) -> np.ndarray:
        if self.amplitude_px == 0:
            return q
        p = q.copy()
        for _ in range(iters):  # a fixed-point iteration: the displacement changes by < 1 % per pixel
            p = p - (self.apply(camera, p) - q)
        return p

    def to_dict(self) -> dict:
        return {"kind": "swirl", "amplitude_px": self.amplitude_px, "period_px": self.period_px}


def _look_rotation(normal_towards_board: np.ndarray, roll: float) -> np.ndarray:
    """Rotation whose third column is ``normal_towards_board`` (board z axis), rolled about it."""
    z = normal_towards_board / np.linalg.norm(normal_towards_board)
    a = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R0 = np.stack([x, y, z], axis=1)
    c, s = np.cos(roll), np.sin(roll)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return R0 @ Rz


def _feature_margin_points(target: PlanarTarget) -> np.ndarray:
    """Board points that must be in view for every feature (and its circle) to be visible."""
    pts = target.points()
    if isinstance(target, CircleGridTarget):
        ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1) * target.radius * 1.6
        pts = (pts[:, None, :] + ring[None]).reshape(-1, 3)
    return pts


def _in_view(camera: CameraModel, p_cam: np.ndarray, margin_px: float = 3.0, theta_margin: float = 0.0) -> np.ndarray:
    q, valid = camera.project_valid(p_cam, nan_ok=True)
    w, h = camera.image_size
    theta = np.arctan2(np.hypot(p_cam[:, 0], p_cam[:, 1]), p_cam[:, 2])
    ok = valid & (theta <= camera.theta_max - theta_margin)
    with np.errstate(invalid="ignore"):
        ok &= (q[:, 0] >= margin_px) & (q[:, 0] <= w - 1 - margin_px) & (q[:, 1] >= margin_px) & (q[:, 1] <= h - 1 - margin_px)
    return ok


def random_board_poses(
    target: PlanarTarget,
    n: int,
    camera: CameraModel | StereoRig,
    distance: tuple[float, float] = (0.3, 0.8),
    max_tilt: float = 50.0,
    max_theta: float | None = None,
    full: bool = True,
    seed: int | np.random.Generator = 0,
    max_tries: int = 20000,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` random poses ``(R, t)`` (board in the camera / left frame) at which the board is in view.

    Parameters
    ----------
    camera : CameraModel or StereoRig
        With a rig, the board must be in view of both cameras.
    distance : (min, max) distance in metres of the board centre from the (left) camera
    max_tilt : largest angle in degrees between the board normal and the line of sight
    max_theta : largest off-axis angle in degrees of the board centre (default: the field of view
        less a margin)
    full : every feature (and the whole circle) in view; otherwise at least 60 % of features
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    cams = [camera.left, camera.right] if isinstance(camera, StereoRig) else [camera]
    rig = camera if isinstance(camera, StereoRig) else None
    tmax = min(c.theta_max for c in cams)
    centre_theta = np.radians(max_theta) if max_theta is not None else tmax * 0.85
    pts_b = _feature_margin_points(target) if full else target.points()
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(max_tries):
        if len(out) == n:
            break
        # direction uniform over the cap theta < centre_theta
        ct = rng.uniform(np.cos(centre_theta), 1.0)
        th = np.arccos(ct)
        ph = rng.uniform(-np.pi, np.pi)
        d = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        dist = rng.uniform(*distance)
        C = d * dist
        # board normal (board +z, pointing away from the camera) near the line of sight
        tilt = np.radians(rng.uniform(0, max_tilt))
        az = rng.uniform(-np.pi, np.pi)
        a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(d, a)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        nrm = np.cos(tilt) * d + np.sin(tilt) * (np.cos(az) * e1 + np.sin(az) * e2)
        R = _look_rotation(nrm, rng.uniform(-np.pi, np.pi))
        t = C - R @ target.center()
        p_left = pts_b @ R.T + t
        ok = True
        for i, cam in enumerate(cams):
            p = p_left if i == 0 else rig.to_right(p_left)  # type: ignore[union-attr]
            # the board must face the camera
            centre = (target.center() @ R.T + t) if i == 0 else rig.to_right(target.center() @ R.T + t)  # type: ignore[union-attr]
            nrm_c = R[:, 2] if i == 0 else rig.R @ R[:, 2]  # type: ignore[union-attr]
            if np.dot(nrm_c, centre) / np.linalg.norm(centre) < np.cos(np.radians(80)):
                ok = False
                break
            vis = _in_view(cam, p, theta_margin=np.radians(1.0))
            if full and not vis.all():
                ok = False
                break
            if not full and vis.mean() < 0.6:
                ok = False
                break
        if ok:
            out.append((R, t))
    if len(out) < n:
        raise InputError(
            f"found only {len(out)} of {n} board poses in view after {max_tries} tries; "
            "widen the distance range or the tilt, or use a smaller target"
        )
    return out


@dataclass
class RenderOptions:
    """How real a rendered image looks."""

    supersample: int = 3  # samples per pixel axis everywhere (a regular grid)
    # samples per axis (stratified, jittered) in pixels whose regular samples disagree -- pattern
    # edges -- and their neighbours: a sensor integrates light over the pixel, and a coarse regular
    # grid quantises an edge's coverage coherently along the edge (3 x 3: ~0.02 px circle-centre
    # errors no real camera has).  0: the regular grid only.
    edge_supersample: int = 16
    blur_sigma: float = 0.7
    noise_sigma: float = 2.0  # grey levels of an 8-bit image
    vignetting: float = 0.0  # 0 .. 1: relative darkening at the edge of the image circle
    light_gradient: float = 0.0  # 0 .. 1: relative brightness change across the image
    occlusion: float = 0.0  # 0 .. 1: probability of a random occluder over part of the board
    white: float = 0.88
    black: float = 0.10
    background: float = 0.35
    board_margin: float | None = None  # metres of white border around the features (default: one pitch)
    decentering: Decentering = field(default_factory=Decentering)
    bit_depth: int = 8

    def record(self) -> dict:
        """The options as a truth file records them (``"render"``; the decentring has its own key)."""
        return {k: v for k, v in self.__dict__.items() if k != "decentering"}


def _pattern(target: PlanarTarget, bx: np.ndarray, by: np.ndarray, opt: RenderOptions) -> np.ndarray:
    """Reflectance at board coordinates (metres); NaN off the board."""
    s = target.spacing
    m = opt.board_margin if opt.board_margin is not None else s
    x0, y0 = -m, -m
    x1, y1 = (target.cols - 1) * s + m, (target.rows - 1) * s + m
    on = (bx >= x0) & (bx <= x1) & (by >= y0) & (by <= y1)
    val = np.full(bx.shape, opt.white)
    if isinstance(target, CircleGridTarget):
        ci = np.clip(np.round(bx / s), 0, target.cols - 1)
        ri = np.clip(np.round(by / s), 0, target.rows - 1)
        d2 = (bx - ci * s) ** 2 + (by - ri * s) ** 2
        val = np.where(d2 <= target.radius**2, opt.black, val)
    elif isinstance(target, CheckerboardTarget):
        # squares between inner corners; the board has one extra square on each side
        ix = np.floor(bx / s)
        iy = np.floor(by / s)
        inside = (ix >= -1) & (ix <= target.cols - 1) & (iy >= -1) & (iy <= target.rows - 1)
        dark = ((ix + iy) % 2 == 0) & inside
        val = np.where(dark, opt.black, val)
    return np.where(on, val, np.nan)


def _radiance(camera: CameraModel, target: PlanarTarget, R: np.ndarray, t: np.ndarray, q: np.ndarray,
              opt: RenderOptions) -> np.ndarray:
    """Scene value (0..1) seen at pixel positions ``q`` (n, 2): the board's pattern, the background
    beside the board, 0 outside the image circle."""
    q = opt.decentering.remove(camera, q)
    ray, valid = camera.unproject_valid(q, nan_ok=True)
    nrm = R[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        lam = float(nrm @ t) / (ray @ nrm)
        pb = (ray * lam[:, None] - t) @ R  # board coordinates
    ok = valid & (lam > 0) & np.isfinite(lam)
    refl = np.where(ok, _pattern(target, pb[:, 0], pb[:, 1], opt), np.nan)
    refl = np.where(np.isnan(refl) & valid, opt.background, refl)
    return np.nan_to_num(refl, nan=0.0)


def render_view(
    camera: CameraModel,
    target: PlanarTarget,
    R: np.ndarray,
    t: np.ndarray,
    options: RenderOptions | None = None,
    seed: int | np.random.Generator = 0,
) -> np.ndarray:
    """Render one view of ``target`` at pose ``X_cam = R @ X_board + t``.

    Returns an (H, W) uint8 image (uint16 when ``options.bit_depth == 16``).  Pixels outside the
    image circle (beyond the camera's ``theta_max``) are black, as in a real fisheye image.
    """
    import cv2

    opt = options or RenderOptions()
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    w, h = camera.image_size
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    img = integrate_pixels(camera, lambda q: _radiance(camera, target, R, t, q, opt), opt, rng)
    img = shade(img, camera, opt, rng)
    if opt.occlusion > 0 and rng.uniform() < opt.occlusion:
        # a random convex blob in the image over part of the board
        p_occ = (target.center() + rng.uniform(-0.5, 0.5, 3) * [*target.extent, 0]) @ R.T + t
        q_c = camera.project(p_occ[None], nan_ok=True)[0]
        if np.all(np.isfinite(q_c)):
            rad = rng.uniform(0.03, 0.08) * min(w, h)
            cv2.circle(img, (int(q_c[0]), int(q_c[1])), int(rad), float(rng.uniform(0.2, 0.6)), -1)
    return quantise(img, opt, rng)


def integrate_pixels(camera: CameraModel, radiance, opt: RenderOptions, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float image: each pixel the mean of ``radiance(q (n, 2)) -> (n,)`` over its area -- a
    regular ``opt.supersample`` grid, then (``opt.edge_supersample > 0``) a stratified, jittered grid
    in the pixels whose samples disagree and their neighbours."""
    import cv2

    w, h = camera.image_size
    s = max(1, int(opt.supersample))
    offs = (np.arange(s) + 0.5) / s - 0.5
    acc = np.zeros((h, w))
    first = np.zeros((h, w))
    mixed = np.zeros((h, w), bool)
    rows_per_chunk = max(1, 2_000_000 // (w * s * s))
    for r0 in range(0, h, rows_per_chunk):
        r1 = min(h, r0 + rows_per_chunk)
        vv, uu = np.mgrid[r0:r1, 0:w].astype(float)
        k = 0
        for dy in offs:
            for dx in offs:
                q = np.stack([uu + dx, vv + dy], -1).reshape(-1, 2)
                val = radiance(q).reshape(r1 - r0, w)
                acc[r0:r1] += val
                if k == 0:
                    first[r0:r1] = val
                else:
                    mixed[r0:r1] |= val != first[r0:r1]
                k += 1
    img = acc / (s * s)
    e = int(opt.edge_supersample)
    if e > 0 and mixed.any():
        # edge pixels -- mixed samples, or a value unlike a neighbour's (an edge running between two
        # rows of samples) -- and their neighbours, integrated again on an e x e stratified grid,
        # each sample jittered inside its cell
        mixed[:, 1:] |= img[:, 1:] != img[:, :-1]
        mixed[:, :-1] |= img[:, 1:] != img[:, :-1]
        mixed[1:] |= img[1:] != img[:-1]
        mixed[:-1] |= img[1:] != img[:-1]
        edge = cv2.dilate(mixed.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        iy, ix = np.nonzero(edge)
        cell = (np.arange(e) + 0.0) / e - 0.5
        gy, gx = (a.ravel() for a in np.meshgrid(cell, cell, indexing="ij"))
        chunk = max(1, 2_000_000 // (e * e))
        for a in range(0, iy.size, chunk):
            sy, sx = iy[a:a + chunk], ix[a:a + chunk]
            n = sy.size
            jit = rng.uniform(0.0, 1.0 / e, (n, e * e, 2))
            q = np.stack([sx[:, None] + gx + jit[..., 0], sy[:, None] + gy + jit[..., 1]], -1).reshape(-1, 2)
            img[sy, sx] = radiance(q).reshape(n, e * e).mean(1)
    return img


def shade(img: np.ndarray, camera: CameraModel, opt: RenderOptions, rng: np.random.Generator) -> np.ndarray:
    """Optical blur, vignetting and uneven light (``opt``) applied to a float image (0..1)."""
    import cv2

    h, w = img.shape
    if opt.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), opt.blur_sigma)
    if opt.vignetting > 0 or opt.light_gradient > 0:
        vv, uu = np.mgrid[0:h, 0:w].astype(float)
        gain = np.ones((h, w))
        if opt.vignetting > 0:
            theta = camera.incidence_angle(np.stack([uu, vv], -1).reshape(-1, 2)).reshape(h, w)
            gain *= 1 - opt.vignetting * np.nan_to_num(theta / camera.theta_max, nan=1.0) ** 2
        if opt.light_gradient > 0:
            ang = rng.uniform(0, 2 * np.pi)
            proj = ((uu - w / 2) * np.cos(ang) + (vv - h / 2) * np.sin(ang)) / max(w, h)
            gain *= 1 + opt.light_gradient * proj
        img = img * gain
    return img


def quantise(img: np.ndarray, opt: RenderOptions, rng: np.random.Generator) -> np.ndarray:
    """Sensor noise (``opt.noise_sigma`` grey levels of 8 bits) and quantisation to ``opt.bit_depth``."""
    scale = 255.0 if opt.bit_depth == 8 else 65535.0
    img = img * scale
    if opt.noise_sigma > 0:
        img = img + rng.normal(0, opt.noise_sigma * scale / 255.0, img.shape)
    img = np.clip(np.round(img), 0, scale)
    return img.astype(np.uint8 if opt.bit_depth == 8 else np.uint16)


def true_projections(
    camera: CameraModel, target: PlanarTarget, R: np.ndarray, t: np.ndarray,
    decentering: Decentering | None = None, margin_px: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """True pixel positions (N, 2) of every feature centre and whether each is in view.

    The projection of the feature's centre through the camera (plus the decentring distortion,
    if any): the image of the true centre, not the centre of the imaged ellipse.  Features
    outside the valid range or outside the image give NaN and ``visible = False``.
    """
    p = target.points() @ np.asarray(R, float).T + np.asarray(t, float)
    q, valid = camera.project_valid(p, nan_ok=True)
    if decentering is not None:
        q = decentering.apply(camera, q)
    w, h = camera.image_size
    with np.errstate(invalid="ignore"):
        vis = valid & (q[:, 0] >= margin_px) & (q[:, 0] <= w - 1 - margin_px) & (q[:, 1] >= margin_px) & (q[:, 1] <= h - 1 - margin_px)
    q[~vis] = np.nan
    return q, vis


@dataclass
class Dataset:
    """A rendered set of views (mono) or pairs (stereo) with its ground truth."""

    target: PlanarTarget
    poses: list[tuple[np.ndarray, np.ndarray]]  # board in the (left) camera frame
    truth: dict
    camera: CameraModel | None = None
    rig: StereoRig | None = None
    images: list = field(default_factory=list)  # mono: arrays; stereo: (left, right) tuples
    names: list[str] = field(default_factory=list)

    def true_points(self, view: int, side: str = "left") -> tuple[np.ndarray, np.ndarray]:
        v = self.truth["views"][view][side]
        q = np.array(v["points"], dtype=float)
        return q, np.array(v["visible"], dtype=bool)


def make_dataset(
    camera_or_rig: CameraModel | StereoRig,
    target: PlanarTarget,
    n_views: int,
    out_dir: str | os.PathLike | None = None,
    options: RenderOptions | None = None,
    seed: int = 0,
    render: bool = True,
    progress=None,
    **pose_kw,
) -> Dataset:
    """Render ``n_views`` views (or pairs, given a rig) at random poses, with the truth.

    With ``out_dir`` the images are written as ``images/NNNN.png`` (mono) or ``left/NNNN.png`` and
    ``right/NNNN.png`` (stereo), plus ``truth.json`` (cameras / rig, target, board poses, true
    projections of every feature centre, 3-D centres).  ``render=False`` skips the images (truth
    only, fast).  ``progress``: an optional wrapper for the loop (e.g. a tqdm).
    """
    from ..imaging.read import write_image
    from ..io.files import write_json

    opt = options or RenderOptions()
    rng = np.random.default_rng(seed)
    poses = random_board_poses(target, n_views, camera_or_rig, seed=rng, **pose_kw)
    rig = camera_or_rig if isinstance(camera_or_rig, StereoRig) else None
    cam = None if rig else camera_or_rig
    sides = [("left", rig.left), ("right", rig.right)] if rig else [("images", cam)]
    views, images, names = [], [], []
    it = range(n_views)
    if progress is not None:
        it = progress(it)
    for i in it:
        R, t = poses[i]
        name = f"{i:04d}.png"
        names.append(name)
        p_left = target.points() @ R.T + t
        view = {"name": name, "board_in_cam": {"R": R.tolist(), "t": t.tolist()}, "centers_3d": p_left.tolist()}
        imgs = []
        for side, c in sides:
            Rs, ts = (R, t) if side in ("left", "images") else (rig.R @ R, rig.R @ t + rig.t)  # type: ignore[union-attr]
            q, vis = true_projections(c, target, Rs, ts, opt.decentering)
            key = "left" if side == "images" else side
            view[key] = {"points": q.tolist(), "visible": vis.tolist()}
            if render:
                img = render_view(c, target, Rs, ts, opt, seed=rng)
                imgs.append(img)
                if out_dir is not None:
                    write_image(Path(out_dir) / side / name, img)
        views.append(view)
        if render:
            images.append(tuple(imgs) if rig else imgs[0])
    truth = {
        "format": TRUTH_FORMAT,
        "version": 1,
        "target": target.to_dict(),
        "decentering": opt.decentering.to_dict(),
        "render": opt.record(),
        "seed": seed,
        "views": views,
    }
    if rig:
        truth["rig"] = rig.to_dict()
    else:
        truth["camera"] = cam.to_dict()  # type: ignore[union-attr]
    if out_dir is not None:
        write_json(Path(out_dir) / "truth.json", truth)
    return Dataset(target=target, poses=poses, truth=truth, camera=cam, rig=rig, images=images, names=names)


def load_truth(path: str | os.PathLike) -> dict:
    """Read a ``truth.json`` written by :func:`make_dataset`."""
    from ..errors import FileFormatError
    from ..io.files import read_json

    d = read_json(path, "truth file")
    if not isinstance(d, dict) or d.get("format") != TRUTH_FORMAT:
        raise FileFormatError(f"{path}: not a synthetic truth file")
    return d


def parse_size(text: str) -> tuple[int, int]:
    """'1280x960' -> (1280, 960)."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"image size must look like 1280x960, got {text!r}") from None
    if not (1 <= w <= 100_000 and 1 <= h <= 100_000):
        raise InputError(f"image size {text!r}: width and height must be whole numbers from 1 to 100000")
    return w, h
