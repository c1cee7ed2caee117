"""Calibration benchmark: stereo_fisheye.calibrate_rig vs cv2.fisheye.calibrate + stereoCalibrate.

Same detections for both, in one run: the renderer's truth projections plus Gaussian noise (or,
with ``--render``, rendered images detected by ``sf.detect_circle_grid``), 14 stereo pairs of a
9 x 7 circle grid, 1280 x 960, three lenses (160 deg stereographic, 185 deg equisolid, 200 deg
equidistant).  OpenCV gets the best guess a user could give: K from the true focal length in
pixels and the true principal point, D = 0 (``CALIB_USE_INTRINSIC_GUESS``); we get none.  When
OpenCV fails, it is tried again with D fitted to the lens's nominal projection (what a user could do
from a datasheet), then also on the points less than 90 degrees off axis only (which a user could
only know from a calibration).

Printed per lens: success, rms, field error (pixel distance between the calibrated and the true
projection of rays over the whole image up to 85 deg, RMS and max), rig rotation / translation
error, wall time, and the time ratio ours / OpenCV; the share of our time spent on the
uncertainty (formal + view-clustered covariance, computed once per fit at the solution); with
``--seeds`` the stated and the formal standard deviations against the spread over noise seeds.

    python benchmarks/bench_calibrate.py [--noise 0.02] [--repeat 3] [--render] [--seeds 20]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import stereo_fisheye as sf
from stereo_fisheye.geometry.so3 import rotation_vector
from stereo_fisheye.synthetic.render import make_dataset, make_rig

LENSES = (("stereographic", 160.0), ("equisolid", 185.0), ("equidistant", 200.0))
TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.01)


def detections(rig, n_pairs, noise, seed, render=False, distance=(0.2, 0.55), full=False, noise_seed=None,
               cache=None):
    """Boards 0.2-0.55 m away, partial boards allowed (>= 60 % in view) so the edges are covered.

    With ``render`` the images are rendered (or read from ``cache``/<case>/ when there) and detected
    without a camera (what a user has before calibrating); ``ds.images`` holds them.
    """
    from pathlib import Path

    from stereo_fisheye.imaging.read import read_image

    # board centres anywhere up to the rim: whole boards (every circle in view) then reach the edge of
    # the image circle too, so the field is observed, not extrapolated, up to its edge
    kw = dict(seed=seed, distance=distance, full=full, max_theta=0.97 * min(rig.left.fov, rig.right.fov) / 2)
    folder = None
    if render and cache:
        folder = Path(cache) / f"{rig.meta['kind']}_{rig.meta['fov']:g}_{'full' if full else 'edges'}_{n_pairs}_{seed}"
    if folder is not None and (folder / "truth.json").is_file():
        ds = make_dataset(rig, TARGET, n_pairs, render=False, **kw)
        ds.images = [(read_image(folder / "left" / n), read_image(folder / "right" / n)) for n in ds.names]
    else:
        ds = make_dataset(rig, TARGET, n_pairs, render=render, out_dir=folder, **kw)
    rng = np.random.default_rng(seed + 1000 if noise_seed is None else noise_seed)
    L, R = [], []
    for i in range(n_pairs):
        for side, out, cam in (("left", L, rig.left), ("right", R, rig.right)):
            if render:
                out.append(sf.detect_circle_grid(ds.images[i][0 if side == "left" else 1], TARGET))
                continue
            q, vis = ds.true_points(i, side)
            ids = np.flatnonzero(vis)
            out.append(sf.Detection(q[ids] + rng.normal(0, noise, (ids.size, 2)), ids, cam.image_size))
    return ds, L, R


def _theta(ds, i, side, rig):
    R, t = ds.poses[i]
    p = TARGET.points() @ R.T + t
    if side == "right":
        p = rig.to_right(p)
    return np.degrees(np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2]))


def _opencv_guess(cam, fit_d: bool):
    """K (and D) a user could give: the nominal focal length and principal point; with ``fit_d`` the
    fisheye polynomial fitted to the lens's nominal projection (datasheet) below 89 degrees."""
    fx, fy = cam.focal_pixels()
    K = np.array([[fx, 0, cam.param("u0")], [0, fy, cam.param("v0")], [0, 0, 1.0]])
    if not fit_d:
        return K, np.zeros(4)
    th = np.linspace(1e-3, min(cam.theta_max, np.radians(89)), 200)
    r = cam.lens.radius(th, cam.params) / cam.lens.radius_derivative(np.zeros(1), cam.params)[0]
    A = np.stack([th ** (2 * i + 3) for i in range(4)], 1)
    D = np.linalg.lstsq(A, r - th, rcond=None)[0]
    return K, D


def opencv_rig(rig, ds, L, R, max_theta=None, fit_d=False):
    """cv2.fisheye.calibrate for each camera, then stereoCalibrate with fixed intrinsics."""
    import cv2

    obj, il, ir, ol, orr, pl, pr = [], [], [], [], [], [], []
    for i, (dl, dr) in enumerate(zip(L, R)):
        if dl is None or dr is None:
            continue
        keep_l = np.ones(len(dl), bool) if max_theta is None else _theta(ds, i, "left", rig)[dl.ids] < max_theta
        keep_r = np.ones(len(dr), bool) if max_theta is None else _theta(ds, i, "right", rig)[dr.ids] < max_theta
        ol.append(TARGET.points()[dl.ids[keep_l]].reshape(-1, 1, 3))
        pl.append(dl.points[keep_l].reshape(-1, 1, 2))
        orr.append(TARGET.points()[dr.ids[keep_r]].reshape(-1, 1, 3))
        pr.append(dr.points[keep_r].reshape(-1, 1, 2))
        ids, ql, qr = dl.subset(keep_l).common(dr.subset(keep_r))
        if ids.size >= 6:
            obj.append(TARGET.points()[ids].reshape(-1, 1, 3))
            il.append(ql.reshape(-1, 1, 2))
            ir.append(qr.reshape(-1, 1, 2))
    size = rig.left.image_size
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    out = {}
    for side, cam, o, p in (("left", rig.left, ol, pl), ("right", rig.right, orr, pr)):
        K0, D0 = _opencv_guess(cam, fit_d)
        rms, K, D, _, _ = cv2.fisheye.calibrate(o, p, size, K0, D0, flags=flags, criteria=crit)
        out[side] = (rms, K, D)
    res = cv2.fisheye.stereoCalibrate(obj, il, ir, out["left"][1], out["left"][2], out["right"][1], out["right"][2],
                                      size, flags=cv2.fisheye.CALIB_FIX_INTRINSIC, criteria=crit)
    rms_s, R_, t_ = res[0], res[5], res[6]
    left = sf.CameraModel.from_opencv_fisheye(out["left"][1], out["left"][2], size)
    right = sf.CameraModel.from_opencv_fisheye(out["right"][1], out["right"][2], size)
    return {"rms": rms_s, "rms_left": out["left"][0], "left": left, "right": right, "R": R_, "t": np.ravel(t_)}


def _projection_difference(truth, cam, theta_max_deg):
    """Field error of ``cam`` against ``truth`` up to ``theta_max_deg`` (no rotation fitted), and the
    rays of ``truth`` there that ``cam`` cannot project at all (``compare_cameras``' count)."""
    try:
        c = sf.compare_cameras(truth, cam, fit_rotation=False, theta_max_deg=theta_max_deg, step_px=8.0,
                               uncertainty=False)
    except sf.InputError:  # no ray in common: every ray of the field is one it cannot project
        w, h = truth.image_size
        uu, vv = np.meshgrid(np.arange(0, w, 8.0), np.arange(0, h, 8.0))
        ray, ok = truth.unproject_valid(np.stack([uu.ravel(), vv.ravel()], -1))
        ok &= np.degrees(np.arccos(np.clip(ray[:, 2], -1, 1))) <= theta_max_deg
        return {"rms": float("inf"), "max": float("inf"), "n_invalid": int(ok.sum())}
    return {"rms": c.rms, "max": c.max, "n_invalid": c.n_unprojectable}


def errors(rig, left, right, R, t):
    fl = _projection_difference(rig.left, left, 85.0)
    fr = _projection_difference(rig.right, right, 85.0)
    dR = float(np.degrees(np.linalg.norm(rotation_vector(np.asarray(R) @ rig.R.T))))
    dt = float(np.linalg.norm(np.asarray(t) - rig.t) * 1000)
    return {"field_rms": max(fl["rms"], fr["rms"]), "field_max": max(fl["max"], fr["max"]),
            "field_invalid": fl["n_invalid"] + fr["n_invalid"], "rot_deg": dR, "t_mm": dt}


def timed(fn, repeat):
    best, out, err = np.inf, None, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        try:
            out = fn()
            err = None
        except Exception as exc:  # noqa: BLE001 - the benchmark reports failures
            err = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1][:90]}"
        best = min(best, time.perf_counter() - t0)
    return out, err, best


def covariance_check(n_seeds: int, noise: float, pairs: int, seed: int) -> None:
    """Reported param_std / rig std (stated, and formal) against the spread of the estimates over
    noise seeds (independent noise: both should be ~1; the stated one is never below the formal)."""
    print(f"\nreported std / spread over {n_seeds} noise seeds (noise {noise} px, edges data; 1 = consistent)")
    for kind, fov in LENSES:
        rig = make_rig(kind, fov)
        est, std, rest, rstd, fstd, frstd = [], [], [], [], [], []
        for k in range(n_seeds):
            _, L, R = detections(rig, pairs, noise, seed, full=False, noise_seed=seed + 5000 + k)
            rc = sf.calibrate_rig(L, R, TARGET)
            est.append(np.r_[rc.left.camera.params, rc.right.camera.params])
            std.append(np.r_[rc.left.param_std, rc.right.param_std])
            fstd.append(np.r_[rc.left.param_std_formal, rc.right.param_std_formal])
            rest.append(np.r_[rotation_vector(rc.rig.R @ rig.R.T), rc.rig.t])
            rstd.append(rc.rig_std)
            frstd.append(np.sqrt(np.diag(rc.covariance_formal)))
        names = [f"L.{n}" for n in rc.left.param_names] + [f"R.{n}" for n in rc.right.param_names]
        spread = np.std(est, 0, ddof=1)
        held = spread <= 1e-9 * np.abs(np.mean(est, 0))  # the gauge mu: the same in every run
        ratio = np.mean(std, 0) / np.where(held, np.nan, spread)
        rr = np.mean(rstd, 0) / np.std(rest, 0, ddof=1)
        cells = [f"{n}={r:.2f}" for n, r in zip(names, ratio) if np.isfinite(r)]
        cells += [f"rig.{n}={r:.2f}" for n, r in zip(("rx", "ry", "rz", "tx", "ty", "tz"), rr)]
        allr = np.r_[ratio[np.isfinite(ratio)], rr]
        fr = np.r_[(np.mean(fstd, 0) / np.where(held, np.nan, spread))[np.isfinite(ratio)],
                   np.mean(frstd, 0) / np.std(rest, 0, ddof=1)]
        print(f"{kind} {fov:g}: stated range {allr.min():.2f}..{allr.max():.2f} (formal {fr.min():.2f}..{fr.max():.2f})  "
              + " ".join(cells))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise", type=float, default=0.02, help="detection noise sigma, px (default 0.02)")
    ap.add_argument("--pairs", type=int, default=14)
    ap.add_argument("--repeat", type=int, default=3, help="timing repeats (best of)")
    ap.add_argument("--lens", choices=[k for k, _ in LENSES], help="only this lens")
    ap.add_argument("--cases", choices=("both", "full", "edges"), default="both", help="which board sets")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--render", action="store_true", help="render images and detect (slow)")
    ap.add_argument("--cache", help="with --render: keep / reuse the rendered images in this folder")
    ap.add_argument("--seeds", type=int, default=0, help="also check param_std against N noise seeds (e.g. 20)")
    a = ap.parse_args(argv)
    print(f"{a.pairs} pairs, {TARGET}, " + ("rendered images; OpenCV gets our detections, ours the images (its time "
          "includes detecting every image three times)" if a.render else f"noise {a.noise} px"))
    print("full: whole board in view (what OpenCV needs); edges: partial boards reaching the image-circle edge")
    from stereo_fisheye.calibrate.views import detection_workers

    import cv2

    print(f"ours: the two cameras' own fits at once in {min(detection_workers(), 2)} process(es) (STEREO_FISHEYE_WORKERS="
          f"1 for one); OpenCV: as it comes (cv2.getNumThreads() = {cv2.getNumThreads()}); load average "
          f"{os.getloadavg()[0]:.2f}")
    hdr = f"{'lens':<24}{'tool':<9}{'ok':<4}{'rms px':>8}{'field rms':>10}{'field max':>10}{'rot deg':>9}{'t mm':>8}{'time s':>8}"
    print(hdr)
    print("-" * len(hdr))
    ratios = []
    import stereo_fisheye.calibrate.camera as cal_camera
    import stereo_fisheye.calibrate.rig as cal_rig

    unc_time = [0.0, 0]
    plain_uncertainty = cal_camera.uncertainty

    def timed_uncertainty(*args, **kw):  # the share of our time the covariances take
        t0 = time.perf_counter()
        out = plain_uncertainty(*args, **kw)
        unc_time[0] += time.perf_counter() - t0
        unc_time[1] += 1
        return out

    def with_timed_uncertainty(fn):
        """``fn()`` in one process (the forked sides' calls would not be counted here) with the
        calibration's covariance calls timed; returns the wall time of the whole call."""
        old_env = os.environ.get("STEREO_FISHEYE_WORKERS")
        os.environ["STEREO_FISHEYE_WORKERS"] = "1"
        cal_camera.uncertainty = cal_rig.uncertainty = timed_uncertainty
        try:
            t0 = time.perf_counter()
            fn()
            return time.perf_counter() - t0
        finally:
            cal_camera.uncertainty = cal_rig.uncertainty = plain_uncertainty
            if old_env is None:
                os.environ.pop("STEREO_FISHEYE_WORKERS", None)
            else:
                os.environ["STEREO_FISHEYE_WORKERS"] = old_env
    fulls = {"both": (True, False), "full": (True,), "edges": (False,)}[a.cases]
    cases = [(kind, fov, full) for full in fulls for kind, fov in LENSES if a.lens in (None, kind)]
    for kind, fov, full in cases:
        rig = make_rig(kind, fov)
        ds, L, R = detections(rig, a.pairs, a.noise, a.seed, a.render, full=full, cache=a.cache)
        if a.render:  # ours gets the images: detection, calibration, detection again with the camera
            imgs_l, imgs_r = [im[0] for im in ds.images], [im[1] for im in ds.images]
            ours, err_o, t_o = timed(lambda il=imgs_l, ir=imgs_r: sf.calibrate_rig(il, ir, TARGET), 1)
        else:
            ours, err_o, t_o = timed(lambda L=L, R=R: sf.calibrate_rig(L, R, TARGET), a.repeat)
        unc_time[:] = [0.0, 0]
        t_serial = with_timed_uncertainty(lambda L=L, R=R: sf.calibrate_rig(L, R, TARGET)) if not a.render else np.nan
        t_unc, n_unc = unc_time
        cv, err_c, t_c = timed(lambda rig=rig, ds=ds, L=L, R=R: opencv_rig(rig, ds, L, R), a.repeat)
        note = ""
        for kw, why in (({"fit_d": True}, " (needed D fitted to the nominal lens)"),
                        ({"fit_d": True, "max_theta": 90.0}, " (needed D fitted and points beyond 90 deg dropped)")):
            if not err_c:
                break
            cv2_, err_c2, t_c2 = timed(lambda rig=rig, ds=ds, L=L, R=R, kw=kw: opencv_rig(rig, ds, L, R, **kw),
                                       a.repeat)
            if not err_c2:
                cv, t_c, note, err_c = cv2_, t_c2, why, None
        name = f"{kind} {fov:g} {'full' if full else 'edges'}"
        if ours is not None and not err_o:
            e = errors(rig, ours.rig.left, ours.rig.right, ours.rig.R, ours.rig.t)
            print(f"{name:<24}{'ours':<9}{'yes':<4}{ours.rms:8.4f}{e['field_rms']:10.4f}{e['field_max']:10.4f}"
                  f"{e['rot_deg']:9.5f}{e['t_mm']:8.4f}{t_o:8.3f}")
            if n_unc:
                u = ours.info["uncertainty"]
                print(f"{'':<24}{'':<9}{'':<4}uncertainty: {n_unc} evaluations, {1000 * t_unc:.1f} ms in all "
                      f"({100 * t_unc / t_serial:.1f} % of ours in one process); rig std stated / formal {min(u['std_ratio'].values()):.2f}"
                      f"..{max(u['std_ratio'].values()):.2f}")
        else:
            print(f"{name:<24}{'ours':<9}{'NO':<4}  {err_o}")
        if cv is not None and not err_c:
            e = errors(rig, cv["left"], cv["right"], cv["R"], cv["t"])
            print(f"{'':<24}{'opencv':<9}{'yes':<4}{cv['rms']:8.4f}{e['field_rms']:10.4f}{e['field_max']:10.4f}"
                  f"{e['rot_deg']:9.5f}{e['t_mm']:8.4f}{t_c:8.3f}{note}"
                  f"{'  (' + str(e['field_invalid']) + ' rays it cannot project)' if e['field_invalid'] else ''}")
            ratios.append(t_o / t_c)
            print(f"{'':<24}{'ratio':<9}{'':<4}{'':>8}{'':>10}{'':>10}{'':>9}{'':>8}{t_o / t_c:8.2f}  (ours / OpenCV time)")
        else:
            print(f"{'':<24}{'opencv':<9}{'NO':<4}  {err_c}   ({t_c:.3f} s)")
    if ratios:
        print(f"time ratio ours / OpenCV where OpenCV succeeds: {', '.join(f'{r:.2f}' for r in ratios)}")
    if a.seeds:
        covariance_check(a.seeds, a.noise, a.pairs, a.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
