"""Projection difference between two calibrations of one camera, as mrcal's cross-validation does it.

Two calibrations of the same lens (two halves of one data set, two tools, two days) are compared
where it matters, in the image: a grid of pixels ``q`` is unprojected with camera A to rays ``v``,
the rays are projected with camera B, and the distance ``|B(R v) - q|`` is mapped over the image.
The two calibrations need not share their camera frame exactly (each solve may have rotated it a
little, and the board poses absorb that), so by default the rotation ``R`` that best maps A's frame
to B's is fitted first (least squares over the compared rays), as mrcal's
``mrcal-show-projection-diff`` does; ``fit_rotation=False`` compares the rays as they are.

When both cameras carry a covariance (from calibration), the difference expected from their
stated uncertainty is propagated to every grid point: ``C = G_A S_A G_A^T + G_B S_B G_B^T`` with
``G = dd / dparams`` the Jacobian of the whole comparison ``d = B(R A^-1(q)) - q``, through A's
unprojection, B's projection and, when it is fitted, the rotation's own dependence on both
parameter sets (the part of a parameter change that a rotation of the frame absorbs does not show
in ``d``, so it must not show in ``C`` either; mrcal propagates the same way).  Calibrations that
agree within their uncertainty have normalised differences ``d^T C^-1 d`` distributed as
chi-square with 2 degrees of freedom (mean 2, 95 % below 5.99), with or without the fitted
rotation; :attr:`CameraComparison.consistency` reports both.
"""

from __future__ import annotations

import io as _stdio
from dataclasses import dataclass, field

import numpy as np

from ..camera import CameraModel
from ..errors import InputError
from ..geometry.so3 import rodrigues, skew


CHI2_2DOF_95 = 5.991464547107979


@dataclass
class CameraComparison:
    """Result of :func:`compare_cameras`.

    Attributes
    ----------
    u, v : (nu,), (nv,) ndarray
        Pixel coordinates of the grid columns and rows.
    difference : (nv, nu) ndarray
        ``|B(R A^-1(q)) - q|`` in pixels; NaN where either camera has no valid ray.
    rms, median, p95, max : float
        Statistics of ``difference`` over the compared points (px).
    n : int
        Grid points compared.
    rotation : (3, 3) ndarray
        ``R``: A's camera frame -> B's (identity when not fitted).
    rotation_deg : float
        Angle of ``rotation``.
    theta_max_deg : float
        Largest incidence angle compared.
    sigma : (nv, nu) ndarray or None
        Standard deviation (px, worst direction) of the difference expected from the two
        covariances, after what the fitted rotation (if any) absorbs; None when a camera has no
        covariance.
    chi2 : (nv, nu) ndarray or None
        Normalised squared difference ``d^T C^-1 d``.
    consistency : dict
        ``mean_chi2`` (2 when consistent), ``frac_within_95`` (0.95 when consistent),
        ``median_sigma_px``; empty without covariances.
    n_unprojectable : int
        Grid points of A's field (within ``theta_max_deg``) whose ray B cannot project at all
        (beyond B's valid range, or invalid inside it): left out of the statistics, which are over
        the field both cover -- a difference of their own (B's model ends there).
    """

    u: np.ndarray
    v: np.ndarray
    difference: np.ndarray
    rms: float
    median: float
    p95: float
    max: float
    n: int
    rotation: np.ndarray
    rotation_deg: float
    theta_max_deg: float
    fit_rotation: bool
    sigma: np.ndarray | None = None
    chi2: np.ndarray | None = None
    consistency: dict = field(default_factory=dict)
    n_unprojectable: int = 0

    def summary(self) -> dict:
        """JSON-friendly statistics (no maps)."""
        d = {"rms_px": self.rms, "median_px": self.median, "p95_px": self.p95, "max_px": self.max,
             "n": self.n, "fit_rotation": self.fit_rotation, "rotation_deg": self.rotation_deg,
             "theta_max_deg": self.theta_max_deg, "n_unprojectable": self.n_unprojectable}
        if self.consistency:
            d["consistency"] = dict(self.consistency)
        return d

    def within_uncertainty(self, level: float = 0.95) -> bool | None:
        """Whether the two calibrations agree within their stated uncertainty: at least ``level``
        minus 10 points of the grid within the 95 % chi-square bound.  None without covariances."""
        if not self.consistency:
            return None
        return bool(self.consistency["frac_within_95"] >= level - 0.10)

    def figure(self, title: str = ""):
        """A matplotlib figure of the difference map (and the expected sigma when known)."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        n = 2 if self.sigma is not None else 1
        fig, axes = plt.subplots(1, n, figsize=(6.4 * n, 4.4), squeeze=False)
        ext = [self.u[0], self.u[-1], self.v[-1], self.v[0]]
        vmax = max(float(np.nanpercentile(self.difference, 99)), 1e-6) if self.n else 1.0
        im = axes[0, 0].imshow(self.difference, extent=ext, origin="upper", vmin=0, vmax=vmax, cmap="viridis")
        fig.colorbar(im, ax=axes[0, 0], label="px")
        axes[0, 0].set_title((f"{title}\n" if title else "") + f"projection difference: rms {self.rms:.3f} px, "
                             f"p95 {self.p95:.3f}, max {self.max:.3f}\n"
                             + (f"after a fitted rotation of {self.rotation_deg:.3f} deg" if self.fit_rotation
                                else "no rotation fitted") + f", rays up to {self.theta_max_deg:.0f} deg",
                             fontsize=9)
        if self.sigma is not None:
            im2 = axes[0, 1].imshow(self.sigma, extent=ext, origin="upper", vmin=0, vmax=vmax, cmap="viridis")
            fig.colorbar(im2, ax=axes[0, 1], label="px")
            c = self.consistency
            axes[0, 1].set_title(f"expected from the covariances (1 sigma)\nmean chi2 {c['mean_chi2']:.2f} "
                                 f"(2 if consistent), {100 * c['frac_within_95']:.0f} % within 95 %", fontsize=9)
        for ax in axes[0]:
            ax.set_xlabel("u (px)")
            ax.set_ylabel("v (px)")
        fig.tight_layout()
        return fig

    def png(self, title: str = "") -> bytes:
        """The figure as PNG bytes (write them with :func:`stereo_fisheye.io.write_bytes`)."""
        import matplotlib.pyplot as plt

        fig = self.figure(title)
        buf = _stdio.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        plt.close(fig)
        return buf.getvalue()


def _fit_rotation(b: CameraModel, rays: np.ndarray, q: np.ndarray, iters: int = 20) -> np.ndarray:
    """R minimising sum |b.project(R v) - q|^2 (Gauss-Newton on a left-multiplied rotation vector)."""
    R = np.eye(3)
    for _ in range(iters):
        p = rays @ R.T
        qq, Jp, _, ok = b.project_jacobians(p, nan_ok=True)
        ok &= np.all(np.isfinite(qq), 1)
        if ok.sum() < 3:
            break
        r = (qq - q)[ok].reshape(-1)
        # d(exp(w) p)/dw = -[p]_x
        J = np.einsum("nij,njk->nik", Jp[ok], -skew(p[ok])).reshape(-1, 3)
        step = -np.linalg.lstsq(J, r, rcond=None)[0]
        R = rodrigues(step) @ R
        if np.linalg.norm(step) < 1e-12:
            break
    return R


def _difference_jacobians(cam_a: CameraModel, cam_b: CameraModel, rays: np.ndarray, R: np.ndarray,
                          ok: np.ndarray, fit_rotation: bool) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``(N, 2, P_A)``, ``(N, 2, P_B)`` of the compared difference with respect to the
    parameters of A and of B, through the whole comparison.

    The difference at grid pixel ``q`` is ``d = B(R v) - q`` with ``v = A^-1(q)``:

    * B's parameters enter through the projection: ``dq/dparams`` of B at ``R v``;
    * A's enter through the ray: ``A(v) = q`` held fixed gives ``dv = -J_v^+ J_A dparams_A``
      (``J_v = dA/dv``, 2 x 3; the pseudo-inverse takes the move across the ray, the
      projection ignores the move along it), carried through ``R`` and B's ``dq/dp``;
    * with ``fit_rotation`` the rotation is itself a function of both parameter sets: the
      least-squares fit over the compared points moves by ``dw = -(J_w^T J_w)^-1 J_w^T J_params``
      (Gauss-Newton, ``J_w`` = ``dd/dw`` for ``R <- exp(w) R``), and every point's Jacobian picks
      up ``J_w dw``.  This is the part of a parameter change that a rotation of the frame absorbs;
      without it the predicted difference is too large wherever the covariance is mostly rotation
      (principal point, correlated focal terms).

    Rows outside ``ok`` are NaN and take no part in the rotation term.
    """
    n = len(rays)
    va = np.where(ok[:, None], rays, [0.0, 0.0, 1.0])
    rb = va @ R.T
    _, Jva, Ja, _ = cam_a.project_jacobians(va, nan_ok=True)
    _, Jpb, Jb, _ = cam_b.project_jacobians(rb, nan_ok=True)
    Ga = np.full((n, 2, cam_a.params.size), np.nan)
    Gb = np.full((n, 2, cam_b.params.size), np.nan)
    Jv, Ja, Jp, Jb = Jva[ok], Ja[ok], Jpb[ok], Jb[ok]
    # dv/dparams_A = -J_v^T (J_v J_v^T)^-1 J_A
    pinv = np.einsum("nji,njk->nik", Jv, np.linalg.inv(np.einsum("nij,nkj->nik", Jv, Jv)))
    dv = -np.einsum("nij,njk->nik", pinv, Ja)
    ga = np.einsum("nij,jk,nkl->nil", Jp, R, dv)
    gb = Jb
    if fit_rotation:
        Jw = np.einsum("nij,njk->nik", Jp, -skew(rb[ok])).reshape(-1, 3)
        H = Jw.T @ Jw
        for g in (ga, gb):
            flat = g.reshape(-1, g.shape[-1])
            dw = -np.linalg.lstsq(H, Jw.T @ flat, rcond=None)[0]  # (3, P)
            g += (Jw @ dw).reshape(g.shape)
    Ga[ok], Gb[ok] = ga, gb
    return Ga, Gb


def _observed_deg(cam: CameraModel) -> float | None:
    cal = cam.meta.get("calibration") if isinstance(cam.meta, dict) else None
    v = cal.get("theta_max_observed_deg") if isinstance(cal, dict) else None
    return float(v) if isinstance(v, (int, float)) and np.isfinite(v) and v > 0 else None


def compare_cameras(
    cam_a: CameraModel,
    cam_b: CameraModel,
    *,
    fit_rotation: bool = True,
    theta_max_deg: float | None = None,
    step_px: float | None = None,
    uncertainty: bool = True,
) -> CameraComparison:
    """Projection difference between two calibrations of one camera over its image.

    Parameters
    ----------
    cam_a, cam_b : CameraModel
        Two models of the same camera (any lens models), same image size.
    fit_rotation : bool
        Fit the rotation between the two camera frames first (default, as mrcal does).
    theta_max_deg : float, optional
        Compare rays up to this incidence angle only.  Default: the smaller of the largest angles
        the two calibrations' data covered (``meta["calibration"]["theta_max_observed_deg"]``,
        written by calibration; beyond it both models extrapolate), else both cameras' valid range.
    step_px : float, optional
        Grid spacing in pixels (default: width / 64).
    uncertainty : bool
        Propagate the cameras' covariances (when both have one) to an expected difference.

    Returns
    -------
    CameraComparison
        Statistics, the difference map and, with covariances, the consistency check.

    Raises
    ------
    InputError
        Not cameras, different image sizes, a bad grid step or angle, or no ray that both cameras
        can project.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> a = sf.CameraModel("equidistant", [1.0, 300.0, 300.0, 399.5, 299.5], (800, 600))
    >>> b = sf.CameraModel("equidistant", [1.0, 301.0, 301.0, 399.5, 299.5], (800, 600))
    >>> c = sf.compare_cameras(a, b, fit_rotation=False)
    >>> round(c.max, 2) > 1
    True
    """
    for name, c in (("cam_a", cam_a), ("cam_b", cam_b)):
        if not isinstance(c, CameraModel):
            raise InputError(f"{name} must be a CameraModel, got {type(c).__name__}")
    if tuple(cam_a.image_size) != tuple(cam_b.image_size):
        raise InputError(f"the cameras have different image sizes {cam_a.image_size} and {cam_b.image_size}: "
                         "they are not two calibrations of one camera (scale one first)")
    w, h = cam_a.image_size
    step = float(step_px) if step_px is not None else max(w / 64.0, 1.0)
    if not (np.isfinite(step) and 0.5 <= step <= max(w, h)):
        raise InputError(f"step_px must be between 0.5 and the image size, got {step_px}")
    tmax_a = cam_a.theta_max  # A's field asked for; the statistics are over the part B covers too
    if theta_max_deg is None:
        seen = [_observed_deg(c) for c in (cam_a, cam_b)]
        if all(x is not None for x in seen):
            theta_max_deg = min(seen)
    if theta_max_deg is not None:
        t = float(theta_max_deg)
        if not (0 < t <= 180):
            raise InputError(f"theta_max_deg must be in (0, 180], got {theta_max_deg}")
        tmax_a = min(tmax_a, np.radians(t))
    tmax = min(tmax_a, cam_b.theta_max)
    u = np.arange(0.0, w - 0.5, step)
    v = np.arange(0.0, h - 0.5, step)
    uu, vv = np.meshgrid(u, v)
    q = np.stack([uu.ravel(), vv.ravel()], -1)
    rays, ok_a = cam_a.unproject_valid(q)
    with np.errstate(invalid="ignore"):
        th = np.arccos(np.clip(rays[:, 2], -1, 1))
        ok = ok_a & (th <= tmax)
        ok_a &= th <= tmax_a
    if ok.sum() < 3:
        raise InputError("no grid point has a ray both cameras can project")
    R = np.eye(3)
    if fit_rotation:
        R = _fit_rotation(cam_b, rays[ok], q[ok])
    rb = np.where(ok_a[:, None], rays, [0.0, 0.0, 1.0]) @ R.T
    qb, okb = cam_b.project_valid(rb, nan_ok=True)
    n_unprojectable = int((ok_a & ~okb).sum())  # beyond B's valid range, or where B fails inside it
    ok &= okb
    if ok.sum() < 3:
        raise InputError("no grid point has a ray both cameras can project")
    dvec = np.where(ok[:, None], qb - q, np.nan)
    d = np.hypot(dvec[:, 0], dvec[:, 1])
    dd = d[ok]
    sigma = chi2 = None
    consistency: dict = {}
    if uncertainty and cam_a.covariance is not None and cam_b.covariance is not None:
        Ga, Gb = _difference_jacobians(cam_a, cam_b, rays, R, ok, fit_rotation)
        C = (np.einsum("nij,jk,nlk->nil", Ga, cam_a.covariance, Ga)
             + np.einsum("nij,jk,nlk->nil", Gb, cam_b.covariance, Gb))
        C[~ok] = np.nan
        ev = np.linalg.eigvalsh(np.where(ok[:, None, None], C, np.eye(2)))
        sig = np.sqrt(np.clip(ev[:, -1], 0, None))
        sig[~ok] = np.nan
        det = C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] * C[:, 1, 0]
        good = ok & (det > 0)
        x = np.full(len(q), np.nan)
        e = dvec[good]
        Cg = C[good]
        inv = np.stack([np.stack([Cg[:, 1, 1], -Cg[:, 0, 1]], -1), np.stack([-Cg[:, 1, 0], Cg[:, 0, 0]], -1)], -2)
        x[good] = np.einsum("ni,nij,nj->n", e, inv, e) / det[good]
        sigma, chi2 = sig.reshape(uu.shape), x.reshape(uu.shape)
        if good.any():
            consistency = {"mean_chi2": float(np.mean(x[good])),
                           "frac_within_95": float(np.mean(x[good] <= CHI2_2DOF_95)),
                           "median_sigma_px": float(np.median(sig[good]))}
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return CameraComparison(
        u=u, v=v, difference=d.reshape(uu.shape), rms=float(np.sqrt(np.mean(dd**2))), median=float(np.median(dd)),
        p95=float(np.percentile(dd, 95)), max=float(dd.max()), n=int(ok.sum()), rotation=R, rotation_deg=ang,
        theta_max_deg=float(np.degrees(tmax)), fit_rotation=bool(fit_rotation), sigma=sigma, chi2=chi2,
        consistency=consistency, n_unprojectable=n_unprojectable,
    )
