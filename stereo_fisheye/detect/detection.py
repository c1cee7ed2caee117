"""The one detection type of the package: labelled feature positions in one image."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..errors import FileFormatError, InputError


class Detection:
    """Labelled pixel positions of target features in one image.

    Parameters
    ----------
    points : (N, 2) float
        Pixel positions (u, v) — the centre of the top-left pixel is (0, 0).
    ids : (N,) int
        Feature ids as the target defines them (``row * cols + col``), unique.
    image_size : (width, height)
    quality : (N,) float, optional
        Per-feature quality (detector specific; larger is better).
    ellipses : (N, 5) float, optional
        Fitted ellipses (cx, cy, a, b, angle_deg) for circle targets.
    info : dict, optional
        Anything else the detector wants to say (method, bias correction applied, timings, ...).
    edges : ((N, K, 2), (N, K)), optional
        The edge points of each circle and their weights, kept in memory (never saved) by the
        circle detector so that its bias correction can be redone with another camera without
        the image (:func:`~stereo_fisheye.detect.circles.detector.bias_correct`).
    """

    def __init__(self, points, ids, image_size, *, quality=None, ellipses=None, info: Mapping | None = None,
                 edges=None):
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            if pts.size == 0:
                pts = pts.reshape(0, 2)
            else:
                raise InputError(f"Detection points must have shape (N, 2), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise InputError("Detection points must be finite")
        ids_a = np.asarray(ids)
        if ids_a.size == 0:
            ids_a = ids_a.reshape(0).astype(np.int64)
        if ids_a.shape != (pts.shape[0],) or not np.issubdtype(ids_a.dtype, np.integer):
            if ids_a.shape == (pts.shape[0],) and np.issubdtype(ids_a.dtype, np.floating) and np.all(ids_a == np.round(ids_a)):
                ids_a = ids_a.astype(np.int64)
            else:
                raise InputError(f"Detection ids must be ({pts.shape[0]},) integers, got {ids_a.shape} {ids_a.dtype}")
        ids_a = ids_a.astype(np.int64)
        if np.unique(ids_a).size != ids_a.size:
            raise InputError("Detection ids must be unique")
        if np.any(ids_a < 0):
            raise InputError("Detection ids must be >= 0")
        try:
            w, h = image_size
            self.image_size = (int(w), int(h))
        except Exception:
            raise InputError(f"image_size must be (width, height), got {image_size!r}") from None
        self.points = pts
        self.ids = ids_a
        self.quality = None if quality is None else np.asarray(quality, dtype=np.float64)
        self.ellipses = None if ellipses is None else np.asarray(ellipses, dtype=np.float64)
        for name, a in (("quality", self.quality), ("ellipses", self.ellipses)):
            if a is not None and a.shape[0] != pts.shape[0]:
                raise InputError(f"Detection {name} must have one row per point")
        self.info: dict[str, Any] = dict(info or {})
        self.edges = None
        if edges is not None:
            e, w_ = np.asarray(edges[0], np.float64), np.asarray(edges[1], np.float64)
            if e.ndim != 3 or e.shape[0] != pts.shape[0] or e.shape[2] != 2 or w_.shape != e.shape[:2]:
                raise InputError("Detection edges must be ((N, K, 2), (N, K)) arrays, one row per point")
            self.edges = (e, w_)

    def __len__(self) -> int:
        return int(self.ids.size)

    def subset(self, mask) -> "Detection":
        """The detections selected by a boolean mask or an index array."""
        m = np.asarray(mask)
        return Detection(
            self.points[m], self.ids[m], self.image_size,
            quality=None if self.quality is None else self.quality[m],
            ellipses=None if self.ellipses is None else self.ellipses[m], info=self.info,
            edges=None if self.edges is None else (self.edges[0][m], self.edges[1][m]),
        )

    def lookup(self, ids) -> np.ndarray:
        """Pixel positions of the given ids (NaN rows for ids not detected)."""
        hit, row = self._rows(ids)
        out = np.full((hit.size, 2), np.nan)
        out[hit] = self.points[row[hit]]
        return out

    def _rows(self, ids) -> tuple[np.ndarray, np.ndarray]:
        """``(hit (n,) bool, row (n,) int)``: whether each id is detected, and its row where it is."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if not self.ids.size:
            return np.zeros(ids.size, bool), np.zeros(ids.size, np.int64)
        order = np.argsort(self.ids)
        row = order[np.clip(np.searchsorted(self.ids[order], ids), 0, self.ids.size - 1)]
        return self.ids[row] == ids, row

    def centre_covariance(self, ids=None) -> np.ndarray | None:
        """Relative covariance shapes (n, 2, 2) of the centres of ``ids`` (all when None) from the
        fitted ellipses (:func:`stereo_fisheye.detect_blobs.centre_covariance`: px^2 per unit edge
        noise); None without ellipses (e.g. checkerboard corners).  Rows of ids not detected are NaN.
        """
        if self.ellipses is None:
            return None
        C = centre_covariance(self.ellipses)
        if ids is None:
            return C
        hit, row = self._rows(ids)
        out = np.full((hit.size, 2, 2), np.nan)
        out[hit] = C[row[hit]]
        return out

    def common(self, other: "Detection") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ids, points_self, points_other)`` for ids present in both detections."""
        ids = np.intersect1d(self.ids, other.ids)
        return ids, self.lookup(ids), other.lookup(ids)

    def to_dict(self) -> dict:
        d: dict[str, Any] = {
            "image_size": list(self.image_size),
            "ids": self.ids.tolist(),
            "points": self.points.tolist(),
        }
        if self.quality is not None:
            d["quality"] = self.quality.tolist()
        if self.ellipses is not None:
            d["ellipses"] = self.ellipses.tolist()
        if self.info:
            d["info"] = self.info
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "Detection":
        """A detection from :meth:`to_dict`'s dictionary; a malformed one raises :class:`FileFormatError`."""
        if not isinstance(d, Mapping):
            raise FileFormatError(f"a detection must be a mapping, got {type(d).__name__}")
        missing = [k for k in ("points", "ids", "image_size") if k not in d]
        if missing:
            raise FileFormatError(f"a detection needs points, ids and image_size; missing {missing}")
        try:
            return cls(d["points"], d["ids"], tuple(d["image_size"]), quality=d.get("quality"),
                       ellipses=d.get("ellipses"), info=d.get("info"))
        except (InputError, TypeError, ValueError, OverflowError) as exc:
            raise FileFormatError(f"a malformed detection ({exc})") from exc

    def __repr__(self) -> str:
        return f"Detection({len(self)} points, image_size={self.image_size})"


def centre_covariance(ellipses: np.ndarray, n: int = 128) -> np.ndarray:
    """Shape (n_e, 2, 2) of the covariance of ellipse centres fitted to noisy edges.

    For edge positions with independent noise of unit variance per pixel of edge length, normal to
    the edge, the centre's information is ``integral n n^T ds`` over the ellipse (``n`` the unit
    normal, ``ds`` the arc length in pixels); its inverse is returned (px^2 per unit edge noise).
    A circle of radius ``r`` gives ``I / (pi r)``: small circles are noisier, and a foreshortened
    circle is least certain along its major axis (its sharp ends carry little edge).  Multiplied by
    an edge-noise variance estimated elsewhere (e.g. from triangulation residuals), it is the
    anisotropic per-circle pixel covariance.  ``ellipses`` (n_e, 5): cx, cy, a, b, angle (deg).
    """
    e = np.asarray(ellipses, dtype=np.float64)
    a, b = e[:, 2:3], np.maximum(e[:, 3:4], 1e-6)
    ang = np.radians(e[:, 4:5])
    t = np.arange(n) * (2 * np.pi / n)
    ds = np.hypot(a * np.sin(t), b * np.cos(t)) * (2 * np.pi / n)  # arc length per sample
    nx, ny = b * np.cos(t), a * np.sin(t)  # normal in the ellipse's own frame
    nn = np.hypot(nx, ny)
    nx, ny = nx / nn, ny / nn
    c, s = np.cos(ang), np.sin(ang)
    ux, uy = c * nx - s * ny, s * nx + c * ny  # normal in the image
    ixx, ixy, iyy = (ux * ux * ds).sum(1), (ux * uy * ds).sum(1), (uy * uy * ds).sum(1)
    det = ixx * iyy - ixy * ixy
    out = np.empty((e.shape[0], 2, 2))
    out[:, 0, 0], out[:, 1, 1] = iyy / det, ixx / det
    out[:, 0, 1] = out[:, 1, 0] = -ixy / det
    return out
