"""Rectification speed and accuracy against OpenCV's fisheye module, in one run.

Compares, for the same Kannala-Brandt camera (converted exactly from OpenCV's K, D), the same
rectifying rotation and the same perspective output camera and size:

* map building: ``stereo_fisheye.rectify_maps.build_map`` (checked interpolation, the default, and
  exact) against ``cv2.fisheye.initUndistortRectifyMap`` (CV_32FC1), and the largest difference
  between the two maps;
* remapping a uint8 image (bicubic): ``RectifiedRig.remap`` against ``cv2.remap`` with OpenCV's maps;
* whole-rig rectification (both maps, output camera choice), perspective and lat-lon;
* the batched torch/kornia path (``kernel='auto'``: OpenCV's kernel on the CPU, ``grid_sample`` on a
  GPU; and ``kernel='grid_sample'`` everywhere): pairs per second for a batch, against the OpenCV loop.

Run:  python benchmarks/bench_rectify.py [--size 1280x960] [--repeat 7] [--batch 8] [--device cpu]
Times are the best of ``--repeat`` runs (the machine may be shared).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

import stereo_fisheye as sf
from stereo_fisheye.geometry.so3 import rodrigues
from stereo_fisheye.rectify.maps import build_map


def best(fn, repeat: int) -> float:
    fn()  # warm up
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def paired(fa, fb, repeat: int) -> tuple[float, float]:
    """Best times of two functions run alternately, so that both see the same machine load."""
    fa(), fb()
    ta, tb = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        fa()
        ta.append(time.perf_counter() - t)
        t = time.perf_counter()
        fb()
        tb.append(time.perf_counter() - t)
    return min(ta), min(tb)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="1280x960")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    ap.add_argument("--fov", type=float, default=100.0, help="perspective output field (degrees)")
    args = ap.parse_args()
    w, h = sf.synthetic.parse_size(args.size)
    rep = args.repeat

    # an OpenCV fisheye camera (a ~190 degree lens) and its exact kannala_brandt equivalent
    f = 0.26 * w
    K = np.array([[f, 0, w / 2 + 1.3], [0, f * 1.002, h / 2 - 0.8], [0, 0, 1]])
    D = np.array([0.012, -0.0031, 0.00042, -0.00002])
    cam = sf.CameraModel.from_opencv_fisheye(K, D, (w, h), fov=190.0)
    # a rig of two such cameras, the right one turned by a fraction of a degree
    R = rodrigues(np.radians([0.4, -0.6, 0.3]))
    rig = sf.StereoRig(cam, cam, R, -R @ np.array([0.12, 0.001, -0.002]))
    rect = sf.rectify_rig(rig, "perspective", fov=args.fov, size=(w, h))
    out = rect.output_camera
    P = np.array([[out.params[1], 0, out.params[3]], [0, out.params[2], out.params[4]], [0, 0, 1]])
    R_cv = rect.R_rect["left"]  # OpenCV's R: camera -> rectified

    print(f"stereo-fisheye {sf.__version__}, OpenCV {cv2.__version__} (threads {cv2.getNumThreads()}), "
          f"size {w}x{h}, perspective output {out.image_size[0]}x{out.image_size[1]} at {args.fov:g} deg, "
          f"best of {rep}")
    rows = []

    # -- map building ---------------------------------------------------------------------------
    cv_map = lambda: cv2.fisheye.initUndistortRectifyMap(K, D, R_cv, P, (w, h), cv2.CV_32FC1)  # noqa: E731
    t_fast, t_cv = paired(lambda: build_map(out, cam, R_cv.T), cv_map, rep)
    t_exact, t_cv2 = paired(lambda: build_map(out, cam, R_cv.T, exact=True), cv_map, max(1, rep // 3))
    cvx, cvy = cv2.fisheye.initUndistortRectifyMap(K, D, R_cv, P, (w, h), cv2.CV_32FC1)
    mx, my, ok, info = build_map(out, cam, R_cv.T)
    ex, ey, _, _ = build_map(out, cam, R_cv.T, exact=True)
    d_cv = float(max(np.max(np.abs(mx - cvx)), np.max(np.abs(my - cvy))))
    d_ex = float(max(np.max(np.abs(mx - ex)), np.max(np.abs(my - ey))))
    d_excv = float(max(np.max(np.abs(ex - cvx)), np.max(np.abs(ey - cvy))))
    rows.append(("map build (one side)", t_fast, t_cv))
    rows.append(("map build, exact", t_exact, t_cv2))

    # -- remapping -------------------------------------------------------------------------------
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (h, w), dtype=np.uint8), (0, 0), 1.5)
    # the same border handling as ours (replicate the source edge)
    t_rsf, t_rcv = paired(lambda: rect.remap(img, img),
                          lambda: [cv2.remap(img, cvx, cvy, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
                                   for _ in range(2)], rep)
    t_rsf, t_rcv = t_rsf / 2, t_rcv / 2
    rows.append(("remap uint8 bicubic (one image)", t_rsf, t_rcv))

    # -- whole rig -------------------------------------------------------------------------------
    t_rig_p, t_cv2x = paired(lambda: sf.rectify_rig(rig, "perspective", fov=args.fov, size=(w, h)),
                             lambda: [cv_map() for _ in range(2)], max(1, rep // 2))
    rows.append(("rectify_rig perspective (2 maps)", t_rig_p, t_cv2x))
    t_rig_l = best(lambda: sf.rectify_rig(rig, "latlon"), max(1, rep // 2))
    ll = sf.rectify_rig(rig, "latlon")

    print()
    print(f"{'':36s} {'ours (ms)':>10s} {'OpenCV (ms)':>12s} {'OpenCV/ours':>12s}")
    for name, a, b in rows:
        print(f"{name:36s} {a * 1e3:10.2f} {b * 1e3:12.2f} {b / a:12.2f}")
    lw, lh = ll.output_camera.image_size
    print(f"{'rectify_rig latlon (2 maps)':36s} {t_rig_l * 1e3:10.2f} {'(none)':>12s}   output {lw}x{lh}")
    print()
    print(f"map accuracy: |ours - OpenCV| max {d_cv:.2e} px; |ours - exact| max {d_ex:.2e} px "
          f"(check {info.max_check_error:.1e}, step {info.step}, exact fraction {info.exact_fraction:.3f}); "
          f"|exact - OpenCV| max {d_excv:.2e} px")

    # -- torch batch -----------------------------------------------------------------------------
    try:
        import kornia  # noqa: F401
        import torch
    except ImportError:
        print("torch/kornia not installed: batched path skipped")
        return
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    n = args.batch
    lefts = np.stack([img] * n)
    tl = torch.from_numpy(lefts)[:, None].to(device)

    def run_torch(kernel):
        a, b = rect.remap(tl, tl, backend="torch", kernel=kernel)
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    a_cv, _ = rect.remap(img, img)
    print()
    print(f"batched remap, {n} pairs of {w}x{h} uint8, bicubic, torch on {device} "
          f"({torch.cuda.get_device_name() if device.startswith('cuda') else f'{torch.get_num_threads()} threads'}):")
    # kernel auto: OpenCV's remap on the CPU (grid_sample on a GPU); grid_sample: torch's kernel everywhere
    for kernel in ("auto", "grid_sample"):
        t_torch, t_loop = paired(lambda k=kernel: run_torch(k), lambda: [rect.remap(im, im) for im in lefts],
                                 max(1, rep // 2))
        a_t, _ = rect.remap(tl[:1], tl[:1], backend="torch", kernel=kernel)
        diff = int(np.max(np.abs(a_t[0, 0].cpu().numpy().astype(int) - a_cv.astype(int))))
        print(f"  torch path, kernel={kernel:<12} {n / t_torch:8.1f} pairs/s   OpenCV loop {n / t_loop:8.1f} pairs/s   "
              f"(torch/OpenCV {t_loop / t_torch:.2f}; max |torch - OpenCV| = {diff} grey levels)")


if __name__ == "__main__":
    main()
