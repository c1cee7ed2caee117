"""Is what a calibration leaves behind noise?  The residual field over the image.

The inlier residuals (observed minus predicted pixel, ``q - project``) of every view are binned on a
grid over the image.  Each cell's mean residual vector has a standard error ``sigma / sqrt(n)``,
``sigma`` the per-axis noise of all residuals (robust); under "no structure" (independent noise)
``chi2 = sum_k n_k |mean_k|^2 / sigma^2`` follows chi-square with two degrees of freedom per cell
(slightly fewer, as the fit absorbed some; the test is conservative).  The field is also split into
its radial and tangential parts about the principal point: a radial polynomial model cannot
represent a tangential swirl.

May import: :mod:`stereo_fisheye.errors`, numpy, scipy, matplotlib (figures only).
"""

from __future__ import annotations

import io as _pyio
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

P_STRUCTURE = 1e-3  # below this p-value the residuals are said to show structure
CELL_Z = 4.0  # a cell whose mean residual lies this many standard errors from zero is counted as significant


@dataclass
class ResidualField:
    """Binned mean residuals of a calibration (see the module docstring).

    Attributes
    ----------
    centres : (K, 2) cell centres (px) of the cells with at least ``min_points`` residuals
    mean, stderr : (K, 2) mean residual vector (px) and its standard error per axis
    n : (K,) residuals per cell
    radial, tangential : (K,) components of the mean along / across the direction from the principal
        point (px; tangential positive counter-clockwise in the image, v down)
    sigma : per-axis noise of all residuals (px)
    chi2, dof, p_value : the test of "no structure"
    n_significant : cells whose mean lies more than :data:`CELL_Z` standard errors from zero
    """

    centres: np.ndarray
    mean: np.ndarray
    stderr: np.ndarray
    n: np.ndarray
    radial: np.ndarray
    tangential: np.ndarray
    sigma: float
    chi2: float
    dof: int
    p_value: float
    n_significant: int
    image_size: tuple[int, int]
    principal_point: tuple[float, float]

    @property
    def structured(self) -> bool:
        return bool(self.p_value < P_STRUCTURE)

    def line(self, model: str, auto_tried: bool = False) -> str:
        """One line for the calibration output (``auto_tried``: ``--model auto`` made this calibration)."""
        head = (f"residual field: {len(self.n)} cells, {self.n_significant} with a mean more than {CELL_Z:g} standard "
                f"errors from zero; chi2 {self.chi2:.1f} on {self.dof} dof, p = {self.p_value:.2g}")
        if not self.structured:
            return head + ": no structure beyond noise"
        hint = ("--model auto (or kannala_brandt_spline: a smooth correction field), --decentering on, or "
                "--board-warp (a bent board)" if model in ("kannala_brandt", "kannala_brandt_decentered")
                else "--board-warp (a bent board), or a more flexible lens model")
        if auto_tried:
            hint = ("--board-warp (a bent board), or more views where the field is sparse (--model auto found no "
                    "more flexible model that the data determine better)")
        tang = float(np.sqrt(np.mean(self.tangential**2))) if self.n.size else 0.0
        rad = float(np.sqrt(np.mean(self.radial**2))) if self.n.size else 0.0
        return (head + f": the residuals show structure (rms of the cell means: radial {rad:.3f} px, tangential "
                f"{tang:.3f} px); try {hint}")

    def summary(self) -> dict:
        return {"cells": int(self.n.size), "n_significant": int(self.n_significant), "chi2": float(self.chi2),
                "dof": int(self.dof), "p_value": float(self.p_value), "structured": self.structured,
                "sigma_px": float(self.sigma),
                "radial_rms_px": float(np.sqrt(np.mean(self.radial**2))) if self.n.size else None,
                "tangential_rms_px": float(np.sqrt(np.mean(self.tangential**2))) if self.n.size else None}

    def png(self, title: str = "calibration residual field") -> bytes:
        """A figure: the mean residual vectors (scaled, with their scale) over the magnitude map."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        w, h = self.image_size
        fig = Figure(figsize=(8.0, 8.0 * h / w + 0.8), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        mag = np.hypot(*self.mean.T) if self.n.size else np.zeros(0)
        sc = ax.scatter(self.centres[:, 0], self.centres[:, 1], c=mag, s=900 * 48 / max(len(mag), 1), marker="s",
                        cmap="magma_r", vmin=0)
        fig.colorbar(sc, ax=ax, label="|mean residual| (px)", shrink=0.8)
        top = float(np.percentile(mag, 90)) if mag.size else 1.0
        scale = 0.4 * (w / np.sqrt(max(len(mag), 1))) / max(top, 1e-9)  # px of arrow per px of residual
        ax.quiver(self.centres[:, 0], self.centres[:, 1], self.mean[:, 0] * scale, self.mean[:, 1] * scale,
                  angles="xy", scale_units="xy", scale=1, color="#1f77b4", width=0.004)
        ax.plot(*self.principal_point, "+", color="k", ms=12)
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_aspect("equal")
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_title(f"{title}: arrows x{scale:.0f}; p = {self.p_value:.2g} ({self.n_significant} of {len(mag)} "
                     f"cells beyond {CELL_Z:g} s.e.)", fontsize=9)
        buf = _pyio.BytesIO()
        fig.savefig(buf, format="png")
        return buf.getvalue()


def residual_field(detections, residuals, image_size, principal_point, cells: tuple[int, int] = (8, 6),
                   min_points: int = 10) -> ResidualField:
    """The residual field of a calibration's inlier residuals (see :class:`ResidualField`)."""
    from scipy.special import chdtrc  # the chi-square tail (scipy.stats costs ~1 s to import)

    from .outliers import robust_sigma

    if len(cells) != 2 or min(cells) < 1:
        raise InputError(f"cells must be (columns, rows) >= 1, got {cells!r}")
    q, r = [], []
    for det, res in zip(detections, residuals):
        if det is None or res is None:
            continue
        ids, e = res
        pts = det.lookup(ids)
        ok = np.all(np.isfinite(pts), axis=1) & np.all(np.isfinite(e), axis=1)
        q.append(pts[ok])
        r.append(-np.asarray(e, float)[ok])  # observed - predicted
    if not q:
        raise InputError("no residuals to bin (no view was used)")
    q, r = np.concatenate(q), np.concatenate(r)
    w, h = image_size
    cx, cy = cells
    iu = np.clip((q[:, 0] + 0.5) * cx / w, 0, cx - 1e-9).astype(int)
    iv = np.clip((q[:, 1] + 0.5) * cy / h, 0, cy - 1e-9).astype(int)
    cell = iv * cx + iu
    sigma = robust_sigma(np.hypot(r[:, 0], r[:, 1]))
    count = np.bincount(cell, minlength=cx * cy)
    keep = np.flatnonzero(count >= min_points)  # the cells with enough points, in order
    n = count[keep].astype(int)

    def cell_mean(a):
        return np.stack([np.bincount(cell, a[:, j], cx * cy)[keep] for j in (0, 1)], axis=1) / np.maximum(n, 1)[:, None]

    centres, mean = cell_mean(q), cell_mean(r)
    se = sigma / np.sqrt(np.maximum(n, 1))
    stderr = np.stack([se, se], axis=1)
    chi2 = float(np.sum(n * np.sum(mean**2, axis=1)) / sigma**2) if n.size and sigma > 0 else 0.0
    dof = int(2 * n.size)
    p = float(chdtrc(dof, chi2)) if dof else 1.0
    d = centres - np.asarray(principal_point, float)
    rad_dir = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    tan_dir = np.stack([rad_dir[:, 1], -rad_dir[:, 0]], axis=1)  # counter-clockwise as seen (v down)
    radial = np.sum(mean * rad_dir, axis=1)
    tangential = np.sum(mean * tan_dir, axis=1)
    n_sig = int(np.sum(np.hypot(*(mean / np.maximum(stderr, 1e-12)).T) > CELL_Z)) if n.size else 0
    return ResidualField(centres, mean, stderr, n, radial, tangential, float(sigma), chi2, dof, p, n_sig,
                         (int(w), int(h)), (float(principal_point[0]), float(principal_point[1])))
