"""The output cameras of rectification: a perspective view of a chosen field (Zhao §4.5) or a latitude-
longitude view sized to cover the calibrated field of both cameras."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from ..camera import CameraModel
from ..errors import InputError, ModelError
from ..models.latlon import LATLON

KINDS = ("perspective", "latlon")


DEFAULT_PERSPECTIVE_FOV = 100.0  # degrees, horizontal


MAX_PERSPECTIVE_FOV = 180.0  # exclusive


LATLON_LON_BAND_DEG = 60.0  # longitude extent is taken from the field within this latitude


MAX_OUTPUT_SCALE = 4  # default output sizes are at most this many times the source size


MAX_OUTPUT_PIXELS = 20000


def _check_kind(kind) -> str:
    if kind not in KINDS:
        raise InputError(f"kind must be one of {KINDS}, got {kind!r}")
    return kind


def _check_fov(fov, kind: str) -> float | None:
    if fov is None:
        return None
    try:
        f = float(fov)
    except (TypeError, ValueError):
        raise InputError(f"fov must be a number of degrees, got {fov!r}") from None
    if not np.isfinite(f) or f <= 0:
        raise InputError(f"fov must be a positive number of degrees, got {fov!r}")
    if kind == "perspective" and f >= MAX_PERSPECTIVE_FOV:
        raise InputError(
            f"a perspective view cannot hold a {f:g} degree field of view (it must be < 180 degrees); "
            "use kind='latlon' for the full field"
        )
    if f > 360:
        raise InputError(f"fov must be at most 360 degrees, got {f:g}")
    return f


def _check_size(size) -> tuple[int, int] | None:
    if size is None:
        return None
    try:
        w, h = size
        wi, hi = int(w), int(h)
    except (TypeError, ValueError):
        raise InputError(f"size must be (width, height) in pixels, got {size!r}") from None
    if wi != w or hi != h or not (2 <= wi <= MAX_OUTPUT_PIXELS and 2 <= hi <= MAX_OUTPUT_PIXELS):
        raise InputError(f"size must be two integers in 2..{MAX_OUTPUT_PIXELS} (width, height), got {size!r}")
    need = wi * hi * BYTES_PER_OUTPUT_PIXEL
    have = available_memory()
    if have is not None and need > 0.8 * have:
        raise InputError(f"size {wi}x{hi}: its maps and images need about {need / 2**30:.1f} GiB and this machine "
                         f"has {have / 2**30:.1f} GiB available; choose a smaller size")
    return wi, hi


# peak bytes per output pixel of a rectification: rays and maps in float64 while they are built, two
# float32 maps and a mask per side, the two resampled images
BYTES_PER_OUTPUT_PIXEL = 96


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``), or None where unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _check_camera(camera, what: str = "camera") -> CameraModel:
    if not isinstance(camera, CameraModel):
        raise InputError(f"{what} must be a CameraModel, got {type(camera).__name__}")
    return camera


def _centre_focal(camera: CameraModel) -> tuple[float, float]:
    """(fx, fy): pixels per radian at the image centre, through the camera's own projection."""
    try:
        fx, fy = camera.focal_pixels()
        if np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0:
            return float(fx), float(fy)
    except (AttributeError, ModelError):
        pass
    h = 1e-6
    q = camera.project(np.array([[0.0, 0.0, 1.0], [h, 0.0, 1.0], [0.0, h, 1.0]]), nan_ok=True)
    fx, fy = (q[1, 0] - q[0, 0]) / h, (q[2, 1] - q[0, 1]) / h
    if not (np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0):
        raise ModelError(f"cannot find the focal length at the centre of {camera!r}")
    return float(fx), float(fy)


def _centre_pixel(camera: CameraModel) -> np.ndarray:
    q = camera.project(np.array([[0.0, 0.0, 1.0]]), nan_ok=True)[0]
    if not np.all(np.isfinite(q)):
        raise ModelError(f"the optical axis of {camera!r} has no image")
    return q


def calibrated_fov_deg(camera: CameraModel) -> float | None:
    """The full field (degrees) the camera's calibration data covered — twice the largest incidence
    angle observed, recorded in ``meta["calibration"]["theta_max_observed_deg"]`` — or None."""
    cal = camera.meta.get("calibration") if isinstance(camera.meta, dict) else None
    t = cal.get("theta_max_observed_deg") if isinstance(cal, dict) else None
    if isinstance(t, (int, float)) and np.isfinite(t) and t > 0:
        return float(2.0 * t)
    return None


def field_choice(cameras, fov: float | None, kind: str) -> tuple[float | None, dict]:
    """The field to use and what was said about it: by default the calibrated field of the cameras
    (lat-lon), and a note when ``fov`` reaches beyond it (the lens model is extrapolated there)."""
    cal = [calibrated_fov_deg(c) for c in cameras]
    known = [c for c in cal if c is not None]
    calibrated = min(known) if known else None
    note: dict = {"calibrated_fov_deg": calibrated}
    if fov is None and kind == "latlon" and calibrated is not None:
        return calibrated, {**note, "field_rule": f"the calibrated field ({calibrated:.1f} deg)"}
    if fov is not None and calibrated is not None and fov > calibrated + 1e-6:
        note["beyond_calibrated_field"] = (f"the field asked for ({fov:g} deg) reaches beyond the calibrated field "
                                           f"({calibrated:.1f} deg): there the lens model is extrapolated")
    return fov, note


def _field_camera(camera: CameraModel, fov: float | None) -> CameraModel:
    """The camera limited to rays within fov / 2 of its axis (unchanged when fov is None or wider)."""
    if fov is None or (camera.fov is not None and fov >= camera.fov):
        return camera
    return CameraModel(camera.model, camera.params, camera.image_size, fov=min(fov, 360.0), meta=camera.meta)


def _perspective_camera(fov: float, size: tuple[int, int]) -> CameraModel:
    w, h = size
    f = (w / 2) / np.tan(np.radians(fov) / 2)
    return CameraModel("perspective", [1.0, f, f, (w - 1) / 2, (h - 1) / 2], (w, h),
                       meta={"made_by": "stereo_fisheye.rectify", "kind": "perspective", "hfov_deg": fov})


def _border_pixels(size: tuple[int, int]) -> np.ndarray:
    w, h = size
    u = np.arange(w, dtype=float)
    v = np.arange(h, dtype=float)
    return np.concatenate([
        np.stack([u, np.zeros(w)], -1), np.stack([u, np.full(w, h - 1.0)], -1),
        np.stack([np.zeros(h), v], -1), np.stack([np.full(h, w - 1.0), v], -1),
    ])


def _covers(out_cam: CameraModel, sources: Sequence[tuple[CameraModel, np.ndarray]]) -> bool:
    """Do the border pixels of ``out_cam`` land inside every source image? (R: rect -> source)"""
    rays = out_cam.unproject(_border_pixels(out_cam.image_size), nan_ok=True)
    for cam, R_src_out in sources:
        q = cam.project(rays @ R_src_out.T, nan_ok=True)
        w, h = cam.image_size
        with np.errstate(invalid="ignore"):
            ok = np.all(np.isfinite(q), axis=1) & (q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) \
                & (q[:, 1] <= h - 0.5)
        if not ok.all():
            return False
    return True


def _perspective_size(fov: float, focal: float, src_size: tuple[int, int]) -> tuple[int, int]:
    W, H = src_size
    w = int(np.clip(round(2 * focal * np.tan(np.radians(fov) / 2)), 2, MAX_OUTPUT_SCALE * W))
    h = int(np.clip(round(w * H / W), 2, MAX_OUTPUT_SCALE * H))
    return w, h


def _choose_perspective(fov, size, sources, focal: float, src_size) -> tuple[CameraModel, dict]:
    """The perspective output camera covering ``fov`` with no empty pixel (see the module docstring)."""

    def camera_for(fv: float) -> CameraModel:
        return _perspective_camera(fv, size or _perspective_size(fv, focal, src_size))

    requested = fov
    fv = DEFAULT_PERSPECTIVE_FOV if fov is None else fov
    cam = camera_for(fv)
    if _covers(cam, sources):
        return cam, {"fov_deg": fv, "fov_rule": "requested" if requested is not None else "default"}
    lo, hi = 0.0, fv
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if mid > 0 and _covers(camera_for(mid), sources):
            lo = mid
        else:
            hi = mid
    if lo <= 0.5:
        raise InputError("no perspective view of the cameras' common field exists (they do not overlap)")
    best = np.floor(lo * 100) / 100
    if requested is not None:
        raise InputError(
            f"a {requested:g} degree perspective view is not covered by the camera field(s) and images "
            f"(its edge pixels would be empty); the largest that is covered is {best:.2f} degrees: "
            "ask for that, or use kind='latlon'"
        )
    return camera_for(best), {"fov_deg": best, "fov_rule": f"default {DEFAULT_PERSPECTIVE_FOV:g} reduced to the largest covered"}


def _latlon_angles(rays_out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lat, lon) of rays in the output frame, through the lat-lon model itself."""
    unit = CameraModel(LATLON, [1.0, 1.0, 0.0, 0.0], (2, 2))
    q = unit.project(rays_out, nan_ok=True)
    return q[:, 0], q[:, 1]


def _field_boundary_angles(cam: CameraModel, R_out_src: np.ndarray, n: int = 2048):
    """(lat, lon) of points on the boundary of a camera's field, plus band-edge and pole points."""
    w, h = cam.image_size
    cands = []
    # the rim: rays at theta_max, where they land inside the image
    tm = cam.theta_max
    if tm < np.pi - 1e-9:
        ph = np.linspace(-np.pi, np.pi, n, endpoint=False)
        rim = np.stack([np.sin(tm) * np.cos(ph), np.sin(tm) * np.sin(ph), np.full(n, np.cos(tm))], -1)
        q = cam.project(rim, nan_ok=True)
        with np.errstate(invalid="ignore"):
            ok = np.all(np.isfinite(q), 1) & (q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= h - 0.5)
        cands.append(rim[ok])
    # the image border, where it is inside the valid range
    border = _border_pixels((w, h))
    border = border + np.where(border == 0, -0.5, 0.0) + np.where(border == np.array([w - 1.0, h - 1.0]), 0.5, 0.0)
    rays = cam.unproject(border, nan_ok=True)
    cands.append(rays[np.all(np.isfinite(rays), 1)])
    # band edges and poles (in the output frame), where they are in the field
    lon = np.linspace(-np.pi, np.pi, 4 * n, endpoint=False)
    band = np.radians(LATLON_LON_BAND_DEG)
    extra = []
    for lat in (-band, band):
        extra.append(np.stack([np.full_like(lon, np.sin(lat)), np.cos(lat) * np.sin(lon), np.cos(lat) * np.cos(lon)], -1))
    extra.append(np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]))
    extra_src = np.concatenate(extra) @ R_out_src  # output frame -> camera frame (rows: x @ R_src_out^T)
    q = cam.project(extra_src, nan_ok=True)
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(q), 1) & (q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= h - 0.5)
    cands.append(extra_src[ok])
    pts = np.concatenate(cands) @ R_out_src.T  # camera frame -> output frame
    return _latlon_angles(pts)


def _choose_latlon(size, sources, focal: float) -> tuple[CameraModel, dict]:
    lats, lons, lats_band = [], [], []
    band = np.radians(LATLON_LON_BAND_DEG) + 1e-9
    for cam, R_src_out in sources:
        lat, lon = _field_boundary_angles(cam, R_src_out.T)
        ok = np.isfinite(lat) & np.isfinite(lon)
        lats.append(lat[ok])
        inb = ok & (np.abs(lat) <= band)
        lons.append(lon[inb])
        lats_band.append(lat[inb])
    lat = np.concatenate(lats)
    lon = np.concatenate(lons)
    if lat.size == 0 or lon.size == 0:
        raise InputError("the camera field is empty (no ray lands inside its image)")
    lat0, lat1 = max(lat.min(), -np.pi / 2), min(lat.max(), np.pi / 2)
    lon0, lon1 = max(lon.min(), -np.pi), min(lon.max(), np.pi)
    if size is None:
        mu = mv = focal
        w = int(np.ceil(mu * (lat1 - lat0))) + 1
        h = int(np.ceil(mv * (lon1 - lon0))) + 1
        if w > MAX_OUTPUT_PIXELS or h > MAX_OUTPUT_PIXELS:
            raise InputError(f"the lat-lon view would be {w}x{h} pixels; pass a smaller size")
    else:
        w, h = size
        mu = (w - 1) / max(lat1 - lat0, 1e-9)
        mv = (h - 1) / max(lon1 - lon0, 1e-9)
    cam = CameraModel(LATLON, [mu, mv, -mu * lat0, -mv * lon0], (w, h),
                      meta={"made_by": "stereo_fisheye.rectify", "kind": "latlon"})
    info = {
        "lat_range_deg": [float(np.degrees(lat0)), float(np.degrees(lat1))],
        "lon_range_deg": [float(np.degrees(lon0)), float(np.degrees(lon1))],
        "lon_band_deg": LATLON_LON_BAND_DEG,
    }
    return cam, info
