"""Circle-grid detection against ``cv2.findCirclesGrid`` on the same rendered fisheye images.

Renders full and partial views of the 9 x 7 circle grid (40 mm pitch, 12 mm radius) through
fisheye lenses of 160-200 degrees with the project's ground-truth renderer (noise sigma 2 grey
levels, blur, vignetting, light gradient, occluders on some partial views), then runs, on every
image in one process:

* ``sf.detect_circle_grid`` without a camera (ellipse centres),
* ``sf.detect_circle_grid`` with the true camera (bias-corrected centres),
* ``cv2.findCirclesGrid`` (symmetric grid, default blob detector).

and prints: full-board detection rate (every circle found, every label right), centre error
against the true image of each circle centre (RMS and max over correctly labelled circles), time
per image (median of ``--repeat`` runs) and partial boards' labelled circles and wrong labels,
with ratios against OpenCV -- of the medians over the images, and of the best of the ``--repeat``
runs per image (the figure least moved by other work on the machine; the load average is printed).
A label counts as right when the labelled position is nearer to that circle's true position than to
any other circle's (up to the grid's symmetry, and for OpenCV also its mirror orderings, since it
states no handedness).

    python benchmarks/bench_detect.py                      # 1280x960, 6 full + 3 partial per lens
    python benchmarks/bench_detect.py --full 2 --partial 1 --size 640x480   # quick look
    python benchmarks/bench_detect.py --cache /tmp/bench_detect              # keep the renders
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np

import stereo_fisheye as sf
from stereo_fisheye.detect.labels import grid_symmetries
from stereo_fisheye.synthetic.render import (
    RenderOptions,
    classic_camera,
    parse_size,
    random_board_poses,
    render_view,
    true_projections,
)

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.012)
LENSES = [("equidistant", 160.0), ("equisolid", 185.0), ("stereographic", 190.0), ("orthographic", 180.0),
          ("equidistant", 200.0)]


def min_minor_axis(cam, target, R, t) -> float:
    """Smallest imaged circle's minor axis (pixels): the detectability of a view."""
    a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    rim = target.points()[:, None, :] + target.radius * np.stack([np.cos(a), np.sin(a), 0 * a], -1)[None]
    q = cam.project(rim.reshape(-1, 3) @ R.T + t, nan_ok=True).reshape(target.n_points, 32, 2)
    d = q - np.nanmean(q, 1, keepdims=True)
    C = np.einsum("nki,nkj->nij", np.nan_to_num(d), np.nan_to_num(d)) / 32
    return float(np.nanmin(2 * np.sqrt(2 * np.clip(np.linalg.eigvalsh(C)[:, 0], 0, None))))


def occlude(img, q, vis, rng):
    """A plain grey disc over part of the board (then noise like the rest of the image)."""
    out = img.astype(float)
    c = q[vis][rng.integers(0, int(vis.sum()))]
    rad = rng.uniform(0.03, 0.08) * min(img.shape)
    cv2.circle(out, (int(c[0]), int(c[1])), int(rad), float(rng.uniform(0.2, 0.6) * 255), -1)
    changed = np.abs(out - img) > 0
    out = out + rng.normal(0, 2.0, out.shape) * changed
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def make_views(size, n_full, n_partial, seed, cache: Path | None):
    views = []
    for li, (kind, fov) in enumerate(LENSES):
        cam = classic_camera(kind, fov, size)
        for full, n in ((True, n_full), (False, n_partial)):
            if n == 0:
                continue
            rng = np.random.default_rng(seed + 100 * li + full)
            poses = []
            for R, t in random_board_poses(TARGET, 4 * n, cam, distance=(0.3, 0.8), max_tilt=60, full=full,
                                               seed=rng):
                # full boards: every circle at least 3 px across (the detectability limit stated by
                # detect_circle_grid); partial boards: anything the pose generator gives
                if not full or min_minor_axis(cam, TARGET, R, t) >= 3.0:
                    poses.append((R, t))
                if len(poses) == n:
                    break
            for j, (R, t) in enumerate(poses):
                name = f"{kind}{fov:.0f}_{'full' if full else 'partial'}_{j}_{size[0]}x{size[1]}_{seed}"
                f = cache / f"{name}.npz" if cache else None
                q, vis = true_projections(cam, TARGET, R, t)
                if f is not None and f.is_file():
                    img = np.load(f)["img"]
                else:
                    opt = RenderOptions(noise_sigma=2.0, vignetting=0.3 * (j % 2), light_gradient=0.2 * (j % 3 == 0))
                    img = render_view(cam, TARGET, R, t, opt, seed=rng)
                    if not full and j % 2 == 0:
                        img = occlude(img, q, vis, rng)
                    if f is not None:
                        f.parent.mkdir(parents=True, exist_ok=True)
                        np.savez_compressed(f, img=img)
                views.append(dict(name=name, cam=cam, img=img, q=q, vis=vis, full=full))
    return views


def _perms(mirror: bool):
    perms = list(grid_symmetries(TARGET))
    if mirror:
        ids = np.arange(TARGET.n_points)
        r, c = ids // TARGET.cols, ids % TARGET.cols
        perms += [r * TARGET.cols + (TARGET.cols - 1 - c), (TARGET.rows - 1 - r) * TARGET.cols + c]
    return perms


def score(points, ids, q, mirror=False):
    """(right labels mask, errors) under the best symmetric relabelling of the truth."""
    qq = np.nan_to_num(q, nan=1e9)
    best = None
    for perm in _perms(mirror):
        phys = perm[ids]
        d = np.linalg.norm(points[:, None, :] - qq[None], axis=2)  # (N, 63)
        right = np.argmin(d, axis=1) == phys
        e = d[np.arange(len(ids)), phys]
        if best is None or right.sum() > best[0].sum():
            best = (right, e)
    return best


def run_ours(img, cam):
    det = sf.detect_circle_grid(img, TARGET, camera=cam)
    if det is None:
        return np.zeros((0, 2)), np.zeros(0, int)
    return det.points, det.ids


def run_cv(img, cam):
    ok, c = cv2.findCirclesGrid(img, (TARGET.cols, TARGET.rows), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
    if not ok or c is None:
        return np.zeros((0, 2)), np.zeros(0, int)
    return c.reshape(-1, 2).astype(np.float64), np.arange(TARGET.n_points)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="1280x960")
    ap.add_argument("--full", type=int, default=6, help="full-board views per lens (default 6)")
    ap.add_argument("--partial", type=int, default=3, help="partial-board views per lens (default 3)")
    ap.add_argument("--repeat", type=int, default=3, help="timing runs per image and method (median)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", help="folder to keep rendered images in (re-used on the next run)")
    args = ap.parse_args()
    size = parse_size(args.size)
    t0 = time.perf_counter()
    views = make_views(size, args.full, args.partial, args.seed, Path(args.cache) if args.cache else None)
    print(f"{len(views)} views ({sum(v['full'] for v in views)} full, {sum(not v['full'] for v in views)} partial) "
          f"at {size[0]}x{size[1]}, lenses {', '.join(f'{k} {f:.0f}' for k, f in LENSES)}; "
          f"rendered/loaded in {time.perf_counter() - t0:.0f} s")
    methods = {
        "ours (no camera)": (run_ours, False, False),
        "ours (camera, bias-corrected)": (run_ours, True, False),
        "cv2.findCirclesGrid": (run_cv, False, True),
    }
    stats = {m: dict(full_ok=0, full_n=0, err=[], times=[], best=[], p_lab=0, p_wrong=0, p_vis=0) for m in methods}
    load0 = os.getloadavg()[0]
    for v in views:
        for m, (fn, use_cam, mirror) in methods.items():
            ts = []
            for _ in range(max(1, args.repeat)):
                t1 = time.perf_counter()
                pts, ids = fn(v["img"], v["cam"] if use_cam else None)
                ts.append(time.perf_counter() - t1)
            s = stats[m]
            s["times"].append(float(np.median(ts)))
            s["best"].append(min(ts))
            right, e = score(pts, ids, v["q"], mirror) if len(ids) else (np.zeros(0, bool), np.zeros(0))
            if v["full"]:
                s["full_n"] += 1
                if len(ids) == TARGET.n_points and right.all():
                    s["full_ok"] += 1
                s["err"].append(e[right])
            else:
                s["p_vis"] += int(v["vis"].sum())
                s["p_lab"] += int(right.sum())
                s["p_wrong"] += int((~right).sum())
    rows = []
    for m, s in stats.items():
        e = np.concatenate(s["err"]) if s["err"] else np.zeros(0)
        rows.append([m, f"{s['full_ok']}/{s['full_n']} ({100 * s['full_ok'] / max(s['full_n'], 1):.0f} %)",
                     f"{np.sqrt(np.mean(e ** 2)):.4f}" if e.size else "-", f"{e.max():.3f}" if e.size else "-",
                     f"{1e3 * np.median(s['times']):.1f}", f"{1e3 * np.max(s['times']):.1f}",
                     f"{s['p_lab']}/{s['p_vis']}", str(s["p_wrong"])])
    header = ["method", "full boards", "RMS px", "max px", "ms/img (median)", "ms (max)", "partial: labelled/visible",
              "wrong labels"]
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    for r in [header, ["-" * w for w in widths]] + rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths)))
    print(f"load average (1 min) {load0:.2f} at the start, {os.getloadavg()[0]:.2f} at the end; "
          f"best of {max(1, args.repeat)} per image, median over images: "
          + ", ".join(f"{m} {1e3 * np.median(s['best']):.1f} ms" for m, s in stats.items()))
    cvs = stats["cv2.findCirclesGrid"]
    ecv = np.concatenate(cvs["err"]) if cvs["err"] else np.zeros(0)
    for m in list(methods)[:2]:
        s = stats[m]
        e = np.concatenate(s["err"]) if s["err"] else np.zeros(0)
        ratio_t = np.median(s["times"]) / np.median(cvs["times"])
        ratio_b = np.median(s["best"]) / np.median(cvs["best"])
        line = f"{m}: time / cv2 = {ratio_t:.2f} (median per image), {ratio_b:.2f} (best of {max(1, args.repeat)} per image)"
        if e.size and ecv.size:
            line += f", RMS error / cv2 = {np.sqrt(np.mean(e ** 2)) / np.sqrt(np.mean(ecv ** 2)):.3f}"
        line += f", full-board rate {s['full_ok']}/{s['full_n']} vs cv2 {cvs['full_ok']}/{cvs['full_n']}"
        print(line)


if __name__ == "__main__":
    main()
