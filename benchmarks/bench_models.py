"""Lens models side by side: plain Kannala-Brandt, KB + decentring, KB + spline correction field (and auto).

Three data sets:

1. ``babelcalib_ov_plane`` (a real ~185 degree lens, corners supplied, BabelCalib's train / test
   split; see its SOURCE.md): each model calibrated on the 18 training views from every supplied
   corner; BabelCalib's protocol on the 7 test views (intrinsics frozen, each view's pose fitted,
   rms over every test corner); the residual field (cells beyond 4 standard errors); OpenCV's
   ``cv2.fisheye.calibrate`` on the same training corners, evaluated the same way, for the ratio.
2. The GMSL sets (checkerboards, ``ros_gmsl_mono`` and each side of ``ros_gmsl_stereo``): held-out
   rms (5-fold over views) per model, what ``model="auto"`` picks, and split-half agreement
   (``sf.split_halves``: even / odd views compared with ``sf.compare_cameras``).
3. A synthetic lens with a known swirl (``synthetic.Swirl``: 0.3 px tangential, period 900 px) and a
   plain synthetic lens: field error against the truth where the data are, the share of the true
   error inside the stated 95 % ellipse, the distances between board points triangulated through a
   rig of two such cameras, and what ``auto`` picks; ``--seeds`` draws for the coverage.

Run:  python benchmarks/bench_models.py [--data ../shared/data] [--skip gmsl,babel,synthetic] [--seeds 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import stereo_fisheye as sf
from stereo_fisheye import synthetic

REPO = Path(__file__).resolve().parents[1]
MODELS = ("kannala_brandt", "kannala_brandt_decentered", "kannala_brandt_spline")


# -- babelcalib ------------------------------------------------------------------------------------
def read_babel(folder: Path):
    """(target, {"train": [Detection], "test": [Detection]}) from the .dsc board and the .orpc corners."""
    lines = (folder / "ov_plane.dsc").read_text().splitlines()
    head = [float(x) for x in lines[0].split(",")]
    n_in, square = int(head[1]) - 1, head[3] / 1000.0  # header: board, rows + 1, cols + 1, square (mm)
    pts = np.array([[float(x) for x in ln.split(",")[3:6]] for ln in lines[2:] if ln.strip()]) / 100.0
    target = sf.CheckerboardTarget(n_in, n_in, square)
    # our id of each listed point: its grid position (the board's own coordinates, shifted to start at 0)
    col = np.rint((pts[:, 0] - pts[:, 0].min()) / square).astype(int)
    row = np.rint((pts[:, 1] - pts[:, 1].min()) / square).astype(int)
    our_id = row * n_in + col
    out = {}
    for split in ("train", "test"):
        dets = []
        for f in sorted((folder / "corners" / split).glob("*.orpc")):
            rows = [ln.split(",") for ln in f.read_text().splitlines() if ln.count(",") == 4]
            a = np.array([[float(x) for x in r] for r in rows])
            w, h = [int(ln.split(":")[1]) for ln in f.read_text().splitlines()[1:3]]
            ids = our_id[a[:, 1].astype(int)]
            dets.append(sf.Detection(a[:, 3:5], ids, (w, h)))
        out[split] = dets
    return target, out


def frozen_test_rms(cam: sf.CameraModel, dets, target, deflection: dict | None = None) -> tuple[float, int]:
    """BabelCalib's protocol: intrinsics frozen, each test view's pose fitted (LM on the pose from the best
    of the seeds through the camera), rms over every corner.  ``deflection``: the board deflection fitted
    on the training views (``info["board_deflection"]``), held fixed too: the same board."""
    from stereo_fisheye.calibrate.outliers import residual_norms
    from stereo_fisheye.calibrate.problem import Observations, State
    from stereo_fisheye.calibrate.seed import pose_candidates
    from stereo_fisheye.calibrate.solver import levenberg_marquardt

    sq, n = 0.0, 0
    P = target.points()
    for d in dets:
        X = P[d.ids]
        z = np.zeros(len(d), dtype=np.int64)
        obs = Observations(z, z, X, d.points.astype(float), z, d.ids.copy())
        best = None
        for R, t in pose_candidates(d.points, X, cam.lens, cam.params, target.center()):  # the best of the seeds
            st = State([cam.lens], [cam.params.copy()], [np.zeros(cam.params.size, bool)], R[None].copy(),
                       t[None].copy(), np.ones(1, bool))
            if deflection is not None:
                st.warp, st.warp_frame = np.array(deflection["c_mm"]) / 1000.0, np.array(deflection["frame_m"])
            st, _ = levenberg_marquardt(st, obs, None, 100, 1e-12)
            e, ok = residual_norms(st, obs)
            if ok.all() and (best is None or np.sum(e**2) < best):
                best = float(np.sum(e**2))
        if best is not None:
            sq += best
            n += len(d)
    return float(np.sqrt(sq / max(n, 1))), n


def cv_fisheye(dets, target):
    """cv2.fisheye.calibrate on the same training corners (None when it fails, as it does beyond ~400 px)."""
    import cv2

    P = target.points()
    objs = [P[d.ids][:, None, :].astype(np.float64) for d in dets]
    imgs = [d.points[:, None, :].astype(np.float64) for d in dets]
    w, h = dets[0].image_size
    K = np.array([[w / 3.5, 0, w / 2], [0, w / 3.5, h / 2], [0, 0, 1.0]])
    try:
        rms, K, D, _, _ = cv2.fisheye.calibrate(objs, imgs, (w, h), K, np.zeros(4), flags=(
            cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS),
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    except cv2.error as exc:
        return None, str(exc).splitlines()[-1][:80]
    return sf.CameraModel.from_opencv_fisheye(K, D, (w, h)), None


def bench_babel(data: Path) -> dict:
    folder = data / "babelcalib_ov_plane"
    target, sets = read_babel(folder)
    print(f"\n== babelcalib_ov_plane: {len(sets['train'])} train / {len(sets['test'])} test views, "
          f"{sum(len(d) for d in sets['train'])} / {sum(len(d) for d in sets['test'])} corners")
    print(f"{'model (spline: 16 x 16)':40s} {'train rms':>9s} {'test rms':>9s} {'corners kept':>12s} {'cells>4se':>9s} {'chi2 p':>8s} "
          f"{'time s':>7s}")
    out = {}
    for warp in (False, True):
        for m in MODELS:
            t0 = time.perf_counter()
            cal = sf.calibrate_camera(sets["train"], target, model=m, decentering=False, max_rms=None,
                                      outlier_k=1e9, board_warp=warp)  # every corner: no point is rejected
            dt = time.perf_counter() - t0
            test, n = frozen_test_rms(cal.camera, sets["test"], target, cal.info.get("board_deflection"))
            rf = cal.residual_field().summary()
            kept = sum(v["n"] for v in cal.per_view)
            label = m + (" + board_warp" if warp else "")
            out[label] = {"train_rms": cal.rms, "test_rms": test, "test_corners": n, "kept": kept, **rf, "time_s": dt}
            print(f"{label:40s} {cal.rms:9.4f} {test:9.4f} {kept:12d} {rf['n_significant']:4d}/{rf['cells']:<4d} "
                  f"{rf['p_value']:8.2g} {dt:7.1f}", flush=True)
    for cut in (None, 400.0):
        dets = sets["train"]
        if cut is not None:  # OpenCV's calibrator needs the far corners dropped (its z = 1 plane)
            c = np.array(dets[0].image_size) / 2.0
            dets = [sf.Detection(d.points[m], d.ids[m], d.image_size) for d in dets
                    for m in [np.hypot(*(d.points - c).T) <= cut] if m.sum() >= 10]
        label = "cv2.fisheye.calibrate" + (f" (<= {cut:g} px)" if cut else "")
        cv, why = cv_fisheye(dets, target)
        if cv is None:
            print(f"{label:40s} failed ({why})")
            continue
        test, _ = frozen_test_rms(cv, sets["test"], target)  # every test corner, through the same KB maths
        print(f"{label:40s} {'':9s} {test:9.4f}   ratio ours / OpenCV test rms: " + ", ".join(
            f"{k} {v['test_rms'] / test:.3f}" for k, v in out.items()))
        out[label] = {"test_rms": test}
    print("(board_warp: the deflection fitted on the training views is held fixed on the test views: the same board)")
    for warp in (False, True):
        cal = sf.calibrate_camera(sets["train"], target, model="auto", decentering=False, max_rms=None, outlier_k=1e9,
                                  board_warp=warp)
        ch = cal.info["model_choice"]
        print(f"model=\"auto\"{' + board_warp' if warp else ''}: keeps {ch['chosen']}; " + _auto_line(ch))
        out["auto" + (" + board_warp" if warp else "")] = ch["chosen"]
    return out


def _auto_line(ch: dict) -> str:
    """The held-out errors and the split-half check of a model="auto" choice, in one line."""
    text = "held-out rms " + ", ".join(f"{m} {ch[m]:.4f}" for m in MODELS)
    for m, h in (ch.get("split_halves") or {}).items():
        text += (f"; {m}'s even / odd halves differ by {h['rms_px']:.3f} px rms, {h['frac_within_95']:.0%} of the "
                 f"field within their stated 95 % bound -> " + ("determined" if h["agree"] else "not determined"))
    return text


# -- GMSL --------------------------------------------------------------------------------------------
def bench_gmsl(data: Path) -> dict:
    from stereo_fisheye.imaging.read import read_image
    from stereo_fisheye.io.files import list_images

    target = sf.load_target(REPO / "calibration" / "targets" / "gmsl_checkerboard_8x6.yaml")
    sets = {"mono": data / "ros_gmsl_mono" / "images", "stereo-left": data / "ros_gmsl_stereo" / "left",
            "stereo-right": data / "ros_gmsl_stereo" / "right"}
    out = {}
    for name, folder in sets.items():
        files = list_images(folder)
        dets = [sf.detect_checkerboard(read_image(f, grey=True), target) for f in files]
        dets = [d for d in dets if d is not None]
        print(f"\n== GMSL {name}: {len(dets)} of {len(files)} images detected")
        cal = sf.calibrate_camera(dets, target, model="auto")
        ch = cal.info["model_choice"]
        row = {m: ch[m] for m in MODELS}
        print(f"  auto keeps {ch['chosen']}: 5-fold over views, " + _auto_line(ch))
        for m in (MODELS[0], MODELS[2]):
            s = sf.split_halves(dets, target, model=m, decentering=False)["difference"]
            row[f"split_{m}"] = s
            print(f"  split halves {m:26s}: difference rms {s['rms']:.3f} px (p95 {s['p95']:.3f}), expected from the "
                  f"stated covariances {s.get('expected_median_px', float('nan')):.3f} px (median), within the stated "
                  f"uncertainty: {s.get('within_uncertainty')}", flush=True)
        row["chosen"] = ch["chosen"]
        out[name] = row
    return out


# -- synthetic ---------------------------------------------------------------------------------------
def _views(cam, target, n, seed, noise, distortion=None, **kw):
    opt = synthetic.RenderOptions(decentering=distortion) if distortion is not None else None
    ds = synthetic.make_dataset(cam, target, n, render=False, seed=seed, options=opt, **kw)
    rng = np.random.default_rng(seed + 100)
    out = []
    for i in range(n):
        q, vis = ds.true_points(i)
        out.append(sf.Detection(q[vis] + rng.normal(0, noise, (int(vis.sum()), 2)), np.flatnonzero(vis), cam.image_size))
    return out


def field_error(cam, truth, distortion, views):
    """(rms px, share within the stated 95 % ellipse) of calibrated vs true projection where the data are."""
    from scipy.spatial import cKDTree

    from stereo_fisheye.compare import _difference_jacobians, _fit_rotation

    w, h = truth.image_size
    tree = cKDTree(np.concatenate([d.points for d in views]))
    uu, vv = np.meshgrid(np.arange(10, w - 10, 20.0), np.arange(10, h - 10, 20.0))
    q = np.stack([uu.ravel(), vv.ravel()], -1)
    q = q[tree.query(q)[0] < 30]
    v = truth.unproject(distortion.remove(truth, q))
    qt = distortion.apply(truth, truth.project(v))
    R = _fit_rotation(cam, v, qt)
    d = cam.project(v @ R.T) - qt
    _, G = _difference_jacobians(cam, cam, v, R, np.ones(len(v), bool), True)
    S = np.einsum("nij,jk,nlk->nil", G, cam.covariance, G)
    z = np.einsum("ni,nij,nj->n", d, np.linalg.inv(S), d)
    return float(np.sqrt(np.mean(np.sum(d * d, 1)))), float(np.mean(z <= 5.991))


def distances(cam, distortion, cal_cam, seed=0) -> float:
    """rms error (mm) of the distances between neighbouring board points triangulated through a rig of two
    calibrated cameras, the images made by the true (distorted) lens."""
    from stereo_fisheye.compare import _fit_rotation

    t_true = np.array([-0.12, 0.0, 0.0])
    rig_true = sf.StereoRig(cam, cam, np.eye(3), t_true)
    # the calibrated camera's frame is the true one up to a small rotation (what the board poses absorb):
    # the rig a rig calibration would find has the baseline in that frame
    v = cam.unproject(np.stack(np.meshgrid(np.arange(40.0, cam.image_size[0], 80), np.arange(40.0, cam.image_size[1], 80)),
                               -1).reshape(-1, 2))
    v = v[np.isfinite(v).all(1)]
    Rf = _fit_rotation(cal_cam, v, distortion.apply(cam, cam.project(v)))
    rig = sf.StereoRig(cal_cam, cal_cam, np.eye(3), Rf @ t_true)
    target = sf.CircleGridTarget(7, 9, 0.04, 0.01)
    errs = []
    for R, t in synthetic.random_board_poses(target, 10, rig_true, seed=seed, distance=(0.5, 1.2)):
        X = target.points() @ R.T + t
        ql = distortion.apply(cam, cam.project(X))
        qr = distortion.apply(cam, cam.project(rig_true.to_right(X)))
        Y = sf.triangulate(rig, ql, qr, method="optimal")
        d_true = np.linalg.norm(X[1:] - X[:-1], axis=1)
        errs.append(np.linalg.norm(Y[1:] - Y[:-1], axis=1) - d_true)
    e = np.concatenate(errs)
    return float(1e3 * np.sqrt(np.nanmean(e * e)))


def bench_synthetic(seeds: int) -> dict:
    truth = sf.CameraModel("kannala_brandt", [1.0, -0.03, 0.002, 0.0, 0.0, 300.0, 300.0, 639.5, 479.5], (1280, 960))
    big = sf.CircleGridTarget(15, 19, 0.03, 0.007)
    out = {}
    for label, dist in (("swirl 0.3 px", synthetic.Swirl(amplitude_px=0.3, period_px=900.0)),
                        ("plain KB", synthetic.Swirl(amplitude_px=0.0))):
        for noise in (0.05, 0.1):
            print(f"\n== synthetic {label}, noise {noise} px, 30 views, {seeds} draw(s)")
            rows = {m: [] for m in MODELS}
            chosen = []
            for s in range(seeds):
                views = _views(truth, big, 30, 3 + s, noise, dist, distance=(0.2, 0.45), full=False)
                for m in MODELS:
                    cal = sf.calibrate_camera(views, big, model=m, decentering=False)
                    fe, cov = field_error(cal.camera, truth, dist, views)
                    rows[m].append((cal.rms, fe, cov, distances(truth, dist, cal.camera, s)))
                if s == 0:
                    ch = sf.calibrate_camera(views, big, model="auto").info["model_choice"]
                    chosen.append(ch["chosen"])
                    print("  auto: " + _auto_line(ch))
            print(f"{'model':28s} {'rms':>7s} {'field err':>9s} {'cover95':>8s} {'dist rms mm':>11s}")
            for m in MODELS:
                a = np.array(rows[m])
                print(f"{m:28s} {a[:, 0].mean():7.4f} {a[:, 1].mean():9.4f} {a[:, 2].mean():8.3f} {a[:, 3].mean():11.4f}")
            print(f"  auto picks: {chosen[0]}")
            out[f"{label} noise {noise}"] = {m: np.array(rows[m]).mean(0).tolist() for m in MODELS} | {"auto": chosen[0]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    ap.add_argument("--skip", default="", help="comma-separated: babel, gmsl, synthetic")
    ap.add_argument("--seeds", type=int, default=1)
    args = ap.parse_args(argv)
    skip = set(filter(None, args.skip.split(",")))
    data = Path(args.data)
    if "babel" not in skip:
        bench_babel(data)
    if "synthetic" not in skip:
        bench_synthetic(args.seeds)
    if "gmsl" not in skip:
        bench_gmsl(data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
