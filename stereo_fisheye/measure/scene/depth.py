"""Dense depth from a calibrated fisheye pair: :func:`dense_depth` and :class:`DepthMap`.

1. Rectify (:func:`~stereo_fisheye.rectify_rig`): ``kind='latlon'`` over the calibrated field of both
   lenses (every row an epipolar plane, rays beyond 90 degrees included), or ``'perspective'`` (the
   usual pinhole views, for comparison).
2. ``cv2.StereoSGBM`` on the rectified grey pair (8-bit; disparities up to the parallax of a point
   ``min_range`` from the rig), with its left-right and uniqueness checks and speckle filter.
3. Sub-pixel refinement of every valid disparity by Gauss-Newton on its window
   (:func:`.match.refine_disparity`), which also gives each pixel's disparity sigma from the image
   noise; the sigma is at least the disparities' own scatter about a local plane over twice that
   window (:func:`.match.disparity_scatter`), which measures the matching error whatever its cause.
4. Disparity to 3-D with the exact geometry of the rectified view
   (:meth:`~stereo_fisheye.RectifiedRig.points_from_disparity`: the two rays intersected in their
   epipolar plane), back in the left camera frame; the range sigma is ``|d range / d disparity|``
   times the disparity sigma (pixel noise), and, where the rig carries a calibration covariance, its
   share added in quadrature (propagated exactly on a 16-pixel grid, each pixel taking its nearest
   grid value: the calibration error varies slowly and is shared by neighbouring pixels).

A pixel is valid when SGBM found a disparity there, the refinement converged, both its left pixel
and its right match are inside the two lenses' fields, and its point lies in front of both cameras.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import InputError, MeasurementError
from ...io.files import write_bytes, write_json
from ...io.guard import guard_write
from ...rectify.rig import RectifiedRig
from ..triangulate import triangulate
from .match import combine_sigma, disparity_scatter, refine_disparity
from .rectified import max_disparity, rectified_pair

DEPTH_FORMAT = "stereo-fisheye/depth"
DENSE_SIGMA_FLOOR = 0.0  # px: an optional floor added in quadrature to each pixel's disparity sigma


@dataclass
class DepthMap:
    """Dense depth on a rectified view of the pair (:func:`dense_depth`).

    Attributes
    ----------
    points : (H, W, 3) left camera frame, metres; NaN where not valid
    range, range_std : (H, W) metres from the left camera centre and its standard deviation
    valid : (H, W) bool
    disparity, disparity_std : (H, W) px (``u_left - u_right`` on the rectified row)
    rectified : RectifiedRig -- the view the maps live on (``rectified.output_camera``: its camera)
    image : (H, W) rectified left grey image (float32, NaN outside the field), for colour
    info : dict
    """

    points: np.ndarray
    range: np.ndarray
    range_std: np.ndarray
    valid: np.ndarray
    disparity: np.ndarray
    disparity_std: np.ndarray
    rectified: RectifiedRig
    image: np.ndarray
    info: dict = field(default_factory=dict)
    sources: tuple = ()

    def __repr__(self) -> str:
        h, w = self.valid.shape
        return (f"DepthMap({self.rectified.kind}, {w}x{h}, {self.valid.mean():.1%} valid, median range "
                f"{np.nanmedian(self.range) if self.valid.any() else float('nan'):.3f} m)")

    @property
    def kind(self) -> str:
        return self.rectified.kind

    def source_valid(self) -> np.ndarray:
        """(H_src, W_src) bool: the left fisheye pixels whose rectified pixel (nearest) has valid depth."""
        cam = self.rectified.source_camera("left")
        w, h = cam.image_size
        vv, uu = np.mgrid[0:h, 0:w].astype(float)
        q = self.rectified.rectify_points("left", np.stack([uu, vv], -1).reshape(-1, 2))
        H, W = self.valid.shape
        with np.errstate(invalid="ignore"):
            iu, iv = np.round(q[:, 0]), np.round(q[:, 1])
            inside = np.isfinite(iu) & np.isfinite(iv) & (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
        out = np.zeros(len(q), bool)
        out[inside] = self.valid[iv[inside].astype(int), iu[inside].astype(int)]
        return out.reshape(h, w)

    def coverage(self) -> dict:
        """Share of the left fisheye image with valid depth: of all its pixels, and of those inside
        the lens's field (the image circle)."""
        sv = self.source_valid()
        cam = self.rectified.source_camera("left")
        w, h = cam.image_size
        vv, uu = np.mgrid[0:h, 0:w].astype(float)
        field_ = np.all(np.isfinite(cam.unproject(np.stack([uu, vv], -1).reshape(-1, 2), nan_ok=True)), 1)
        return {"of_image": float(sv.mean()), "of_field": float(sv.reshape(-1)[field_].mean()) if field_.any() else 0.0}

    def summary(self) -> dict:
        r = self.range[self.valid]
        s = self.range_std[self.valid]
        h, w = self.valid.shape
        pct = (lambda a, p: float(np.percentile(a, p)) if a.size else None)
        return {"kind": self.kind, "size": [w, h], "valid_fraction": float(self.valid.mean()),
                "fisheye_coverage": self.coverage(), "range_m": {"min": pct(r, 0), "median": pct(r, 50),
                                                                 "max": pct(r, 100)},
                "range_std_m": {"median": pct(s, 50), "p95": pct(s, 95)},
                "relative_range_std": {"median": pct(s / r, 50) if r.size else None}}

    # -- exports ------------------------------------------------------------------------------------
    def colours(self) -> np.ndarray:
        """(n, 3) RGB in [0, 1] of the valid points: the rectified left image's grey level."""
        g = self.image[self.valid].astype(np.float64)
        hi = max(float(np.nanmax(g)) if g.size else 1.0, 1.0)
        g = np.clip(np.nan_to_num(g) / hi, 0, 1)
        return np.repeat(g[:, None], 3, axis=1)

    def to_point_cloud(self):
        """An ``open3d.geometry.PointCloud`` of the valid points (m, left frame), coloured by the image."""
        try:
            import open3d as o3d
        except ImportError as exc:  # pragma: no cover - optional dependency
            raise MeasurementError("point clouds need open3d (pip install 'stereo-fisheye[pointcloud]')") from exc
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(np.ascontiguousarray(self.points[self.valid], dtype=np.float64))
        pc.colors = o3d.utility.Vector3dVector(self.colours())
        return pc

    def ply_bytes(self) -> bytes:
        """Binary little-endian PLY of the valid points: x y z (float32, m), red green blue (uchar),
        ``range_std_mm`` (float32) -- what open3d, MeshLab and CloudCompare read."""
        n = int(self.valid.sum())
        dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                       ("range_std_mm", "<f4")])
        rec = np.empty(n, dt)
        rec["x"], rec["y"], rec["z"] = self.points[self.valid].T
        rgb = np.round(self.colours() * 255).astype(np.uint8)
        rec["red"], rec["green"], rec["blue"] = rgb.T
        rec["range_std_mm"] = 1e3 * self.range_std[self.valid]
        header = "\n".join([
            "ply", "format binary_little_endian 1.0",
            f"comment stereo-fisheye dense depth ({self.kind}); metres, left camera frame",
            f"element vertex {n}", "property float x", "property float y", "property float z",
            "property uchar red", "property uchar green", "property uchar blue", "property float range_std_mm",
            "end_header", "",
        ])
        return header.encode("ascii") + rec.tobytes()

    def save_ply(self, path: str | os.PathLike) -> Path:
        """Write the coloured point cloud as PLY (atomically), never over the input images."""
        return write_bytes(guard_write(path, self.sources), self.ply_bytes())

    def depth_png(self, vmax: float | None = None) -> np.ndarray:
        """(H, W + bar, 3) uint8 BGR image of the range on turbo (black: invalid) with a scale bar in metres."""
        import cv2
        from matplotlib import colormaps

        r = self.range
        lo = float(np.nanpercentile(r[self.valid], 1)) if self.valid.any() else 0.0
        hi = float(vmax) if vmax is not None else (float(np.nanpercentile(r[self.valid], 99)) if self.valid.any() else 1.0)
        hi = max(hi, lo + 1e-6)
        t = np.clip((np.nan_to_num(r, nan=lo) - lo) / (hi - lo), 0, 1)
        rgb = np.asarray(colormaps["turbo"](t))[..., :3]
        rgb[~self.valid] = 0
        img = np.round(rgb[..., ::-1] * 255).astype(np.uint8)
        h = img.shape[0]
        bar_w = 70
        bar = np.full((h, bar_w, 3), 255, np.uint8)
        ramp = np.linspace(1, 0, max(h - 20, 2))
        col = np.round(np.asarray(colormaps["turbo"](ramp))[:, :3][:, ::-1] * 255).astype(np.uint8)
        bar[10:10 + len(col), 6:22] = col[:, None, :]
        for k in range(5):
            y = int(10 + k * (len(col) - 1) / 4)
            val = hi - k * (hi - lo) / 4
            cv2.putText(bar, f"{val:.2f}", (24, min(max(y + 4, 10), h - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(bar, "m", (30, h - 2 if h > 30 else h - 1), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        return np.concatenate([img, bar], axis=1)

    def save(self, out_dir: str | os.PathLike, range_format: str = "npy") -> dict:
        """Write ``range.npy`` (or ``range.tiff``: float32 metres, NaN invalid), ``range_std`` likewise,
        ``depth.png`` (coloured, with a scale bar), ``depth.ply`` and ``depth.json`` (summary, the
        rectified camera and rotations) into ``out_dir``; returns the paths by key."""
        from ...imaging.read import write_image

        if range_format not in ("npy", "tiff"):
            raise InputError(f"range_format must be 'npy' or 'tiff', got {range_format!r}")
        out = Path(out_dir)
        paths = {"range": out / f"range.{range_format}", "range_std": out / f"range_std.{range_format}",
                 "png": out / "depth.png", "ply": out / "depth.ply", "json": out / "depth.json"}
        for p in paths.values():
            guard_write(p, self.sources)
        for key in ("range", "range_std"):
            a = np.where(self.valid, getattr(self, key), np.nan).astype(np.float32)
            if range_format == "npy":
                import io

                buf = io.BytesIO()
                np.save(buf, a)
                write_bytes(paths[key], buf.getvalue())
            else:
                write_image(paths[key], a)
        write_image(paths["png"], self.depth_png())
        self.save_ply(paths["ply"])
        write_json(paths["json"], self.to_dict())
        return paths

    def to_dict(self) -> dict:
        from ...camera import provenance

        rect = self.rectified
        return {"format": DEPTH_FORMAT, "version": 1, "meta": provenance(), "summary": self.summary(),
                "output_camera": rect.output_camera.to_dict(), "R_rect_left": rect.R_rect["left"].tolist(),
                "R_rect_right": rect.R_rect["right"].tolist(), "baseline_m": rect.baseline,
                "convention": "points in the left camera frame (m); maps on the rectified left view; "
                              "X_rect_left = R_rect_left @ X_left", "info": self.info}


def _sgbm(left8: np.ndarray, right8: np.ndarray, num_disp: int, block: int) -> np.ndarray:
    import cv2

    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disp, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=1,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    return sgbm.compute(left8, right8).astype(np.float32) / 16.0


def _to8(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.clip(np.round((np.nan_to_num(a, nan=0.0) - lo) * (255.0 / max(hi - lo, 1e-6))), 0, 255).astype(np.uint8)


CAL_GRID_PX = 16  # the calibration's share of each pixel's sigma is computed on this grid, then interpolated


def _calibration_range_std(rig, rect, disparity: np.ndarray, valid: np.ndarray, points: np.ndarray):
    """Per-pixel range std (m) from the rig's calibration covariance alone, or None without one.

    The calibration error moves neighbouring points alike, and varies slowly over the view: it is
    propagated exactly (:func:`~stereo_fisheye.triangulate` with the calibration covariance and a
    negligible pixel noise) at the valid pixels of a ``CAL_GRID_PX`` grid, and each valid pixel takes
    the value of its nearest grid pixel with one."""
    if rig.joint_covariance is None and rig.covariance is None and rig.left.covariance is None \
            and rig.right.covariance is None:
        return None
    H, W = valid.shape
    vv, uu = np.mgrid[CAL_GRID_PX // 2:H:CAL_GRID_PX, CAL_GRID_PX // 2:W:CAL_GRID_PX]
    sel = valid[vv, uu]
    if not sel.any():
        return None
    q = np.stack([uu[sel], vv[sel]], -1).astype(np.float64)
    ql = rect.unrectify_points("left", q)
    qr = rect.unrectify_points("right", np.stack([q[:, 0] - disparity[vv[sel], uu[sel]], q[:, 1]], -1))
    tri = triangulate(rig, ql, qr, "optimal", return_covariance=True, full_output=True, pixel_sigma=1e-9)
    if tri.covariance_calibration is None:
        return None
    X = points[vv[sel], uu[sel]]
    e = X / np.linalg.norm(X, axis=1, keepdims=True)
    s = np.sqrt(np.clip(np.einsum("ni,nij,nj->n", e, tri.covariance_calibration, e), 0, None))
    coarse = np.full(vv.shape, np.nan)
    coarse[sel] = np.where(np.isfinite(s), s, np.nan)
    # nearest grid pixel with a value: fill the grid's holes from their neighbours, then expand
    from scipy import ndimage

    hole = ~np.isfinite(coarse)
    if hole.all():
        return None
    _, (iy, ix) = ndimage.distance_transform_edt(hole, return_indices=True)
    coarse = coarse[iy, ix]
    gy = np.clip(np.arange(H) // CAL_GRID_PX, 0, coarse.shape[0] - 1)  # the nearest grid row / column
    gx = np.clip(np.arange(W) // CAL_GRID_PX, 0, coarse.shape[1] - 1)
    out = coarse[gy[:, None], gx[None, :]]
    return np.where(valid, out, np.nan)


def dense_depth(rig, left_image, right_image, kind: str = "latlon", *, min_range: float = 0.3, block: int = 5,
                window: int = 11, min_score: float = 0.8, refine: bool = True, sigma_floor: float = DENSE_SIGMA_FLOOR, fov: float | None = None, size=None,
                rectified: RectifiedRig | None = None) -> DepthMap:
    """Dense depth of a fisheye pair (module docstring).

    Parameters
    ----------
    rig : StereoRig
    left_image, right_image : images of the rig's size (arrays or file paths)
    kind : {'latlon', 'perspective'}
    min_range : metres; the disparity search covers points at least this far
    block : odd SGBM block size (px)
    window : odd side (px) of the refinement's window
    min_score : NCC the refined windows need (lower: invalid)
    refine : sub-pixel Gauss-Newton refinement of SGBM's disparities (and their sigma); without it the
        sigma is SGBM's 1/16 px grid's; either way the sigma is at least the disparities' measured
        local scatter (:func:`.match.disparity_scatter`)
    sigma_floor : px added in quadrature to each pixel's disparity sigma (default none)
    fov, size : of the rectified view (:func:`~stereo_fisheye.rectify_rig`)
    rectified : a RectifiedRig of this rig and ``kind``, made once for many pairs

    Returns
    -------
    DepthMap

    Raises
    ------
    InputError
        Bad rig, images, kind or options.
    MeasurementError
        No pixel with valid depth.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> from stereo_fisheye.synthetic.scene import room_scene
    >>> rig = sf.synthetic.make_rig("equisolid", 185, (480, 360))
    >>> left, right = room_scene().render_pair(rig)
    >>> depth = sf.dense_depth(rig, left, right)
    >>> depth.points.shape[2], bool(depth.valid.any())
    (3, True)
    """
    if kind not in ("latlon", "perspective"):
        raise InputError(f"kind must be 'latlon' or 'perspective', got {kind!r}")
    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 3 or block % 2 == 0 or block > 21:
        raise InputError(f"block must be an odd number of pixels in 3..21, got {block!r}")
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 3 or window % 2 == 0:
        raise InputError(f"window must be an odd number of pixels >= 3, got {window!r}")
    if not (-1 < min_score < 1):
        raise InputError(f"min_score must lie in (-1, 1), got {min_score!r}")
    if not (np.isfinite(sigma_floor) and sigma_floor >= 0):
        raise InputError(f"sigma_floor must be >= 0 (px), got {sigma_floor!r}")
    if rectified is not None and getattr(rectified, "kind", None) != kind:
        raise InputError(f"rectified is a {getattr(rectified, 'kind', '?')} rectification, kind is {kind!r}")
    pair = rectified_pair(rig, left_image, right_image, kind, rectified=rectified, fov=fov, size=size)
    rect = pair.rect
    L, R = pair.left, pair.right
    both = np.concatenate([L[np.isfinite(L)], R[np.isfinite(R)]])
    if both.size == 0:
        raise MeasurementError("the rectified images are empty: the lenses' fields do not overlap")
    lo, hi = float(np.percentile(both, 0.5)), float(np.percentile(both, 99.5))
    d_max = max_disparity(rect, min_range)
    W = L.shape[1]
    num = int(min(max(16, 16 * int(np.ceil(d_max / 16))), 16 * ((W - 1) // 16)))
    if num < 16:
        raise InputError(f"the rectified view ({W} px wide) is too narrow for a disparity search")
    d = _sgbm(_to8(L, lo, hi), _to8(R, lo, hi), num, int(block))
    H = L.shape[0]
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    ok = (d > 0) & np.isfinite(L)
    if refine:
        d, sd, ok = refine_disparity(L, R, d, ok, half=int(window) // 2, noise=pair.noise, sigma_floor=0.0,
                                     min_score=min_score)
    else:
        sd = np.where(ok, np.sqrt((1 / 16) ** 2 / 12), np.nan)  # SGBM's 1/16 px steps
        d = np.where(ok, d, np.nan)
    # the matching error measured on the disparities: their scatter about a local plane over twice
    # the refinement's window (match module docstring); each pixel takes the larger sigma
    scatter_px = 2 * int(window) - 1
    sc, measured = disparity_scatter(d, ok, scatter_px)
    sd, ratio = combine_sigma(sd, sc, measured)
    sd = np.sqrt(sd**2 + sigma_floor**2)
    # the match must be inside the right field
    ur = np.round(uu - np.nan_to_num(d)).astype(int)
    inside = (ur >= 0) & (ur < W)
    ok &= inside
    okr = np.zeros_like(ok)
    okr[inside] = np.isfinite(R[vv.astype(int)[inside], ur[inside]])
    ok &= okr
    q = np.stack([uu[ok], vv[ok]], -1)
    P = rect.points_from_disparity(q, d[ok])
    hstep = 0.05
    P2 = rect.points_from_disparity(q, d[ok] + hstep)
    r = np.linalg.norm(P, axis=1)
    dr = np.abs(np.linalg.norm(P2, axis=1) - r) / hstep
    good = np.all(np.isfinite(P), 1) & np.isfinite(dr)
    valid = np.zeros((H, W), bool)
    valid[ok] = good
    if not valid.any():
        raise MeasurementError("no pixel has valid depth: the images may not overlap, lack texture, or the "
                               "scene is nearer than min_range")
    points = np.full((H, W, 3), np.nan)
    points[valid] = P[good]
    rng = np.full((H, W), np.nan)
    rng[valid] = r[good]
    rstd = np.full((H, W), np.nan)
    rstd[valid] = (dr * sd[ok])[good]
    cal_std = _calibration_range_std(rig, rect, d, valid, points)
    if cal_std is not None:  # the calibration's error: shared by neighbouring pixels, added in quadrature
        rstd = np.sqrt(rstd**2 + cal_std**2)
    disp = np.where(valid, d, np.nan)
    dstd = np.where(valid, sd, np.nan)
    info = {"kind": kind, "size": [W, H], "min_range_m": min_range, "num_disparities": num, "block_px": int(block),
            "refined": bool(refine), "sigma_floor_px": sigma_floor, "noise_grey": pair.noise,
            "scatter_window_px": scatter_px, "scatter_measured": float(measured.sum() / max(ok.sum(), 1)),
            "sigma_scatter_over_formula": round(ratio, 3),
            "calibration_covariance": cal_std is not None,
            "baseline_m": rect.baseline, "rectification": {k: v for k, v in rect.info.items() if k != "maps"}}
    return DepthMap(points, rng, rstd, valid, disp, dstd, rect, L, info, pair.names)
