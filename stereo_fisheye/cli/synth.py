"""``stereo-fisheye synth``: render a synthetic stereo (or mono) data set with its ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import progress

MAX_PAIRS = 10000  # views or pairs one synth call renders
MAX_PIXELS = 64_000_000  # pixels per rendered image


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="render synthetic fisheye views of a target with ground truth",
        description="Render a circle-grid (or checkerboard) target through known fisheye cameras: writes "
        "left/ and right/ PNGs (or images/ with --mono), truth.json (cameras, rig, board poses, true "
        "projections of every feature centre, 3-D centres) and rig.json / camera.json.",
    )
    p.add_argument("--out", required=True, help="output folder (created; files of an earlier data set are replaced only with --overwrite)")
    p.add_argument("--lens", default="equisolid",
                   choices=["perspective", "stereographic", "equidistant", "equisolid", "orthographic"],
                   help="the classic projection of the rendered lens (default equisolid)")
    p.add_argument("--fov", type=float, default=185.0, help="full field of view in degrees (default 185)")
    p.add_argument("--size", default="1280x960", help="image size WxH (default 1280x960)")
    p.add_argument("--baseline", type=float, default=0.12, help="stereo baseline in metres (default 0.12)")
    p.add_argument("--pairs", type=int, default=10, help="number of pairs / views (default 10)")
    p.add_argument("--mono", action="store_true", help="one camera only (images/)")
    p.add_argument("--target", help="target file (default: 9x7 circles, 40 mm pitch)")
    p.add_argument("--distance", default="0.3,0.8", help="board distance range in metres (default 0.3,0.8)")
    p.add_argument("--noise", type=float, default=2.0, help="noise sigma in grey levels (default 2)")
    p.add_argument("--blur", type=float, default=0.7, help="optical blur sigma in pixels (default 0.7)")
    p.add_argument("--decentering", type=float, default=0.0,
                   help="size of an extra decentring distortion (p1 = p2 = value; e.g. 2e-5)")
    p.add_argument("--seed", type=int, default=0, help="random seed of poses and noise (default 0)")
    p.add_argument("--force", action="store_true", help="the same as --overwrite (replace the files of an earlier "
                   "data set in --out)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import CircleGridTarget, InputError, OutputGuard, load_target, save_camera, save_rig, save_target
    from ..synthetic import (
        Decentering,
        RenderOptions,
        classic_camera,
        make_dataset,
        make_rig,
        parse_size,
    )

    out = Path(args.out)
    if not 1 <= args.pairs <= MAX_PAIRS:
        raise InputError(f"--pairs must be between 1 and {MAX_PAIRS}, got {args.pairs}")
    if not 0 <= args.seed < 2**63:
        raise InputError(f"--seed must be a whole number from 0 to 2**63 - 1, got {args.seed}")
    size = parse_size(args.size)
    if size[0] * size[1] > MAX_PIXELS:
        raise InputError(f"--size {args.size}: {size[0] * size[1] / 1e6:.0f} megapixels per image is more than "
                         f"synth renders ({MAX_PIXELS / 1e6:.0f} MP)")
    for name, v, lo, hi in (("--fov", args.fov, 1.0, 360.0), ("--baseline", args.baseline, 1e-4, 100.0),
                            ("--noise", args.noise, 0.0, 255.0), ("--blur", args.blur, 0.0, 50.0)):
        if not lo <= v <= hi:
            raise InputError(f"{name} must lie in [{lo:g}, {hi:g}], got {v:g}")
    g = OutputGuard([args.target] if args.target else [], overwrite=args.overwrite or args.force)
    g.add_folder(out)
    sides = ("images",) if args.mono else ("left", "right")
    for i in range(args.pairs):
        for side in sides:
            g.add(out / side / f"{i:04d}.png", "image")
    for name in ("truth.json", "camera.json" if args.mono else "rig.json", "target.yaml"):
        g.add(out / name)
    target = load_target(args.target, check_plausible=not args.allow_implausible) if args.target else CircleGridTarget(7, 9, 0.04, 0.012)
    try:
        dmin, dmax = (float(x) for x in args.distance.split(","))
    except ValueError:
        raise InputError(f"--distance must be MIN,MAX in metres, got {args.distance!r}") from None
    if not 0.01 <= dmin <= dmax <= 1000.0:
        raise InputError(f"--distance must be MIN,MAX with 0.01 <= MIN <= MAX <= 1000 metres, got {args.distance!r}")
    opt = RenderOptions(noise_sigma=args.noise, blur_sigma=args.blur,
                        decentering=Decentering(args.decentering, args.decentering))
    if args.mono:
        what = classic_camera(args.lens, args.fov, size)
    else:
        what = make_rig(args.lens, args.fov, size, args.baseline, seed=args.seed)
    with g:
        make_dataset(what, target, args.pairs, out_dir=out, options=opt, seed=args.seed, distance=(dmin, dmax),
                     progress=lambda it: progress(it, total=args.pairs, desc="rendering"))
        if args.mono:
            save_camera(what, out / "camera.json", made_by="stereo-fisheye synth (ground truth)")
        else:
            save_rig(what, out / "rig.json", made_by="stereo-fisheye synth (ground truth)")
        save_target(target, out / "target.yaml")
    print(f"wrote {args.pairs} {'views' if args.mono else 'pairs'} of a {args.fov:g} degree {args.lens} "
          f"{'camera' if args.mono else 'rig'} to {out}")
    return 0
