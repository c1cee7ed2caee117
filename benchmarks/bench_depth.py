"""Dense depth of a fisheye pair: sf.dense_depth (lat-lon over the calibrated field, and perspective)
against the usual OpenCV recipe (cv2.fisheye.stereoRectify + initUndistortRectifyMap + StereoSGBM +
reprojectImageTo3D) on the same rendered pairs of a textured room with known depth.

Prints, per method: the share of the fisheye image (inside the lens's field) with valid depth (and,
for a survey's reading of "valid", the share whose depth is also within 1 % of the truth), the
median and p95 relative range error by incidence angle, the share of 95 % intervals that hold the
error (ours), and the time per pair (maps built once, outside the timing); then ratios to OpenCV.

    PYTHONPATH=. python benchmarks/bench_depth.py [--size 1280x960] [--pairs 2]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

import stereo_fisheye as sf
from stereo_fisheye.synthetic import RenderOptions
from stereo_fisheye.synthetic.scene import room_scene

BINS = [(0, 30), (30, 60), (60, 75), (75, 90), (90, 95)]


def truth_on(rays_left: np.ndarray, scene) -> np.ndarray:
    lam = np.full(len(rays_left), np.nan)
    ok = np.all(np.isfinite(rays_left), 1)
    lam[ok] = scene.cast(np.zeros(3), rays_left[ok])[0]
    return lam


def field_share(good, qr, in_field, front=True):
    """Share of the left fisheye field whose pixels, at ``qr`` (N, 2) in a rectified view, land on a
    ``good`` pixel of it (``front``: which of them may count at all)."""
    H, W = good.shape
    iu, iv = np.round(qr[:, 0]), np.round(qr[:, 1])
    ins = front & np.isfinite(iu) & np.isfinite(iv) & (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
    sv = np.zeros(len(qr), bool)
    sv[ins] = good[iv[ins].astype(int), iu[ins].astype(int)]
    return sv[in_field].mean()


def source_share(rig, rect, good, q_src, in_field):
    """Share of the left fisheye field whose pixel lands on a ``good`` pixel of our rectified view."""
    return field_share(good, rect.rectify_points("left", q_src), in_field)


def field_pixels(cam):
    w, h = cam.image_size
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    q = np.stack([uu, vv], -1).reshape(-1, 2)
    return q, np.all(np.isfinite(cam.unproject(q, nan_ok=True)), 1)


def opencv_setup(rig, min_range):
    K1, D1, _ = sf.fit_opencv_fisheye(rig.left)
    K2, D2, _ = sf.fit_opencv_fisheye(rig.right)
    size = rig.left.image_size
    R1, R2, P1, P2, Q = cv2.fisheye.stereoRectify(K1, D1, K2, D2, size, rig.R, rig.t.reshape(3, 1),
                                                  flags=cv2.CALIB_ZERO_DISPARITY)
    m1 = cv2.fisheye.initUndistortRectifyMap(K1, D1, R1, P1, size, cv2.CV_32FC1)
    m2 = cv2.fisheye.initUndistortRectifyMap(K2, D2, R2, P2, size, cv2.CV_32FC1)
    B = float(np.linalg.norm(rig.t))
    num = int(16 * np.ceil(P1[0, 0] * B / min_range / 16 / 0.64))
    return dict(K1=K1, D1=D1, R1=R1, P1=P1, Q=Q, m1=m1, m2=m2, num=min(num, 16 * ((size[0] - 1) // 16)))


def opencv_depth(cv, left, right, block=5):
    lr = cv2.remap(left, *cv["m1"], cv2.INTER_CUBIC)
    rr = cv2.remap(right, *cv["m2"], cv2.INTER_CUBIC)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=cv["num"], blockSize=block, P1=8 * block * block,
                                 P2=32 * block * block, disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100,
                                 speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    d = sgbm.compute(lr, rr).astype(np.float32) / 16.0
    valid = d > 0
    X = cv2.reprojectImageTo3D(d, cv["Q"])  # rectified-left frame
    X = X @ cv["R1"]  # back to the left camera frame (R1^T x)
    X[~valid] = np.nan
    return X, valid


def stats(err_rel, theta, label, extra=""):
    cells = []
    for a, b in BINS:
        m = (theta >= a) & (theta < b) & np.isfinite(err_rel)
        cells.append(f"{np.median(err_rel[m]) * 100:5.2f}/{np.percentile(err_rel[m], 95) * 100:5.2f}"
                     if m.sum() > 50 else "    --     ")
    print(f"  {label:<22}" + "  ".join(cells) + extra)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="1280x960")
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--min-range", type=float, default=0.3)
    a = ap.parse_args()
    size = sf.synthetic.parse_size(a.size)
    rig = sf.synthetic.make_rig("equisolid", 185, size, baseline=0.12)
    q_src, in_field = field_pixels(rig.left)
    rects = {k: sf.rectify_rig(rig, k) for k in ("latlon", "perspective")}
    cv = opencv_setup(rig, a.min_range)
    res = {k: {"cov": [], "acc": [], "t": [], "err": [], "th": [], "z": []} for k in ("latlon", "perspective", "opencv")}
    for p in range(a.pairs):
        scene = room_scene(half_size=(1.0 + 0.2 * p, 0.8, 1.0 + 0.1 * p), seed=10 * p, texel=0.003)
        t0 = time.perf_counter()
        left, right = scene.render_pair(rig, RenderOptions(supersample=2), seed=p)
        print(f"pair {p}: rendered in {time.perf_counter() - t0:.1f} s")
        for kind in ("latlon", "perspective"):
            t0 = time.perf_counter()
            dm = sf.dense_depth(rig, left, right, kind, min_range=a.min_range, rectified=rects[kind])
            res[kind]["t"].append(time.perf_counter() - t0)
            res[kind]["cov"].append(dm.source_valid().reshape(-1)[in_field].mean())
            rect = dm.rectified
            H, W = dm.valid.shape
            vv, uu = np.mgrid[0:H, 0:W].astype(float)
            rays = rect.output_camera.unproject(np.stack([uu, vv], -1).reshape(-1, 2), nan_ok=True) @ rect.R_rect["left"]
            rt = truth_on(rays, scene).reshape(H, W)
            v = dm.valid
            res[kind]["err"].append(np.abs(dm.range[v] - rt[v]) / rt[v])
            good = v & (np.abs(dm.range - rt) <= 0.01 * rt)
            res[kind]["acc"].append(source_share(rig, rect, good, q_src, in_field))
            res[kind]["th"].append(np.degrees(np.arccos(np.clip(rays.reshape(H, W, 3)[v][:, 2], -1, 1))))
            res[kind]["z"].append(np.abs(dm.range[v] - rt[v]) / dm.range_std[v])
        t0 = time.perf_counter()
        X, valid = opencv_depth(cv, left, right)
        res["opencv"]["t"].append(time.perf_counter() - t0)
        # which fisheye pixels have valid depth: where they land in the rectified view
        qr = cv2.fisheye.undistortPoints(q_src.reshape(-1, 1, 2).astype(np.float64), cv["K1"], cv["D1"], R=cv["R1"],
                                         P=cv["P1"]).reshape(-1, 2)
        # undistortPoints folds rays behind the image plane onto it: keep rays in front (theta < 90)
        front = (rig.left.unproject(q_src, nan_ok=True) @ cv["R1"].T)[:, 2] > 0
        res["opencv"]["cov"].append(field_share(valid, qr, in_field, front))
        rng_cv = np.linalg.norm(X, axis=2)
        rt_cv = truth_on((X / rng_cv[..., None]).reshape(-1, 3), scene).reshape(rng_cv.shape)
        with np.errstate(invalid="ignore"):
            good_cv = valid & (np.abs(rng_cv - rt_cv) <= 0.01 * rt_cv)
        res["opencv"]["acc"].append(field_share(good_cv, qr, in_field, front))
        r = np.linalg.norm(X[valid], axis=1)
        ray = X[valid] / r[:, None]
        rt = truth_on(ray, scene)
        res["opencv"]["err"].append(np.abs(r - rt) / rt)
        res["opencv"]["th"].append(np.degrees(np.arccos(np.clip(ray[:, 2], -1, 1))))
    print(f"\nrig: equisolid 185 deg, {size[0]}x{size[1]}, baseline 12 cm; {a.pairs} rendered room pairs "
          f"(walls ~1 m); same SGBM settings for all")
    print("  relative range error, median/p95 (%) by incidence angle (deg): "
          + "  ".join(f"{x}-{y}" for x, y in BINS))
    for k, label in (("latlon", "sf latlon"), ("perspective", "sf perspective"), ("opencv", "opencv fisheye")):
        e, th = np.concatenate(res[k]["err"]), np.concatenate(res[k]["th"])
        extra = ""
        if res[k]["z"]:
            z = np.concatenate(res[k]["z"])
            extra = f"   95% interval holds {np.mean(z < 1.959964):.1%}"
        stats(e, th, label, extra)
    print()
    cov_cv, t_cv = np.mean(res["opencv"]["cov"]), np.mean(res["opencv"]["t"])
    acc_cv = np.mean(res["opencv"]["acc"])
    for k, label in (("latlon", "sf latlon"), ("perspective", "sf perspective"), ("opencv", "opencv fisheye")):
        c, t = np.mean(res[k]["cov"]), np.mean(res[k]["t"])
        e = np.concatenate(res[k]["err"])
        acc = np.mean(res[k]["acc"])
        print(f"  {label:<16} valid share of the fisheye field {c:6.1%} ({c / cov_cv:4.2f}x opencv), within 1 % "
              f"{acc:6.1%} ({acc / acc_cv:4.2f}x)   median error {np.median(e) * 100:.2f} %   time/pair {t:.2f} s "
              f"({t / t_cv:4.2f}x opencv)")


if __name__ == "__main__":
    main()
