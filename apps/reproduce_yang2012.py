"""Reproduce Tables 2 and 3 of Yang, Chen & Yin (2012): line-based fisheye correction.

The paper corrects radial distortion from distorted straight lines with its slope method and
compares it with an iterative line-fit method ("gradient", Devernay & Faugeras) and an algebraic
method (Alvarez, Gomez & Sendra), with 2nd- and 4th-order correction polynomials, on synthetic
grid images of a polynomial lens (Table 2) and an equidistant fisheye (Table 3), two distortion
strengths each (the two column groups A and B), 8 samples per line, metrics D, EA and EM.

The paper gives neither its distortion parameters nor formulas for the metrics.  This program:

* renders the grid images with :func:`stereo_fisheye.lines_synth.render_line_grid`;
* sets the strength of each column (the incidence angle at the image corner) so that *our*
  2nd-order gradient baseline has the paper's EA for that column -- the only statement the paper
  makes about its distortion strength.  That row therefore matches by construction (marked
  ``=cal``); every other number is a prediction.  ``--calibrate`` recomputes the angles (bisection,
  about two minutes); the defaults are the result of that calibration;
* finds the lines in each image automatically (grey minima below 40) and runs every method with
  the paper's 8 samples per line and with all samples;
* runs every method once more on exact, noise-free points of the true lines: the *floor* of a
  method on that lens, i.e. what remains of its error when the sampling is perfect (model bias);
* prints our table beside the paper's, and says for each number that is above the paper's why.

Metrics (``sf.line_correction_metrics``): D = mean over the true lines of the RMS distance of the
corrected line points to their fitted straight line, pixels of the corrected image; EA / EM = mean
/ max over the pixels of the image of the relative error of the corrected radius, both models
normalised to C(0) = 1.

Usage::

    python apps/reproduce_yang2012.py [--calibrate] [--levels] [--json results.json]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from yang2012_tables import YANG2012_COLUMN_ANGLES, YANG2012_TABLES

import stereo_fisheye as sf
from stereo_fisheye.synthetic import CORNER_ANGLE_DEG, render_line_grid, sample_lines

extract_lines = sf.lines.extract_lines
write_json = sf.write_json


def table(rows, header=None) -> str:
    """Plain aligned columns (header first)."""
    cells = [[str(c) for c in r] for r in ([header] if header else []) + list(rows)]
    width = [max(len(r[i]) if i < len(r) else 0 for r in cells) for i in range(max(len(r) for r in cells))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, width)) for r in cells)


# the paper's rows: (label, method, paper's parameter count, our n_terms)
ROWS = [
    ("gradient 2", "gradient", 2, 1),
    ("gradient 4", "gradient", 4, 2),
    ("algebraic 2", "algebraic", 2, 1),
    ("algebraic 4", "algebraic", 4, 2),
    ("slope 4 (paper)", "slope", 4, 2),
    ("slope 6 (ours)", "slope", 6, 3),  # not in the paper: one more term, k6
]
PAPER = YANG2012_TABLES  # {kind: {row: ((D, EA, EM) of column A, of column B)}}
TABLE = {"polynomial": "Table 2 (polynomial distortion)", "equidistant": "Table 3 (equidistant fisheye)"}
CALIBRATED = YANG2012_COLUMN_ANGLES  # corner angles of the columns, from --calibrate
SIZE = (640, 480)


def run_methods(lines, truth, samples_per_line):
    """{row label: (D, EA, EM) or an error string} for every paper row."""
    out = {}
    for label, method, _, n_terms in ROWS:
        try:
            corr = sf.estimate_line_correction(
                lines, method, n_terms=n_terms, image_size=truth.image_size, samples_per_line=samples_per_line
            )
            out[label] = tuple(sf.line_correction_metrics(corr, truth, stride=2))
        except sf.StereoFisheyeError as exc:
            out[label] = f"failed: {exc}"
    return out


def calibrate(kind: str, target_ea: float, size) -> float:
    """Corner angle at which our 2nd-order gradient EA (8 samples per line) is ``target_ea``."""
    lo, hi = 30.0, 82.0
    for _ in range(9):
        mid = 0.5 * (lo + hi)
        img, truth = render_line_grid(kind, "medium", size, corner_angle=mid)
        corr = sf.estimate_line_correction(extract_lines(img), "gradient", n_terms=1, image_size=size, samples_per_line=8)
        if sf.line_correction_metrics(corr, truth, stride=2).EA < target_ea:
            lo = mid
        else:
            hi = mid
    return round(0.5 * (lo + hi), 2)


def column(kind: str, angle: float, size):
    img, truth = render_line_grid(kind, "medium", size, corner_angle=angle)
    lines = extract_lines(img)
    return {
        "angle": angle,
        "lines_found": len(lines),
        "lines_true": len(truth.lines),
        "paper8": run_methods(lines, truth, 8),
        "all": run_methods(lines, truth, None),
        "floor": run_methods(sample_lines(truth, step=2.0), truth, None),
    }


def fmt(v, nd=4):
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def why(kind, row, metric, ours, paper, floor, all_samples, calibrated) -> str | None:
    """Why one of our numbers is above the paper's (None when it is not)."""
    if isinstance(ours, str):
        return f"{row}: {ours}"
    i = {"D": 0, "EA": 1, "EM": 2}[metric]
    if ours[i] <= paper[i] * 1.0000001:
        return None
    if calibrated and metric == "EA":
        return None
    if metric == "D":
        return f"{row} D {ours[0]:.4f} > paper {paper[0]:.4f} (see the note on D)"
    fl = floor[i] if not isinstance(floor, str) else np.nan
    if np.isfinite(fl) and fl >= 0.8 * paper[i]:
        return f"{row} {metric} {ours[i]:.4f} > paper {paper[i]:.4f}: model bias (exact-point floor {fl:.4f}, see below)"
    alln = all_samples[i] if not isinstance(all_samples, str) else np.nan
    extra = f"; with all samples instead of 8 ours is {alln:.4f}" if np.isfinite(alln) else ""
    return (
        f"{row} {metric} {ours[i]:.4f} > paper {paper[i]:.4f}: sampling -- the exact-point floor is {fl:.4f}, the rest "
        f"comes from the 8 integer-pixel grey-minimum samples per line{extra}"
    )


def print_table(kind, cols):
    print(f"\n{TABLE[kind]} -- our numbers (8 samples/line, lines found automatically) beside the paper's")
    print(
        f"column A: corner angle {cols['A']['angle']:g} deg, column B: {cols['B']['angle']:g} deg "
        f"(found {cols['A']['lines_found']} / {cols['B']['lines_found']} lines; "
        f"{cols['A']['lines_true']} / {cols['B']['lines_true']} true lines cross the image)"
    )
    head = ["method", "params"]
    for col in "AB":
        head += [f"{col}:D paper", "D ours", f"{col}:EA paper", "EA ours", f"{col}:EM paper", "EM ours"]
    rows = []
    for label, _, npar, _ in ROWS:
        r = [label.split()[0] + (" (paper)" if "paper" in label else " (ours)" if "ours" in label else ""), str(npar)]
        for ci, col in enumerate("AB"):
            p = PAPER[kind][label][ci] if label in PAPER[kind] else (None, None, None)
            o = cols[col]["paper8"][label]
            for i in range(3):
                cal = label == "gradient 2" and i == 1
                r += [fmt(p[i]), ("=cal " if cal else "") + (fmt(o[i]) if not isinstance(o, str) else "failed")]
        rows.append(r)
    print(table(rows, head))
    print("\nsame methods: all samples per line | exact noise-free points (the floor)")
    rows = []
    for label, _, npar, _ in ROWS:
        r = [label, str(npar)]
        for col in "AB":
            for key in ("all", "floor"):
                o = cols[col][key][label]
                r += [" ".join(fmt(x) for x in o) if not isinstance(o, str) else "failed"]
        rows.append(r)
    print(table(rows, ["method", "params", "A: all D/EA/EM", "A: floor D/EA/EM", "B: all D/EA/EM", "B: floor D/EA/EM"]))
    notes = []
    for ci, col in enumerate("AB"):
        for label, _, _, _ in ROWS:
            if label not in PAPER[kind]:
                continue
            for metric in ("EA", "EM", "D"):
                w = why(
                    kind, f"{col} {label}", metric, cols[col]["paper8"][label], PAPER[kind][label][ci],
                    cols[col]["floor"][label], cols[col]["all"][label], label == "gradient 2",
                )
                if w:
                    notes.append(w)
    matched = []
    for ci, col in enumerate("AB"):
        o = cols[col]["paper8"]["slope 4 (paper)"]
        p = PAPER[kind]["slope 4 (paper)"][ci]
        if not isinstance(o, str):
            ok = [o[i] <= p[i] for i in (1, 2)]
            matched.append(f"column {col}: EA {'at or below' if ok[0] else 'ABOVE'} the paper's, EM {'at or below' if ok[1] else 'ABOVE'}")
    print("\nslope method vs the paper: " + "; ".join(matched))
    for ci, col in enumerate("AB"):
        o = cols[col]["paper8"]["slope 6 (ours)"]
        p = PAPER[kind]["slope 4 (paper)"][ci]
        if not isinstance(o, str):
            print(
                f"  with one more coefficient (k6, not in the paper) column {col}: EA {o[1]:.4f}, EM {o[2]:.4f} "
                f"({'at or below' if o[1] <= p[1] and o[2] <= p[2] else 'not both at or below'} the paper's slope row)"
            )
    if notes:
        print("numbers above the paper's, and why:")
        for n in notes:
            print("  - " + n)
        if any("model bias" in n for n in notes):
            print(
                "  - model bias: the same method run on exact, noise-free points of the true lines (the floor) is "
                "no better, so the gap is the bias of the correction polynomial on this lens at this strength"
                + (" (a 4th-order polynomial cannot follow tan(theta)/theta of an equidistant fisheye)" if kind == "equidistant" else "")
                + ", not the sampling; the paper's smaller number implies a milder lens or another metric "
                "definition (the paper publishes neither)"
            )
        if any(" D " in n for n in notes):
            print(
                "  - note on D: the paper does not define D; ours is the mean over the true lines of the RMS distance "
                "(px of the corrected image) of dense true line points to their fitted straight line, over a grid "
                "filling the image, so only the ordering of the rows is comparable, not the values"
            )


def levels_section(size):
    print("\nOur three strengths (lines found automatically, all samples; D in px of the corrected image)")
    rows = []
    for kind in ("polynomial", "equidistant"):
        for level in ("mild", "medium", "strong"):
            img, truth = render_line_grid(kind, level, size)
            lines = extract_lines(img)
            r = [kind, f"{level} ({CORNER_ANGLE_DEG[level]:g} deg)"]
            for method, n_terms in (("slope", 2), ("gradient", 2), ("algebraic", 2), ("slope", 4)):
                try:
                    c = sf.estimate_line_correction(lines, method, n_terms=n_terms, image_size=size)
                    m = sf.line_correction_metrics(c, truth, stride=2)
                    r.append(f"{m.D:.3f} / {m.EA:.4f} / {m.EM:.4f}")
                except sf.StereoFisheyeError as exc:
                    r.append(f"failed ({exc})")
            rows.append(r)
    print(table(rows, ["lens", "strength", "slope 4 D/EA/EM", "gradient 4", "algebraic 4", "slope 8th order (n_terms=4)"]))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibrate", action="store_true", help="recompute the column strengths (slow)")
    ap.add_argument("--levels", action="store_true", help="also run our mild / medium / strong images")
    ap.add_argument("--json", help="write all numbers to this JSON file (atomically)")
    args = ap.parse_args(argv)
    t0 = time.time()
    results = {}
    for kind in ("polynomial", "equidistant"):
        cols = {}
        for ci, col in enumerate("AB"):
            angle = (
                calibrate(kind, PAPER[kind]["gradient 2"][ci][1], SIZE) if args.calibrate else CALIBRATED[(kind, col)]
            )
            cols[col] = column(kind, angle, SIZE)
        print_table(kind, cols)
        results[kind] = cols
    if args.levels:
        results["levels"] = levels_section(SIZE)
    print(f"\n{SIZE[0]}x{SIZE[1]} images, {time.time() - t0:.1f} s")
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
