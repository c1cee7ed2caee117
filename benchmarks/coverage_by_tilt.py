"""Coverage of the stated uncertainty against the board's viewing angle, with the true rig.

Renders pairs of a 9x7 circle grid through a 185 deg equisolid rig (12 cm baseline, 1280 x 960) at
board tilts from 0 to 75 degrees (random tilt axis, position and distance 0.45-0.7 m), measures each
pair with ``sf.measure_pair`` and the true rig, and prints per tilt: the pairs measured, the share of
distance errors inside the stated 95 % interval (mean and worst pair) and the median / largest
viewing angle (between the board normal and the lines of sight of either camera).

This is where ``stereo_fisheye.measure.plausibility.GRAZING_LIMIT_DEG`` comes from: beyond it the
pair is reported as "uncertainty not backed".  Distances of one pair share their board, so a pair's
coverage is one correlated sample; read the worst pair as much as the mean.

Run:  python benchmarks/coverage_by_tilt.py [--pairs 8] [--tilts 0,30,45,55,60,65,70,75]
"""

from __future__ import annotations

import argparse

import numpy as np

import stereo_fisheye as sf
from stereo_fisheye.geometry.so3 import rodrigues
from stereo_fisheye.synthetic import RenderOptions, make_rig, render_view


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--tilts", default="0,30,45,55,60,65,70,75")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rig = make_rig("equisolid", 185, (1280, 960), 0.12, seed=1)
    target = sf.CircleGridTarget(7, 9, 0.04, 0.012)
    centre = np.array([0.16, 0.12, 0.0])
    rng = np.random.default_rng(a.seed)
    print("tilt_deg  pairs  coverage_mean  coverage_worst  view_angle_median  view_angle_max")
    for tilt in (float(x) for x in a.tilts.split(",")):
        cov, ang = [], []
        for k in range(a.pairs):
            axis = rng.normal(size=2)
            axis /= np.linalg.norm(axis)
            R = rodrigues(np.radians(tilt) * np.array([axis[0], axis[1], 0.0]))
            p = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.45, 0.7)])
            t = p - R @ centre
            imgs = [render_view(rig.left, target, R, t, RenderOptions(), seed=k),
                    render_view(rig.right, target, rig.R @ R, rig.R @ t + rig.t, RenderOptions(), seed=k)]
            try:
                m = sf.measure_pair(rig, imgs[0], imgs[1], target)
            except sf.StereoFisheyeError:
                continue
            d = m.distances
            cov.append(float(np.mean(np.abs(d["error_m"]) / d["sigma_m"] < 1.959964)))
            ang += list((m.summary["pair_check"]["view_angle_deg"] or {}).values())
        if cov:
            print(f"{tilt:8.0f}  {len(cov):5d}  {np.mean(cov):13.3f}  {np.min(cov):14.3f}  {np.median(ang):17.1f}  "
                  f"{np.max(ang):14.1f}")
        else:
            print(f"{tilt:8.0f}      0  (no pair measured)")


if __name__ == "__main__":
    main()
