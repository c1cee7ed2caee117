"""Triangulation benchmark: stereo_fisheye.triangulate vs OpenCV, speed on one core and accuracy.

One run, same points for both: N random points in view of both cameras of a 185 degree equisolid
rig (12 cm baseline, 1280 x 960), at 0.3-3 m, their true projections plus Gaussian pixel noise.

* speed (best of ``--repeat``, one thread: BLAS and OpenCV pinned to one core): ``midpoint``,
  ``optimal``, ``optimal`` with covariance, on the classic-model rig and on a kannala_brandt rig
  (the model a calibration gives); OpenCV's fisheye pipeline (``cv2.fisheye.undistortPoints`` on
  both sides + ``cv2.triangulatePoints`` + de-homogenisation) on the points it can take (less than
  90 degrees off both axes: it works on the z = 1 plane);
* accuracy on the same noisy pixels: RMS 3-D error of each method, for the points OpenCV can take.

    python benchmarks/bench_triangulate.py [-n 1000000] [--noise 0.1] [--repeat 3]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import stereo_fisheye as sf  # noqa: E402
from stereo_fisheye.synthetic.render import make_rig

TARGETS = {"midpoint": 5e6, "optimal": 1e6}  # point pairs per second (issue 6)


def scene(rig, n, noise, seed=0):
    rng = np.random.default_rng(seed)
    X = np.zeros((0, 3))
    while len(X) < n:
        P = rng.normal(size=(2 * n, 3))
        P /= np.linalg.norm(P, axis=1)[:, None]
        P *= rng.uniform(0.3, 3.0, (2 * n, 1))
        _, vl = rig.left.project_valid(P, nan_ok=True)
        _, vr = rig.right.project_valid(rig.to_right(P), nan_ok=True)
        X = np.concatenate([X, P[vl & vr]])
    X = X[:n]
    ql = rig.left.project(X) + rng.normal(0, noise, (n, 2))
    qr = rig.right.project(rig.to_right(X)) + rng.normal(0, noise, (n, 2))
    return X, ql, qr


def kb_rig(rig):
    """The rig with each camera replaced by a 5-term kannala_brandt fit of its r(theta)."""
    cams = []
    for c in (rig.left, rig.right):
        th = np.linspace(1e-3, c.theta_max, 400)
        r = c.lens.radius(th, c.params)
        A = np.stack([th ** (2 * k + 1) for k in range(5)], 1)
        k = np.linalg.lstsq(A, r, rcond=None)[0]
        cams.append(sf.CameraModel("kannala_brandt", [*k, *c.params[-4:]], c.image_size, fov=c.fov))
    return sf.StereoRig(cams[0], cams[1], rig.R, rig.t)


def best(fn, repeat):
    t = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        t = min(t, time.perf_counter() - t0)
    return out, t


def opencv_pipeline(rig):
    import cv2

    cv2.setNumThreads(1)
    Kl, Dl = _kd(rig.left)
    Kr, Dr = _kd(rig.right)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([rig.R, rig.t[:, None]])

    def run(ql, qr):
        ul = cv2.fisheye.undistortPoints(ql.reshape(-1, 1, 2), Kl, Dl).reshape(-1, 2)
        ur = cv2.fisheye.undistortPoints(qr.reshape(-1, 1, 2), Kr, Dr).reshape(-1, 2)
        H = cv2.triangulatePoints(P1, P2, ul.T, ur.T)
        return (H[:3] / H[3]).T

    return run


def _kd(cam):
    """OpenCV's fisheye K, D of a camera (exact for kannala_brandt; a fit for the classic models)."""
    if cam.model != "kannala_brandt":
        th = np.linspace(1e-3, min(cam.theta_max, np.radians(89)), 400)
        r = cam.lens.radius(th, cam.params)
        A = np.stack([th ** (2 * k + 1) for k in range(5)], 1)
        k = np.linalg.lstsq(A, r, rcond=None)[0]
        cam = sf.CameraModel("kannala_brandt", [*k, *cam.params[-4:]], cam.image_size)
    return cam.to_opencv_fisheye()


def _err_mm(P, X):
    e = 1e3 * np.linalg.norm(P - X, axis=1)
    e = e[np.isfinite(e)]
    return float(np.median(e)), float(np.percentile(e, 90))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=1_000_000, help="point pairs (default 1e6)")
    ap.add_argument("--noise", type=float, default=0.1, help="pixel noise sigma (default 0.1 px)")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    base = make_rig("equisolid", 185.0)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{a.n} point pairs at 0.3-3 m, noise {a.noise} px, one thread; load average {load:.1f} on "
          f"{os.cpu_count()} cpus (timings on a busy machine are pessimistic; process cpu time in brackets)")
    hdr = (f"{'rig':<16}{'method':<22}{'M pairs/s':>10}{'target':>8}{'vs OpenCV':>11}"
           f"{'median / p90 3-D error mm (<89 deg)':>38}{'  all points':>14}")
    print(hdr)
    print("-" * len(hdr))
    for name, r in (("equisolid", base), ("kannala_brandt", kb_rig(base))):
        X, ql, qr = scene(r, a.n, a.noise)
        Xr = r.to_right(X)
        th_l = np.degrees(np.arctan2(np.hypot(X[:, 0], X[:, 1]), X[:, 2]))
        th_r = np.degrees(np.arctan2(np.hypot(Xr[:, 0], Xr[:, 1]), Xr[:, 2]))
        front = (th_l < 89) & (th_r < 89)
        run_cv = opencv_pipeline(r)
        Xcv, t_cv = best(lambda f=run_cv, u=ql[front], v=qr[front]: f(u, v), a.repeat)
        cv_rate = front.sum() / t_cv
        for method, kw in (("midpoint", {}), ("optimal", {}), ("optimal+covariance", {"return_covariance": True})):
            m = method.split("+")[0]
            c0 = time.process_time()
            out, t = best(lambda r=r, u=ql, v=qr, m=m, kw=kw: sf.triangulate(r, u, v, method=m, pixel_sigma=a.noise, **kw),
                          a.repeat)
            cpu = (time.process_time() - c0) / a.repeat
            P = out[0] if isinstance(out, tuple) else out
            med, p90 = _err_mm(P[front], X[front])
            amed, ap90 = _err_mm(P, X)
            rate = a.n / t
            tgt = TARGETS.get(method)
            mark = "" if tgt is None else ("ok" if rate >= tgt else "BELOW")
            print(f"{name:<16}{method:<22}{rate / 1e6:10.2f}{mark:>8}{rate / cv_rate:10.2f}x"
                  f"{med:>24.3f} / {p90:<11.3f}{amed:8.3f} / {ap90:<7.3f}[{a.n / cpu / 1e6:.2f} M/s cpu]")
        exact = "exact model" if r.left.model == "kannala_brandt" else "4-term fit of the model"
        med, p90 = _err_mm(Xcv, X[front])
        print(f"{'':<16}{'opencv undistort+DLT':<22}{cv_rate / 1e6:10.2f}{'':>8}{1.0:10.2f}x{med:>24.3f} / {p90:<11.3f}"
              f"  ({exact}; only the {100 * front.mean():.0f} % of points < 89 deg)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
