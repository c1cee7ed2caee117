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
VERB_MODULES = ("measure", "detect", "calibrate", "rectify", "lines", "interop", "batch", "synth", "scene")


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
    for verb in sub.choices.values():  # every verb writes something: one flag, one meaning
        verb.add_argument("--overwrite", action="store_true",
                          help="replace output files that already exist (inputs are never replaced)")
        verb.add_argument("--allow-implausible", action="store_true",
                          help="accept a rig baseline outside 1 mm - 100 m or a target spacing outside 1 mm - 1 m "
                          "(refused by default: usually millimetres written as metres, or one camera twice)")
    return parser


def main(argv: list[str] | None = None) -> int:
    from .. import StereoFisheyeError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if args.verb is None else 2
    previous = _on_sigterm()
    try:
        rc = args.func(args)
    except StereoFisheyeError as exc:
        return _fail(args.verb, str(exc))
    except OSError as exc:  # the file system: permissions, a full disk, a name too long, a loop
        return _fail(args.verb, _os_message(exc))
    except MemoryError:
        return _fail(args.verb, "not enough memory for this input (try smaller images or a smaller --size)")
    except KeyboardInterrupt:
        print(f"stereo-fisheye {args.verb}: interrupted; nothing partial was left behind", file=sys.stderr)
        return 130
    except _Terminated:
        print(f"stereo-fisheye {args.verb}: terminated; nothing partial was left behind", file=sys.stderr)
        return 143
    finally:
        _restore_sigterm(previous)
    return int(rc or 0)


class _Terminated(BaseException):
    """SIGTERM, raised where the process is so that outputs are taken back and locks released."""


def _on_sigterm():
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise _Terminated()

    return signal.signal(signal.SIGTERM, handler)


def _restore_sigterm(previous) -> None:
    import signal

    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


# API keywords that errors of the library name, and the flags a command-line user knows them by
_FLAGS = {"max_rms": "--max-rms", "n_terms": "--n-terms", "fov_guess": "--fov-guess", "outlier_k": "--outlier-k",
          "pixel_sigma": "--pixel-sigma", "board_warp": "--board-warp",
          "theta_max_deg": "--theta-max", "step_px": "--step", "allow_unmatched": "--skip-unmatched",
          "retry_failed": "--retry-failed", "scheduler_timeout": "--scheduler-timeout", "out_dir": "--out"}


def cli_words(message: str) -> str:
    """An error message in the command line's words: API keywords become the flags (``max_rms=2`` ->
    ``--max-rms 2``), and "CLI flag / API keyword" alternatives keep the flag."""
    import re

    text = re.sub(r"(--[a-z-]+) / [a-z_]+=\w+", r"\1", message)
    for kw, flag in _FLAGS.items():
        text = re.sub(rf"(?<![\w-]){kw}=", f"{flag} ", text)
        text = re.sub(rf"(?<![\w.-]){kw}(?![\w(])", flag, text)
    return text


def _fail(verb: str, message: str) -> int:
    text = " ".join(cli_words(message).split())  # one line, in the command line's words
    print(f"stereo-fisheye {verb}: error: {text}", file=sys.stderr)
    return 2


def _os_message(exc: OSError) -> str:
    what = exc.strerror or type(exc).__name__
    names = [n for n in (exc.filename, exc.filename2) if n]
    if names:
        return f"{' -> '.join(str(n) for n in names)}: {what}"
    return str(exc) or what


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
