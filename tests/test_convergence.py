"""Levenberg-Marquardt says how it ended: convergence is recorded in the result and the camera / rig
file, a fit that did not converge is a CalibrationError, and only the model's own errors count as a
refused step."""

from __future__ import annotations

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.calibrate import solver
from stereo_fisheye.synthetic import classic_camera, make_dataset

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.012)


@pytest.fixture(scope="module")
def dets():
    cam = classic_camera("equisolid", 185.0, (640, 480))
    ds = make_dataset(cam, TARGET, 8, render=False, seed=3, distance=(0.2, 0.5))
    rng = np.random.default_rng(0)
    out = []
    for i in range(len(ds.poses)):
        q, vis = ds.true_points(i)
        out.append(sf.Detection(q[vis] + rng.normal(0, 0.1, (vis.sum(), 2)), np.flatnonzero(vis), cam.image_size))
    return out


def test_convergence_is_recorded_in_the_result_and_the_file(dets, tmp_path):
    cal = sf.calibrate_camera(dets, TARGET)
    conv = cal.info["convergence"]
    assert conv["converged"] and conv["reason"] in ("ftol", "no_descent") and conv["iterations"] >= 1
    assert conv["predicted_decrease"] < solver.CONVERGED_DECREASE
    sf.save_camera(cal.camera, tmp_path / "cam.json")
    assert sf.load_camera(tmp_path / "cam.json").meta["calibration"]["convergence"]["converged"] is True


def test_a_fit_that_does_not_converge_raises(dets, monkeypatch):
    monkeypatch.setattr(solver, "_at_minimum", lambda Ne: (1.0, 0.5))  # a step would still gain 50 %
    with pytest.raises(sf.CalibrationError, match="did not converge"):
        sf.calibrate_camera(dets, TARGET)


def test_lm_reports_max_iter_far_from_the_minimum(dets, monkeypatch):
    """One iteration from the seed is not a minimum: the solver says max_iter, not converged."""
    seen = []
    real = solver.levenberg_marquardt

    def spy(st, obs, weights=None, max_iter=50, ftol=1e-10, *args, **kw):
        st2, info = real(st, obs, weights, max_iter, ftol, *args, **kw)
        seen.append((max_iter, info))
        return st2, info

    import stereo_fisheye.calibrate.fit as fit

    monkeypatch.setattr(fit, "levenberg_marquardt", spy)
    sf.calibrate_camera(dets, TARGET)
    first = [info for m, info in seen if m <= 3]
    assert first and any(i.reason == "max_iter" and not i.converged and i.predicted_decrease > 1e-6 for i in first)
    assert seen[-1][1].converged


def test_only_the_models_own_errors_count_as_a_refused_step(dets, monkeypatch):
    from stereo_fisheye.models.radial import RadialModel

    def broken(self, p):
        raise RuntimeError("a bug, not a verdict on the parameters")

    monkeypatch.setattr(RadialModel, "_check_specific", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        sf.calibrate_camera(dets, TARGET)
