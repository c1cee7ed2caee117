"""End-to-end measurement benchmark: images -> calibrated rig -> measured distances, vs OpenCV.

The issue-6 set-up: the project's renderer, a 185 degree equisolid rig with a 12 cm baseline
(``synthetic.make_rig('equisolid', 185, SIZE)``), the paper's 9 x 7 circle grid (40 mm pitch).

ours
    Calibration pairs rendered and calibrated from the images (``sf.calibrate_rig``: detection,
    bias correction, joint adjustment); then every measurement pair (boards 0.3-0.8 m, rendered,
    never seen by the calibration) measured from its images with that rig (``sf.measure_pair``):
    distance errors between all centre pairs, and the share inside the reported 95 % interval.
ours, true rig
    The same measurement images with the true rig: what detection alone costs.
OpenCV
    The same pipeline through OpenCV fed *perfect* centres plus 0.05 px Gaussian noise (the true
    projections; no detection at all): ``cv2.fisheye.calibrate`` per camera (best possible initial
    K), ``cv2.fisheye.stereoCalibrate``, then ``cv2.fisheye.undistortPoints`` +
    ``cv2.triangulatePoints`` for the measurement pairs.  OpenCV works on the z = 1 plane, so points
    90 degrees or more off an axis are dropped for it.

Printed: mean / 95th percentile / max absolute distance error (mm), mean relative error (%), the
coverage of the reported 95 % interval, against the targets (mean <= 0.1 mm, p95 <= 0.4 mm).
Rendering is slow (1280 x 960 with supersampling): ``--cache DIR`` keeps the images for later runs.

    python benchmarks/bench_measure.py [--size 1280x960] [--calib-pairs 20] [--pairs 10] [--cache DIR]
                                       [--edge-supersample N]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import stereo_fisheye as sf
from stereo_fisheye.imaging.read import read_image
from stereo_fisheye.io.files import list_images
from stereo_fisheye.synthetic.render import RenderOptions, load_truth, make_dataset, make_rig, parse_size

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.012)
GOAL = {"mean": 0.1, "p95": 0.4}  # mm (issue 6)


def dataset(rig, n, seed, cache: Path | None, name: str, opts: RenderOptions, **pose_kw):
    """Rendered pairs (and their truth), from the cache folder when it holds them."""
    if cache is not None:
        d = cache / name
        truth = load_truth(d / "truth.json") if (d / "truth.json").exists() else None
        # images rendered with other options (or by an older renderer) are rendered again
        if truth is not None and truth.get("render") == opts.record() and len(list_images(d / "left")) == n:
            imgs = [(read_image(d / "left" / v["name"]), read_image(d / "right" / v["name"]))
                    for v in truth["views"]]
            return truth, imgs
        ds = make_dataset(rig, TARGET, n, out_dir=d, options=opts, seed=seed, **pose_kw)
    else:
        ds = make_dataset(rig, TARGET, n, options=opts, seed=seed, **pose_kw)
    return ds.truth, ds.images


def true_pixels(truth, i, side):
    v = truth["views"][i][side]
    q = np.array([[np.nan, np.nan] if p is None else p for p in v["points"]], float)
    return q, np.array(v["visible"], bool)


def distance_errors(X, ids):
    P = TARGET.points()[ids]
    i, j = np.triu_indices(len(ids), 1)
    dm = np.linalg.norm(X[i] - X[j], axis=1)
    dt = np.linalg.norm(P[i] - P[j], axis=1)
    return dm - dt, dt


def stats(err_m, true_m, sig_m=None) -> dict:
    a = 1e3 * np.abs(err_m)
    out = {"n": a.size, "mean": a.mean(), "p95": np.percentile(a, 95), "max": a.max(),
           "pct": 100 * np.mean(np.abs(err_m) / true_m)}
    if sig_m is not None:
        out["cov"] = 100 * np.mean(np.abs(err_m) <= 1.96 * sig_m)
    return out


def opencv(rig, cal_truth, meas_truth, noise, rng):
    """cv2.fisheye calibration + triangulation on perfect centres plus noise (points < 90 deg)."""
    import cv2

    def theta(p):
        return np.degrees(np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2]))

    def views(truth, i):
        R = np.array(truth["views"][i]["board_in_cam"]["R"])
        t = np.array(truth["views"][i]["board_in_cam"]["t"])
        pl = TARGET.points() @ R.T + t
        ok_l = theta(pl) < 89.0
        ok_r = theta(rig.to_right(pl)) < 89.0
        ql, vl = true_pixels(truth, i, "left")
        qr, vr = true_pixels(truth, i, "right")
        return ql + rng.normal(0, noise, ql.shape), qr + rng.normal(0, noise, qr.shape), vl & ok_l, vr & ok_r

    obj_l, img_l, obj_r, img_r, obj_s, s_l, s_r = [], [], [], [], [], [], []
    for i in range(len(cal_truth["views"])):
        ql, qr, ml, mr = views(cal_truth, i)
        for m, q, o, im in ((ml, ql, obj_l, img_l), (mr, qr, obj_r, img_r)):
            if m.sum() >= 6:
                o.append(TARGET.points()[m].reshape(-1, 1, 3))
                im.append(q[m].reshape(-1, 1, 2))
        both = ml & mr
        if both.sum() >= 6:
            obj_s.append(TARGET.points()[both].reshape(-1, 1, 3))
            s_l.append(ql[both].reshape(-1, 1, 2))
            s_r.append(qr[both].reshape(-1, 1, 2))
    # OpenCV 5.1's fisheye.stereoCalibrate fails ("total number of matrix elements is not
    # divisible ...") unless every view has the same number of points: keep the views with at least
    # 20 common points and a seeded random subset of the same size of each
    keep = [k for k in range(len(obj_s)) if len(obj_s[k]) >= 20]
    n_min = min(len(obj_s[k]) for k in keep)
    sub = [np.sort(rng.choice(len(obj_s[k]), n_min, replace=False)) for k in keep]
    obj_s = [obj_s[k][s] for k, s in zip(keep, sub)]
    s_l = [s_l[k][s] for k, s in zip(keep, sub)]
    s_r = [s_r[k][s] for k, s in zip(keep, sub)]
    size = rig.left.image_size
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    KD = {}
    for side, cam, o, im in (("left", rig.left, obj_l, img_l), ("right", rig.right, obj_r, img_r)):
        fx, fy = cam.focal_pixels()
        K0 = np.array([[fx, 0, cam.param("u0")], [0, fy, cam.param("v0")], [0, 0, 1.0]])
        _, K, D, _, _ = cv2.fisheye.calibrate(o, im, size, K0, np.zeros(4), flags=flags, criteria=crit)
        KD[side] = (K, D)
    res = cv2.fisheye.stereoCalibrate(obj_s, s_l, s_r, *KD["left"], *KD["right"], size,
                                      flags=cv2.fisheye.CALIB_FIX_INTRINSIC, criteria=crit)
    R, t = res[5], np.ravel(res[6])
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([R, t[:, None]])
    errs, trues = [], []
    for i in range(len(meas_truth["views"])):
        ql, qr, ml, mr = views(meas_truth, i)
        m = np.flatnonzero(ml & mr)
        ul = cv2.fisheye.undistortPoints(ql[m].reshape(-1, 1, 2), *KD["left"]).reshape(-1, 2)
        ur = cv2.fisheye.undistortPoints(qr[m].reshape(-1, 1, 2), *KD["right"]).reshape(-1, 2)
        H = cv2.triangulatePoints(P1, P2, ul.T, ur.T)
        X = (H[:3] / H[3]).T
        e, d = distance_errors(X, m)
        errs.append(e)
        trues.append(d)
    return np.concatenate(errs), np.concatenate(trues)


def measure_all(rig, truth, images):
    errs, trues, sigs, fails = [], [], [], []
    for i, (L, R) in enumerate(images):
        try:
            m = sf.measure_pair(rig, L, R, TARGET, collinearity=False, names=(f"left {i}", f"right {i}"))
        except sf.StereoFisheyeError as exc:
            fails.append(f"{i}: {exc}")
            continue
        errs.append(m.distances["error_m"])
        trues.append(m.distances["true_m"])
        sigs.append(m.distances["sigma_m"])
    return np.concatenate(errs), np.concatenate(trues), np.concatenate(sigs), fails


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="1280x960")
    ap.add_argument("--calib-pairs", type=int, default=20)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--noise", type=float, default=0.05, help="OpenCV's centre noise (px), default 0.05")
    ap.add_argument("--cache", help="folder keeping the rendered images between runs")
    ap.add_argument("--seed", type=int, default=6)
    ap.add_argument("--edge-supersample", type=int, default=RenderOptions().edge_supersample,
                    help="renderer's samples per axis on edge pixels (0: the regular 3 x 3 grid alone, whose "
                         "coherent edge quantisation costs ~0.02 px per centre)")
    a = ap.parse_args(argv)
    size = parse_size(a.size)
    cache = Path(a.cache) if a.cache else None
    rig = make_rig("equisolid", 185.0, size, 0.12, seed=a.seed)
    opts = RenderOptions(edge_supersample=a.edge_supersample)
    tag = f"{size[0]}x{size[1]}_s{a.seed}" + ("" if a.edge_supersample == RenderOptions().edge_supersample else f"_e{a.edge_supersample}")
    t0 = time.perf_counter()
    cal_truth, cal_imgs = dataset(rig, a.calib_pairs, a.seed + 100, cache, f"calib_{tag}_{a.calib_pairs}", opts,
                                  distance=(0.2, 0.6), full=False, max_theta=0.97 * 185 / 2)
    meas_truth, meas_imgs = dataset(rig, a.pairs, a.seed + 200, cache, f"measure_{tag}_{a.pairs}", opts,
                                    distance=(0.3, 0.8))
    print(f"rendered / loaded {a.calib_pairs} calibration and {a.pairs} measurement pairs at {size[0]}x{size[1]} "
          f"in {time.perf_counter() - t0:.0f} s; target {TARGET}")
    t0 = time.perf_counter()
    cal = sf.calibrate_rig([p[0] for p in cal_imgs], [p[1] for p in cal_imgs], TARGET)
    t_cal = time.perf_counter() - t0
    print(f"calibrated from images in {t_cal:.0f} s: rms {cal.rms:.4f} px, baseline {1e3 * cal.rig.baseline:.3f} mm "
          f"(true {1e3 * rig.baseline:.3f})")
    hdr = f"{'pipeline':<50}{'distances':>10}{'mean mm':>9}{'p95 mm':>9}{'max mm':>9}{'mean %':>9}{'in 95%':>8}"
    print(hdr)
    print("-" * len(hdr))
    rows = []

    def row(name, st, fl):
        rows.append(st)
        cov = f"{st['cov']:7.1f}%" if "cov" in st else f"{'-':>8}"
        print(f"{name:<50}{st['n']:>10}{st['mean']:9.4f}{st['p95']:9.4f}{st['max']:9.3f}{st['pct']:9.4f}{cov}"
              + (f"   ({len(fl)} pairs failed: {fl})" if fl else ""), flush=True)

    t0 = time.perf_counter()
    e, d, s, fails = measure_all(cal.rig, meas_truth, meas_imgs)
    t_meas = time.perf_counter() - t0
    row("ours: images, rig calibrated from images", stats(e, d, s), fails)
    e, d, s, fails2 = measure_all(rig, meas_truth, meas_imgs)
    row("ours: images, true rig", stats(e, d, s), fails2)
    rng = np.random.default_rng(a.seed)
    e, d = opencv(rig, cal_truth, meas_truth, a.noise, rng)
    row(f"OpenCV: perfect centres + {a.noise} px (pts < 89 deg)", stats(e, d), [])
    ours, cv = rows[0], rows[2]
    print(f"targets: mean <= {GOAL['mean']} mm: {'ok' if ours['mean'] <= GOAL['mean'] else 'MISSED'}; "
          f"p95 <= {GOAL['p95']} mm: {'ok' if ours['p95'] <= GOAL['p95'] else 'MISSED'}; "
          f"coverage in 90-98 %: {'ok' if 90 <= ours.get('cov', 0) <= 98 else 'MISSED'}")
    print(f"ratio OpenCV / ours: mean {cv['mean'] / ours['mean']:.1f}x, max {cv['max'] / ours['max']:.1f}x; "
          f"measuring took {t_meas / max(1, a.pairs):.2f} s per pair")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
