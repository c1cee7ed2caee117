"""The figures of the accuracy report (matplotlib, PNG bytes): error histogram with its tails,
predicted vs observed error, errors by length and pair, projections and residual maps."""

from __future__ import annotations

import io as _pyio
from pathlib import Path
from typing import Any

import numpy as np

from ...models.radial import CLASSIC_MODELS, classic_unit_radius
from ...rig import StereoRig
from ..pair import Measurement

CLASSIC = CLASSIC_MODELS


def _unit_r(name: str, th: np.ndarray) -> np.ndarray:
    """r(theta) / f of a classic projection for the comparison figure (perspective cut at 85 deg)."""
    r = classic_unit_radius(name, th)
    return np.where(th < np.radians(85), r, np.nan) if name == "perspective" else r


def _figure(w: float = 7.0, h: float = 4.2):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100, layout="constrained")
    return fig


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = _pyio.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def _fig_histogram(err_mm: np.ndarray, sig_mm: np.ndarray | None) -> bytes:
    fig = _figure()
    ax = fig.add_subplot()
    # the whole range, counts on a log scale: the tails (a bad pair, a mislabelled centre) stay visible
    lim = float(np.max(np.abs(err_mm))) * 1.05 if err_mm.size else 1.0
    lim = max(lim, 1e-6)
    bins = np.linspace(-lim, lim, 81)
    ax.hist(err_mm, bins=bins, density=True, color="#4c72b0", alpha=0.8, label="observed")
    ax.set_yscale("log")
    if err_mm.size:
        ax.set_ylim(0.5 / (err_mm.size * (bins[1] - bins[0])), None)  # half a count per bin
    if sig_mm is not None and sig_mm.size:
        x = np.linspace(-lim, lim, 400)
        s = sig_mm[np.isfinite(sig_mm) & (sig_mm > 0)]
        if s.size:
            sub = s if s.size <= 4000 else np.random.default_rng(0).choice(s, 4000, replace=False)
            dens = np.mean(np.exp(-0.5 * (x[:, None] / sub[None]) ** 2) / (np.sqrt(2 * np.pi) * sub[None]), axis=1)
            ax.plot(x, dens, color="#dd8452", lw=2, label="predicted (from the reported uncertainties)")
    ax.set_xlabel("distance error (mm)")
    ax.set_ylabel("density (log scale)")
    ax.set_title("Distance errors over all pairs")
    ax.legend(loc="upper right", fontsize=8)
    return _png(fig)


def _fig_predicted_vs_observed(err_mm: np.ndarray, sig_mm: np.ndarray) -> bytes:
    fig = _figure(9.0, 4.0)
    a1, a2 = fig.subplots(1, 2)
    ok = np.isfinite(sig_mm) & (sig_mm > 0)
    e, s = np.abs(err_mm[ok]), sig_mm[ok]
    if e.size:
        sel = np.arange(e.size) if e.size <= 20000 else np.random.default_rng(0).choice(e.size, 20000, replace=False)
        a1.scatter(s[sel], e[sel], s=3, alpha=0.3, color="#4c72b0", rasterized=True)
        lo, hi = max(float(s.min()), 1e-6), float(s.max())
        xs = np.array([lo, hi])
        a1.plot(xs, 1.96 * xs, color="#dd8452", lw=1.5, label="95 % interval (1.96 sigma)")
        a1.plot(xs, xs, color="#55a868", lw=1, ls="--", label="1 sigma")
        from matplotlib.ticker import NullFormatter

        a1.set_xscale("log")
        a1.set_yscale("log")
        a1.xaxis.set_minor_formatter(NullFormatter())
        a1.yaxis.set_minor_formatter(NullFormatter())
        a1.set_ylim(max(float(np.percentile(e, 0.5)), 1e-7), None)
        a1.legend(fontsize=8)
        # binned: RMS of the observed error in bins of predicted sigma
        edges = np.quantile(s, np.linspace(0, 1, 11))
        idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, 9)
        pred = np.array([np.sqrt(np.mean(s[idx == k] ** 2)) if np.any(idx == k) else np.nan for k in range(10)])
        obs = np.array([np.sqrt(np.mean(e[idx == k] ** 2)) if np.any(idx == k) else np.nan for k in range(10)])
        a2.plot(pred, obs, "o-", color="#4c72b0", label="observed RMS per bin")
        top = float(np.nanmax(np.concatenate([pred, obs]))) * 1.1
        a2.plot([0, top], [0, top], color="#55a868", ls="--", label="ideal: observed = predicted")
        a2.set_xlim(0, top)
        a2.set_ylim(0, top)
        a2.legend(fontsize=8)
    a1.set_xlabel("predicted sigma (mm)")
    a1.set_ylabel("|observed error| (mm)")
    a1.set_title("Each distance")
    a2.set_xlabel("predicted RMS error (mm)")
    a2.set_ylabel("observed RMS error (mm)")
    a2.set_title("Binned by predicted sigma")
    return _png(fig)


def _fig_error_vs_length(true_m: np.ndarray, err_mm: np.ndarray) -> bytes:
    fig = _figure()
    ax = fig.add_subplot()
    sel = np.arange(err_mm.size) if err_mm.size <= 20000 else np.random.default_rng(0).choice(err_mm.size, 20000, replace=False)
    ax.scatter(1e3 * true_m[sel], err_mm[sel], s=3, alpha=0.3, color="#4c72b0", rasterized=True)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("true distance (mm)")
    ax.set_ylabel("error (mm)")
    ax.set_title("Distance error against length (a slope is a scale error)")
    return _png(fig)


def _fig_per_pair(names: list[str], rows: list[dict]) -> bytes:
    fig = _figure(max(6.0, min(16.0, 0.35 * len(names) + 3)), 4.0)
    ax = fig.add_subplot()
    x = np.arange(len(names))
    mean = [r.get("mean_abs_mm", np.nan) for r in rows]
    p95 = [r.get("p95_abs_mm", np.nan) for r in rows]
    pred = [r.get("predicted_rms_mm", np.nan) for r in rows]
    ax.bar(x - 0.2, mean, 0.4, label="mean |error|", color="#4c72b0")
    ax.bar(x + 0.2, p95, 0.4, label="95th percentile |error|", color="#8172b2")
    ax.plot(x, pred, "o", color="#dd8452", label="predicted RMS")
    step = max(1, int(np.ceil(len(names) / 40)))  # at most ~40 labels: readable, not overlapping
    ax.set_xticks(x[::step])
    ax.set_xticklabels([Path(n).name for n in names][::step], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("mm")
    ax.set_title("Distance errors per pair")
    ax.legend(fontsize=8)
    return _png(fig)


def _fig_projections(rig: StereoRig) -> bytes:
    fig = _figure(9.0, 4.2)
    a1, a2 = fig.subplots(1, 2)
    styles = dict(zip(CLASSIC, ["#c44e52", "#8172b2", "#55a868", "#dd8452", "#937860"]))
    observed = []
    for side, cam in (("left", rig.left), ("right", rig.right)):
        cal = cam.meta.get("calibration") if isinstance(cam.meta, dict) else None
        obs = cal.get("theta_max_observed_deg") if isinstance(cal, dict) else None
        if isinstance(obs, (int, float)) and np.isfinite(obs):
            observed.append(float(obs))
        th = np.linspace(0, cam.theta_max, 300)
        q = cam.project(np.stack([np.sin(th), 0 * th, np.cos(th)], -1), nan_ok=True)
        r = np.abs(q[:, 0] - cam.project([[0.0, 0.0, 1.0]])[0, 0])  # pixels from the axis, along u
        f = cam.focal_pixels()[0]
        ls = "-" if side == "left" else ":"
        a1.plot(np.degrees(th), r, color="k", lw=2, ls=ls, label=f"fitted ({side}: {cam.model})")
        if side == "left":
            for name in CLASSIC:
                a1.plot(np.degrees(th), f * _unit_r(name, th), color=styles[name], lw=1, label=name)
        rd = r / (f * th + 1e-300) - 1
        rd[0] = 0.0
        a2.plot(np.degrees(th), 100 * rd, color="k", lw=2, ls=ls, label=f"fitted ({side})")
        if side == "left":
            for name in CLASSIC:
                with np.errstate(invalid="ignore", divide="ignore"):
                    cr = _unit_r(name, th) / th - 1
                cr[0] = 0.0
                a2.plot(np.degrees(th), 100 * cr, color=styles[name], lw=1, label=name)
    if observed:
        lim = min(observed)
        for ax in (a1, a2):
            ax.axvspan(lim, np.degrees(max(rig.left.theta_max, rig.right.theta_max)), color="#999999", alpha=0.15,
                       lw=0, label=f"beyond the calibration data ({lim:.0f} deg)" if ax is a1 else None)
    a1.set_ylim(0, 1.6 * float(np.nanmax(r)))
    a1.set_xlabel("incidence angle theta (deg)")
    a1.set_ylabel("r(theta) (px)")
    a1.set_title("Radial projection (same focal length)")
    a1.legend(fontsize=7)
    a2.set_ylim(-60, 60)
    a2.axhline(0, color="k", lw=0.5)
    a2.set_xlabel("incidence angle theta (deg)")
    a2.set_ylabel("r(theta) / (f theta) - 1  (%)")
    a2.set_title("Against the equidistant projection")
    return _png(fig)


def _fig_calibration_per_view(per_view: list[dict]) -> bytes:
    fig = _figure(max(6.0, min(16.0, 0.3 * len(per_view) + 3)), 3.8)
    ax = fig.add_subplot()
    x = np.arange(len(per_view))
    for key, col in (("rms_left", "#4c72b0"), ("rms_right", "#dd8452"), ("rms", "#4c72b0")):
        vals = [v.get(key) for v in per_view]
        if all(v is None for v in vals):
            continue
        vals = [np.nan if v is None else v for v in vals]
        off = {"rms_left": -0.2, "rms_right": 0.2, "rms": 0.0}[key]
        ax.bar(x + off, vals, 0.4, color=col, label=key.replace("_", " "))
    ax.set_xticks(x)
    ax.set_xticklabels([str(v.get("view", v.get("index", ""))) for v in per_view], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("reprojection RMS (px)")
    ax.set_title("Calibration residuals per view")
    ax.legend(fontsize=8)
    return _png(fig)


def _fig_residual_map(cals: list[tuple[str, Any]]) -> bytes | None:
    fig = _figure(4.6 * len(cals), 4.2)
    axes = fig.subplots(1, len(cals), squeeze=False)[0]
    drew = False
    for ax, (side, cal) in zip(axes, cals):
        pos, res = [], []
        for det, rv in zip(getattr(cal, "detections", []) or [], getattr(cal, "residuals", []) or []):
            if det is None or rv is None:
                continue
            ids, e = rv
            p = det.lookup(ids)
            ok = np.all(np.isfinite(p), axis=1)
            pos.append(p[ok])
            res.append(np.asarray(e)[ok])
        w, h = cal.camera.image_size
        if pos:
            P = np.concatenate(pos)
            E = np.concatenate(res)
            mag = np.linalg.norm(E, axis=1)
            hb = ax.hexbin(P[:, 0], P[:, 1], C=mag, gridsize=18, reduce_C_function=lambda v: np.sqrt(np.mean(np.square(v))),
                           cmap="viridis", extent=(0, w, 0, h), mincnt=1)
            fig.colorbar(hb, ax=ax, label="RMS residual (px)", shrink=0.8)
            scale = 0.05 * min(w, h) / max(float(np.percentile(mag, 95)), 1e-9)
            sub = np.arange(len(P)) if len(P) <= 1500 else np.random.default_rng(0).choice(len(P), 1500, replace=False)
            ax.quiver(P[sub, 0], P[sub, 1], E[sub, 0] * scale, E[sub, 1] * scale, angles="xy", scale_units="xy",
                      scale=1, width=0.002, color="w", alpha=0.7)
            drew = True
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.set_title(f"{side} camera: residuals over the image")
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
    return _png(fig) if drew else None


def _fig_rectified(rect, left: np.ndarray, right: np.ndarray) -> bytes:
    from ...imaging.read import to_grey

    lr, rr = rect.remap(to_grey(left), to_grey(right))
    a = np.nan_to_num(np.asarray(lr, float))
    b = np.nan_to_num(np.asarray(rr, float))
    h, w = a.shape[:2]
    fig = _figure(9.0, 9.0 * h / (2 * w) + 0.8)
    ax = fig.add_subplot()
    both = np.concatenate([a, np.full((h, max(2, w // 100)), 255.0), b], axis=1)
    ax.imshow(both, cmap="gray", vmin=0, vmax=255 if both.max() > 1.5 else 1.0, interpolation="antialiased")
    for y in np.linspace(0, h - 1, 13)[1:-1]:
        ax.axhline(y, color="#00c0ff", lw=0.7, alpha=0.8)
    ax.set_axis_off()
    ax.set_title(f"Rectified example pair ({rect.kind}): corresponding points lie on the same row")
    return _png(fig)


def _example_size(rig: StereoRig) -> tuple[int, int]:
    """A modest rectified-image size for the example figure (the figure is downscaled anyway)."""
    w, h = rig.left.image_size
    k = min(1.0, 640.0 / w)
    return max(64, int(round(w * k))), max(48, int(round(h * k)))


def _fig_board_3d(m: Measurement) -> bytes:
    fig = _figure(6.0, 5.0)
    ax = fig.add_subplot(projection="3d")
    P = 1e3 * m.points
    e = 1e3 * m.point_error
    sc = ax.scatter(P[:, 0], P[:, 2], -P[:, 1], c=e, cmap="viridis", s=18, depthshade=False)
    fig.colorbar(sc, ax=ax, label="rigid-fit error (mm)", shrink=0.7)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_zlabel("-y (mm)")
    ax.set_title(f"Measured centres of {Path(m.names[0]).name}")
    return _png(fig)
