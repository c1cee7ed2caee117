"""The latitude-longitude (equirectangular) output camera of wide-angle rectification.

A registry entry (:class:`LatLonModel`, name ``"latlon"``) so that a :class:`~stereo_fisheye.CameraModel`
can hold the output camera of a lat-lon rectification, save it, and project / unproject with it
like any lens.  This module registers the entry with :func:`stereo_fisheye.models.register_model`
when it is imported; :mod:`stereo_fisheye.rectify` imports it, so the entry exists whenever
rectification has been used.  (Reading a saved lat-lon camera file in a fresh process needs
``import stereo_fisheye.rectify_latlon`` first, until the models module imports it itself.)

Geometry
--------
The polar axis is the camera's **x axis** (after stereo rectification: the baseline), so that every
plane through the x axis -- every epipolar plane of a rectified pair -- is one image row::

    lat = atan2(x, hypot(y, z))      in [-pi/2, pi/2]   angle out of the y-z plane
    lon = atan2(y, z)                in (-pi, pi]       angle about the x axis, 0 on the optical axis
    u = mu * lat + u0                v = mv * lon + v0

``mu, mv`` are pixels per radian.  Every ray has an image, including rays beyond 90 degrees from the
optical axis and behind the camera (``lon`` near +-pi).  At the two poles (rays along +-x,
``hypot(y, z) = 0``) ``lon`` is undefined; :meth:`LatLonModel.project` returns ``lon = 0`` there,
and :meth:`LatLonModel.project_jacobians` returns NaN (the map is singular).

Unprojection inverts this for ``|lat| <= pi/2`` and ``|lon| <= pi``; pixels outside give NaN rays.
"""

from __future__ import annotations

import numpy as np

from ..errors import ModelError
from .base import LensModel
from .registry import register_model

LATLON = "latlon"


class LatLonModel(LensModel):
    """Equirectangular projection with the polar axis along camera x (see the module docstring).

    Parameters are ``(mu, mv, u0, v0)``: pixels per radian of latitude and longitude and the pixel
    of the optical axis (``lat = lon = 0``).
    """

    name = LATLON
    param_names = ("mu", "mv", "u0", "v0")
    doc = "u = mu atan2(x, hypot(y, z)) + u0, v = mv atan2(y, z) + v0 (polar axis x): rows are planes through x"

    def example_params(self) -> np.ndarray:
        return np.array([300.0, 303.0, 641.2, 479.6])

    def _check_specific(self, params: np.ndarray) -> None:
        if params[0] <= 0 or params[1] <= 0:
            raise ModelError(f"model {self.name!r}: mu, mv (pixels per radian) must be > 0, got {params[:2]}")

    def image_circle_radius(self, params: np.ndarray, theta_max: float) -> float:
        """Pixels along u to latitude ``min(theta_max, 90 deg)`` (the lat-lon view has no image circle)."""
        return float(params[0] * min(float(theta_max), np.pi / 2))

    def theta_limit(self, params: np.ndarray) -> float:
        return float(np.pi)  # every direction has an image

    @staticmethod
    def _angles(p: np.ndarray):
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        rho = np.hypot(y, z)
        n2 = x * x + rho * rho
        lat = np.arctan2(x, rho)
        lon = np.arctan2(y, z)
        valid = (n2 > 0) & np.isfinite(lat) & np.isfinite(lon)
        return x, y, z, rho, n2, lat, lon, valid

    def project(self, p: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mu, mv, u0, v0 = params
        _, _, _, _, _, lat, lon, valid = self._angles(p)
        q = np.stack([mu * lat + u0, mv * lon + v0], axis=-1)
        q[~valid] = np.nan
        return q, valid

    def project_jacobians(self, p: np.ndarray, params: np.ndarray, with_params: bool = True):
        """Pixels, d q / d p (..., 2, 3), d q / d params (..., 2, 4), valid (False at the poles)."""
        mu, mv, u0, v0 = params
        x, y, z, rho, n2, lat, lon, valid = self._angles(p)
        valid = valid & (rho > 0)
        rho_s = np.where(rho > 0, rho, 1.0)
        n2_s = np.where(n2 > 0, n2, 1.0)
        shape = p.shape[:-1]
        Jp = np.empty(shape + (2, 3))
        # d lat: d atan2(x, rho) = (rho dx - x drho) / n2, drho = (y dy + z dz) / rho
        Jp[..., 0, 0] = mu * rho / n2_s
        Jp[..., 0, 1] = -mu * x * y / (rho_s * n2_s)
        Jp[..., 0, 2] = -mu * x * z / (rho_s * n2_s)
        # d lon: d atan2(y, z) = (z dy - y dz) / rho^2
        Jp[..., 1, 0] = 0.0
        Jp[..., 1, 1] = mv * z / rho_s**2
        Jp[..., 1, 2] = -mv * y / rho_s**2
        q = np.stack([mu * lat + u0, mv * lon + v0], axis=-1)
        if not with_params:
            for a in (q, Jp):
                a[~valid] = np.nan
            return q, Jp, None, valid
        Jk = np.zeros(shape + (2, 4))
        Jk[..., 0, 0] = lat
        Jk[..., 1, 1] = lon
        Jk[..., 0, 2] = 1.0
        Jk[..., 1, 3] = 1.0
        for a in (q, Jp, Jk):
            a[~valid] = np.nan
        return q, Jp, Jk, valid

    def unproject(self, q: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mu, mv, u0, v0 = params
        lat = (q[..., 0] - u0) / mu
        lon = (q[..., 1] - v0) / mv
        with np.errstate(invalid="ignore"):
            valid = (np.abs(lat) <= np.pi / 2) & (np.abs(lon) <= np.pi)
        cl = np.cos(lat)
        v = np.stack([np.sin(lat), cl * np.sin(lon), cl * np.cos(lon)], axis=-1)
        v[~valid] = np.nan
        return v, valid

    def angles(self, q: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(lat, lon)`` in radians of pixels (no range check)."""
        mu, mv, u0, v0 = params
        return (q[..., 0] - u0) / mu, (q[..., 1] - v0) / mv


LATLON_MODEL = LatLonModel()
register_model(LATLON_MODEL)
