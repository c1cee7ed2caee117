"""``stereo-fisheye detect``: find and label the target (circle grid or checkerboard) in images; JSON and
overlays."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import guard, progress, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "detect",
        help="find and label the target (circle grid or checkerboard) in images",
        description="Detect the target in each image -- a circle grid or a checkerboard, whatever the "
        "target file says: every feature that can be labelled with certainty gets its id (row * cols + "
        "col) and a sub-pixel centre.  With --camera the centres are refined with the lens model "
        "(bias-corrected circle centres, undistorted corner patches).  Prints one line per image; "
        "--json writes the detections, --draw an overlay of ids and centres for checking by eye.  "
        "Exit status 0 when every image gave a target, 1 when some did not.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files (grey or colour, 8 or 16 bit)")
    p.add_argument("--target", required=True, help="target file (YAML/JSON: circle_grid or checkerboard)")
    p.add_argument("--camera", help="camera file (JSON) of the images: centres refined with the lens model")
    p.add_argument("--json", dest="json_out", metavar="OUT", help="write the detections to this JSON file")
    p.add_argument("--draw", metavar="OVERLAY",
                   help="write an overlay PNG (one image) or a folder of overlays <name>_detect.png (several; "
                   "images of equal names in different folders get the folder in the name)")
    p.set_defaults(func=run)


def overlay_paths(draw: str, images: list[Path]) -> list[Path]:
    """Overlay file names: ``<stem>_detect.png`` in the folder ``draw``; where stems repeat (left/0001.png,
    right/0001.png) the names carry as many parent folders as make them unique, then a counter."""
    if len(images) == 1 and Path(draw).suffix:
        return [Path(draw)]
    folder = Path(draw)
    resolved = [p.resolve() for p in images]

    def name(k: int, depth: int) -> str:
        parents = resolved[k].parent.parts[-depth:] if depth else ()
        return "_".join([*(x.strip("/") or "root" for x in parents), resolved[k].stem])

    names = [name(k, 0) for k in range(len(images))]
    for depth in range(1, 8):
        clash = {n for n in names if names.count(n) > 1}
        if not clash:
            break
        names = [name(k, depth) if names[k] in clash else names[k] for k in range(len(images))]
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(folder / (f"{n}_detect.png" if seen[n] == 1 else f"{n}_{seen[n]}_detect.png"))
    return out


def _note(det, target) -> str:
    info = det.info
    if "edge_rms_px_median" in info:
        return f"edge rms {info['edge_rms_px_median']:.3f} px"
    if info.get("partial"):
        return "partial board"
    return ""


def run(args: argparse.Namespace) -> int:
    from .. import detect_verbose, draw_detection, load_camera, load_target, read_image, write_image, write_json

    images = [Path(p) for p in args.images]
    g = guard(args, [*images, Path(args.target)] + ([Path(args.camera)] if args.camera else []))
    if args.json_out:
        g.add(args.json_out, "--json")
    overlays = overlay_paths(args.draw, images) if args.draw else []
    if overlays and len(overlays) > 1:
        g.add_folder(args.draw, "--draw")
    for o in overlays:
        g.add(o, "overlay")
    target = load_target(args.target, check_plausible=not args.allow_implausible)
    camera = load_camera(args.camera) if args.camera else None
    rows, results = [], []
    found = 0
    with g:
        for k, path in enumerate(progress(images, total=len(images), desc="detect")):
            try:
                img = read_image(path)
            except Exception as exc:  # a bad file among many: said, skipped
                from .. import StereoFisheyeError

                if not isinstance(exc, (StereoFisheyeError, OSError)) or len(images) == 1:
                    raise
                rows.append([path.name, "-", "-", f"unreadable: {exc}"])
                results.append({"image": str(path), "detection": None, "reason": f"unreadable: {exc}"})
                continue
            det, info = detect_verbose(img, target, camera)
            if det is None:
                rows.append([path.name, f"0/{target.n_points}", "-", info.get("reason", "no target")])
            else:
                found += 1
                rows.append([path.name, f"{len(det)}/{target.n_points}",
                             "yes" if det.info.get("bias_corrected") or camera is not None else "no", _note(det, target)])
            results.append({"image": str(path), "detection": None if det is None else det.to_dict(),
                            "reason": None if det is not None else info.get("reason")})
            if overlays:
                write_image(overlays[k], draw_detection(img, det, target))
        print(table(rows, ["image", "features", "lens-refined", "note"]))
        if args.json_out:
            write_json(args.json_out, {"format": "stereo-fisheye/detections", "version": 1,
                                       "target": target.to_dict(), "camera": args.camera, "images": results})
    if found < len(images):
        print(f"no target in {len(images) - found} of {len(images)} images", file=sys.stderr)
    return 0 if found == len(images) else 1
