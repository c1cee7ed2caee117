"""``stereo-fisheye correct-lines``: target-free correction of one image from its straight lines."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "correct-lines",
        help="correct radial distortion from the straight lines of one image (no target)",
        description="Estimate a radial correction C(r) about the image centre from the dark straight lines "
        "of IMAGE and write the corrected image (weighted bilinear interpolation, same size). By default "
        "(--method refined) the lines are found to a fraction of a pixel, made straight in the image's pixels "
        "and the model (polynomial k0 + k2 r^2 + ..., division k0 / (1 + k2 r^2 + ...) or fisheye "
        "k0 tan(theta) / theta B with theta^2 = q r^2 B^2, B = 1 + b2 r^2 + ..., 1 to 4 terms) is "
        "chosen by the straightness of held-out lines; --method slope is the paper's (Yang, Chen & Yin 2012: "
        "local grey minima below a threshold, equidistant pairs, one linear solve). "
        "Never overwrites the input; files are written atomically. Exit status 0 on success, 2 on bad "
        "input (no lines, one line, lines through the centre, centre outside the image).",
    )
    p.add_argument("image", metavar="IMAGE", help="distorted image with dark straight lines on a light background")
    p.add_argument("-o", "--out", required=True, metavar="OUT", help="corrected image (format from the suffix)")
    p.add_argument("--method", choices=("refined", "slope", "gradient", "algebraic"), default="refined",
                   help="refined: straightness in image pixels, model chosen by held-out lines (default); "
                   "slope: the paper's linear solve; gradient: iterative line fit (Devernay & Faugeras); "
                   "algebraic: Alvarez, Gomez & Sendra")
    p.add_argument("--model", choices=("auto", "polynomial", "division", "fisheye"), default="auto",
                   help="model family of --method refined (default auto: chosen by held-out lines)")
    p.add_argument("--json", metavar="PARAMS", help="also write the correction (k, centre, zoom, diagnostics) as JSON")
    p.add_argument("--n-terms", type=int, default=None, metavar="N",
                   help="coefficients after k0, 1 to 4 (algebraic: 1 or 2); default: chosen by held-out lines "
                   "for refined, 2 (the paper's k2 k4) for the others")
    p.add_argument("--center", type=float, nargs=2, metavar=("U", "V"),
                   help="distortion centre in pixels (default: the image centre)")
    p.add_argument("--estimate-center", action="store_true",
                   help="fit the distortion centre with the coefficients (--method refined; about twice the time)")
    p.add_argument("--detector", choices=("ridge", "edge", "minima"),
                   help="how lines are found: ridge (centres of dark lines, sub-pixel; default for refined), "
                   "edge (grey steps: checkerboards, buildings), minima (the paper's grey minima; default for "
                   "the paper's methods)")
    p.add_argument("--threshold", type=float, default=40.0,
                   help="grey-minima detector (the paper's methods): grey level below which a pixel can be a "
                   "line sample, 8-bit scale (default 40)")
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
    from .common import guard, phase, table

    g = guard(args, [args.image])
    out = g.add(args.out, "-o")
    if args.json:
        g.add(args.json, "--json")
    img = read_image(args.image)
    check_image_format(out, img)
    if args.method == "refined":
        phase("finding the lines, fitting the candidate models on held-out lines")

    def on_progress(done: int, total: int) -> None:
        phase(f"candidate model {done + 1} of at most {total}")

    if args.estimate_center and args.center is not None:
        from .. import InputError

        raise InputError("--center and --estimate-center exclude each other: give the centre or have it estimated")
    corr = estimate_line_correction(
        img, args.method, center="estimate" if args.estimate_center else args.center, n_terms=args.n_terms, model=args.model, threshold=args.threshold,
        samples_per_line=args.samples_per_line, subpixel=args.subpixel, reject_outliers=args.reject_outliers,
        detector=args.detector, progress=on_progress if args.method == "refined" else None,
    )
    corrected = corr.apply(img)
    with g:
        write_image(out, corrected)
        if args.json:
            d = corr.to_dict()
            d["provenance"] = provenance(input=str(args.image), output=str(out))
            write_json(args.json, d)
    info = corr.info
    held = info.get("held_out_rms_px")
    rows = [[corr.method, corr.model, corr.n_terms, info.get("lines", "-"), info.get("lines_through_center", 0),
             info.get("lines_rejected", 0), " ".join(f"{x:.6g}" for x in corr.k), f"{corr.zoom:.6f}",
             f"{info['line_rms_before_px']:.3f} -> {info['line_rms_after_px']:.3f}",
             "-" if held is None else f"{held:.3f}"]]
    print(f"distortion centre ({corr.center[0]:.2f}, {corr.center[1]:.2f})"
          + (" (estimated)" if args.estimate_center else ""))
    print(table(rows, ["method", "model", "n_terms", "lines", "through centre", "rejected",
                       " ".join(corr.to_dict()["k_names"]), "zoom", "line rms px", "held-out rms px"]))
    if info.get("warning"):
        import sys

        print(f"stereo-fisheye correct-lines: warning: {info['warning']}", file=sys.stderr)
    print(f"wrote {out}" + (f" and {args.json}" if args.json else ""))
    return 0
