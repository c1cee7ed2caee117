"""A calibrated camera: a lens model from the registry, its parameters and the image it makes."""

from __future__ import annotations

import datetime as _dt
import os
from typing import Any, Mapping, Sequence

import numpy as np

from .errors import FileFormatError, InputError, ModelError
from .io.files import read_json, write_json
from .models.base import LensModel, as_pixels, as_points
from .models.registry import get_model, model_variants

CAMERA_FORMAT = "stereo-fisheye/camera"


FORMAT_VERSION = 1


def provenance(**extra: Any) -> dict:
    """What every saved artefact records about how it was made."""
    import sys

    from ._version import __version__

    meta = {
        "tool": f"stereo-fisheye {__version__}",
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv) if sys.argv and sys.argv[0] else "",
    }
    meta.update({k: v for k, v in extra.items() if v is not None})
    return meta


def check_image_size(image_size, minimum: int = 1) -> tuple[int, int]:
    """Validate ``(width, height)``: two integers in ``minimum .. 100000``."""
    try:
        w, h = image_size
        wi, hi = int(w), int(h)
    except Exception:
        raise InputError(f"image_size must be (width, height), got {image_size!r}") from None
    if wi != w or hi != h or wi < minimum or hi < minimum or wi > 100000 or hi > 100000:
        raise InputError(f"image_size must be two integers >= {minimum} (width, height), got {image_size!r}")
    return wi, hi


class CameraModel:
    """A camera: lens model + parameters + image size.

    Parameters
    ----------
    model : str
        A registry name (``sf.list_models()``): ``perspective``, ``stereographic``,
        ``equidistant``, ``equisolid``, ``orthographic`` or ``kannala_brandt``.
    params : sequence of float or mapping name -> value
        In the order of the model's ``param_names``; for ``kannala_brandt`` the number of terms
        (1-5) follows from the length: ``k1 .. kn, mu, mv, u0, v0``.
    image_size : (width, height)
        Pixels.
    fov : float, optional
        Full field of view of the lens in degrees.  Rays beyond ``fov / 2`` from the axis project to
        NaN even where the model would still be defined (the image circle ends there).
    covariance : (P, P) array, optional
        Covariance of ``params`` (from calibration).
    meta : dict, optional
        Provenance: what made this camera (tool, date, command, residual statistics, ...).

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> cam = sf.CameraModel("equidistant", [1.0, 300.0, 300.0, 640.0, 480.0], image_size=(1280, 960))
    >>> cam.project([[0.0, 0.0, 1.0]])
    array([[640., 480.]])
    """

    def __init__(
        self,
        model: str,
        params: Sequence[float] | Mapping[str, float] | np.ndarray,
        image_size: tuple[int, int] = (0, 0),
        *,
        fov: float | None = None,
        covariance: np.ndarray | None = None,
        meta: dict | None = None,
    ):
        if isinstance(model, LensModel):
            lens = model
        else:
            if not isinstance(model, str):
                raise ModelError(f"model must be a model name (str), got {type(model).__name__}")
            if isinstance(params, Mapping):
                # the variant (e.g. number of polynomial terms) whose parameter names are given
                candidates = list(model_variants(model).values()) or [get_model(model)]
                keys = set(params)
                lens = max(candidates, key=lambda m: (len(keys & set(m.param_names)), -len(m.param_names)))
                params = lens.from_dict(params)
            else:
                try:
                    n = len(params)  # type: ignore[arg-type]
                except TypeError:
                    raise ModelError(f"params must be a sequence or a mapping, got {type(params).__name__}") from None
                lens = get_model(model, n_params=n)
        try:
            p = np.array(params, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ModelError(f"params of {lens.name!r} are not numbers ({exc})") from None
        lens.check_params(p)
        self.lens = lens
        self._params = p
        self._params.setflags(write=False)
        self.image_size = check_image_size(image_size) if tuple(image_size) != (0, 0) else (0, 0)
        if self.image_size == (0, 0):
            raise InputError("image_size=(width, height) is required")
        if fov is not None:
            fov = float(fov)
            if not (0 < fov <= 360):
                raise InputError(f"fov must be in (0, 360] degrees, got {fov}")
        self.fov = fov
        self.covariance = None if covariance is None else self._check_cov(covariance)
        self.meta = dict(meta or {})

    # -- basic properties ------------------------------------------------------------------------
    @property
    def model(self) -> str:
        return self.lens.name

    @property
    def params(self) -> np.ndarray:
        return self._params

    @property
    def param_names(self) -> tuple[str, ...]:
        return self.lens.param_names

    @property
    def n_terms(self) -> int | None:
        """Number of polynomial terms (kannala_brandt and its decentred variant), else None."""
        return self.lens.n_terms

    @property
    def theta_max(self) -> float:
        """Largest valid incidence angle (rad): the model's monotonic range and the lens's fov."""
        t = self.lens.theta_limit(self._params)
        if self.fov is not None:
            t = min(t, np.radians(self.fov) / 2)
        return float(t)

    @property
    def param_std(self) -> np.ndarray | None:
        if self.covariance is None:
            return None
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    def param(self, name: str) -> float:
        try:
            return float(self._params[self.param_names.index(name)])
        except ValueError:
            raise ModelError(f"model {self.model!r} has no parameter {name!r} ({self.param_names})") from None

    @property
    def principal_point(self) -> np.ndarray:
        return np.array([self.param("u0"), self.param("v0")])

    def focal_pixels(self) -> tuple[float, float]:
        """(fx, fy): pixels per radian at the optical axis (r'(0) * (mu, mv) for a radial lens)."""
        return self.lens.focal_pixels(self._params)

    def _check_cov(self, cov) -> np.ndarray:
        c = np.asarray(cov, dtype=np.float64)
        n = len(self._params)
        if c.shape != (n, n) or not np.all(np.isfinite(c)):
            raise InputError(f"covariance must be a finite ({n}, {n}) array, got shape {c.shape}")
        return c

    def with_params(self, params, **kw) -> "CameraModel":
        """A copy with other parameters (same model, image size and fov)."""
        args = dict(fov=self.fov, meta=self.meta)
        args.update(kw)
        return CameraModel(self.model, np.asarray(params, float), self.image_size, **args)

    # -- projection --------------------------------------------------------------------------------
    def project(self, points, nan_ok: bool = False) -> np.ndarray:
        """Pixels (N, 2) of 3-D points or rays (N, 3) in the camera frame.

        Points beyond the valid range (``theta_max``) or at the centre of projection give NaN rows.
        Non-finite input raises :class:`InputError` unless ``nan_ok=True`` (then it gives NaN rows).
        """
        q, _ = self.project_valid(points, nan_ok=nan_ok)
        return q

    def _within_fov(self, p: np.ndarray) -> np.ndarray:
        """theta <= fov / 2, compared as cosines (cheaper than the angle)."""
        n = np.sqrt(np.einsum("...i,...i->...", p, p))
        with np.errstate(invalid="ignore", divide="ignore"):
            return p[..., 2] >= np.cos(self.theta_max) * n

    def project_valid(self, points, nan_ok: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``(pixels, valid)``: as :meth:`project`, plus the boolean validity mask."""
        p = as_points(points, nan_ok=nan_ok)
        q, valid = self.lens.project(p, self._params)
        if self.fov is not None:
            valid = valid & self._within_fov(p)
            q[~valid] = np.nan
        return q, valid

    def project_jacobians(self, points, nan_ok: bool = False, with_params: bool = True):
        """``(pixels (N,2), dq/dp (N,2,3), dq/dparams (N,2,P), valid (N,))``, analytic.

        ``with_params=False`` skips dq/dparams (returned as None).
        """
        p = as_points(points, nan_ok=nan_ok)
        q, Jp, Jk, valid = self.lens.project_jacobians(p, self._params, with_params=with_params)
        if self.fov is not None:
            valid = valid & self._within_fov(p)
            for a in (q, Jp, Jk):
                if a is not None:
                    a[~valid] = np.nan
        return q, Jp, Jk, valid

    def unproject(self, pixels, nan_ok: bool = False) -> np.ndarray:
        """Unit rays (N, 3) of pixels (N, 2); NaN rows outside the image of the valid range."""
        v, _ = self.unproject_valid(pixels, nan_ok=nan_ok)
        return v

    def unproject_valid(self, pixels, nan_ok: bool = False) -> tuple[np.ndarray, np.ndarray]:
        q = as_pixels(pixels, nan_ok=nan_ok)
        v, valid = self.lens.unproject(q, self._params)
        if self.fov is not None:
            with np.errstate(invalid="ignore"):  # unit rays: z = cos(theta)
                valid = valid & (v[..., 2] >= np.cos(self.theta_max) - 1e-12)
            v[~valid] = np.nan
        return v, valid

    def incidence_angle(self, pixels, nan_ok: bool = True) -> np.ndarray:
        """theta (rad) of each pixel's ray (NaN outside the valid range)."""
        v = self.unproject(pixels, nan_ok=nan_ok)
        return np.arccos(np.clip(v[..., 2], -1, 1))

    def image_circle_radius(self) -> float:
        """Radius in pixels (along u) of the image of ``theta_max``."""
        return self.lens.image_circle_radius(self._params, self.theta_max)

    # -- OpenCV fisheye conversion (exact) -------------------------------------------------------
    @classmethod
    def from_opencv_fisheye(cls, K, D, image_size, **kw) -> "CameraModel":
        """The kannala_brandt camera equal to OpenCV's fisheye (K, D=k1..k4).

        OpenCV's ``theta_d = theta (1 + D1 theta^2 + ... + D4 theta^8)`` with ``u = fx x' + cx`` is
        our polynomial with ``k1 = 1, k_{i+1} = D_i`` and ``mu = fx, mv = fy`` (Zhao 2019 eq 9).
        K's skew must be zero.
        """
        K = np.asarray(K, dtype=np.float64)
        D = np.asarray(D, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
        if D.shape != (4,) or not np.all(np.isfinite(D)):
            raise InputError(f"D must hold the 4 fisheye coefficients k1..k4, got shape {D.shape}")
        if abs(K[0, 1]) > 1e-12 * abs(K[0, 0]):
            raise ModelError("K has a skew term; the kannala_brandt model has none")
        params = [1.0, *D, K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        return cls("kannala_brandt", params, image_size, **kw)

    def to_opencv_fisheye(self) -> tuple[np.ndarray, np.ndarray]:
        """``(K, D)`` for ``cv2.fisheye`` (exact for kannala_brandt with up to 5 terms)."""
        if self.model != "kannala_brandt":
            raise ModelError(
                f"only kannala_brandt converts exactly to OpenCV fisheye; this camera is {self.model!r} "
                "(fit a kannala_brandt model to it first)"
            )
        n = self.n_terms or 0
        k = np.zeros(5)
        k[:n] = self._params[:n]
        mu, mv, u0, v0 = self._params[n : n + 4]
        K = np.array([[k[0] * mu, 0.0, u0], [0.0, k[0] * mv, v0], [0.0, 0.0, 1.0]])
        D = k[1:] / k[0]
        return K, D

    # -- serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {
            "format": CAMERA_FORMAT,
            "version": FORMAT_VERSION,
            "model": self.model,
            "image_size": list(self.image_size),
            "params": self.lens.to_dict(self._params),
        }
        if self.fov is not None:
            d["fov"] = self.fov
        if self.covariance is not None:
            d["covariance"] = self.covariance.tolist()
        if self.meta:
            d["meta"] = self.meta
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "CameraModel":
        """Inverse of :meth:`to_dict`; malformed dictionaries raise :class:`FileFormatError`."""
        if not isinstance(d, Mapping):
            raise FileFormatError(f"a camera must be a mapping, got {type(d).__name__}")
        fmt = d.get("format", CAMERA_FORMAT)
        if fmt != CAMERA_FORMAT:
            raise FileFormatError(f"not a camera (format {fmt!r}, expected {CAMERA_FORMAT!r})")
        for key in ("model", "params", "image_size"):
            if key not in d:
                raise FileFormatError(f"camera is missing {key!r}")
        params = d["params"]
        if isinstance(params, Mapping):
            bad = [k for k, v in params.items() if not isinstance(v, (int, float)) or isinstance(v, bool)]
        elif isinstance(params, list):
            bad = [i for i, v in enumerate(params) if not isinstance(v, (int, float)) or isinstance(v, bool)]
        else:
            raise FileFormatError("camera 'params' must be a mapping name -> number")
        if bad:
            raise FileFormatError(f"camera parameters {bad} are not numbers")
        try:
            return cls(
                d["model"], params, tuple(d["image_size"]), fov=d.get("fov"),
                covariance=d.get("covariance"), meta=d.get("meta") if isinstance(d.get("meta"), dict) else None,
            )
        except (ModelError, InputError) as exc:
            raise FileFormatError(f"invalid camera: {exc}") from exc
        except TypeError as exc:
            raise FileFormatError(f"invalid camera: {exc}") from exc

    def __repr__(self) -> str:
        ps = ", ".join(f"{n}={v:.6g}" for n, v in zip(self.param_names, self._params))
        return f"CameraModel({self.model!r}, {ps}, image_size={self.image_size})"

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, CameraModel)
            and self.model == other.model
            and self.image_size == other.image_size
            and np.array_equal(self._params, other._params)
            and self.fov == other.fov
        )

    __hash__ = None  # type: ignore[assignment]


def save_artefact(obj, cls: type, path: str | os.PathLike, provenance_extra: dict) -> None:
    """Write a camera or rig (``obj.to_dict()``) as JSON, atomically, with provenance in ``meta``."""
    if not isinstance(obj, cls):
        raise InputError(f"expected a {cls.__name__} to save, got {type(obj).__name__}")
    d = obj.to_dict()
    d["meta"] = {**provenance(**provenance_extra), **obj.meta}
    write_json(path, d)


def load_artefact(cls, path: str | os.PathLike, what: str):
    """Read a JSON file written by :func:`save_artefact` back into ``cls``."""
    d = read_json(path, what)
    try:
        return cls.from_dict(d)
    except FileFormatError as exc:
        raise FileFormatError(f"{path}: {exc}") from exc
    except (OverflowError, InputError, ModelError, TypeError) as exc:  # e.g. an integer beyond float range
        raise FileFormatError(f"{path}: not a valid {what} ({exc})") from exc


def save_camera(camera: CameraModel, path: str | os.PathLike, **provenance_extra) -> None:
    """Write a camera as JSON (atomically), adding provenance to its ``meta``."""
    save_artefact(camera, CameraModel, path, provenance_extra)


def load_camera(path: str | os.PathLike) -> CameraModel:
    """Read a camera JSON file written by :func:`save_camera`."""
    return load_artefact(CameraModel, path, "camera file")
