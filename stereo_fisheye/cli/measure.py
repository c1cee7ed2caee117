"""``stereo-fisheye measure`` and ``stereo-fisheye report``: the product's main job."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "measure",
        help="measure a known target in one stereo pair: 3-D centres, distance errors with uncertainties",
        description="Detect the target in both images, triangulate every centre seen in both (optimal "
        "method, with covariance), and compare with the target's geometry: distances between all centre "
        "pairs, straightness of rows and columns, planarity, rigid-fit error, the paper's image-space "
        "collinearity -- each with its uncertainty.  Prints a summary table.",
    )
    p.add_argument("--rig", required=True, help="rig file (stereo-fisheye calibrate-rig)")
    p.add_argument("--target", required=True, help="target file (YAML/JSON)")
    p.add_argument("left", help="left image")
    p.add_argument("right", help="right image")
    p.add_argument("--ply", help="write the measured centres as a PLY point cloud coloured by error")
    p.add_argument("--json", help="write the full measurement as JSON")
    _common(p)
    p.set_defaults(func=run_measure)

    r = sub.add_parser(
        "report",
        help="accuracy report over many stereo pairs (self-contained HTML + JSON)",
        description="Measure every pair of DIR/left and DIR/right (paired by equal names, by names that differ "
        "only in a left/right word, or by natural sort order), carry on past pairs that cannot be measured, "
        "and write one self-contained HTML report (figures embedded) and its numbers as JSON.",
    )
    r.add_argument("--rig", required=True, help="rig file")
    r.add_argument("--target", required=True, help="target file (YAML/JSON)")
    r.add_argument("--pairs", required=True, help="folder holding left/ and right/")
    r.add_argument("-o", "--out", required=True, help="HTML report to write")
    r.add_argument("--json", help="also write the numbers as JSON (default: OUT with .json)")
    r.add_argument("--title", help="report title")
    r.add_argument("--no-rectified", action="store_true", help="leave out the rectified example pair")
    _common(r)
    r.set_defaults(func=run_report)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--method", choices=["optimal", "midpoint"], default="optimal", help="triangulation method")
    p.add_argument("--pixel-sigma", type=float, metavar="PX",
                   help="detection noise in px per axis (default: estimated from each pair)")
    p.add_argument("--no-collinearity", action="store_true", help="skip the image-space collinearity check")


def _inputs(args):
    from .. import load_rig, load_target

    rig = load_rig(args.rig, check_plausible=not args.allow_implausible)
    target = load_target(args.target, check_plausible=not args.allow_implausible)
    return rig, target


def _sigma(args):
    from .. import InputError

    s = args.pixel_sigma
    if s is not None and not (s > 0 and s < 1e3):
        raise InputError(f"--pixel-sigma must be a positive number of pixels, got {s}")
    return s


def run_measure(args) -> int:
    from .. import measure_pair
    from .common import guard, table

    sigma = _sigma(args)
    g = guard(args, [args.rig, args.target, args.left, args.right])
    if args.ply:
        g.add(args.ply, "--ply")
    if args.json:
        g.add(args.json, "--json")
    rig, target = _inputs(args)
    m = measure_pair(rig, args.left, args.right, target, method=args.method, pixel_sigma=sigma,
                     collinearity=not args.no_collinearity)
    print(f"{args.left} / {args.right}: {len(m)} centres measured "
          f"(left {m.summary['n_left']}, right {m.summary['n_right']} detected)")
    print(table(m.summary_rows(), ["figure", "value", "uncertainty / expected"]))
    if m.rejected:
        print("rejected: " + ", ".join(f"{r['id']} ({r['reason']})" for r in m.rejected))
    for w in m.warnings:
        print(f"stereo-fisheye measure: warning: {args.left} / {args.right}: {w}", file=sys.stderr)
    with g:
        if args.ply:
            m.save_ply(args.ply)
        if args.json:
            m.save_json(args.json)
    for o in (args.ply, args.json):
        if o:
            print(f"wrote {o}")
    return 0


def run_report(args) -> int:
    from .. import FileFormatError, accuracy_report, pair_files
    from .common import guard, phase, progress

    sigma = _sigma(args)
    d = Path(args.pairs)
    if not (d / "left").is_dir() or not (d / "right").is_dir():
        raise FileFormatError(f"{d}: expected sub-folders left/ and right/ with the images")
    json_out = args.json or str(Path(args.out).with_suffix(".json"))
    if Path(json_out).resolve() == Path(args.out).resolve():
        json_out = str(Path(args.out)) + ".json"
    pairing = pair_files(d / "left", d / "right")
    images = [p for pair in pairing.pairs for p in pair] + list(pairing.unmatched_left) + list(pairing.unmatched_right)
    g = guard(args, [args.rig, args.target, *images])
    g.add(args.out, "report")
    g.add(json_out, "--json")
    rig, target = _inputs(args)
    print(pairing.describe())
    rep = accuracy_report(rig, pairing, target, method=args.method, pixel_sigma=sigma,
                          collinearity=not args.no_collinearity, title=args.title,
                          progress=lambda it: progress(it, total=len(pairing.pairs), desc="measuring"))
    for f in rep.failures:
        print(f"skipped {f['pair']}: {f['error']}", file=sys.stderr)
    for f in rep.flagged:
        print(f"left out {f['pair']}: {'; '.join(f['reasons'])}", file=sys.stderr)
    for f in rep.calibration_flagged:
        print(f"flagged by the calibration: {f['view']}: {f['reason']}", file=sys.stderr)
    s = rep.summary
    dd = s["distances"]
    if dd.get("n"):
        print(f"{s['n_measured']} of {s['n_pairs']} pairs measured and kept ({s.get('n_flagged', 0)} left out as not "
              f"fitting the rig, {s['n_failed']} could not be measured), {dd['n']} distances: mean |error| "
              f"{dd['mean_abs_mm']:.3f} mm, 95th pct {dd['p95_abs_mm']:.3f} mm, max {dd['max_abs_mm']:.3f} mm; "
              f"{100 * dd.get('coverage_95', float('nan')):.1f} % inside the reported 95 % interval")
    else:
        print(f"none of the {s['n_pairs']} pairs could be measured")
    phase("drawing the report's figures")
    with g:
        rep.save_html(args.out, rectified=not args.no_rectified)
        rep.save_json(json_out)
    print(f"wrote {args.out} and {json_out}")
    return 0 if s["n_measured"] else 1
