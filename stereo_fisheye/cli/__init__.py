"""The ``stereo-fisheye`` command: a thin front end over the public API.

Each verb group lives in its own module of this package and registers its sub-commands with
``register(subparsers)``; the modules parse arguments, call ``stereo_fisheye``'s public API and
format the output — no maths here.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# verb modules, in the order ``--help`` lists them
VERB_MODULES = ("measure", "detect", "calibrate", "rectify", "lines", "interop", "batch", "synth")


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="stereo-fisheye",
        description="Calibrate a pair of fisheye cameras and measure with it: detect targets, calibrate, "
        "rectify, triangulate with uncertainty, report.",
    )
    parser.add_argument("--version", action="version", version=f"stereo-fisheye {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for name in VERB_MODULES:
        try:
            module = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as exc:  # a verb group not built yet
            if exc.name == f"{__name__}.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .. import StereoFisheyeError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if args.verb is None else 2
    try:
        rc = args.func(args)
    except StereoFisheyeError as exc:
        print(f"stereo-fisheye {args.verb}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"stereo-fisheye {args.verb}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
