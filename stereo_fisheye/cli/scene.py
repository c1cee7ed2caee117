"""``stereo-fisheye measure-points`` and ``stereo-fisheye depth``: measuring the scene with a rig."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import pair_arguments


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "measure-points",
        help="3-D points with uncertainty of pixels of the left image (matched along epipolar curves)",
        description="Measure points of the scene: each left pixel of --points (CSV name,u,v) is searched for "
        "along its epipolar curve in the right image (lat-lon rectified pair, sub-pixel NCC) unless "
        "--right-points gives its match, and triangulated with the match's noise and the rig's calibration "
        "covariance.  Weak or repeated matches are reported as no_match / ambiguous, never as points.  "
        "Writes OUT.csv (name, u, v, u_right, v_right, X, Y, Z, sigma_X, sigma_Y, sigma_Z, range, "
        "sigma_range, score, status; metres, left camera frame) or OUT.json (with the distances between "
        "the points and their sigma), and --ply.",
    )
    pair_arguments(p, "rig file")
    p.add_argument("--points", required=True, help="CSV of left pixels: name,u,v (a header line is allowed)")
    p.add_argument("--right-points", help="CSV of the matching right pixels: name,u,v (same names)")
    p.add_argument("-o", "--out", required=True, help="output .csv or .json")
    p.add_argument("--ply", help="also write the measured points as a PLY point cloud")
    p.add_argument("--min-range", type=float, default=0.2, help="metres: the nearest point searched for (0.2)")
    p.add_argument("--window", type=int, default=11, help="odd NCC window side in pixels (11)")
    p.add_argument("--min-score", type=float, default=0.8, help="NCC a match needs (0.8)")
    p.set_defaults(func=run_measure_points)

    d = sub.add_parser(
        "depth",
        help="dense depth of a pair (lat-lon rectified over the calibrated field, or perspective)",
        description="Dense depth: rectify (lat-lon over the calibrated field, or perspective), SGBM, sub-pixel "
        "refinement, the exact geometry of the rectified view.  Writes into OUTDIR range.npy (or .tiff: "
        "float32 metres from the left camera, NaN invalid, on the rectified left view), range_std, "
        "depth.png (coloured, with a scale bar), depth.ply (coloured points, left camera frame) and "
        "depth.json (summary, rectified camera and rotations).",
    )
    pair_arguments(d, "rig file")
    d.add_argument("-o", "--out", required=True, help="output folder (created)")
    d.add_argument("--kind", choices=["latlon", "perspective"], default="latlon",
                   help="latlon: the whole calibrated field (default); perspective: pinhole views, for comparison")
    d.add_argument("--min-range", type=float, default=0.3, help="metres: the nearest depth searched for (0.3)")
    d.add_argument("--format", choices=["npy", "tiff"], default="npy", help="of the range maps (npy)")
    d.set_defaults(func=run_depth)


def read_points_csv(path) -> tuple[list[str], list[list[float]]]:
    """``(names, [[u, v], ...])`` of a CSV ``name,u,v`` (a first line that is not numbers is a header)."""
    import csv
    import io

    from .. import FileFormatError

    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise FileFormatError(f"{path}: not a text CSV file (name,u,v)") from None
    names, uv = [], []
    for k, row in enumerate(csv.reader(io.StringIO(text)), 1):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 3:
            raise FileFormatError(f"{path}: line {k} has {len(row)} fields; expected name,u,v")
        try:
            u, v = float(row[1]), float(row[2])
        except ValueError:
            if not names and k == 1:
                continue  # a header
            raise FileFormatError(f"{path}: line {k}: u and v must be numbers (pixels), got {row[1]!r}, {row[2]!r}") \
                from None
        names.append(row[0].strip())
        uv.append([u, v])
    if not names:
        raise FileFormatError(f"{path}: no points (expected lines name,u,v)")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise FileFormatError(f"{path}: repeated point names: {', '.join(dup[:5])}")
    return names, uv


def run_measure_points(args: argparse.Namespace) -> int:
    from .. import InputError, check_image, load_rig, measure_points, read_image
    from .common import guard

    out = Path(args.out)
    if out.suffix.lower() not in (".csv", ".json"):
        raise InputError(f"{out}: -o must end in .csv or .json")
    inputs = [args.rig, args.left, args.right, args.points] + ([args.right_points] if args.right_points else [])
    g = guard(args, inputs)
    g.add(out, "-o")
    if args.ply:
        g.add(args.ply, "--ply")
    names, uv = read_points_csv(args.points)
    right = None
    if args.right_points:
        rnames, ruv = read_points_csv(args.right_points)
        by = dict(zip(rnames, ruv))
        missing = [n for n in names if n not in by]
        if missing:
            raise InputError(f"{args.right_points}: no right pixel for {', '.join(missing[:5])}")
        right = [by[n] for n in names]
    rig = load_rig(args.rig, check_plausible=not args.allow_implausible)
    left = read_image(args.left)
    rimg = read_image(args.right)
    check_image(left, rig.left.image_size, f"left image {args.left}")
    check_image(rimg, rig.right.image_size, f"right image {args.right}")
    m = measure_points(rig, left, rimg, uv, right, names=names, min_range=args.min_range, window=args.window,
                       min_score=args.min_score)
    with g:
        if out.suffix.lower() == ".csv":
            m.save_csv(out)
        else:
            m.save_json(out)
        if args.ply:
            m.save_ply(args.ply)
    counts = ", ".join(f"{k} {v}" for k, v in m.status_counts().items())
    print(f"{len(m)} points: {counts} -> {out}" + (f", {args.ply}" if args.ply else ""))
    return 0


def run_depth(args: argparse.Namespace) -> int:
    from .. import check_image, dense_depth, load_rig, read_image
    from .common import guard, phase, progress

    out = Path(args.out)
    g = guard(args, [args.rig, args.left, args.right])
    g.add_folder(out, "-o")
    for name in (f"range.{args.format}", f"range_std.{args.format}", "depth.png", "depth.ply", "depth.json"):
        g.add(out / name)
    steps = ["reading", "matching", "writing"]
    it = iter(progress(steps, total=len(steps), desc="depth"))
    next(it)
    rig = load_rig(args.rig, check_plausible=not args.allow_implausible)
    left = read_image(args.left)
    right = read_image(args.right)
    check_image(left, rig.left.image_size, f"left image {args.left}")
    check_image(right, rig.right.image_size, f"right image {args.right}")
    next(it)
    phase(f"rectifying ({args.kind}) and matching")
    depth = dense_depth(rig, left, right, args.kind, min_range=args.min_range)
    next(it)
    with g:
        depth.save(out, range_format=args.format)
    for _ in it:
        pass
    s = depth.summary()
    cov = s["fisheye_coverage"]
    print(f"depth ({depth.kind}, {s['size'][0]}x{s['size'][1]}): {s['valid_fraction']:.1%} of the view valid, "
          f"{cov['of_field']:.1%} of the lens field; median range {s['range_m']['median']:.3f} m -> {out}")
    return 0
