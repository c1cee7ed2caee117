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
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ...detect.detection import Detection
from ...errors import InputError, StereoFisheyeError
from ...imaging.read import read_image
from ...io.files import to_json, write_json, write_text
from ...io.guard import guard_write
from ...io.pairs import Pairing
from ...rig import StereoRig
from ...targets import PlanarTarget
from ..checks import _distance_summary
from ..pair import Measurement, measure_pair
from .figures import (
    _example_size,
    _fig_board_3d,
    _fig_calibration_per_view,
    _fig_error_vs_length,
    _fig_histogram,
    _fig_per_pair,
    _fig_predicted_vs_observed,
    _fig_projections,
    _fig_rectified,
    _fig_residual_map,
)
from .html import _fmt, _table, page

REPORT_FORMAT = "stereo-fisheye/accuracy-report"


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
    flagged : list of dict
        Pairs measured but left out of the summary and the figures: ``pair``, ``reasons`` (they do
        not fit the rig, or the stated uncertainty is not backed for them), ``mean_abs_mm``.
    calibration_flagged : list of dict
        Pairs the calibration itself flagged (``view``, ``reason``), when the rig file records them.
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
    flagged: list = field(default_factory=list)
    calibration_flagged: list = field(default_factory=list)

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
                from ...rectify.rig import rectify_rig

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
            "flagged": self.flagged,
            "calibration_flagged": self.calibration_flagged,
            "calibration": self.calibration,
            "figures": sorted(self.figures),
        }

    def save_json(self, path: str | os.PathLike) -> Path:
        """The numbers (no images) as JSON, atomically; never over an image of the report."""
        return write_json(guard_write(path, self._inputs()), self.to_dict())

    def _inputs(self) -> list:
        paths = [n for m in self.measurements for n in m.names] + [f.get(k) for f in self.failures
                                                                   for k in ("left", "right")]
        return [p for p in paths + [f.get("pair") for f in self.flagged] if p]

    def html(self, rectified: bool = True) -> str:
        """The report as one self-contained HTML document."""
        self.build_figures(rectified)
        return _render_html(self)

    def save_html(self, path: str | os.PathLike, rectified: bool = True) -> Path:
        """Write the self-contained HTML report (figures embedded as PNG), atomically; never over an image
        of the report."""
        return write_text(guard_write(path, self._inputs()), self.html(rectified))


def _render_html(rep: Report) -> str:
    s = rep.summary
    d = s.get("distances", {})
    parts = [f"<h1>{html.escape(rep.title)}</h1>"]
    parts.append(f"<p class='muted'>{html.escape(rep.meta.get('tool', ''))} &middot; {html.escape(rep.meta.get('created', ''))}"
                 f" &middot; target: {html.escape(rep.target.describe())} &middot; rig baseline {1e3 * rep.rig.baseline:.2f} mm,"
                 f" {html.escape(rep.rig.left.model)} / {html.escape(rep.rig.right.model)},"
                 f" {rep.rig.left.image_size[0]}x{rep.rig.left.image_size[1]} px</p>")
    if d.get("n"):
        cov = d.get("coverage_95", np.nan)
        verdict = "honest" if 0.90 <= cov <= 0.98 else ("too optimistic" if cov < 0.90 else "conservative")
        parts.append(
            f"<p class='lead'>Over <b>{len(rep.measurements)}</b> measured pairs ({len(rep.failures)} could not be "
            f"measured, {len(rep.flagged)} left out because they do not fit the rig or lie beyond what the uncertainty "
            f"covers) and <b>{d['n']}</b> distances between target centres, the mean absolute distance error is "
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
    parts.append("<h2>Pairs left out of the summary</h2>")
    if rep.flagged:
        parts.append(_table(["pair", "mean |err| mm", "why"], [
            (html.escape(Path(f["pair"]).name), _fmt(f.get("mean_abs_mm")),
             f"<span class='bad'>{html.escape('; '.join(f['reasons']))}</span>") for f in rep.flagged]))
    else:
        parts.append("<p>None: every measured pair fits the rig and is seen at angles the uncertainty covers.</p>")
    if rep.calibration_flagged:
        parts.append("<h3>Pairs the calibration flagged</h3>")
        parts.append(_table(["pair", "reason"], [(html.escape(f["view"]), html.escape(f["reason"]))
                                                 for f in rep.calibration_flagged]))
    parts.append("<h2>Pairs that could not be measured</h2>")
    if rep.failures:
        parts.append(_table(["pair", "reason"], [(html.escape(Path(f["pair"]).name), f"<span class='bad'>{html.escape(f['error'])}</span>")
                                                 for f in rep.failures]))
    else:
        parts.append("<p>None.</p>")
    parts.append("<h2>Calibration</h2>")
    cal = rep.calibration
    crow = [(html.escape(k), html.escape(_fmt(v, 4) if not isinstance(v, (dict, list)) else to_json(v)[:300]))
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
    return page(rep.title, parts)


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
    from ...camera import provenance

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
            li = read_image(left) if isinstance(left, (str, os.PathLike)) else left
            ri = read_image(right) if isinstance(right, (str, os.PathLike)) else right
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

    # a pair that does not fit the rig, or whose uncertainty is not backed, is listed, not pooled
    flagged = []
    kept = [k for k, m in enumerate(measurements) if (m.summary.get("pair_check") or {}).get("uncertainty_holds", True)]
    for k, m in enumerate(measurements):
        if k not in kept:
            flagged.append({"pair": got_names[k], "reasons": m.warnings,
                            "mean_abs_mm": m.summary["distances"].get("mean_abs_mm"),
                            "pixel_sigma_px": m.summary.get("pixel_sigma_px")})
    measurements = [measurements[k] for k in kept]
    got_names = [got_names[k] for k in kept]
    tabs = [m.distances for m in measurements]
    if tabs:
        allt = {k: np.concatenate([t[k] for t in tabs]) for k in ("measured_m", "true_m", "error_m")}
        if all("sigma_m" in t for t in tabs):
            allt["sigma_m"] = np.concatenate([t["sigma_m"] for t in tabs])
        dsum = _distance_summary(allt)
    else:
        dsum = {"n": 0}
    summary: dict = {
        "n_pairs": len(items), "n_measured": len(measurements), "n_failed": len(failures), "n_flagged": len(flagged),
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
        title=title or "Stereo accuracy report", flagged=flagged, calibration_flagged=_calibration_flagged(rig),
    )


def _calibration_flagged(rig: StereoRig) -> list[dict]:
    """The pairs the rig's calibration left out as a pair (not exposed together, mislabelled), from its file."""
    cal = rig.meta.get("calibration") if isinstance(rig.meta, dict) else None
    rej = cal.get("rejected") if isinstance(cal, dict) else None
    if not isinstance(rej, list):
        return []
    return [{"view": str(r.get("view")), "reason": str(r.get("reason"))} for r in rej
            if isinstance(r, dict) and r.get("side") == "pair"]
