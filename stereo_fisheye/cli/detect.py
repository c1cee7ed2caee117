"""``stereo-fisheye detect``: find and label the circle grid in images; JSON and overlays."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import progress, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "detect",
        help="find and label the circles of a circle-grid target in images",
        description="Detect a circle-grid target in each image: every whole circle that can be labelled "
        "with certainty gets its id (row * cols + col) and a sub-pixel centre.  With --camera the centres "
        "are bias-corrected (the image of each circle's true centre).  Prints one line per image; "
        "--json writes the detections, --draw an overlay of ids and centres for checking by eye.  "
        "Exit status 0 when every image gave a grid, 1 when some did not.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files (grey or colour, 8 or 16 bit)")
    p.add_argument("--target", required=True, help="target file (YAML/JSON, type: circle_grid)")
    p.add_argument("--camera", help="camera file (JSON) of the images: bias-corrected centres")
    p.add_argument("--json", dest="json_out", metavar="OUT", help="write the detections to this JSON file")
    p.add_argument("--draw", metavar="OVERLAY",
                   help="write an overlay PNG (one image) or a folder of overlays <name>_detect.png (several)")
    p.set_defaults(func=run)


def _overlay_paths(draw: str, images: list[Path]) -> list[Path]:
    if len(images) == 1 and Path(draw).suffix:
        return [Path(draw)]
    folder = Path(draw)
    return [folder / f"{p.stem}_detect.png" for p in images]


def run(args: argparse.Namespace) -> int:
    from .. import (
        CircleGridTarget,
        InputError,
        check_output,
        detect_circle_grid_explain,
        draw_detection,
        load_camera,
        load_target,
        read_image,
        write_image,
        write_json,
    )

    target = load_target(args.target)
    if not isinstance(target, CircleGridTarget):
        raise InputError(f"{args.target}: detect needs a circle_grid target, got {target.kind}")
    camera = load_camera(args.camera) if args.camera else None
    images = [Path(p) for p in args.images]
    inputs = [*images, Path(args.target)] + ([Path(args.camera)] if args.camera else [])
    json_out = check_output(args.json_out, inputs) if args.json_out else None
    overlays = _overlay_paths(args.draw, images) if args.draw else []
    for o in overlays:
        check_output(o, inputs)
    rows, results = [], []
    found = 0
    for k, path in enumerate(progress(images, total=len(images), desc="detect")):
        img = read_image(path)
        info: dict = {}
        det = detect_circle_grid_explain(img, target, camera, info)
        if det is None:
            rows.append([path.name, f"0/{target.n_points}", "-", info.get("reason", "no grid")])
        else:
            found += 1
            rows.append([path.name, f"{len(det)}/{target.n_points}",
                         "yes" if det.info.get("bias_corrected") else "no",
                         f"edge rms {det.info['edge_rms_px_median']:.3f} px"])
        results.append({"image": str(path), "detection": None if det is None else det.to_dict(),
                        "reason": None if det is not None else info.get("reason")})
        if overlays:
            write_image(overlays[k], draw_detection(img, det, target))
    print(table(rows, ["image", "circles", "bias-corrected", "note"]))
    if json_out is not None:
        write_json(json_out, {"format": "stereo-fisheye/detections", "version": 1, "target": target.to_dict(),
                                 "camera": args.camera, "images": results})
    if found < len(images):
        print(f"no grid in {len(images) - found} of {len(images)} images", file=sys.stderr)
    return 0 if found == len(images) else 1
