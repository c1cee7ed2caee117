"""Real fisheye captures: our detection and calibration against OpenCV's on the same corners.

Data: the GMSL fisheye sets in ``../shared/data`` (800 x 503 grey, checkerboard 8 x 6 inner corners;
see their SOURCE.md).  For each set the program

1. detects every image with ``sf.detect_checkerboard`` and with OpenCV's usual recipe
   (``cv2.findChessboardCorners`` + ``cv2.cornerSubPix`` 11 x 11) — images found, time per image
   (each image's fastest of ``--repeat`` passes, default 3, the two detectors interleaved);
2. calibrates one camera (mono set; and each side of the stereo set) with ``sf.calibrate_camera``
   (kannala_brandt, 5 terms) and with ``cv2.fisheye.calibrate`` (the same polynomial family:
   theta (1 + k1 theta^2 + ... + k4 theta^8)) **on the same corners**: ours; and OpenCV's
   calibrator fed our inlier corners, so both rms values (sqrt(mean |e|^2), recomputed here for
   OpenCV from its own poses) are over identical points; also both calibrators on OpenCV's corners;
3. cross-validates: each calibrator on the even and on the odd views, the two halves compared with
   ``sf.compare_cameras`` (fitted rotation, rays up to the smaller observed angle) and, for ours,
   the difference their stated covariances predict, beside what the formal ones predict; then
   ``--splits`` random halves (default 8) for the same check on more than one split;
4. stereo: ``sf.calibrate_rig`` against ``cv2.fisheye.stereoCalibrate`` (intrinsics seeded from its
   mono fits) on the pairs both sides detect, with the ids both sides see; rms, baseline, rotation;
5. compares our cameras with the calibrations the data set's source published (reference/).

Prints every figure with the ratio ours / OpenCV; ``--json`` also writes them.

Run:  python benchmarks/bench_real.py [--data ../shared/data] [--json out.json] [--splits 8]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

import stereo_fisheye as sf
from stereo_fisheye.geometry.so3 import rotation_vector
from stereo_fisheye.imaging.read import read_image
from stereo_fisheye.io.files import list_images, write_json

REPO = Path(__file__).resolve().parents[1]
TARGET_FILE = REPO / "calibration" / "targets" / "gmsl_checkerboard_8x6.yaml"
OURS: dict = {}  # extra keyword arguments of our calibrators (--board-warp)
CRIT = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)


def cv_detect(img, target):
    ok, c = cv2.findChessboardCorners(img, (target.cols, target.rows),
                                      flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    return cv2.cornerSubPix(img, c, (5, 5), (-1, -1), CRIT).reshape(-1, 2)


def relabel(cv_pts, ours):
    """OpenCV's corners with our ids (nearest of our corners within 3 px), or None."""
    if cv_pts is None or ours is None:
        return None
    from scipy.spatial import cKDTree

    d, i = cKDTree(ours.points).query(cv_pts)
    keep = d < 3.0
    if keep.sum() < 0.9 * len(cv_pts) or len(np.unique(i[keep])) != keep.sum():
        return None
    return sf.Detection(cv_pts[keep], ours.ids[i[keep]], ours.image_size)


REPEAT = 3  # timed passes over a set (--repeat)


def detect_set(paths, target):
    """Both detectors on every image; the time per image is each side's fastest of ``REPEAT``
    passes, the two sides interleaved image by image (a change of the machine's load hits both)."""
    imgs = [read_image(p, grey=True) for p in paths]
    sf.detect_checkerboard(imgs[0], target)  # untimed first calls: imports and first-use set-up
    cv_detect(imgs[0], target)
    t_o = np.full((REPEAT, len(imgs)), np.inf)
    t_c = np.full((REPEAT, len(imgs)), np.inf)
    ours, cvc = [], []  # the first pass's results
    for r in range(REPEAT):
        for i, im in enumerate(imgs):
            t0 = time.perf_counter()
            d = sf.detect_checkerboard(im, target)
            t1 = time.perf_counter()
            c = cv_detect(im, target)
            t_o[r, i], t_c[r, i] = t1 - t0, time.perf_counter() - t1
            if r == 0:
                ours.append(d)
                cvc.append(c)
    t_ours, t_cv = float(t_o.min(0).mean()), float(t_c.min(0).mean())
    theirs = [relabel(c, o) for c, o in zip(cvc, ours)]
    return imgs, ours, theirs, t_ours, t_cv, sum(c is not None for c in cvc)


def inliers(cal, dets):
    """The detections restricted to the points our calibration kept (None for dropped views)."""
    out = [None] * len(dets)
    for i, r in enumerate(cal.residuals):
        if r is None or dets[i] is None:
            continue
        m = np.isin(dets[i].ids, np.asarray(r[0]))
        out[i] = dets[i].subset(m)
    return out


def cv_fisheye_calibrate(dets, target, size, guess=None):
    """cv2.fisheye.calibrate on the given detections; rms recomputed from its own poses.

    OpenCV's own initialisation fails on some real view sets ("too few image points can be
    undistorted"); then it is retried from ``guess`` (OpenCV's own fit to all views), and the result
    says so.  Returns None when both fail."""
    views = [d for d in dets if d is not None and len(d) >= 6]
    obj = [target.points()[d.ids].reshape(-1, 1, 3).astype(np.float64) for d in views]
    img = [d.points.reshape(-1, 1, 2).astype(np.float64) for d in views]
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    t0 = time.perf_counter()
    note = ""
    try:
        rms_cv, K, D, rv, tv = cv2.fisheye.calibrate(obj, img, size, np.eye(3), np.zeros(4), flags=flags, criteria=crit)
    except cv2.error as exc:
        if guess is None:
            print(f"  cv2.fisheye.calibrate failed: {str(exc).strip().splitlines()[-2][:100]}")
            return None
        note = "OpenCV's own initialisation failed; started from its full-set fit"
        try:
            rms_cv, K, D, rv, tv = cv2.fisheye.calibrate(obj, img, size, guess["K"].copy(), guess["D"].reshape(4, 1).copy(),
                                                         flags=flags | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
        except cv2.error as exc2:
            print(f"  cv2.fisheye.calibrate failed twice: {str(exc2).strip().splitlines()[-2][:100]}")
            return None
    dt = time.perf_counter() - t0
    e2 = []
    for o, q, r, t in zip(obj, img, rv, tv):
        p, _ = cv2.fisheye.projectPoints(o, r, t, K, D)
        e2.append(((p - q).reshape(-1, 2) ** 2).sum(1))
    rms = float(np.sqrt(np.mean(np.concatenate(e2))))
    cam = sf.CameraModel.from_opencv_fisheye(K, D.ravel(), size)
    return {"camera": cam, "rms": rms, "rms_reported": float(rms_cv), "n": int(sum(len(x) for x in e2)),
            "views": len(views), "time_s": dt, "K": K, "D": D.ravel(), "note": note}


def deflection_text(info: dict) -> str:
    """The fitted board deflection (--board-warp), "" when the board was taken flat."""
    d = info.get("board_deflection")
    if not d:
        return ""
    s = d.get("std_mm") or [float("nan")] * 2
    return f"board deflection (ours): c_x {d['c_mm'][0]:.3f} +- {s[0]:.3f} mm, c_y {d['c_mm'][1]:.3f} +- {s[1]:.3f} mm"


def ours_calibrate(dets, target, names):
    t0 = time.perf_counter()
    cal = sf.calibrate_camera(dets, target, names=names, **OURS)
    return cal, time.perf_counter() - t0


def compare_halves(a, b) -> tuple:
    """compare_cameras of two half calibrations with their stated and with their formal covariances."""
    from stereo_fisheye.calibrate.results import _with_covariance

    tmax = min(a.info["theta_max_observed_deg"], b.info["theta_max_observed_deg"])
    c = sf.compare_cameras(a.camera, b.camera, theta_max_deg=tmax)
    cf = sf.compare_cameras(_with_covariance(a.camera, a.covariance_formal),
                            _with_covariance(b.camera, b.covariance_formal), theta_max_deg=tmax)
    return c, cf, tmax


def halves(dets, target, names, guess):
    """Both calibrators on even and odd views; the halves compared."""
    out = {}
    a, _ = ours_calibrate(dets[0::2], target, names[0::2])
    b, _ = ours_calibrate(dets[1::2], target, names[1::2])
    c, cf, tmax = compare_halves(a, b)
    out["ours"] = {**c.summary(), "within_uncertainty": c.within_uncertainty(), "formal": cf.consistency,
                   "within_formal": cf.within_uncertainty(),
                   "inflation": [x.info["uncertainty"]["max_variance_ratio"] for x in (a, b)],
                   "std_ratio": [x.info["uncertainty"]["std_ratio"] for x in (a, b)]}
    size = dets[next(i for i, d in enumerate(dets) if d is not None)].image_size
    ca = cv_fisheye_calibrate(inliers(a, dets[0::2]), target, size, guess)
    cb = cv_fisheye_calibrate(inliers(b, dets[1::2]), target, size, guess)
    if ca is None or cb is None:
        out["opencv"] = None
        return out
    c2 = sf.compare_cameras(ca["camera"], cb["camera"], theta_max_deg=tmax)
    out["opencv"] = {**c2.summary(), "note": "; ".join(sorted({ca["note"], cb["note"]} - {""}))}
    return out


def random_splits(dets, target, k: int, seed: int = 1) -> dict:
    """Ours on ``k`` random halves of the views: the halves compared, stated vs formal covariances."""
    rng = np.random.default_rng(seed)
    views = [d for d in dets if d is not None]
    n = len(views)
    rows = []
    for _ in range(k):
        p = rng.permutation(n)
        a = sf.calibrate_camera([views[i] for i in np.sort(p[: n // 2])], target, **OURS)
        b = sf.calibrate_camera([views[i] for i in np.sort(p[n // 2:])], target, **OURS)
        c, cf, _ = compare_halves(a, b)
        rows.append([c.consistency["mean_chi2"], cf.consistency["mean_chi2"], c.consistency["frac_within_95"],
                     cf.consistency["frac_within_95"]])
    r = np.array(rows)
    return {"n": k, "mean_chi2_stated": float(r[:, 0].mean()), "median_chi2_stated": float(np.median(r[:, 0])),
            "mean_chi2_formal": float(r[:, 1].mean()), "median_chi2_formal": float(np.median(r[:, 1])),
            "frac_within_95_stated": float(r[:, 2].mean()), "frac_within_95_formal": float(r[:, 3].mean()),
            "chi2_stated": r[:, 0].tolist()}


def mono_section(label, paths, target, report, splits: int = 0):
    print(f"\n=== {label}: {len(paths)} images")
    imgs, ours, theirs, t_o, t_c, n_cv = detect_set(paths, target)
    names = [Path(p).name for p in paths]
    n_o = sum(d is not None for d in ours)
    print(f"detection: ours {n_o}/{len(paths)} images, {1000 * t_o:.1f} ms/image; OpenCV {n_cv}/{len(paths)}, "
          f"{1000 * t_c:.1f} ms/image (ratio {t_o / t_c:.2f})")
    cal, t_cal = ours_calibrate(ours, target, names)
    same = inliers(cal, ours)
    cv_same = cv_fisheye_calibrate(same, target, cal.camera.image_size)
    cv_all = cv_fisheye_calibrate(ours, target, cal.camera.image_size)
    rows = [
        ["ours, our corners (inliers)", f"{cal.rms:.4f}", sum(v["n"] for v in cal.per_view), cal.n_views, f"{t_cal:.2f}"],
        ["cv2.fisheye, the same points", f"{cv_same['rms']:.4f}", cv_same["n"], cv_same["views"], f"{cv_same['time_s']:.2f}"],
        ["cv2.fisheye, all our corners", f"{cv_all['rms']:.4f}", cv_all["n"], cv_all["views"], f"{cv_all['time_s']:.2f}"],
    ]
    if deflection_text(cal.info):
        print(deflection_text(cal.info))
    th = [d for d in theirs]
    if sum(d is not None for d in th) >= 3:
        cal_t, _ = ours_calibrate(th, target, names)
        cv_t = cv_fisheye_calibrate(inliers(cal_t, th), target, cal.camera.image_size)
        rows += [["ours, OpenCV's corners (inliers)", f"{cal_t.rms:.4f}", sum(v["n"] for v in cal_t.per_view),
                  cal_t.n_views, "-"],
                 ["cv2.fisheye, the same points", f"{cv_t['rms']:.4f}", cv_t["n"], cv_t["views"], "-"]]
        # the two detectors on identical views and ids (inliers of both), no further rejection
        a_in, b_in = inliers(cal, ours), inliers(cal_t, th)
        da, db = [], []
        for x, y in zip(a_in, b_in):
            if x is None or y is None:
                da.append(None)
                db.append(None)
                continue
            ids = np.intersect1d(x.ids, y.ids)
            da.append(x.subset(np.isin(x.ids, ids)))
            db.append(y.subset(np.isin(y.ids, ids)))
        ca = sf.calibrate_camera(da, target, names=names, outlier_k=1e6, **OURS)
        cb_ = sf.calibrate_camera(db, target, names=names, outlier_k=1e6, **OURS)
        rows += [["detectors on identical ids: ours", f"{ca.rms:.4f}", sum(v["n"] for v in ca.per_view), ca.n_views, "-"],
                 ["detectors on identical ids: OpenCV", f"{cb_.rms:.4f}", sum(v["n"] for v in cb_.per_view),
                  cb_.n_views, "-"]]
        report.setdefault("detectors_identical_ids", {})[label] = {"ours": ca.rms, "opencv": cb_.rms}
    from stereo_fisheye.cli.common import table

    print(table(rows, ["calibration", "rms px", "points", "views", "time s"]))
    print(f"rms ratio ours / cv2.fisheye on identical points: {cal.rms / cv_same['rms']:.3f}")
    rej = [r for r in cal.rejected if r.get("ids") is None]
    print(f"views rejected by ours: {len(rej)}" + "".join(f"\n  {r['view']}: {r['reason']}" for r in rej))
    diff = sf.compare_cameras(cal.camera, cv_same["camera"], theta_max_deg=cal.info["theta_max_observed_deg"])
    print(f"ours vs cv2.fisheye (same points): {diff.rms:.3f} px rms apart (max {diff.max:.3f})")
    hv = halves(ours, target, names, cv_all)
    o, c = hv["ours"], hv["opencv"]
    print(f"cross-validation (even / odd halves, fitted rotation): ours {o['rms_px']:.3f} px rms "
          f"(p95 {o['p95_px']:.3f}); " + ("cv2.fisheye failed" if c is None else
                                          f"cv2.fisheye {c['rms_px']:.3f} px rms (p95 {c['p95_px']:.3f}); ratio "
                                          f"{o['rms_px'] / c['rms_px']:.2f}" + (f" ({c['note']})" if c['note'] else "")))
    if o.get("consistency"):
        for what, k, ok in (("stated", o["consistency"], o["within_uncertainty"]),
                            ("formal", o["formal"], o["within_formal"])):
            print(f"  ours, {what} covariances: expected {k['median_sigma_px']:.3f} px (median sigma), mean chi2 "
                  f"{k['mean_chi2']:.2f} (2 if right), {100 * k['frac_within_95']:.0f} % within 95 %: "
                  f"{'within' if ok else 'NOT within'} the {what} uncertainty")
        print(f"  stated / formal: largest variance ratio {o['inflation'][0]:.3g} / {o['inflation'][1]:.3g} (halves), "
              f"std ratio {min(min(r.values()) for r in o['std_ratio']):.2f}-{max(max(r.values()) for r in o['std_ratio']):.2f}")
    if splits:
        rs = random_splits(ours, target, splits)
        print(f"  {splits} random halves: mean chi2 stated {rs['mean_chi2_stated']:.2f} (median "
              f"{rs['median_chi2_stated']:.2f}), formal {rs['mean_chi2_formal']:.2f} (median {rs['median_chi2_formal']:.2f}); "
              f"within 95 %: stated {100 * rs['frac_within_95_stated']:.0f} %, formal {100 * rs['frac_within_95_formal']:.0f} %")
        hv["random_splits"] = rs
    report[label] = {
        "detect_ms": {"ours": 1000 * t_o, "opencv": 1000 * t_c}, "found": {"ours": n_o, "opencv": n_cv},
        "rms": {"ours": cal.rms, "opencv_same_points": cv_same["rms"], "opencv_all_corners": cv_all["rms"]},
        "time_s": {"ours": t_cal, "opencv": cv_same["time_s"]}, "halves": hv,
        "rejected_views": [r["view"] for r in rej], "board_deflection": cal.info.get("board_deflection"),
    }
    return cal, ours, cv_same


def stereo_section(data, target, report, cals):
    from stereo_fisheye.io.pairs import pair_files

    pairing = pair_files(data / "ros_gmsl_stereo" / "left", data / "ros_gmsl_stereo" / "right")
    by_l = dict(zip((p.name for p in list_images(data / "ros_gmsl_stereo" / "left")), cals["left"][1]))
    by_r = dict(zip((p.name for p in list_images(data / "ros_gmsl_stereo" / "right")), cals["right"][1]))
    dl = [by_l[a.name] for a, _ in pairing.pairs]
    dr = [by_r[b.name] for _, b in pairing.pairs]
    names = [p.name for p, _ in pairing.pairs]
    print(f"\n=== stereo: {len(names)} pairs")
    t0 = time.perf_counter()
    rc = sf.calibrate_rig(dl, dr, target, names=names, **OURS)
    t_ours = time.perf_counter() - t0
    size = rc.rig.left.image_size
    cl, cr = cals["left"][2], cals["right"][2]
    # OpenCV (a) on every pair both sides detect, ids both see; (b) on the pairs and points our joint
    # solution kept (the same points), intrinsics from cv2.fisheye.calibrate on those points
    all_l, all_r = dl, dr
    kept_l, kept_r = inliers(rc.left, dl), inliers(rc.right, dr)
    flagged = {r["index"] for r in rc.rejected if r.get("ids") is None and "index" in r}
    kept_l = [None if i in flagged else d for i, d in enumerate(kept_l)]
    runs = {}
    for key, (A, B) in {"every pair": (all_l, all_r), "our kept pairs, whole boards": (kept_l, kept_r)}.items():
        obj, il, ir = [], [], []
        for a, b in zip(A, B):
            if a is None or b is None:
                continue
            ids, pa, pb = a.common(b)
            # cv2.fisheye.stereoCalibrate (OpenCV 5.1) fails unless every pair has the same number of
            # points ("not divisible by the new number of rows"): whole boards only
            if len(ids) != target.n_points:
                continue
            obj.append(target.points()[ids].reshape(-1, 1, 3))
            il.append(pa.reshape(-1, 1, 2))
            ir.append(pb.reshape(-1, 1, 2))
        if key == "every pair":
            gl, gr = cl, cr
        else:
            gl = cv_fisheye_calibrate(kept_l, target, size, cl) or cl
            gr = cv_fisheye_calibrate(kept_r, target, size, cr) or cr
        for fl_name, fl in (("fixed intrinsics", cv2.fisheye.CALIB_FIX_INTRINSIC),
                            ("intrinsics refined", cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
                             | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW)):
            t0 = time.perf_counter()
            try:
                res = cv2.fisheye.stereoCalibrate(obj, il, ir, gl["K"].copy(), gl["D"].reshape(4, 1).copy(),
                                                  gr["K"].copy(), gr["D"].reshape(4, 1).copy(), size, flags=fl,
                                                  criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12))
                R_cv, T_cv = res[5], res[6]
                ang = float(np.degrees(np.linalg.norm(rotation_vector(rc.rig.R @ np.asarray(R_cv).T))))
                runs[f"{key}, {fl_name}"] = {"rms": float(res[0]), "pairs": len(obj), "points": int(sum(len(o) for o in obj)),
                                            "baseline_mm": float(1000 * np.linalg.norm(T_cv)), "rotation_diff_deg": ang,
                                            "time_s": time.perf_counter() - t0}
            except cv2.error as exc:
                runs[f"{key}, {fl_name}"] = {"error": str(exc).strip().splitlines()[-1][:100]}
    from stereo_fisheye.cli.common import table

    print(f"ours: rms {rc.rms:.4f} px (left {rc.left.rms:.4f}, right {rc.right.rms:.4f}) over {len(rc.per_view)} pairs, "
          f"baseline {1000 * rc.rig.baseline:.2f} mm, {t_ours:.1f} s (detection not included)")
    if deflection_text(rc.info):
        print(deflection_text(rc.info))
    rows = []
    for k, v in runs.items():
        if "error" in v:
            rows.append([k, "failed", "-", "-", "-", "-", v["error"]])
        else:
            rows.append([k, f"{v['rms']:.4f}", v["pairs"], v["points"], f"{v['baseline_mm']:.2f}",
                         f"{v['rotation_diff_deg']:.3f}", f"{v['time_s']:.2f}"])
    print(table(rows, ["cv2.fisheye.stereoCalibrate on", "rms px", "pairs", "points", "baseline mm",
                       "R vs ours deg", "time s"]))
    # ours on exactly those points (no further rejection)
    sel_l, sel_r = [], []
    for a, b in zip(kept_l, kept_r):
        ok = a is not None and b is not None and len(a.common(b)[0]) == target.n_points
        sel_l.append(a if ok else None)
        sel_r.append(b if ok else None)
    t0 = time.perf_counter()
    rc_same = sf.calibrate_rig(sel_l, sel_r, target, names=names, outlier_k=1e6, **OURS)
    t_same = time.perf_counter() - t0
    n_same = sum(v.get("n_left", 0) + v.get("n_right", 0) for v in rc_same.per_view)
    print(f"ours on the same {sum(a is not None for a in sel_l)} pairs / {n_same} points (no rejection): rms "
          f"{rc_same.rms:.4f} px, baseline {1000 * rc_same.rig.baseline:.2f} mm, {t_same:.2f} s")
    runs["ours, same points"] = {"rms": rc_same.rms, "points": n_same, "baseline_mm": 1000 * rc_same.rig.baseline,
                                 "time_s": t_same}
    same = runs.get("our kept pairs, whole boards, intrinsics refined", {})
    if "rms" in same:
        print(f"rms ratio ours / cv2.fisheye.stereoCalibrate on identical points: {rc_same.rms / same['rms']:.3f}; "
              f"wall time ratio {t_same / same['time_s']:.2f}")
    if "rms" in same:
        print(f"rms ratio ours (all kept points) / OpenCV (kept pairs, whole boards, intrinsics refined): "
              f"{rc.rms / same['rms']:.3f}")
    rms_cv = same.get("rms", float("nan"))
    T_cv = np.array([same.get("baseline_mm", float("nan")) / 1000, 0, 0])
    t_cv = same.get("time_s", float("nan"))
    ang = same.get("rotation_diff_deg", float("nan"))
    rej = [r for r in rc.rejected if r.get("ids") is None]
    print(f"whole views and pairs set aside by ours: {len(rej)}"
          + "".join(f"\n  {r.get('side', '')} {r['view']}: {r['reason']}" for r in rej))
    report["stereo"] = {"rms": {"ours": rc.rms, "opencv": rms_cv}, "baseline_mm": {"ours": 1000 * rc.rig.baseline,
                        "opencv": float(1000 * np.linalg.norm(T_cv))}, "time_s": {"ours": t_ours, "opencv": t_cv},
                        "flagged": [r["view"] for r in rej], "rotation_diff_deg": ang, "opencv_runs": runs,
                        "board_deflection": rc.info.get("board_deflection")}
    return rc


def reference_section(data, report, cals, rc):
    ref = data / "ros_gmsl_stereo" / "reference"
    print("\n=== against the source's published calibrations (fitted rotation, rays up to the observed angle)")
    rows = []
    for side in ("left", "right"):
        mine = rc.rig.left if side == "left" else rc.rig.right
        tmax = (rc.left if side == "left" else rc.right).info.get("theta_max_observed_deg", 80.0)
        refcam = sf.import_camera(ref / f"{side}.yaml")
        st = sf.import_camera(ref / "cam_stereo.yml", image_size=mine.image_size)
        c1 = sf.compare_cameras(mine, refcam, theta_max_deg=tmax)
        c2 = sf.compare_cameras(mine, st.left if side == "left" else st.right, theta_max_deg=tmax)
        c3 = sf.compare_cameras(mine, cals[side][2]["camera"], theta_max_deg=tmax)
        rows.append([side, f"{c1.rms:.3f}", f"{c2.rms:.3f}", f"{c3.rms:.3f}"])
    from stereo_fisheye.cli.common import table

    print(table(rows, ["camera", "vs left/right.yaml rms px", "vs cam_stereo.yml", "vs cv2.fisheye here"]))
    report["reference"] = rows


def main(argv=None) -> int:
    global REPEAT
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    ap.add_argument("--json", help="write the figures as JSON")
    ap.add_argument("--splits", type=int, default=8, help="random halves for the uncertainty check (0: none)")
    ap.add_argument("--repeat", type=int, default=REPEAT, help="timed detection passes (the fastest counts)")
    ap.add_argument("--board-warp", action="store_true", help="ours fits the board's deflection (board_warp=True)")
    args = ap.parse_args(argv)
    if args.board_warp:
        OURS["board_warp"] = True
    REPEAT = max(1, args.repeat)
    data = Path(args.data)
    if not (data / "ros_gmsl_mono").is_dir():
        print(f"no real data at {data} (expected ros_gmsl_mono/ and ros_gmsl_stereo/)", file=sys.stderr)
        return 2
    target = sf.load_target(TARGET_FILE)
    report: dict = {}
    from stereo_fisheye.detect.checkerboard import saddle_jit

    loop = "compiled (numba)" if saddle_jit.available() else "numpy (no numba, or STEREO_FISHEYE_JIT=0)"
    print(f"stereo-fisheye {sf.__version__}, OpenCV {cv2.__version__}; target {target}; corner refinement loop: {loop}")
    mono_section("mono", list_images(data / "ros_gmsl_mono" / "images"), target, report, args.splits)
    cals = {}
    for side in ("left", "right"):
        cal, dets, cvs = mono_section(f"stereo {side} (alone)", list_images(data / "ros_gmsl_stereo" / side),
                                      target, report, args.splits)
        cals[side] = (cal, dets, cvs)
    rc = stereo_section(data, target, report, cals)
    reference_section(data, report, cals, rc)
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
