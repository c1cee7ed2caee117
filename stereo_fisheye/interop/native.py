"""The native form of a camera for other tools: exact where a format holds the model (OpenCV fisheye =
Kannala-Brandt with fx = k1 mu, D_i = k_{i+1} / k1, Zhao 2019 eq 9), else the closest OpenCV fisheye fit with its error stated."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..camera import CameraModel
from ..errors import FileFormatError, InputError, ModelError

FORMATS = ("opencv", "kalibr", "colmap", "ros")


@dataclass
class _Native:
    """A camera as the formats see it: ``kind`` "fisheye" (K, D = k1..k4) or "pinhole" (K, D =
    OpenCV's k1 k2 p1 p2 k3), exact or fitted."""

    kind: str
    K: np.ndarray
    D: np.ndarray
    image_size: tuple[int, int]
    exact: bool
    fit: dict | None = None


def _fisheye_exact(cam: CameraModel) -> tuple[np.ndarray, np.ndarray] | None:
    if cam.model == "kannala_brandt":
        K, D = cam.to_opencv_fisheye()
        return K, D[:4]
    if cam.model == "equidistant":
        f, mu, mv, u0, v0 = cam.params
        return np.array([[f * mu, 0, u0], [0, f * mv, v0], [0, 0, 1.0]]), np.zeros(4)
    if cam.model == "kannala_brandt_decentered":
        names = cam.param_names
        p = dict(zip(names, cam.params))
        if p.get("p1", 0.0) == 0.0 and p.get("p2", 0.0) == 0.0:
            ks = [p[n] for n in names if re.fullmatch(r"k\d", n)]
            kb = CameraModel("kannala_brandt", [*ks, p["mu"], p["mv"], p["u0"], p["v0"]], cam.image_size, fov=cam.fov)
            return _fisheye_exact(kb)
    return None


def _pinhole_exact(cam: CameraModel) -> tuple[np.ndarray, np.ndarray] | None:
    if cam.model != "pinhole_brown":
        return None
    f, k1, k2, k3, p1, p2, mu, mv, u0, v0 = cam.params
    K = np.array([[f * mu, 0, u0], [0, f * mv, v0], [0, 0, 1.0]])
    # models_extra: our p1 / p2 are the paper's roles; OpenCV's are swapped
    return K, np.array([k1, k2, p2, p1, k3])


def fit_opencv_fisheye(camera: CameraModel, theta_max_deg: float | None = None,
                       grid: int = 48) -> tuple[np.ndarray, np.ndarray, dict]:
    """The OpenCV fisheye model (K, D = k1..k4) closest to any camera.

    Pixels on a ``grid x grid`` lattice over the image are unprojected with ``camera`` (rays up to
    ``theta_max_deg``, default the camera's valid range) and the fisheye parameters are fitted by
    least squares so that they project those rays back to the same pixels.

    Returns
    -------
    K (3, 3), D (4,), info
        ``info``: ``rms_px``, ``max_px`` (fit error over the grid), ``n`` (rays), ``theta_max_deg``.

    Raises
    ------
    ModelError
        When the camera's image holds too few valid rays to fit, or the fit diverges.
    """
    from scipy.optimize import least_squares

    w, h = camera.image_size
    uu, vv = np.meshgrid(np.linspace(0, w - 1, grid), np.linspace(0, h - 1, grid))
    q = np.stack([uu.ravel(), vv.ravel()], -1)
    v, ok = camera.unproject_valid(q)
    tmax = camera.theta_max if theta_max_deg is None else min(camera.theta_max, np.radians(theta_max_deg))
    with np.errstate(invalid="ignore"):
        ok &= np.arccos(np.clip(v[:, 2], -1, 1)) <= tmax
    if ok.sum() < 20:
        raise ModelError(f"camera {camera.model!r} has only {int(ok.sum())} valid rays on its image: nothing to fit")
    v, q = v[ok], q[ok]
    c0 = camera.project([[0.0, 0.0, 1.0]])[0]
    e = 1e-3
    fx0 = (camera.project([[np.sin(e), 0.0, np.cos(e)]])[0, 0] - c0[0]) / e
    fy0 = (camera.project([[0.0, np.sin(e), np.cos(e)]])[0, 1] - c0[1]) / e
    x0 = np.array([0.0, 0.0, 0.0, 0.0, fx0, fy0, c0[0], c0[1]])

    def cam_of(x):
        return CameraModel("kannala_brandt", [1.0, *x[:4], *x[4:]], camera.image_size)

    def res(x):
        try:
            qq = cam_of(x).project(v, nan_ok=True)
        except ModelError:
            return np.full(2 * len(v), 1e6)
        return np.nan_to_num((qq - q).ravel(), nan=1e3)

    def jac(x):
        try:
            _, _, Jk, valid = cam_of(x).project_jacobians(v, nan_ok=True)
        except ModelError:
            return np.zeros((2 * len(v), 8))
        J = Jk[:, :, 1:]  # every parameter but k1 (held at 1: OpenCV's gauge)
        return np.nan_to_num(J.reshape(-1, 8))

    sol = least_squares(res, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=500)
    d = np.hypot(*(cam_of(sol.x).project(v, nan_ok=True) - q).T)
    if not np.all(np.isfinite(d)):
        raise ModelError(f"fitting an OpenCV fisheye model to the {camera.model!r} camera failed")
    fx, fy, cx, cy = sol.x[4:]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    info = {"from": camera.model, "rms_px": float(np.sqrt(np.mean(d**2))), "max_px": float(d.max()),
            "n": int(len(d)), "theta_max_deg": float(np.degrees(tmax))}
    return K, sol.x[:4].copy(), info


def _native(cam: CameraModel, allow: Sequence[str], theta_max_deg: float | None) -> _Native:
    if "fisheye" in allow:
        ex = _fisheye_exact(cam)
        if ex is not None:
            return _Native("fisheye", ex[0], ex[1], cam.image_size, True)
    if "pinhole" in allow:
        ex = _pinhole_exact(cam)
        if ex is not None:
            return _Native("pinhole", ex[0], ex[1], cam.image_size, True)
    K, D, info = fit_opencv_fisheye(cam, theta_max_deg)
    return _Native("fisheye", K, D, cam.image_size, False, info)


def _camera_of(nat_kind: str, K: np.ndarray, D: np.ndarray, image_size, what: str) -> CameraModel:
    """Our camera from a native (K, D) pair."""
    K = np.asarray(K, float)
    D = np.asarray(D, float).reshape(-1)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise FileFormatError(f"{what}: the camera matrix must be 3 x 3 finite numbers")
    if not np.all(np.isfinite(D)):
        raise FileFormatError(f"{what}: distortion coefficients must be finite")
    try:
        if nat_kind == "fisheye":
            if D.size != 4:
                raise FileFormatError(f"{what}: a fisheye (equidistant) model has 4 coefficients, got {D.size}")
            return CameraModel.from_opencv_fisheye(K, D, image_size)
        if D.size not in (4, 5):
            raise FileFormatError(f"{what}: a pinhole (plumb_bob / radtan) model has 4 or 5 coefficients, got {D.size}")
        k1, k2, p1c, p2c = D[:4]
        k3 = D[4] if D.size == 5 else 0.0
        if abs(K[0, 1]) > 1e-12 * abs(K[0, 0]):
            raise FileFormatError(f"{what}: the camera matrix has a skew term; our models have none")
        return CameraModel("pinhole_brown", [1.0, k1, k2, k3, p2c, p1c, K[0, 0], K[1, 1], K[0, 2], K[1, 2]], image_size)
    except (ModelError, InputError) as exc:
        raise FileFormatError(f"{what}: {exc}") from exc


def _cv2():
    import cv2

    return cv2


def _yaml_dump(d: Any) -> str:
    import yaml

    class _D(yaml.SafeDumper):
        pass

    def _float(dumper, x):
        return dumper.represent_scalar("tag:yaml.org,2002:float", repr(float(x)))

    _D.add_representer(float, _float)
    return yaml.dump(d, Dumper=_D, sort_keys=False, default_flow_style=None, width=1000)


def _homogeneous(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T
