"""Accuracy reports over many stereo pairs: figures, tables, one self-contained HTML file, JSON.

:func:`accuracy_report` measures every pair (:func:`stereo_fisheye.measure_pair`), carrying on past
pairs that cannot be measured (they are listed with the reason), and gathers:

* the distance errors over all pairs (mean, RMS, 95th percentile, max, in mm and %), the share of
  errors inside their reported 95 % interval, straightness, planarity and rigid-fit figures
  against what noise alone predicts, per pair and overall;
* figures: the distance-error histogram against the predicted error distribution, predicted
  against observed error, error against length, per-pair errors, the fitted r(theta) of both
  lenses against the five classic projections (Zhao's Figure 1), the calibration residuals per view
  and as a map over each image (when a calibration result is given), a rectified example pair
  (epipolar lines are image rows), and one measured board in 3-D coloured by its error.

:meth:`Report.save_html` writes a single HTML file with every figure embedded as a base64 PNG and
no reference to anything outside it (no network, no scripts needed); :meth:`Report.save_json` the
numbers.
"""

from __future__ import annotations

import base64
import html
import io as _pyio
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from . import io as _io
from .detection import Detection
from .errors import InputError, StereoFisheyeError
from .measure import Measurement, _distance_summary, measure_pair
from .models import CLASSIC_MODELS, classic_unit_radius
from .pairs import Pairing
from .rig import StereoRig
from .targets import PlanarTarget

REPORT_FORMAT = "stereo-fisheye/accuracy-report"
CLASSIC = CLASSIC_MODELS


def _unit_r(name: str, th: np.ndarray) -> np.ndarray:
    """r(theta) / f of a classic projection for the comparison figure (perspective cut at 85 deg)."""
    r = classic_unit_radius(name, th)
    return np.where(th < np.radians(85), r, np.nan) if name == "perspective" else r



# -- figures ---------------------------------------------------------------------------------------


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
    lim = float(np.percentile(np.abs(err_mm), 99.5)) * 1.15 if err_mm.size else 1.0
    lim = max(lim, 1e-6)
    bins = np.linspace(-lim, lim, 61)
    ax.hist(np.clip(err_mm, -lim, lim), bins=bins, density=True, color="#4c72b0", alpha=0.8, label="observed")
    if sig_mm is not None and sig_mm.size:
        x = np.linspace(-lim, lim, 400)
        s = sig_mm[np.isfinite(sig_mm) & (sig_mm > 0)]
        if s.size:
            sub = s if s.size <= 4000 else np.random.default_rng(0).choice(s, 4000, replace=False)
            dens = np.mean(np.exp(-0.5 * (x[:, None] / sub[None]) ** 2) / (np.sqrt(2 * np.pi) * sub[None]), axis=1)
            ax.plot(x, dens, color="#dd8452", lw=2, label="predicted (from the reported uncertainties)")
    ax.set_xlabel("distance error (mm)")
    ax.set_ylabel("density")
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
    ax.set_xticks(x)
    ax.set_xticklabels([Path(n).name for n in names], rotation=60, ha="right", fontsize=7)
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
        r = cam.lens.radius(th, cam.params) * cam.param("mu")  # type: ignore[attr-defined]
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
    from .io import to_grey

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


# -- the report ---------------------------------------------------------------------------------------


@dataclass
class Report:
    """An accuracy report over many pairs (see :func:`accuracy_report`).

    Attributes
    ----------
    measurements : list of Measurement
    names : list of str
        One per measured pair (the left image's name).
    failures : list of dict
        Pairs that could not be measured: ``pair`` (name), ``left``, ``right``, ``error`` (message)
        and ``type`` (error class).
    summary : dict
        Figures over all pairs.
    per_pair : list of dict
        The summary of each measured pair.
    calibration : dict
        What is known about the calibration (from the result given or the rig file's meta).
    figures : dict
        Name -> (PNG bytes, caption), filled by :meth:`build_figures` (``save_html`` calls it).
    """

    rig: StereoRig
    target: PlanarTarget
    measurements: list[Measurement]
    names: list[str]
    failures: list[dict]
    summary: dict
    per_pair: list[dict]
    calibration: dict
    pairing: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    _cal: Any = field(default=None, repr=False)
    _example: Any = field(default=None, repr=False)
    title: str = "Stereo accuracy report"

    def __repr__(self) -> str:
        d = self.summary.get("distances", {})
        return (f"Report({len(self.measurements)} pairs measured, {len(self.failures)} failed, "
                f"mean |error| {d.get('mean_abs_mm', float('nan')):.3f} mm)")

    # -- figures -------------------------------------------------------------------------------
    def build_figures(self, rectified: bool = True) -> dict:
        """Render every figure (PNG bytes, caption); idempotent."""
        if self.figures:
            return self.figures
        figs: dict = {}
        err = np.concatenate([m.distances["error_m"] for m in self.measurements]) if self.measurements else np.zeros(0)
        sig = np.concatenate([m.distances.get("sigma_m", np.full(m.distances["error_m"].size, np.nan))
                              for m in self.measurements]) if self.measurements else np.zeros(0)
        true = np.concatenate([m.distances["true_m"] for m in self.measurements]) if self.measurements else np.zeros(0)
        if err.size:
            figs["histogram"] = (_fig_histogram(1e3 * err, 1e3 * sig),
                                 "Histogram of the errors of all measured distances (measured minus true length), with "
                                 "the distribution the reported uncertainties predict. The two should agree; a wider "
                                 "histogram means the uncertainties are too optimistic.")
            figs["predicted_vs_observed"] = (_fig_predicted_vs_observed(1e3 * err, 1e3 * sig),
                                             "Left: each distance's error against its predicted standard deviation; "
                                             f"{100 * self.summary['distances'].get('coverage_95', np.nan):.1f} % of "
                                             "the points lie below the 95 % line (ideal 95 %). Right: the RMS of the "
                                             "observed errors in ten bins of predicted sigma; honest uncertainties "
                                             "follow the diagonal.")
            figs["error_vs_length"] = (_fig_error_vs_length(true, 1e3 * err),
                                       "Distance error against the true length. A trend that grows with length is a "
                                       "scale error (baseline or focal length); a constant offset a bias in centres.")
        if len(self.measurements) > 1:
            figs["per_pair"] = (_fig_per_pair(self.names, self.per_pair),
                                "Mean and 95th-percentile absolute distance error of every pair, with the RMS error "
                                "its uncertainties predict.")
        figs["projections"] = (_fig_projections(self.rig),
                               "The fitted radial projection r(theta) of both lenses against the five classic "
                               "projections with the same focal length (Zhao 2019, Figure 1); right, each relative to "
                               "the equidistant projection f theta.")
        pv = self.calibration.get("per_view")
        if pv:
            figs["calibration_per_view"] = (_fig_calibration_per_view(pv),
                                            "Reprojection RMS of every calibration view (left and right camera). A "
                                            "view far above the others is worth a look (motion blur, a wrong label).")
        if self._cal is not None:
            cals = [(s, getattr(self._cal, s)) for s in ("left", "right") if hasattr(self._cal, s)] \
                if hasattr(self._cal, "left") else [("camera", self._cal)]
            png = _fig_residual_map(cals)
            if png is not None:
                figs["residual_map"] = (png, "Calibration residuals over each image: colour is the RMS residual in "
                                              "each cell, arrows the residual vectors (magnified). Structure (a swirl, "
                                              "growth towards the edge) means the lens model misses something.")
        if rectified and self._example is not None:
            try:
                from .rectify import rectify_rig

                # the wide-angle (latitude-longitude) rectification keeps the whole field of both lenses
                rect = rectify_rig(self.rig, "latlon", size=_example_size(self.rig))
                figs["rectified"] = (_fig_rectified(rect, *self._example),
                                     f"The first pair rectified to {rect.kind} views (the whole field of both lenses) in a "
                                     "common frame whose x axis is the baseline. Corresponding features lie on the same "
                                     "image row; the blue rows help the eye check it.")
            except (ImportError, StereoFisheyeError) as exc:
                self.meta.setdefault("notes", []).append(f"no rectified example: {exc}")
        if self.measurements:
            figs["board_3d"] = (_fig_board_3d(self.measurements[0]),
                                "The centres measured in the first pair, in the left camera frame, coloured by their "
                                "distance from the target after the best rigid fit.")
        self.figures = figs
        return figs

    # -- output ----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "format": REPORT_FORMAT,
            "version": 1,
            "meta": self.meta,
            "title": self.title,
            "target": self.target.to_dict(),
            "rig": {"baseline_m": self.rig.baseline, "left": self.rig.left.to_dict(), "right": self.rig.right.to_dict(),
                    "R": self.rig.R.tolist(), "t": self.rig.t.tolist()},
            "pairing": self.pairing,
            "summary": self.summary,
            "per_pair": [{"pair": n, **p} for n, p in zip(self.names, self.per_pair)],
            "failures": self.failures,
            "calibration": self.calibration,
            "figures": sorted(self.figures),
        }

    def save_json(self, path: str | os.PathLike) -> Path:
        """The numbers (no images) as JSON, atomically."""
        return _io.write_json(path, self.to_dict())

    def html(self, rectified: bool = True) -> str:
        """The report as one self-contained HTML document."""
        self.build_figures(rectified)
        return _render_html(self)

    def save_html(self, path: str | os.PathLike, rectified: bool = True) -> Path:
        """Write the self-contained HTML report (figures embedded as PNG), atomically."""
        return _io.write_text(path, self.html(rectified))


# -- HTML ----------------------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;margin:0;color:#222;background:#fafafa}
main{max-width:1100px;margin:0 auto;padding:24px 28px 60px;background:#fff}
h1{font-size:1.7em;margin:0.2em 0}h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ddd;padding-bottom:4px}
p.lead{font-size:1.08em;line-height:1.5}.muted{color:#666;font-size:0.9em}
table{border-collapse:collapse;margin:8px 0;font-size:0.9em}th,td{padding:4px 10px;border-bottom:1px solid #eee;text-align:right}
th:first-child,td:first-child{text-align:left}th{background:#f3f3f3}
figure{margin:18px 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:0.9em;color:#444;max-width:900px;line-height:1.4}
.bad{color:#b00020}.ok{color:#1b7f3b}code{background:#f3f3f3;padding:1px 4px;border-radius:3px}
"""


def _fmt(v, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        f = float(v)
    except (TypeError, ValueError):
        return html.escape(str(v))
    if not np.isfinite(f):
        return "-"
    return f"{f:.{nd}f}"


def _table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _render_html(rep: Report) -> str:
    s = rep.summary
    d = s.get("distances", {})
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(rep.title)}</title>"
             f"<meta name='viewport' content='width=device-width, initial-scale=1'><style>{_CSS}</style></head><body><main>"]
    parts.append(f"<h1>{html.escape(rep.title)}</h1>")
    parts.append(f"<p class='muted'>{html.escape(rep.meta.get('tool', ''))} &middot; {html.escape(rep.meta.get('created', ''))}"
                 f" &middot; target {html.escape(str(rep.target))} &middot; rig baseline {1e3 * rep.rig.baseline:.2f} mm,"
                 f" {html.escape(rep.rig.left.model)} / {html.escape(rep.rig.right.model)},"
                 f" {rep.rig.left.image_size[0]}x{rep.rig.left.image_size[1]} px</p>")
    if d.get("n"):
        cov = d.get("coverage_95", np.nan)
        verdict = "honest" if 0.90 <= cov <= 0.98 else ("too optimistic" if cov < 0.90 else "conservative")
        parts.append(
            f"<p class='lead'>Over <b>{len(rep.measurements)}</b> measured pairs ({len(rep.failures)} could not be "
            f"measured) and <b>{d['n']}</b> distances between target centres, the mean absolute distance error is "
            f"<b>{d['mean_abs_mm']:.3f} mm</b> ({d['mean_abs_pct']:.3f} % of the length), 95 % of the errors are below "
            f"<b>{d['p95_abs_mm']:.3f} mm</b> and the largest is {d['max_abs_mm']:.3f} mm. The reported uncertainties "
            f"put {100 * cov:.1f} % of the errors inside their 95 % interval (ideal 95 %): they are "
            f"<b class='{'ok' if verdict == 'honest' else 'bad'}'>{verdict}</b>.</p>")
    else:
        parts.append("<p class='lead bad'>No pair could be measured; see the failures below.</p>")

    parts.append("<h2>Summary over all pairs</h2>")
    rows = []
    if d.get("n"):
        rows += [
            ("distances measured", _fmt(d["n"]), ""),
            ("mean |error|", f"{_fmt(d['mean_abs_mm'])} mm", f"predicted RMS {_fmt(d.get('predicted_rms_mm'))} mm"),
            ("RMS error", f"{_fmt(d['rms_mm'])} mm", f"normalised RMS {_fmt(d.get('z_rms'), 2)} (1 = as predicted)"),
            ("95th percentile |error|", f"{_fmt(d['p95_abs_mm'])} mm",
             f"{_fmt(100 * d.get('coverage_95', np.nan), 1)} % inside the 95 % interval"),
            ("max |error|", f"{_fmt(d['max_abs_mm'])} mm", f"{_fmt(d['max_abs_pct'])} %"),
            ("mean |error| (relative)", f"{_fmt(d['mean_abs_pct'], 4)} %", f"scale error {_fmt(d['scale_error_ppm'], 0)} ppm"),
            ("mean error (bias)", f"{_fmt(d['mean_mm'])} mm", ""),
        ]
    for key, label in (("straightness", "row/column straightness RMS"), ("planarity", "planarity RMS"),
                       ("shape", "rigid-fit RMS")):
        v = s.get(key, {})
        if v.get("rms_mm") is not None:
            rows.append((label, f"{_fmt(v['rms_mm'])} mm", f"noise alone {_fmt(v.get('expected_rms_mm'))} mm"))
    c = s.get("collinearity", {})
    for side in ("left", "right"):
        if c.get(f"{side}_rows_px") is not None:
            rows.append((f"image collinearity, {side} (rows / cols)",
                         f"{_fmt(c[f'{side}_rows_px'], 4)} / {_fmt(c[f'{side}_cols_px'], 4)} px",
                         f"noise alone {_fmt(c.get(f'{side}_expected_px'), 4)} px"))
    if s.get("pixel_sigma_px") is not None:
        rows.append(("detection noise (median over pairs)", f"{_fmt(s['pixel_sigma_px'], 4)} px", ""))
    parts.append(_table(["figure", "value", "uncertainty / expected"], rows))

    order = ["histogram", "predicted_vs_observed", "error_vs_length", "per_pair", "board_3d", "projections",
             "calibration_per_view", "residual_map", "rectified"]
    titles = {"histogram": "Distance errors", "predicted_vs_observed": "Predicted against observed error",
              "error_vs_length": "Error against length", "per_pair": "Per pair", "board_3d": "One board in 3-D",
              "projections": "Lens projection against the classic projections",
              "calibration_per_view": "Calibration residuals per view", "residual_map": "Calibration residual map",
              "rectified": "Rectified example pair"}
    parts.append("<h2>Figures</h2>")
    for name in order + sorted(set(rep.figures) - set(order)):
        if name not in rep.figures:
            continue
        png, caption = rep.figures[name]
        b64 = base64.b64encode(png).decode("ascii")
        parts.append(f"<figure id='fig-{name}'><h3>{html.escape(titles.get(name, name))}</h3>"
                     f"<img class='figure' alt='{html.escape(titles.get(name, name))}' src='data:image/png;base64,{b64}'>"
                     f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    parts.append("<h2>Pairs</h2>")
    prow = []
    for n, p in zip(rep.names, rep.per_pair):
        prow.append((html.escape(Path(n).name), _fmt(p.get("n_points")), _fmt(p.get("mean_abs_mm")), _fmt(p.get("p95_abs_mm")),
                     _fmt(p.get("max_abs_mm")), _fmt(100 * p.get("coverage_95", np.nan), 1), _fmt(p.get("pixel_sigma_px"), 4),
                     _fmt(p.get("straightness_rms_mm")), _fmt(p.get("planarity_rms_mm")), _fmt(p.get("range_m_max"), 2)))
    parts.append(_table(["pair", "points", "mean |err| mm", "p95 mm", "max mm", "in 95 % %", "sigma px",
                         "straight. mm", "planar. mm", "max range m"], prow))
    if rep.pairing:
        pr = rep.pairing
        parts.append(f"<p class='muted'>Pairing rule: {html.escape(str(pr.get('rule', '')))}."
                     + (f" No partner: {html.escape(', '.join(pr.get('unmatched_left', []) + pr.get('unmatched_right', [])))}."
                        if pr.get("unmatched_left") or pr.get("unmatched_right") else "") + "</p>")
    parts.append("<h2>Pairs that could not be measured</h2>")
    if rep.failures:
        parts.append(_table(["pair", "reason"], [(html.escape(Path(f["pair"]).name), f"<span class='bad'>{html.escape(f['error'])}</span>")
                                                 for f in rep.failures]))
    else:
        parts.append("<p>None.</p>")
    parts.append("<h2>Calibration</h2>")
    cal = rep.calibration
    crow = [(html.escape(k), html.escape(_fmt(v, 4) if not isinstance(v, (dict, list)) else _io.to_json(v)[:300]))
            for k, v in cal.items() if k not in ("per_view", "rejected")]
    parts.append(_table(["item", "value"], crow) if crow else "<p>The rig file carries no calibration record.</p>")
    parts.append("<h2>How to read this report</h2><p>Every distance between two measured target centres is compared "
                 "with its true length from the target definition. Each measurement comes with a standard deviation "
                 "propagated from the detection noise (estimated from the pair itself unless given) and, where the "
                 "rig carries it, the calibration covariance (the joint one of the whole rig, cross-terms included, when "
                 "the rig file has it); the share of errors inside 1.96 standard deviations "
                 "should be close to 95 %. Straightness, planarity and rigid-fit figures are compared with what "
                 "noise alone would give: a value well above it is a real deformation or a calibration error.</p>")
    parts.append(f"<p class='muted'>Made by {html.escape(rep.meta.get('tool', ''))}; command: "
                 f"<code>{html.escape(rep.meta.get('command', ''))}</code></p>")
    parts.append("</main></body></html>")
    return "\n".join(parts)


# -- building a report ------------------------------------------------------------------------------------


def _pair_summary(m: Measurement) -> dict:
    d = m.summary["distances"]
    return {
        "n_points": m.summary["n_points"], "n_rejected": len(m.rejected),
        **{k: d.get(k) for k in ("n", "mean_abs_mm", "rms_mm", "p95_abs_mm", "max_abs_mm", "mean_abs_pct",
                                  "coverage_95", "z_rms", "predicted_rms_mm", "scale_error_ppm")},
        "pixel_sigma_px": m.summary["pixel_sigma_px"],
        "reprojection_rms_px": m.summary["reprojection_rms_px"],
        "straightness_rms_mm": m.summary["straightness"].get("rms_mm"),
        "planarity_rms_mm": m.planarity.get("rms_mm"),
        "shape_rms_mm": m.shape.get("rms_mm"),
        "range_m_min": m.summary["range_m"][0], "range_m_max": m.summary["range_m"][1],
    }


def _pool(ms: list[Measurement], key: str) -> dict:
    """RMS over pairs (weighted by points) of one of the fit figures and its noise-alone value."""
    vals, exps, ws = [], [], []
    for m in ms:
        src = m.summary["straightness"] if key == "straightness" else getattr(m, key)
        if src.get("rms_mm") is None:
            continue
        vals.append(src["rms_mm"])
        exps.append(src.get("expected_rms_mm", np.nan))
        ws.append(m.summary["n_points"])
    if not vals:
        return {}
    w = np.asarray(ws, float)
    return {"rms_mm": float(np.sqrt(np.sum(w * np.square(vals)) / w.sum())),
            "expected_rms_mm": float(np.sqrt(np.sum(w * np.square(exps)) / w.sum())),
            "worst_pair_mm": float(np.max(vals))}


def _calibration_info(rig: StereoRig, calibration) -> dict:
    info: dict = {}
    meta_cal = rig.meta.get("calibration") if isinstance(rig.meta, dict) else None
    if isinstance(meta_cal, dict):
        info.update({k: v for k, v in meta_cal.items() if not isinstance(v, (dict, list)) or k in ("per_view", "rig_std")})
    if calibration is not None:
        for k in ("rms", "sigma"):
            v = getattr(calibration, k, None)
            if isinstance(v, (int, float)):
                info[f"{k}_px"] = float(v)
        pv = getattr(calibration, "per_view", None)
        if pv:
            info["per_view"] = pv
        for side in ("left", "right"):
            sub = getattr(calibration, side, None)
            if sub is not None and isinstance(getattr(sub, "rms", None), float):
                info[f"rms_{side}_px"] = sub.rms
        std = getattr(calibration, "rig_std", None)
        if std is not None:
            std = np.asarray(std, float)
            info["rig_std"] = {"rotation_deg": np.degrees(std[:3]).tolist(), "translation_mm": (1e3 * std[3:]).tolist()}
    info["rig_has_covariance"] = rig.covariance is not None
    # the joint one (cross-terms between the cameras and the rig transform) is what triangulation uses
    info["rig_has_joint_covariance"] = rig.joint_covariance is not None
    info["cameras_have_covariance"] = rig.left.covariance is not None and rig.right.covariance is not None
    return info


def accuracy_report(
    rig: StereoRig,
    pairs: Sequence | Pairing,
    target: PlanarTarget,
    calibration=None,
    *,
    names: Sequence[str] | None = None,
    pixel_sigma: float | None = None,
    method: str = "optimal",
    progress: Callable | None = None,
    title: str | None = None,
    **measure_kw,
) -> Report:
    """Measure many pairs of a known target and gather the accuracy figures into a :class:`Report`.

    Parameters
    ----------
    rig : StereoRig
    pairs : sequence or Pairing
        Each item a :class:`Measurement` (used as it is) or a ``(left, right)`` pair of images,
        image paths or Detections (measured with :func:`stereo_fisheye.measure_pair`); or the
        :class:`stereo_fisheye.pairs.Pairing` of :func:`stereo_fisheye.pairs.pair_files` (its rule
        and unmatched files go into the report).
    target : CircleGridTarget or CheckerboardTarget
    calibration : RigCalibration or CameraCalibration, optional
        The result of :func:`stereo_fisheye.calibrate_rig`: adds the residuals per view and as a map
        over each image.  Without it, the per-view figures come from the rig file's record, if any.
    names : sequence of str, optional
        One per pair (default: the left image's path, or ``pair NNN``).
    pixel_sigma, method, **measure_kw
        Passed to :func:`stereo_fisheye.measure_pair`.
    progress : callable, optional
        Wraps the iteration over the pairs (e.g. a tqdm).
    title : str, optional

    Returns
    -------
    Report
        Pairs that cannot be measured (unreadable file, wrong size, target not in view, too few
        common centres) are listed in ``failures`` with the reason; the others are measured.

    Raises
    ------
    InputError
        Not a rig / target, ``pairs`` not a sequence, ``names`` of another length.
    """
    from .camera import provenance

    if not isinstance(rig, StereoRig):
        raise InputError(f"accuracy_report needs a StereoRig, got {type(rig).__name__}")
    if not isinstance(target, PlanarTarget):
        raise InputError(f"target must be a CircleGridTarget or CheckerboardTarget, got {type(target).__name__}")
    pairing: dict = {}
    if isinstance(pairs, Pairing):
        pairing = {"rule": pairs.rule, "unmatched_left": [p.name for p in pairs.unmatched_left],
                   "unmatched_right": [p.name for p in pairs.unmatched_right], "n_pairs": len(pairs.pairs)}
        pairs = list(pairs.pairs)
    try:
        items = list(pairs)
    except TypeError:
        raise InputError(f"pairs must be a sequence of (left, right) pairs or Measurements, got {type(pairs).__name__}") from None
    if names is not None and len(names) != len(items):
        raise InputError(f"names has {len(names)} entries for {len(items)} pairs")
    measurements: list[Measurement] = []
    got_names: list[str] = []
    failures: list[dict] = []
    example = None
    it = range(len(items))
    if progress is not None:
        it = progress(it)
    for k in it:
        item = items[k]
        if isinstance(item, Measurement):
            measurements.append(item)
            got_names.append(names[k] if names is not None else item.names[0])
            continue
        try:
            left, right = item
        except (TypeError, ValueError):
            raise InputError(f"pair {k}: expected (left, right) or a Measurement, got {type(item).__name__}") from None
        nm = names[k] if names is not None else (str(left) if isinstance(left, (str, os.PathLike)) else f"pair {k:03d}")
        try:
            li = _io.read_image(left) if isinstance(left, (str, os.PathLike)) else left
            ri = _io.read_image(right) if isinstance(right, (str, os.PathLike)) else right
            m = measure_pair(rig, li, ri, target, method=method, pixel_sigma=pixel_sigma,
                             names=(str(left) if isinstance(left, (str, os.PathLike)) else f"{nm} (left)",
                                    str(right) if isinstance(right, (str, os.PathLike)) else f"{nm} (right)"),
                             **measure_kw)
        except StereoFisheyeError as exc:
            failures.append({"pair": nm, "left": str(left) if isinstance(left, (str, os.PathLike)) else None,
                             "right": str(right) if isinstance(right, (str, os.PathLike)) else None,
                             "error": str(exc), "type": type(exc).__name__})
            continue
        measurements.append(m)
        got_names.append(nm)
        if example is None and isinstance(li, np.ndarray) and isinstance(ri, np.ndarray) and not isinstance(li, Detection):
            example = (li, ri)

    tabs = [m.distances for m in measurements]
    if tabs:
        allt = {k: np.concatenate([t[k] for t in tabs]) for k in ("measured_m", "true_m", "error_m")}
        if all("sigma_m" in t for t in tabs):
            allt["sigma_m"] = np.concatenate([t["sigma_m"] for t in tabs])
        dsum = _distance_summary(allt)
    else:
        dsum = {"n": 0}
    summary: dict = {
        "n_pairs": len(items), "n_measured": len(measurements), "n_failed": len(failures),
        "n_points": int(sum(len(m) for m in measurements)),
        "distances": dsum,
        "straightness": _pool(measurements, "straightness"),
        "planarity": _pool(measurements, "planarity"),
        "shape": _pool(measurements, "shape"),
        "pixel_sigma_px": float(np.median([m.summary["pixel_sigma_px"] for m in measurements])) if measurements else None,
    }
    coll: dict = {}
    for side in ("left", "right"):
        vals = [m.collinearity.get(side, {}) for m in measurements]
        vals = [v for v in vals if isinstance(v, dict) and "rows_px" in v]
        if vals:
            coll[f"{side}_rows_px"] = float(np.sqrt(np.mean([v["rows_px"] ** 2 for v in vals])))
            coll[f"{side}_cols_px"] = float(np.sqrt(np.mean([v["cols_px"] ** 2 for v in vals])))
            ex = [v.get("expected_px", np.nan) for v in vals]
            coll[f"{side}_expected_px"] = float(np.sqrt(np.nanmean(np.square(ex)))) if np.isfinite(ex).any() else None
    summary["collinearity"] = coll
    return Report(
        rig=rig, target=target, measurements=measurements, names=got_names, failures=failures, summary=summary,
        per_pair=[_pair_summary(m) for m in measurements], calibration=_calibration_info(rig, calibration),
        pairing=pairing, meta=provenance(), _cal=calibration, _example=example,
        title=title or "Stereo accuracy report",
    )
