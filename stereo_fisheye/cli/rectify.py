"""``stereo-fisheye rectify`` and ``stereo-fisheye correct``: rectified pairs and corrected images."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import pair_arguments

GUIDE_SPACING = 32  # px between the horizontal guide lines of the side-by-side image


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rectify",
        help="rectify a stereo pair (perspective or lat-lon) so that matching points share a row",
        description="Rotate both cameras of a rig to a common frame whose x axis is the baseline and resample "
        "both images to one output camera: a perspective view (< 180 degrees) or a latitude-longitude view "
        "that keeps the whole field of both lenses.  Writes left_rect.png, right_rect.png, side_by_side.png "
        "(with horizontal guide lines every 32 px) and rectification.json (output camera, rotations, baseline).",
    )
    pair_arguments(p, "rig file (stereo-fisheye calibrate-rig / synth)")
    p.add_argument("-o", "--out", required=True, help="output folder (created)")
    p.add_argument("--kind", choices=["perspective", "latlon"], default="perspective",
                   help="perspective: pinhole views (< 180 deg, the OpenCV way); latlon: latitude-longitude views "
                   "that keep the whole field (default perspective)")
    p.add_argument("--fov", type=float, help="degrees: perspective horizontal field (< 180, default 100 or what "
                   "both cameras cover); lat-lon: the part of each lens's field to keep (default all)")
    p.add_argument("--size", help="output size WxH (default: the source's centre resolution)")
    p.add_argument("--interpolation", choices=["bicubic", "bilinear", "nearest", "lanczos"], default="bicubic",
                   help="resampling kernel (default bicubic)")
    p.set_defaults(func=run_rectify)

    c = sub.add_parser(
        "correct",
        help="correct a fisheye image to a perspective or lat-lon view",
        description="Resample one image to the central projection (perspective, < 180 degrees) or a "
        "latitude-longitude view, indirectly (inverse map + interpolation, default) or directly (forward "
        "splatting + hole filling).  Writes OUT and OUT's camera as <OUT without suffix>.camera.json.",
    )
    c.add_argument("--camera", required=True, help="camera file")
    c.add_argument("image", help="input image")
    c.add_argument("-o", "--out", required=True, help="output image file (.png, .tif, ...)")
    c.add_argument("--kind", choices=["perspective", "latlon"], default="perspective",
                   help="perspective (< 180 deg) or latlon (the whole field) output view (default perspective)")
    c.add_argument("--fov", type=float, help="degrees (as for rectify)")
    c.add_argument("--size", help="output size WxH")
    c.add_argument("--method", choices=["indirect", "direct"], default="indirect",
                   help="indirect: inverse map + interpolation (default); direct: forward splatting + hole filling")
    c.add_argument("--interpolation", choices=["bicubic", "bilinear", "nearest", "lanczos"], default="bicubic",
                   help="resampling kernel of the indirect method (default bicubic)")
    c.set_defaults(func=run_correct)


def _field_note(verb: str, info: dict) -> None:
    """Say which field was used when it was the calibrated one, and warn beyond it."""
    import sys

    if info.get("field_rule"):
        print(f"field: {info['field_rule']} (--fov to choose another)")
    if info.get("beyond_calibrated_field"):
        print(f"stereo-fisheye {verb}: warning: {info['beyond_calibrated_field']}", file=sys.stderr)


def _size(text):
    if text is None:
        return None
    from ..synthetic import parse_size

    return parse_size(text)


def side_by_side(left, right, spacing: int = GUIDE_SPACING):
    """An 8-bit BGR image of the two rectified images next to each other with horizontal guide lines."""
    import numpy as np

    from .. import to_grey

    def to8(img):
        a = np.asarray(img)
        if a.dtype != np.uint8:
            f = np.nan_to_num(a.astype(np.float64), nan=0.0)
            hi = np.percentile(f, 99.5) if f.size else 1.0
            a = np.clip(f * (255.0 / max(hi, 1e-12)), 0, 255).astype(np.uint8)
        g = to_grey(a) if a.ndim == 3 else a
        return np.repeat(g[..., None], 3, axis=2)

    a, b = to8(left), to8(right)
    h = max(a.shape[0], b.shape[0])
    gap = np.zeros((h, 4, 3), np.uint8)
    out = np.concatenate([a, gap, b], axis=1)
    for y in range(spacing // 2, h, spacing):
        out[y, :, :] = (0, 255, 0)
    return out


def run_rectify(args: argparse.Namespace) -> int:
    from .. import load_rig, read_image, rectify_rig, write_image, write_json
    from .common import guard

    out = Path(args.out)
    g = guard(args, [args.rig, args.left, args.right])
    g.add_folder(out, "-o")
    names = {"left": out / "left_rect.png", "right": out / "right_rect.png", "sbs": out / "side_by_side.png",
             "json": out / "rectification.json"}
    for p in names.values():
        g.add(p)
    rig = load_rig(args.rig, check_plausible=not args.allow_implausible)
    left = read_image(args.left)
    right = read_image(args.right)
    from .. import check_image

    check_image(left, rig.left.image_size, f"left image {args.left}")
    check_image(right, rig.right.image_size, f"right image {args.right}")
    rect = rectify_rig(rig, args.kind, fov=args.fov, size=_size(args.size))
    lr, rr = rect.remap(left, right, interpolation=args.interpolation)
    with g:
        write_image(names["left"], lr)
        write_image(names["right"], rr)
        write_image(names["sbs"], side_by_side(lr, rr))
        write_json(names["json"], _rectification_record(rect, args))
    w, h = rect.output_camera.image_size
    print(f"rectified ({rect.kind}, {w}x{h}) -> {names['left']}, {names['right']}, {names['sbs']}")
    _field_note("rectify", rect.info)
    return 0


def _rectification_record(rect, args) -> dict:
    import numpy as np

    from .. import provenance

    return {
        "format": "stereo-fisheye/rectification",
        "version": 1,
        "kind": rect.kind,
        "output_camera": rect.output_camera.to_dict(),
        "R_rect_left": rect.R_rect["left"],
        "R_rect_right": rect.R_rect["right"],
        "baseline": rect.baseline,
        "convention": "X_rect_side = R_rect_side @ X_side; X_rect_right = X_rect_left - (baseline, 0, 0); "
                      "disparity = u_left - u_right",
        "valid_fraction": {s: float(np.mean(rect.valid[s])) for s in ("left", "right")},
        "info": rect.info,
        "meta": provenance(rig=str(args.rig), left=str(args.left), right=str(args.right)),
    }


def run_correct(args: argparse.Namespace) -> int:
    from .. import check_image_format, correct_image, load_camera, read_image, save_camera, write_image
    from .common import guard

    out = Path(args.out)
    cam_out = out.with_name(out.stem + ".camera.json")
    g = guard(args, [args.camera, args.image])
    g.add(out, "-o")
    g.add(cam_out, "camera file of -o")
    camera = load_camera(args.camera)
    image = read_image(args.image)
    check_image_format(out, image)
    corrected, ocam = correct_image(image, camera, kind=args.kind, fov=args.fov, size=_size(args.size),
                                    method=args.method, interpolation=args.interpolation)
    from .. import field_choice

    _field_note("correct", field_choice([camera], args.fov, args.kind)[1])
    with g:
        write_image(out, corrected)
        save_camera(ocam, cam_out, source_camera=str(args.camera), image=str(args.image), method=args.method)
    w, h = ocam.image_size
    print(f"corrected ({args.kind}, {args.method}, {w}x{h}) -> {out}, {cam_out}")
    return 0
