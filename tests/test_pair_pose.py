"""A new pair is held against the rig as the calibration held its own pairs (``pair_pose_test``).

A board that moves along the baseline between the two exposures leaves the epipolar residuals
small (the rays still meet) but puts every point at the wrong depth: on the real GMSL pairs two such
pairs held out from the calibration had 2 % and 19 % of their distance errors inside the stated 95 %
interval, while their noise was only 2-3x the calibration's.  The board poses each camera sees
alone show it.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
from scipy.stats import binom

import stereo_fisheye as sf
from stereo_fisheye.calibrate.pairs import CHI2_6_PAIR, pair_pose_test
from stereo_fisheye.synthetic import make_dataset, make_rig, random_board_poses, true_projections

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.01)
NOISE = 0.05  # px


def _dets(cam, R, t, rng, noise=NOISE):
    q, vis = true_projections(cam, TARGET, R, t)
    ids = np.flatnonzero(vis)
    return sf.Detection(q[ids] + rng.normal(0, noise, (ids.size, 2)), ids, cam.image_size)


@lru_cache(maxsize=None)
def _calibrated():
    """A rig calibrated from 12 noisy pairs of a known rig, and that true rig."""
    true = make_rig("equisolid", 185.0, seed=3)
    ds = make_dataset(true, TARGET, 12, render=False, seed=5, distance=(0.3, 0.6))
    rng = np.random.default_rng(7)
    dl, dr = [], []
    for R, t in ds.poses:
        dl.append(_dets(true.left, R, t, rng))
        dr.append(_dets(true.right, true.R @ R, true.R @ t + true.t, rng))
    return sf.calibrate_rig(dl, dr, TARGET).rig, true


def _held_out_pairs(n, seed, move=np.zeros(3)):
    """``n`` new pairs of the true rig; the board moved by ``move`` (m, left frame) before the right
    exposure."""
    _, true = _calibrated()
    rng = np.random.default_rng(seed)
    out = []
    for R, t in random_board_poses(TARGET, n, true, seed=rng, distance=(0.3, 0.6)):
        t2 = t + move
        out.append((_dets(true.left, R, t, rng), _dets(true.right, true.R @ R, true.R @ t2 + true.t, rng)))
    return out


def test_the_calibration_records_its_pair_test():
    rig, _ = _calibrated()
    pt = rig.meta["calibration"]["pair_test"]
    assert pt["threshold_chi2_6"] == CHI2_6_PAIR and pt["n_pairs"] == 12
    assert 1.0 <= pt["covariance_scale"] < 3.0  # Gaussian noise: the formal covariances are about right
    assert pt["pixel_sigma_px"] == pytest.approx([NOISE, NOISE], rel=0.2)
    path_rig = sf.StereoRig.from_dict(rig.to_dict())  # and survives the rig file
    assert path_rig.meta["calibration"]["pair_test"] == pt


def test_a_board_moved_along_the_baseline_between_exposures_is_flagged():
    rig, _ = _calibrated()
    (dl, dr), = _held_out_pairs(1, seed=11, move=np.array([0.004, 0.0, 0.0]))  # 4 mm along the baseline
    m = sf.measure_pair(rig, dl, dr, TARGET)
    pc = m.summary["pair_check"]
    assert pc["noise_ratio"] < 3.0  # the epipolar residuals alone do not show it ...
    assert pc["pose_test"]["sigmas"] > pc["pose_test"]["threshold_sigmas"]  # ... the poses do
    assert not pc["fits_rig"] and "board poses the two cameras see alone differ" in m.warnings[0]
    assert m.summary["distances"]["coverage_95"] < 0.5  # and rightly: the distances are wrong


def test_pairs_exposed_together_pass_at_the_test_level():
    """The threshold is the 1e-4 tail of chi-square(6): among 40 good held-out pairs, two or more
    flags have probability < 1e-4 even at ten times that rate (binomial), so they mean a wrong test."""
    rig, _ = _calibrated()
    pairs = _held_out_pairs(40, seed=12)
    flags = 0
    for dl, dr in pairs:
        ids, ql, qr = dl.common(dr)
        X = TARGET.points()[ids]
        from stereo_fisheye.geometry.rigid import rigid_fit

        start = rigid_fit(X, sf.triangulate(rig, ql, qr, method="midpoint"))
        res = pair_pose_test(rig, X, ql, qr, start)
        assert res is not None and np.isfinite(res["sigmas"])
        flags += not res["fits"]
    assert binom.sf(flags - 1, 40, 1e-3) > 1e-4 or flags == 0, flags


def test_a_rig_without_a_recorded_pair_test_says_so():
    rig, true = _calibrated()
    (dl, dr), = _held_out_pairs(1, seed=13, move=np.array([0.004, 0.0, 0.0]))
    m = sf.measure_pair(true, dl, dr, TARGET)  # a rig file with no calibration record
    assert m.summary["pair_check"]["pose_test"] is None
