"""Textured scenes with per-pixel depth truth: planes and boxes at known poses, for dense stereo and
scene-point measurement.

A :class:`Scene` is a set of textured rectangles (:class:`TexturedPlane`; :func:`textured_box` makes
the six faces of a box, facing out -- an object -- or in -- a room around the rig).  Rendering uses
the target renderer's pixel integration, blur, vignetting, noise and quantisation
(:func:`~stereo_fisheye.synthetic.render.integrate_pixels`, ``shade``, ``quantise``): every sample
is unprojected through the camera's own model to a ray, the ray is cast into the scene and the
nearest surface's texture is looked up at the hit.  The truth is the same ray cast at pixel centres:
:meth:`Scene.range_map` (distance from the camera centre, metres) and :meth:`Scene.points_map`
(3-D points in the camera frame), NaN where a pixel sees no surface.

Frames: the scene is given in one frame -- for a rig, the **left camera frame** -- and a camera
at pose ``X_cam = R @ X_scene + t`` (for the right camera of a rig ``R, t = rig.R, rig.t``).

Textures are deterministic (seeded): ``"noise"`` is band-limited random noise of three octaves
(blobs of about ``texel``, 3 ``texel`` and 9 ``texel``), unique everywhere -- what dense matching
needs; ``"stripes"`` is a sine along the plane's x axis of period ``period`` metres -- a repeated
pattern, on which matching along x is ambiguous.  Scenes are rendered on the regular supersample
grid only (``edge_supersample`` is not used: every textured pixel would count as an edge).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..camera import CameraModel
from ..errors import InputError
from ..imaging.sample import sample
from ..rig import StereoRig
from .render import RenderOptions, integrate_pixels, quantise, shade

TEXTURES = ("noise", "stripes")


CAST_CHUNK = 65536  # rays per vectorised block of Scene.cast


@dataclass
class TexturedPlane:
    """A textured rectangle ``X = centre + x * axes[:, 0] + y * axes[:, 1]``, ``|x| <= size[0] / 2``,
    ``|y| <= size[1] / 2`` (scene frame, metres); ``axes[:, 2]`` is its normal.

    Parameters
    ----------
    axes : (3, 3) rotation, columns the plane's x, y and normal directions
    centre : (3,) metres
    size : (width, height) metres along x and y
    texture : 'noise' or 'stripes'
    texel : metres, the finest scale of the noise texture
    period : metres, of the stripes
    seed : of the noise
    contrast : standard deviation of the reflectance about its mean (0.5)
    """

    axes: np.ndarray
    centre: np.ndarray
    size: tuple[float, float]
    texture: str = "noise"
    texel: float = 0.002
    period: float = 0.02
    seed: int = 0
    contrast: float = 0.15
    _tex: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        self.axes = np.asarray(self.axes, dtype=np.float64)
        self.centre = np.asarray(self.centre, dtype=np.float64).reshape(3)
        if self.axes.shape != (3, 3) or not np.allclose(self.axes.T @ self.axes, np.eye(3), atol=1e-9):
            raise InputError("axes must be a (3, 3) rotation (columns: the plane's x, y and normal)")
        w, h = (float(s) for s in self.size)
        if not (np.isfinite(w) and np.isfinite(h) and w > 0 and h > 0):
            raise InputError(f"size must be two positive lengths in metres, got {self.size!r}")
        self.size = (w, h)
        if self.texture not in TEXTURES:
            raise InputError(f"texture must be one of {TEXTURES}, got {self.texture!r}")
        if not (self.texel > 0 and self.period > 0):
            raise InputError("texel and period must be positive lengths in metres")
        n = max(w, h) / self.texel
        if self.texture == "noise" and n > 8192:
            raise InputError(f"a {w:g} x {h:g} m plane with a {self.texel:g} m texel needs a texture of {n:.0f} "
                             "texels per side (at most 8192): choose a larger texel")

    def _texture(self) -> np.ndarray:
        import cv2

        if self._tex is None:
            rng = np.random.default_rng(self.seed)
            w, h = self.size
            nx, ny = int(np.ceil(w / self.texel)) + 8, int(np.ceil(h / self.texel)) + 8
            tex = np.zeros((ny, nx), np.float32)
            for scale, weight in ((1.0, 0.5), (3.0, 0.35), (9.0, 0.25)):
                g = cv2.GaussianBlur(rng.standard_normal((ny, nx)).astype(np.float32), (0, 0), scale)
                tex += weight * g / max(float(g.std()), 1e-12)
            tex = 0.5 + self.contrast * tex / max(float(tex.std()), 1e-12)
            self._tex = np.clip(tex, 0.02, 0.98).astype(np.float32)
        return self._tex

    def hit(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance along each unit ray ``dirs`` (n, 3) from ``origin`` (3,) to the rectangle (NaN:
        misses, or behind) and the plane coordinates (n, 2) of the hits."""
        nrm = self.axes[:, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            lam = float(nrm @ (self.centre - origin)) / (dirs @ nrm)
        p = origin + dirs * lam[:, None] - self.centre
        xy = p @ self.axes[:, :2]
        w, h = self.size
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(lam) & (lam > 0) & (np.abs(xy[:, 0]) <= w / 2) & (np.abs(xy[:, 1]) <= h / 2)
        return np.where(ok, lam, np.nan), xy

    def reflectance(self, xy: np.ndarray) -> np.ndarray:
        """Texture value (0..1) at plane coordinates (n, 2), metres."""
        if self.texture == "stripes":
            return 0.5 + 2.0 * self.contrast * np.sin(2 * np.pi * xy[:, 0] / self.period)
        w, h = self.size
        q = np.stack([(xy[:, 0] + w / 2) / self.texel + 4.0, (xy[:, 1] + h / 2) / self.texel + 4.0], -1)
        return sample(self._texture(), q, "bicubic", replicate=True).astype(np.float64)


def plane_facing(centre, normal_towards_viewer, size, up=(0.0, -1.0, 0.0), **kw) -> TexturedPlane:
    """A :class:`TexturedPlane` at ``centre`` whose front faces ``normal_towards_viewer`` (the x axis
    level with ``up`` where possible); ``kw`` as for :class:`TexturedPlane`."""
    n = -np.asarray(normal_towards_viewer, float)
    n /= np.linalg.norm(n)
    u = np.asarray(up, float)
    x = np.cross(u, n)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross([1.0, 0.0, 0.0], n)
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    return TexturedPlane(np.stack([x, y, n], axis=1), np.asarray(centre, float), size, **kw)


def textured_box(centre, size, R=None, *, inward: bool = False, seed: int = 0, **kw) -> list[TexturedPlane]:
    """The six faces of a box of ``size`` (a, b, c) metres along the axes of ``R`` (default: the scene
    axes) centred at ``centre``: facing out (an object) or, with ``inward``, in (a room around the rig).
    Each face gets its own texture seed (``seed``, ``seed + 1``, ...)."""
    R = np.eye(3) if R is None else np.asarray(R, float)
    a = np.asarray(size, float)
    if a.shape != (3,) or not np.all(a > 0):
        raise InputError(f"size must be three positive lengths in metres, got {size!r}")
    c = np.asarray(centre, float)
    faces = []
    k = 0
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        for sign in (1.0, -1.0):
            out_n = sign * R[:, axis]
            view_n = -out_n if inward else out_n
            # the face's own axes: the two other box axes, normal pointing away from a viewer in front
            x, y = R[:, others[0]], R[:, others[1]]
            nrm = -view_n
            if np.dot(np.cross(x, y), nrm) < 0:
                y = -y
            faces.append(TexturedPlane(np.stack([x, y, nrm], axis=1), c + out_n * a[axis] / 2,
                                       (a[others[0]], a[others[1]]), seed=seed + k, **kw))
            k += 1
    return faces


@dataclass
class Scene:
    """Textured surfaces in one frame (a rig's left camera frame) and the value seen where a ray
    meets none (``background``; 0 outside a camera's field)."""

    surfaces: list
    background: float = 0.35

    def __post_init__(self):
        self.surfaces = list(self.surfaces)
        if not self.surfaces or not all(isinstance(s, TexturedPlane) for s in self.surfaces):
            raise InputError("a Scene needs a non-empty list of TexturedPlane surfaces")

    def cast(self, origin, dirs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest hit of unit rays ``dirs`` (n, 3) from ``origin`` (3,): ``(distance (n,), surface
        index (n,), plane coordinates (n, 2))``; distance NaN and index -1 where the ray meets nothing."""
        dirs = np.asarray(dirs, float)
        origin = np.asarray(origin, float).reshape(3)
        n, k = dirs.shape[0], len(self.surfaces)
        # every surface at once: normal, x and y axes as columns; offsets of the origin along them
        A = np.concatenate([np.stack([s.axes[:, 2], s.axes[:, 0], s.axes[:, 1]], axis=1) for s in self.surfaces], 1)
        off = np.concatenate([(origin - s.centre) @ np.stack([s.axes[:, 2], s.axes[:, 0], s.axes[:, 1]], axis=1)
                              for s in self.surfaces]).reshape(k, 3)
        half = np.array([[s.size[0] / 2, s.size[1] / 2] for s in self.surfaces])
        best = np.full(n, np.nan)
        idx = np.full(n, -1, np.int32)
        xy = np.full((n, 2), np.nan)
        for a in range(0, n, CAST_CHUNK):
            D = (dirs[a:a + CAST_CHUNK] @ A).reshape(-1, k, 3)
            with np.errstate(invalid="ignore", divide="ignore"):
                lam = -off[None, :, 0] / D[..., 0]
                px = off[None, :, 1] + lam * D[..., 1]
                py = off[None, :, 2] + lam * D[..., 2]
                ok = np.isfinite(lam) & (lam > 0) & (np.abs(px) <= half[:, 0]) & (np.abs(py) <= half[:, 1])
            lam = np.where(ok, lam, np.inf)
            j = np.argmin(lam, axis=1)
            r = np.arange(len(j))
            hit = np.isfinite(lam[r, j])
            best[a:a + CAST_CHUNK] = np.where(hit, lam[r, j], np.nan)
            idx[a:a + CAST_CHUNK] = np.where(hit, j, -1)
            xy[a:a + CAST_CHUNK] = np.where(hit[:, None], np.stack([px[r, j], py[r, j]], -1), np.nan)
        return best, idx, xy

    def radiance(self, origin, dirs) -> np.ndarray:
        """Reflectance seen along rays (n, 3) from ``origin``: the nearest surface's texture, else
        the background; NaN rays give 0."""
        dirs = np.asarray(dirs, float)
        bad = ~np.all(np.isfinite(dirs), axis=1)
        d = np.where(bad[:, None], np.array([0.0, 0.0, 1.0]), dirs)
        _, idx, xy = self.cast(origin, d)
        val = np.full(len(d), self.background)
        for k, s in enumerate(self.surfaces):
            m = idx == k
            if m.any():
                val[m] = s.reflectance(xy[m])
        val[bad] = 0.0
        return val

    # -- one camera -------------------------------------------------------------------------------
    @staticmethod
    def _pose(R, t) -> tuple[np.ndarray, np.ndarray]:
        R = np.eye(3) if R is None else np.asarray(R, float)
        t = np.zeros(3) if t is None else np.asarray(t, float).reshape(3)
        return R, t

    def render(self, camera: CameraModel, R=None, t=None, options: RenderOptions | None = None,
               seed: int | np.random.Generator = 0) -> np.ndarray:
        """The image (uint8, or uint16 with ``options.bit_depth == 16``) a camera at pose
        ``X_cam = R @ X_scene + t`` (default: the scene frame) sees."""
        if not isinstance(camera, CameraModel):
            raise InputError(f"render needs a CameraModel, got {type(camera).__name__}")
        R, t = self._pose(R, t)
        opt = replace(options or RenderOptions(), edge_supersample=0)
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        origin = -R.T @ t

        def radiance(q):
            rays = camera.unproject(q, nan_ok=True)
            return self.radiance(origin, rays @ R)  # rows: R^T v, camera -> scene

        img = integrate_pixels(camera, radiance, opt, rng)
        return quantise(shade(img, camera, opt, rng), opt, rng)

    def points_map(self, camera: CameraModel, R=None, t=None) -> np.ndarray:
        """(H, W, 3) true 3-D point (camera frame, metres) seen at each pixel centre; NaN where the
        pixel's ray meets no surface or the pixel is outside the camera's valid range."""
        if not isinstance(camera, CameraModel):
            raise InputError(f"points_map needs a CameraModel, got {type(camera).__name__}")
        R, t = self._pose(R, t)
        w, h = camera.image_size
        vv, uu = np.mgrid[0:h, 0:w].astype(float)
        rays = camera.unproject(np.stack([uu, vv], -1).reshape(-1, 2), nan_ok=True)
        ok = np.all(np.isfinite(rays), axis=1)
        lam = np.full(len(rays), np.nan)
        lam[ok] = self.cast(-R.T @ t, rays[ok] @ R)[0]
        return (rays * lam[:, None]).reshape(h, w, 3)

    def range_map(self, camera: CameraModel, R=None, t=None) -> np.ndarray:
        """(H, W) true range (metres from the camera centre) at each pixel centre; NaN where none."""
        return np.linalg.norm(self.points_map(camera, R, t), axis=2)

    # -- a rig --------------------------------------------------------------------------------------
    def render_pair(self, rig: StereoRig, options: RenderOptions | None = None, seed: int = 0):
        """``(left, right)`` images of the scene (given in the left frame) seen by a rig."""
        if not isinstance(rig, StereoRig):
            raise InputError(f"render_pair needs a StereoRig, got {type(rig).__name__}")
        rng = np.random.default_rng(seed)
        return self.render(rig.left, options=options, seed=rng), self.render(rig.right, rig.R, rig.t, options, rng)


def room_scene(half_size=(1.0, 0.8, 1.0), centre=(0.0, 0.0, 0.0), objects: bool = True, seed: int = 0,
               texel: float = 0.002) -> Scene:
    """A textured room around the rig (every ray of a fisheye meets a wall: depth truth over the
    whole field), by default with a box and a tilted plane in it, ~0.6-1 m in front of the rig.

    ``half_size``: metres from ``centre`` (scene = left camera frame) to the walls along x, y, z.
    """
    hs = np.asarray(half_size, float)
    if hs.shape != (3,) or not np.all(hs > 0.2):
        raise InputError(f"half_size must be three lengths above 0.2 m, got {half_size!r}")
    surfaces = textured_box(centre, 2 * hs, inward=True, seed=seed, texel=texel)
    if objects:
        surfaces += textured_box((-0.25, 0.1, 0.7), (0.2, 0.2, 0.2), seed=seed + 10, texel=texel)
        tilt = np.radians(35.0)
        surfaces.append(plane_facing((0.3, -0.05, 0.8), (-np.sin(tilt), 0.0, -np.cos(tilt)), (0.35, 0.3),
                                     seed=seed + 20, texel=texel))
    return Scene(surfaces)
