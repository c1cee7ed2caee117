"""``stereo-fisheye calibrate`` and ``calibrate-rig``: calibrate a camera or a stereo rig from target views."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .common import guard, phase, progress, table


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--target", required=True, help="target file (YAML/JSON: circle_grid or checkerboard)")
    p.add_argument("-o", "--output", required=True, help="output JSON file (written atomically, never over an input)")
    p.add_argument("--model", default="kannala_brandt",
                   help="lens model: kannala_brandt (default), kannala_brandt_decentered, kannala_brandt_spline "
                        "(KB plus a smooth correction field), stereographic, equidistant, equisolid, orthographic, "
                        "perspective, pinhole_brown; or auto (the simplest of KB, KB + decentring, KB + spline "
                        "within noise of the best held-out error, by cross-validation over the views)")
    p.add_argument("--n-terms", type=int, default=5, help="polynomial terms of kannala_brandt, 1-5 (default 5)")
    p.add_argument("--spline-grid", type=int, default=None,
                   help="control values per axis of kannala_brandt_spline: 10 or 16 (default 16)")
    p.add_argument("--fix", default="", help="comma-separated parameters to hold at their seed (mu always is)")
    p.add_argument("--fov-guess", type=float, action="append", metavar="DEG",
                   help="field-of-view guess(es) for the seed (default: 100, 130, 160, 190, 220 tried)")
    p.add_argument("--loss", default="huber", choices=("huber", "cauchy", "soft_l1", "linear"),
                   help="robust loss of the staged fits (default huber)")
    p.add_argument("--outlier-k", type=float, default=5.0, help="reject points beyond k robust sigmas (default 5)")
    p.add_argument("--max-rms", type=float, default=2.0,
                   help="fail when the final rms exceeds this many pixels (default 2; 0 = no limit)")
    p.add_argument("--decentering", default="auto", choices=("off", "on", "auto"),
                   help="decentring terms p1, p2: auto (default: kept only when cross-validation over the views "
                        "says they help), on, or off")
    p.add_argument("--no-redetect", action="store_true",
                   help="do not detect again with the calibrated camera (bias-corrected centres)")
    p.add_argument("--residual-plot", metavar="PNG",
                   help="write the residual field (binned mean residual vectors over the image) as a PNG figure; "
                   "for a rig, PNG-left and PNG-right")
    p.add_argument("--board-warp", action="store_true",
                   help="also fit the board's deflection z = c_x (1 - u^2) + c_y (1 - v^2) (mm, shared by all "
                        "views; u, v the board coordinates in [-1, 1]); printed and saved in the metadata, the "
                        "target is unchanged (needs at least 4 views)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibrate one fisheye camera from images of a planar target",
        description="Calibrate one camera (Zhao 2019 §4.2-4.4): automatic seed from the image size and field-of-view "
        "guesses, sparse Levenberg-Marquardt over intrinsics and board poses, outlier rejection, detection again "
        "with the calibrated camera.  Prints the rms, the worst views and every parameter with its standard "
        "deviation; writes the camera (with covariance and provenance) as JSON.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of images of the target")
    src.add_argument("--detections", help="detections JSON (from `stereo-fisheye detect --json`), instead of images")
    _common(p)
    p.add_argument("--compare-models", action="store_true",
                   help="also fit the five classic projections and pinhole + Brown to the same views and "
                        "print their rms: which projection the lens resembles, and why the classic model fails")
    p.add_argument("--split-halves", action="store_true",
                   help="also calibrate the even and the odd views apart and report how far the two cameras "
                        "project apart (cross-validation, px)")
    p.set_defaults(func=run_calibrate)

    r = sub.add_parser(
        "calibrate-rig",
        help="calibrate a stereo rig (both cameras and X_right = R X_left + t) from image pairs",
        description="Calibrate a stereo pair: each camera alone, then one joint adjustment over both cameras' "
        "intrinsics, the rig transform and every board pose (left frame).  Left and right images are paired by "
        "file name (see stereo_fisheye.pairs).  Writes the rig (both cameras, R, t, covariances, provenance).",
    )
    r.add_argument("--left", required=True, help="folder of left images")
    r.add_argument("--right", required=True, help="folder of right images")
    _common(r)
    r.set_defaults(func=run_calibrate_rig)


def _fix(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _options(args) -> dict:
    return {
        "model": args.model, "n_terms": args.n_terms, "fix": _fix(args.fix), "fov_guess": args.fov_guess,
        "loss": args.loss, "outlier_k": args.outlier_k, "max_rms": args.max_rms if args.max_rms > 0 else None,
        "redetect": not args.no_redetect,
        "decentering": {"off": False, "on": True, "auto": "auto"}[args.decentering],
        "board_warp": bool(args.board_warp),
        "spline_grid": args.spline_grid,
    }


def _deflection_line(d: dict | None) -> str:
    """One line on the fitted board deflection (mm) with its stated std, "" when not fitted."""
    if not d:
        return ""
    c = d["c_mm"]
    s = d.get("std_mm")
    pm = [f" +- {x:.3f}" for x in s] if s else ["", ""]
    return (f"board deflection: c_x {c[0]:.3f}{pm[0]} mm, c_y {c[1]:.3f}{pm[1]} mm (z = c_x (1 - u^2) + "
            f"c_y (1 - v^2), u, v in [-1, 1] over the board, z into it: the centre lies {c[0] + c[1]:+.3f} mm "
            f"along z from the corners)")


def _bar(total: int, desc: str, then: str | None = None):
    return lambda it: progress(it, total=total, desc=desc, then=then)


def _param_rows(cal) -> list[list[str]]:
    rows = []
    ratio = (cal.info.get("uncertainty") or {}).get("std_ratio", {})
    lens = cal.camera.lens
    n_coef = getattr(lens, "n_coef", 0)  # the spline's control values: one summary row, not hundreds
    shown = len(cal.param_names) - 2 * n_coef
    for n, v, s in list(zip(cal.param_names, cal.camera.params, cal.param_std))[:shown]:
        fixed = "fixed (gauge)" if n == "mu" else ("fixed" if s == 0 else "")
        rows.append([n, f"{v:.8g}", fixed or f"{s:.3g}", f"{ratio[n]:.2f}" if n in ratio and not fixed else ""])
    if n_coef:
        mu = cal.camera.param("mu")
        c, sd = cal.camera.params[shown:] * mu, cal.param_std[shown:] * mu
        rows.append([f"{2 * n_coef} control values (px)", f"max |{np.abs(c).max():.3g}|", f"median {np.median(sd):.3g}",
                     ""])
    return rows


def _uncertainty_line(u: dict | None, what: str = "views") -> str:
    """One line on how the stated covariance relates to the formal one."""
    if not u:
        return ""
    if u.get("note"):
        return f"uncertainty: formal covariance only ({u['note']})"
    r = list(u.get("std_ratio", {}).values())
    span = f"{min(r):.2f}-{max(r):.2f}" if r else "-"
    return (f"uncertainty: stated std = formal std x {span}, variance up to {u['max_variance_ratio']:.3g}x the formal "
            f"(the {u['n_views']} {what} scatter more than independent pixel noise predicts; view-clustered estimate, "
            f"shrinkage {u['shrinkage']:.2f}, never below the formal one)")


def _print_camera(cal, title: str = "") -> None:
    if title:
        print(f"== {title}")
    worst = sorted(cal.per_view, key=lambda v: -v["rms"])[:5]
    fx, fy = cal.camera.focal_pixels()
    print(f"model {cal.camera.model}: rms {cal.rms:.4f} px over {sum(v['n'] for v in cal.per_view)} points in "
          f"{cal.n_views} views, noise sigma {cal.sigma:.4f} px, focal {fx:.2f} x {fy:.2f} px/rad, "
          f"observed up to {cal.info.get('theta_max_observed_deg', float('nan')):.1f} deg")
    print(table([[v["view"], v["n"], f"{v['rms']:.4f}", f"{v['max']:.4f}"] for v in worst],
                ["worst views", "points", "rms px", "max px"]))
    print(table(_param_rows(cal), ["parameter", "value", "std", "std/formal"]))
    ch = cal.info.get("model_choice")
    if ch:
        held = {k: v for k, v in ch.items() if isinstance(v, float)}
        if held:
            print(f"model choice: {ch['chosen']} (held-out rms, 5-fold over views: "
                  + ", ".join(f"{k} {v:.4f} px" for k, v in held.items()) + ")")
            for m, h in (ch.get("split_halves") or {}).items():
                print(f"  {m}: " + (f"its fits to the even and the odd views differ by {h['rms_px']:.3f} px rms, "
                                    f"{h['frac_within_95']:.0%} of the field within their stated 95 % bound"
                                    if "rms_px" in h else h.get("why", "")) + " -> "
                      + ("determined by the data, taken" if h["agree"] else "not determined by the data, not taken"))
        elif ch.get("in_sample"):
            print(f"model choice: {ch['chosen']} (in-sample rms: "
                  + ", ".join(f"{k} {v:.4f} px" for k, v in ch["in_sample"].items())
                  + "; decentring gains less than 0.5 % on the fitted points: cross-validation not run)")
    line = _uncertainty_line(cal.info.get("uncertainty"), "pairs" if title else "views")
    if line:
        print(line)
    field = _field(cal)
    if field is not None:
        print(field.line(cal.camera.model, auto_tried="kannala_brandt_spline" in (ch or {})))  # --model auto ran
    _print_rejected(cal.rejected)


def _field(cal):
    from .. import InputError

    try:
        return cal.residual_field()
    except InputError:
        return None


def _side_name(path: str, side: str) -> Path:
    p = Path(path)
    return p.with_name(f"{p.stem}-{side}{p.suffix or '.png'}")


def _print_rejected(rejected) -> None:
    if not rejected:
        return
    print(f"rejected ({len(rejected)}):")
    for r in rejected:
        side = f"{r['side']} " if r.get("side") else ""
        what = "whole view" if r.get("ids") is None else f"ids {r['ids']}"
        view = f"{r['view']} / {r['right']}" if r.get("right") and r.get("side") == "pair" else r["view"]
        print(f"  {side}{view}: {what}: {r['reason']}")


def _report_folder(folder) -> None:
    """Files of an image folder that are not images: named on stderr (they are skipped)."""
    from .. import list_images

    images = {p.name for p in list_images(folder)}
    for f in sorted(Path(folder).iterdir()):
        if f.is_file() and f.name not in images and not f.name.startswith("."):
            print(f"{f.name}: skipped, not an image file", file=sys.stderr)


_INPUT_WORDS = ("skipped", "duplicate of", "no target detected")


def _report_skipped(rejected, n_files: int, side: str = "") -> None:
    """Per-file messages (stderr) for the files left out before calibration, and what is used."""
    bad = [r for r in rejected if r.get("ids") is None and any(w in r["reason"] for w in _INPUT_WORDS)]
    for r in bad:
        print(f"{side}{r['view']}: {r['reason']}", file=sys.stderr)
    if bad:
        print(f"{side}continuing with {n_files - len(bad)} of {n_files} image files", file=sys.stderr)


def _load_detections(path: Path):
    from .. import Detection, FileFormatError, read_json

    d = read_json(path, "detections file")
    if not isinstance(d, dict) or d.get("format") != "stereo-fisheye/detections" or not isinstance(d.get("images"), list):
        raise FileFormatError(f"{path}: not a detections file (stereo-fisheye detect --json)")
    views, names = [], []
    for k, item in enumerate(d["images"]):
        try:
            det = item.get("detection")
            views.append(None if det is None else Detection.from_dict(det))
            names.append(Path(str(item.get("image", f"view {k}"))).name)
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise FileFormatError(f"{path}: image entry {k} is malformed ({exc})") from exc
    return views, names


def run_calibrate(args: argparse.Namespace) -> int:
    from .. import (
        InputError,
        calibrate_camera,
        fit_projections,
        list_images,
        load_target,
        save_camera,
        write_bytes,
        split_halves,
    )

    target = load_target(args.target, check_plausible=not args.allow_implausible)
    if args.images:
        views = list_images(args.images)
        if not views:
            raise InputError(f"{args.images}: no images (png, jpg, tif, bmp, ...)")
        names = [p.name for p in views]
        inputs = [*views, Path(args.target)]
        _report_folder(args.images)
    else:
        views, names = _load_detections(Path(args.detections))
        inputs = [Path(args.detections), Path(args.target)]
    g = guard(args, inputs)
    out = g.add(args.output, "-o")
    if args.residual_plot:
        g.add(args.residual_plot, "--residual-plot")
    opts = _options(args)
    cal = calibrate_camera(views, target, names=names, skip_bad_input=True,
                           progress=_bar(len(views), "detect", "fitting the camera (seed, Levenberg-Marquardt, outliers)"),
                           **opts)
    _report_skipped(cal.rejected, len(views))
    _print_camera(cal)
    line = _deflection_line(cal.info.get("board_deflection"))
    if line:
        print(line)
    extra = {}
    if args.split_halves:
        phase("calibrating the even and the odd views apart")
        sh = split_halves(views, target, names=names, **opts)
        d = sh["difference"]
        print(f"split halves (even / odd views, {sh['a'].n_views} + {sh['b'].n_views}): the two cameras project "
              f"{d['rms']:.4f} px apart (rms; max {d['max']:.4f}, 95 % {d['p95']:.4f}) over rays up to "
              f"{d['theta_max_deg']:.1f} deg")
        if d.get("mean_chi2") is not None:
            verdict = {True: "agree within", False: "do NOT agree within", None: "-"}[d.get("within_uncertainty")]
            print(f"  stated covariances: expected median {d['expected_median_px']:.4f} px, mean chi2 "
                  f"{d['mean_chi2']:.3g} (2 if consistent), {100 * d['frac_within_95']:.0f} % within 95 %: the halves "
                  f"{verdict} their stated uncertainty (inflation {d['inflation']['a']:.3g} / "
                  f"{d['inflation']['b']:.3g})")
            print(f"  formal covariances: expected median {d['expected_median_px_formal']:.4f} px, mean chi2 "
                  f"{d['mean_chi2_formal']:.3g}, {100 * d['frac_within_95_formal']:.0f} % within 95 %")
        extra = {"split_halves": {k: v for k, v in d.items()}}
        cal.camera.meta["calibration"].update(extra)
    if args.compare_models:
        phase("fitting the classic projections")
        fits = fit_projections(cal.detections, target, names=cal.names, fov_guess=args.fov_guess, loss=args.loss,
                               outlier_k=args.outlier_k)
        print(table([[f["model"], f"{f['rms']:.4f}" if np.isfinite(f["rms"]) else "-",
                      f.get("n_points", "-"), f.get("n_rejected", "-"), f.get("error", "")[:60]] for f in fits],
                    ["model", "rms px", "points", "rejected", "note"]))
        cal.camera.meta["calibration"]["model_comparison"] = [
            {k: v for k, v in f.items() if k != "camera"} for f in fits]
    with g:
        save_camera(cal.camera, out)
        field = _field(cal) if args.residual_plot else None
        if field is not None:
            write_bytes(args.residual_plot, field.png(f"{Path(args.images or args.detections).name}: residual field"))
    print(f"wrote {out}" + (f" and {args.residual_plot}" if args.residual_plot else ""))
    return 0


def run_calibrate_rig(args: argparse.Namespace) -> int:
    from .. import calibrate_rig, load_target, pair_files, rotation_vector, save_rig, write_bytes

    target = load_target(args.target, check_plausible=not args.allow_implausible)
    pairing = pair_files(args.left, args.right)
    if pairing.unmatched_left or pairing.unmatched_right:
        print(f"pairing: {pairing.describe()}", file=sys.stderr)
    left = [p for p, _ in pairing.pairs]
    right = [q for _, q in pairing.pairs]
    g = guard(args, [*left, *right, Path(args.target)])
    out = g.add(args.output, "-o")
    plots = {s: g.add(_side_name(args.residual_plot, s), "--residual-plot") for s in ("left", "right")} \
        if args.residual_plot else {}
    rc = calibrate_rig(left, right, target, names=[p.name for p in left],
                       progress=_bar(len(left), "detect pairs", "fitting each camera, then both cameras and the rig "
                                     "jointly (and detecting again with the calibrated lenses)"),
                       skip_bad_input=True,
                       **_options(args))
    _print_camera(rc.left, "left camera")
    _print_camera(rc.right, "right camera")
    std = rc.rig_std
    ang = np.degrees(rotation_vector(rc.rig.R))
    u = rc.info.get("uncertainty") or {}
    ratio = [u.get("std_ratio", {}).get(k) for k in ("rx", "ry", "rz", "tx", "ty", "tz")]
    rat = [", ".join("-" if x is None else f"{x:.2f}" for x in part) for part in (ratio[:3], ratio[3:])]
    print("== rig: X_right = R X_left + t")
    print(table([
        ["rotation vector (deg)", ", ".join(f"{a:.4f}" for a in ang), ", ".join(f"{s:.2g}" for s in np.degrees(std[:3])),
         rat[0]],
        ["t (mm)", ", ".join(f"{x * 1000:.3f}" for x in rc.rig.t), ", ".join(f"{s * 1000:.2g}" for s in std[3:]), rat[1]],
        ["baseline (mm)", f"{rc.rig.baseline * 1000:.3f}", "", ""],
    ], ["", "value", "std", "std/formal"]))
    line = _uncertainty_line(u, "pairs")
    if line:
        print(line.replace("uncertainty:", "rig uncertainty:", 1))
    print(f"rms {rc.rms:.4f} px over both cameras, {len(rc.per_view)} pairs ({pairing.describe()})")
    line = _deflection_line(rc.info.get("board_deflection"))
    if line:
        print(line)
    _print_rejected([r for r in rc.rejected if r.get("side") == "pair"])
    with g:
        save_rig(rc.rig, out)
        for side, path in plots.items():
            field = _field(getattr(rc, side))
            if field is not None:
                write_bytes(path, field.png(f"{side} camera: residual field"))
    print(f"wrote {out}" + "".join(f" and {p}" for p in plots.values()))
    return 0
