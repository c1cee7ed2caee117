"""Reproduce Tables 2 and 3 of Yang, Chen & Yin (2012) from what the paper states, and no more.

The paper corrects radial distortion from distorted straight lines with its slope method and
compares it with an iterative line fit ("gradient", Devernay & Faugeras) and an algebraic method
(Alvarez, Gomez & Sendra), with 2nd- and 4th-order correction polynomials, on grid images of a
polynomial-distortion lens (Table 2) and of an equidistant fisheye (Table 3), 8 samples per line,
samples darker than 40, equidistant pairs within 0.3 px.  That is what this program uses.

The paper does **not** state the distortion strength of its two columns (A, B), the image size,
grid or noise, nor the formulas of D, EA and EM.  So this program does not pick one strength: it
runs every row at a spread of plausible strengths (the incidence angle at the image corner, 40 to 75
degrees; the polynomial lens gets the same corner magnification ``tan(theta) / theta``) and prints,
for each row and metric, the range over those strengths beside the paper's A and B.  Our images are
640 x 480, grid spacing 40 px, lines 2 px wide, blur 0.5 px, no noise
(:func:`stereo_fisheye.synthetic.render_line_grid`); our metrics are those of
:func:`stereo_fisheye.line_correction_metrics` (D: mean over the true lines of the RMS distance of the
corrected line points from a straight line, px; EA / EM: mean / max over the pixels of the relative
error of the corrected radius, both corrections normalised to C(0) = 1).  A paper number inside our
range is consistent with some strength; one outside is not, at any strength we tried.

One row more than the paper: ``refined`` (this project's default: the lines made straight in the
image's pixels from sub-pixel ridge samples, the model chosen by held-out lines).

Usage::

    python apps/reproduce_yang2012.py [--angles 40 50 60 70 75] [--json results.json]
"""

from __future__ import annotations

import argparse
import sys
import time

from yang2012_tables import YANG2012_NOT_STATED, YANG2012_STATED, YANG2012_TABLES

import stereo_fisheye as sf
from stereo_fisheye.synthetic import render_line_grid

extract_lines = sf.lines.extract_lines
write_json = sf.write_json

SIZE = (640, 480)
ANGLES = (40.0, 50.0, 60.0, 70.0, 75.0)
# the paper's rows: (label, method, paper's parameter count, our n_terms)
ROWS = [
    ("gradient 2", "gradient", 2, 1),
    ("gradient 4", "gradient", 4, 2),
    ("algebraic 2", "algebraic", 2, 1),
    ("algebraic 4", "algebraic", 4, 2),
    ("slope 4 (paper)", "slope", 4, 2),
]
TABLE = {"polynomial": "Table 2 (polynomial distortion)", "equidistant": "Table 3 (equidistant fisheye)"}


def table(rows, header=None) -> str:
    """Plain aligned columns (header first)."""
    cells = [[str(c) for c in r] for r in ([header] if header else []) + list(rows)]
    width = [max(len(r[i]) if i < len(r) else 0 for r in cells) for i in range(max(len(r) for r in cells))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, width)) for r in cells)


def one_strength(kind: str, angle: float) -> dict:
    """{row: (D, EA, EM) or an error string} at one corner angle."""
    img, truth = render_line_grid(kind, "medium", SIZE, corner_angle=angle)
    lines = extract_lines(img, YANG2012_STATED["grey_threshold"])
    out = {}
    for label, method, _, n_terms in ROWS:
        try:
            c = sf.estimate_line_correction(lines, method, n_terms=n_terms, image_size=SIZE,
                                            samples_per_line=YANG2012_STATED["samples_per_line"],
                                            pair_tolerance=YANG2012_STATED["pair_tolerance_px"])
            out[label] = tuple(sf.line_correction_metrics(c, truth, stride=2))
        except sf.StereoFisheyeError as exc:
            out[label] = f"failed: {exc}"
    try:
        c = sf.estimate_line_correction(img)
        out["refined"] = tuple(sf.line_correction_metrics(c, truth, stride=2))
        out["refined model"] = f"{c.model}-{c.n_terms}"
    except sf.StereoFisheyeError as exc:
        out["refined"] = f"failed: {exc}"
    return out


def spread(values) -> str:
    v = [x for x in values if not isinstance(x, str)]
    if not v:
        return "failed"
    return f"{min(v):.4f}-{max(v):.4f}"


def report(kind: str, runs: dict) -> list[str]:
    print(f"\n{TABLE[kind]}: our range over corner angles {', '.join(f'{a:g}' for a in runs)} deg, beside the paper")
    head = ["row", "params"]
    for m in ("D", "EA", "EM"):
        head += [f"{m} paper A / B", f"{m} ours (range)"]
    rows, notes = [], []
    labels = [(lbl, npar) for lbl, _, npar, _ in ROWS] + [("refined", "auto")]
    for label, npar in labels:
        r = [label, str(npar)]
        for i, m in enumerate(("D", "EA", "EM")):
            ours = [runs[a][label][i] if not isinstance(runs[a][label], str) else "x" for a in runs]
            p = YANG2012_TABLES[kind].get(label)
            r += ["-" if p is None else f"{p[0][i]:.4f} / {p[1][i]:.4f}", spread(ours)]
            num = [x for x in ours if not isinstance(x, str)]
            if p is not None and num and m != "D":
                for col, pv in zip("AB", (p[0][i], p[1][i])):
                    if not (min(num) <= pv <= max(num)):
                        side = "below" if pv < min(num) else "above"
                        notes.append(f"{label} {m} column {col}: the paper's {pv:.4f} is {side} our range at every "
                                     f"strength tried")
        rows.append(r)
    print(table(rows, head))
    print("per strength, refined: " + ", ".join(
        f"{a:g} deg {runs[a].get('refined model', '?')} EA {runs[a]['refined'][1]:.5f} EM {runs[a]['refined'][2]:.5f}"
        for a in runs if not isinstance(runs[a]["refined"], str)))
    per = []
    for a in runs:
        s = runs[a]["slope 4 (paper)"]
        if not isinstance(s, str):
            per.append(f"{a:g} deg EA {s[1]:.4f} EM {s[2]:.4f}")
    print("per strength, slope 4 (the paper's method): " + ", ".join(per))
    for n in notes:
        print("  - " + n)
    return notes


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--angles", type=float, nargs="+", default=list(ANGLES),
                    help="corner incidence angles (degrees) to spread the unstated strength over")
    ap.add_argument("--json", help="write all numbers to this JSON file (atomically)")
    args = ap.parse_args(argv)
    print("What the paper states, and is used here: " + "; ".join(f"{k} = {v}" for k, v in YANG2012_STATED.items()))
    print("What it does not state (so we show a spread, not a match): " + "; ".join(YANG2012_NOT_STATED))
    t0 = time.time()
    results = {}
    for kind in ("polynomial", "equidistant"):
        runs = {a: one_strength(kind, a) for a in args.angles}
        notes = report(kind, runs)
        results[kind] = {"runs": {str(a): v for a, v in runs.items()}, "notes": notes}
    print(f"\n{SIZE[0]}x{SIZE[1]} images, {time.time() - t0:.1f} s")
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
