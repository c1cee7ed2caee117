"""``stereo-fisheye correct-lines``: target-free correction of one image from its straight lines."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "correct-lines",
        help="correct radial distortion from the straight lines of one image (no target)",
        description="Estimate the radial correction C(r) = k0 + k2 r^2 + k4 r^4 about the image centre from "
        "the dark straight lines of IMAGE (Yang, Chen & Yin 2012: local grey minima below a threshold, "
        "grouped into lines) and write the corrected image (weighted bilinear interpolation, same size). "
        "Never overwrites the input; files are written atomically. Exit status 0 on success, 2 on bad "
        "input (no lines, one line, lines through the centre, centre outside the image).",
    )
    p.add_argument("image", metavar="IMAGE", help="distorted image with dark straight lines on a light background")
    p.add_argument("-o", "--out", required=True, metavar="OUT", help="corrected image (format from the suffix)")
    p.add_argument("--method", choices=("slope", "gradient", "algebraic"), default="slope",
                   help="slope: the paper's linear solve (default); gradient: iterative line fit "
                   "(Devernay & Faugeras); algebraic: Alvarez, Gomez & Sendra")
    p.add_argument("--json", metavar="PARAMS", help="also write the correction (k, centre, zoom, diagnostics) as JSON")
    p.add_argument("--n-terms", type=int, default=2, metavar="N",
                   help="coefficients after k0: 1 = k2, 2 = k2 k4 (the paper's, default), up to 4 (slope, gradient)")
    p.add_argument("--center", type=float, nargs=2, metavar=("U", "V"),
                   help="distortion centre in pixels (default: the image centre)")
    p.add_argument("--threshold", type=float, default=40.0,
                   help="grey level below which a pixel can be a line sample, 8-bit scale (default 40)")
    p.add_argument("--samples-per-line", type=int, metavar="N", help="use only N samples per line (the paper: 8)")
    p.add_argument("--subpixel", action="store_true", help="refine the samples across the line (not in the paper)")
    p.add_argument("--reject-outliers", action="store_true",
                   help="drop curves that stay bent after the fit and fit again (not in the paper)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    from .. import (
        check_image_format,
        estimate_line_correction,
        provenance,
        read_image,
        write_image,
        write_json,
    )
    from .common import guard, table

    g = guard(args, [args.image])
    out = g.add(args.out, "-o")
    if args.json:
        g.add(args.json, "--json")
    img = read_image(args.image)
    check_image_format(out, img)
    corr = estimate_line_correction(
        img, args.method, center=args.center, n_terms=args.n_terms, threshold=args.threshold,
        samples_per_line=args.samples_per_line, subpixel=args.subpixel, reject_outliers=args.reject_outliers,
    )
    corrected = corr.apply(img)
    with g:
        write_image(out, corrected)
        if args.json:
            d = corr.to_dict()
            d["provenance"] = provenance(input=str(args.image), output=str(out))
            write_json(args.json, d)
    info = corr.info
    rows = [[corr.method, corr.n_terms, info.get("lines", "-"), info.get("lines_through_center", 0),
             info.get("lines_rejected", 0), " ".join(f"{x:.6g}" for x in corr.k), f"{corr.zoom:.6f}"]]
    print(table(rows, ["method", "n_terms", "lines", "through centre", "rejected", "k0 k2 k4 ...", "zoom"]))
    if info.get("warning"):
        import sys

        print(f"stereo-fisheye correct-lines: warning: {info['warning']}", file=sys.stderr)
    print(f"wrote {out}" + (f" and {args.json}" if args.json else ""))
    return 0
