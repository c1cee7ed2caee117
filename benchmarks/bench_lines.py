"""Target-free line correction: every method against the limit of its model, the paper and OpenCV.

1. Rendered grids (``benchmarks/line_truth.py``: an independent renderer, the lens inverse-mapped
   through its true function) of five distortion families at several strengths, each with two
   image conditions (noise sigma 2 grey levels + blur 0.7 px; noise 5 + blur 1.2), 640 x 480:
   ``refined`` (the default: model chosen by held-out lines) and the paper's ``slope`` with its
   baselines ``gradient`` and ``algebraic`` (the paper's 2-term polynomial) on the same sub-pixel
   ridge samples, and ``slope/minima``: the paper's method on the paper's grey-minimum samples
   (threshold halfway between paper and ink, since our ink is not the paper's black).
   EA / EM over radii against the true mapping, beside the *oracle* of the same model (the best that
   model can do on the lens) and the ratio; ``target`` says whether EA and EM are each within 1.5x
   the oracle, or within the oracle plus what the samples' noise allows (``noise allows``: the 95th
   percentile of EA / EM between the estimate and corrections drawn from its own coefficient
   covariance, ``line_truth.noise_allowance``; refined only);
   ``target in``: the same within the largest radius the extracted lines reach (``r lines``), with
   the oracle over the same radii (the image corners beyond the grid are extrapolated).
2. The paper's Tables 2-3 (its method's row) beside our polynomial and equidistant rows.
3. Real images (``../shared/data/ros_gmsl_mono``: a GMSL fisheye, 24 views of an 8 x 6 checkerboard):
   the board's rows and columns of corners (``cv2.findChessboardCorners`` + ``cornerSubPix``) are
   straight lines of the scene.  On the even views we estimate our target-free correction from
   those lines alone and ``cv2.fisheye.calibrate`` from the board (it also knows the board is a
   square grid); on the odd views (held out) the straightness of every corrected row / column is
   measured: RMS distance from its straight line over its length (scale free), median over lines.
   Also ours from every straight *edge* of six even views (board, ceiling, windows; the edge
   detector, curves rejected): no corner detection at all.  Ratios ours / OpenCV; times of both.

Run:  python benchmarks/bench_lines.py [--quick] [--data ../shared/data] [--json out.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import cv2
import numpy as np

import stereo_fisheye as sf

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import line_truth as lt  # noqa: E402

CASES = [("polynomial", 1.2), ("polynomial", 1.45), ("polynomial", 2.0), ("division", 1.45),
         ("equidistant", 40.0), ("equidistant", 55.0), ("equidistant", 70.0), ("equisolid", 55.0),
         ("equisolid", 70.0), ("stereographic", 55.0), ("stereographic", 70.0)]
QUICK = [("polynomial", 1.45), ("equidistant", 55.0), ("equisolid", 70.0)]
CONDITIONS = [(2.0, 0.7), (5.0, 1.2)]
# sub-samples per pixel side of the rendered truth: at 4 a line's edges snap to quarter pixels, which
# puts ~0.05 px of error into the images themselves (axis-aligned lines near the centre, where the
# snap is the same all along a line); at 12 the samples of a noise-free image lie 0.01-0.02 px from
# the true lines and the polynomial 1.45 estimate's EA drops from 4.7e-5 to 4e-6
SUPERSAMPLE = 12


def table(rows, header) -> str:
    cells = [[str(c) for c in r] for r in [header] + list(rows)]
    width = [max(len(r[i]) for r in cells) for i in range(len(header))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, width)) for r in cells)


def paper_tables():
    spec = importlib.util.spec_from_file_location("yang2012_tables", HERE.parent / "apps" / "yang2012_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.YANG2012_TABLES


def synthetic(cases, size):
    rows, out = [], []
    for fam, st in cases:
        for noise, blur in CONDITIONS:
            img, F, Rc = lt.render(fam, st, size, noise=noise, blur=blur, supersample=SUPERSAMPLE)
            thr = 0.5 * (float(np.percentile(img, 0.5)) + float(np.median(img)))
            runs = [("refined", "refined", {})] + [(m, m, {"detector": "ridge"}) for m in ("slope", "gradient", "algebraic")]
            runs.append(("slope/minima", "slope", {"threshold": thr}))
            for label, method, kw in runs:
                t0 = time.perf_counter()
                try:
                    c = sf.estimate_line_correction(img, method, **kw)
                except sf.StereoFisheyeError as exc:
                    rows.append([fam, st, f"{noise:g}/{blur:g}", label, "failed", str(exc)[:60]] + [""] * 8)
                    continue
                dt = time.perf_counter() - t0
                ea, em = lt.errors(c.factor, F, Rc)
                oa, om = lt.oracle(c.model, c.n_terms, F, Rc)
                ra, rm = ea / max(oa, 1e-300), em / max(om, 1e-300)
                # within the radius the lines reach (beyond it every model extrapolates)
                rs = c.info["max_sample_radius_px"]
                ea_in, em_in = lt.errors(c.factor, F, Rc, rs)
                oa_in, om_in = lt.oracle(c.model, c.n_terms, F, Rc, rs)
                allow = lt.noise_allowance(c, Rc) if method == "refined" else (0.0, 0.0)
                allow_in = lt.noise_allowance(c, Rc, rs) if method == "refined" else (0.0, 0.0)
                ok_in = lt.within_target(ea_in, em_in, oa_in, om_in, allow_in)
                ok = lt.within_target(ea, em, oa, om, allow)
                held = c.info.get("held_out_rms_px")
                rows.append([fam, st, f"{noise:g}/{blur:g}", label, f"{c.model[:4]}-{c.n_terms}",
                             f"{ea:.2e}", f"{em:.2e}", f"{oa:.2e}", f"{om:.2e}",
                             f"{ra:.2f}" if oa > 1e-9 else "-", f"{rm:.2f}" if om > 1e-9 else "-",
                             f"{allow[0]:.1e}/{allow[1]:.1e}",
                             "yes" if ok else "NO", f"{rs:.0f}", f"{em_in:.2e}", f"{om_in:.2e}", "yes" if ok_in else "NO",
                             "-" if held is None else f"{held:.3f}", f"{dt:.1f}"])
                out.append({"family": fam, "strength": st, "noise": noise, "blur": blur, "method": label,
                            "model": c.model, "n_terms": c.n_terms, "EA": ea, "EM": em, "oracle_EA": oa,
                            "oracle_EM": om, "allowance": allow, "allowance_in": allow_in, "target": ok, "held_out_rms_px": held, "seconds": dt,
                            "max_sample_radius_px": rs, "EA_in": ea_in, "EM_in": em_in, "oracle_EA_in": oa_in,
                            "oracle_EM_in": om_in, "target_in": ok_in})
        print(f"  {fam} {st:g} done", file=sys.stderr, flush=True)
    print(table(rows, ["family", "strength", "noise/blur", "method", "model", "EA", "EM", "oracle EA", "oracle EM",
                       "EA/or", "EM/or", "noise allows EA/EM", "target", "r lines", "EM in", "oracle EM in", "target in",
                       "held-out px", "s"]))
    return out


def paper_section(results):
    P = paper_tables()
    print("\nThe paper's method (Tables 2-3, its 'slope 4' row, columns A / B; strengths not stated) beside ours")
    for kind, fam in (("polynomial", "polynomial"), ("equidistant", "equidistant")):
        pa = P[kind]["slope 4 (paper)"]
        print(f"  {kind}: paper EA {pa[0][1]:.4f} / {pa[1][1]:.4f}, EM {pa[0][2]:.4f} / {pa[1][2]:.4f}")
        for r in results:
            if r["family"] == fam and r["method"] in ("refined", "slope"):
                below = r["EA"] < min(pa[0][1], pa[1][1]) and r["EM"] < min(pa[0][2], pa[1][2])
                print(f"    {r['method']:8s} strength {r['strength']:g} noise {r['noise']:g}: EA {r['EA']:.4f} "
                      f"EM {r['EM']:.4f} ({'below both columns' if below else 'NOT below both columns'})")


def board_lines(corners: np.ndarray, cols: int = 8, rows: int = 6) -> list[np.ndarray]:
    g = corners.reshape(rows, cols, 2)
    return [g[i] for i in range(rows)] + [g[:, j] for j in range(cols)]


def straightness(lines) -> float:
    """Median over lines of the RMS distance from the line's TLS fit over the line's length."""
    out = []
    for p in lines:
        p = p[np.all(np.isfinite(p), axis=1)]
        if len(p) < 3:
            continue
        m = p.mean(axis=0)
        _, sv, vt = np.linalg.svd(p - m, full_matrices=False)
        out.append(float(np.sqrt(np.mean(((p - m) @ vt[1]) ** 2)) / np.ptp((p - m) @ vt[0])))
    return float(np.median(out))


def real(data: Path):
    from stereo_fisheye.imaging.read import read_image
    from stereo_fisheye.io.files import list_images

    folder = data / "ros_gmsl_mono" / "images"
    if not folder.is_dir():
        print(f"\nreal images: {folder} not found, skipped")
        return None
    views = []
    files = []
    for f in list_images(folder):
        img = read_image(f)
        g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        ok, c = cv2.findChessboardCorners(g, (8, 6))
        if not ok:
            continue
        c = cv2.cornerSubPix(g, c, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
        views.append(c.reshape(-1, 2).astype(np.float64))
        files.append(f)
    h, w = g.shape
    train, test = views[0::2], views[1::2]
    train_lines = [ln for v in train for ln in board_lines(v)]
    test_lines = [ln for v in test for ln in board_lines(v)]
    rows = [["none", "-", "-", f"{1e3 * straightness(test_lines):.3f}", "-", "-"]]
    # OpenCV's fisheye calibration from the board on the training views
    obj = np.zeros((48, 1, 3), np.float64)
    obj[:, 0, :2] = np.mgrid[0:8, 0:6].T.reshape(-1, 2)
    # OpenCV's own initialisation fails on these views; start it from an equidistant guess
    # (180 degrees across the width) at the image centre
    f0 = w / np.pi
    K = np.array([[f0, 0, (w - 1) / 2], [0, f0, (h - 1) / 2], [0, 0, 1]])
    D = np.zeros((4, 1))
    t0 = time.perf_counter()
    try:
        rms, K, D, _, _ = cv2.fisheye.calibrate(
            [obj] * len(train), [v.reshape(-1, 1, 2) for v in train], (w, h), K, D,
            flags=cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10))
    except cv2.error as exc:
        print(f"\nreal images: cv2.fisheye.calibrate failed ({str(exc).strip().splitlines()[-1][:80]}); skipped")
        return None
    t_cv = time.perf_counter() - t0
    cv_lines = [cv2.fisheye.undistortPoints(ln.reshape(1, -1, 2), K, D).reshape(-1, 2) for ln in test_lines]
    s_cv = straightness(cv_lines)
    res = {"views": len(views), "opencv": s_cv, "opencv_s": t_cv}
    for label, kw in (("refined, image centre", {}), ("refined, centre estimated", {"center": "estimate"}),
                      ("refined, OpenCV's principal point", {"center": (K[0, 2], K[1, 2])}),
                      ("slope (paper), image centre", {"method": "slope"})):
        t0 = time.perf_counter()
        try:
            c = sf.estimate_line_correction(train_lines, image_size=(w, h), **kw)
        except sf.StereoFisheyeError as exc:
            rows.append([label, "failed", str(exc)[:50], "", "", ""])
            continue
        dt = time.perf_counter() - t0
        s = straightness([c.undistort_points(ln) for ln in test_lines])
        rows.append([label, f"{c.model}-{c.n_terms}", f"({c.center[0]:.1f}, {c.center[1]:.1f})", f"{1e3 * s:.3f}",
                     f"{s / s_cv:.2f}", f"{dt:.2f}"])
        res[label] = {"straightness": s, "model": c.model, "n_terms": c.n_terms, "seconds": dt,
                      "center": [float(v) for v in c.center]}
    # target-free for real: every straight edge the even views show (the board, the ceiling, the
    # windows), found by the edge detector; curves that stay bent are rejected
    t0 = time.perf_counter()
    lines_e, w_e = [], []
    for f in files[0::2][:6]:
        img = read_image(f)
        le, we = sf.lines.extract_lines(img, detector="edge", min_length=40.0, return_weights=True)
        lines_e += le
        w_e += we
    try:
        c = sf.estimate_line_correction(lines_e, weights=w_e, image_size=(w, h), reject_outliers=True)
        dt = time.perf_counter() - t0
        s = straightness([c.undistort_points(ln) for ln in test_lines])
        label = f"refined, scene edges of 6 even views ({len(lines_e)} lines, {c.info['lines_rejected']} rejected)"
        rows.append([label, f"{c.model}-{c.n_terms}", f"({c.center[0]:.1f}, {c.center[1]:.1f})", f"{1e3 * s:.3f}",
                     f"{s / s_cv:.2f}", f"{dt:.2f}"])
        res["scene edges"] = {"straightness": s, "model": c.model, "n_terms": c.n_terms, "seconds": dt,
                              "lines": len(lines_e), "rejected": c.info["lines_rejected"]}
    except sf.StereoFisheyeError as exc:
        rows.append(["refined, scene edges", "failed", str(exc)[:50], "", "", ""])
    rows.append(["OpenCV fisheye.calibrate (board)", "kannala-brandt 4", f"({K[0, 2]:.1f}, {K[1, 2]:.1f})",
                 f"{1e3 * s_cv:.3f}", "1.00", f"{t_cv:.2f}"])
    print(f"\nReal images ({folder}): {len(views)} views, {len(train_lines)} training lines (even views), "
          f"{len(test_lines)} held-out lines (odd views); straightness = median RMS / length x 1000")
    print(table(rows, ["correction", "model", "centre", "held-out straightness", "ratio to OpenCV", "s"]))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="three lenses only")
    ap.add_argument("--only", choices=("synthetic", "real"), help="run one part only")
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--data", default=str(HERE.parent.parent / "shared" / "data"))
    ap.add_argument("--json", help="write every number to this JSON file")
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    results = []
    if args.only != "real":
        print(f"Rendered grids {size[0]}x{size[1]}, spacing 40 px, lines 2 px wide (contrast 200 grey levels)")
        results = synthetic(QUICK if args.quick else CASES, size)
        summary(results)
    real_res = real(Path(args.data)) if args.only != "synthetic" else None
    if args.json:
        sf.write_json(args.json, {"synthetic": results, "real": real_res})
    return 0


def summary(results):
    n_ok = sum(r["target"] for r in results if r["method"] == "refined")
    n_ref = sum(r["method"] == "refined" for r in results)
    n_in = sum(r["target_in"] for r in results if r["method"] == "refined")
    print(f"\nrefined within target (EA and EM at most 1.5x the oracle of its model, or the oracle plus what the noise allows) "
          f"on {n_ok} of {n_ref} images over the whole image, on {n_in} of {n_ref} within the radius the lines reach "
          "('r lines'; the corners beyond it are extrapolated by every model)")
    paper_section(results)


if __name__ == "__main__":
    sys.exit(main())
