"""``stereo-fisheye export`` and ``compare``: hand a calibration to other tools, compare two calibrations."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import table


def register(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser(
        "export",
        help="write a camera or rig in OpenCV, Kalibr, COLMAP or ROS format",
        description="Write a camera or rig file (ours, or any format import_camera reads) for another tool: "
        "opencv (cv2.FileStorage YAML: K, D / K1 D1 K2 D2 R T), kalibr (camchain YAML, pinhole-equi), "
        "colmap (cameras.txt OPENCV_FISHEYE lines) or ros (camera_info YAML; a rig gives -left and -right "
        "files).  Where the format cannot hold the model exactly the closest fisheye model is fitted and the "
        "fit error is printed.",
    )
    e.add_argument("input", help="camera or rig file (ours, or opencv / kalibr / colmap / ros)")
    e.add_argument("--format", required=True, choices=("opencv", "kalibr", "colmap", "ros"),
                   help="opencv (FileStorage YAML), kalibr (camchain), colmap (cameras.txt) or ros (camera_info)")
    e.add_argument("-o", "--output", required=True, help="file to write (atomically; never over the input)")
    e.add_argument("--name", default="camera", help="camera name where the format has one (ROS)")
    e.add_argument("--theta-max", type=float, metavar="DEG",
                   help="largest incidence angle over which a model the format cannot hold is fitted")
    e.set_defaults(func=run_export)

    c = sub.add_parser(
        "compare",
        help="projection difference between two calibrations of one camera (cross-validation)",
        description="Unproject a grid of pixels with camera A, project the rays with camera B (after fitting the "
        "best rotation between the two camera frames, as mrcal does) and report the pixel difference over the "
        "image; with covariances, also the difference their stated uncertainty predicts.  A and B may be our "
        "camera or rig files or any format import_camera reads; for a rig say which side with FILE:left or "
        "FILE:right (default left).",
    )
    c.add_argument("a", help="camera A (FILE or FILE:left / FILE:right for a rig)")
    c.add_argument("b", help="camera B")
    c.add_argument("--no-rotation", action="store_true", help="compare the rays as they are (no fitted rotation)")
    c.add_argument("--theta-max", type=float, metavar="DEG",
                   help="compare rays up to this incidence angle (default: the largest angle both calibrations' "
                        "data covered, when their files record it; else the valid range)")
    c.add_argument("--step", type=float, metavar="PX", help="grid spacing in pixels (default width / 64)")
    c.add_argument("--plot", help="write a PNG figure of the difference map")
    c.add_argument("--json", help="write the statistics as JSON")
    c.set_defaults(func=run_compare)


def _split(spec: str) -> tuple[str, str | None]:
    for s in ("left", "right"):
        if spec.endswith(":" + s) and not Path(spec).exists():
            return spec[: -len(s) - 1], s
    return spec, None


def _load_any(spec: str, image_size=None):
    from .. import InputError, StereoRig, import_camera

    path, side = _split(spec)
    obj = import_camera(path, image_size=image_size)
    if isinstance(obj, StereoRig):
        return getattr(obj, side or "left"), path
    if side is not None:
        raise InputError(f"{path} holds one camera, not a rig: drop ':{side}'")
    return obj, path


def _load_pair(spec_a: str, spec_b: str):
    """Both cameras; a file without an image size (OpenCV's stereo sample) takes the other's."""
    from .. import FileFormatError

    loaded, errors = {}, {}
    for key, spec in (("a", spec_a), ("b", spec_b)):
        try:
            loaded[key] = _load_any(spec)
        except FileFormatError as exc:
            if "image_size" not in str(exc):
                raise
            errors[key] = exc
    for key, spec in (("a", spec_a), ("b", spec_b)):
        if key in errors:
            other = loaded.get("b" if key == "a" else "a")
            if other is None:
                raise errors[key]
            loaded[key] = _load_any(spec, image_size=other[0].image_size)
            print(f"note: {spec} records no image size; taking {other[0].image_size} from the other camera",
                  file=sys.stderr)
    return loaded["a"], loaded["b"]


def run_export(args: argparse.Namespace) -> int:
    from .. import export_camera, import_camera

    obj = import_camera(args.input)
    res = export_camera(obj, args.format, args.output, name=args.name, theta_max_deg=args.theta_max,
                        inputs=[args.input], overwrite=args.overwrite)  # checks every file before writing
    print(res.describe())
    for p in res.written:
        print(f"wrote {p}")
    return 0


def run_compare(args: argparse.Namespace) -> int:
    from .. import compare_cameras, to_json, write_bytes, write_text
    from .common import guard

    g = guard(args, [_split(args.a)[0], _split(args.b)[0]])
    for flag, out in (("--plot", args.plot), ("--json", args.json)):
        if out:
            g.add(out, flag)
    (a, pa), (b, pb) = _load_pair(args.a, args.b)
    c = compare_cameras(a, b, fit_rotation=not args.no_rotation, theta_max_deg=args.theta_max, step_px=args.step)
    from .. import field_choice

    beyond = field_choice([a, b], None if args.theta_max is None else 2 * args.theta_max, "compare")[1]
    if beyond.get("beyond_calibrated_field"):
        print(f"stereo-fisheye compare: warning: --theta-max {args.theta_max:g} deg reaches beyond the calibrated "
              f"field ({beyond['calibrated_fov_deg'] / 2:.1f} deg off axis): there both models are extrapolated",
              file=sys.stderr)
    rows = [["rms", f"{c.rms:.4f}"], ["median", f"{c.median:.4f}"], ["95 %", f"{c.p95:.4f}"],
            ["max", f"{c.max:.4f}"]]
    print(f"projection difference {args.a} -> {args.b} over {c.n} grid points up to {c.theta_max_deg:.1f} deg"
          + (f", after a fitted rotation of {c.rotation_deg:.4f} deg" if c.fit_rotation else ", no rotation fitted"))
    print(table(rows, ["statistic", "px"]))
    if c.n_unprojectable:
        print(f"{c.n_unprojectable} grid points of {args.a} have a ray {args.b} cannot project (its model ends "
              "there): left out of the statistics above")
    if c.consistency:
        k = c.consistency
        verdict = "agree" if c.within_uncertainty() else "do NOT agree"
        print(f"expected from the covariances: median sigma {k['median_sigma_px']:.4f} px; mean chi2 "
              f"{k['mean_chi2']:.2f} (2 if consistent), {100 * k['frac_within_95']:.1f} % within the 95 % bound: "
              f"the calibrations {verdict} within their stated uncertainty")
    else:
        print("no covariance in one of the cameras: no uncertainty comparison", file=sys.stderr)
    with g:
        if args.json:
            write_text(args.json, to_json({"a": args.a, "b": args.b, **c.summary()}) + "\n")
        if args.plot:
            write_bytes(args.plot, c.png(f"{Path(pa).name} vs {Path(pb).name}"))
    for out in (args.json, args.plot):
        if out:
            print(f"wrote {out}")
    return 0
