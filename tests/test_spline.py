"""kannala_brandt_spline: a lens with a known non-radial distortion (a swirl) recovered against ground
truth, the prior in the solver and the covariance, model="auto", the camera file and the exports.

Calibrations run on synthetic detections (``render=False`` truth plus Gaussian noise), not images; and
on the real ~185 degree lens of ../shared/data/babelcalib_ov_plane (corners supplied, BabelCalib's
train / test split and protocol).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye import synthetic

NOISE = 0.05  # px per coordinate (circle centres found to ~0.05 px; the benchmark also runs 0.1)
TRUTH = sf.CameraModel("kannala_brandt", [1.0, -0.03, 0.002, 0.0, 0.0, 300.0, 300.0, 639.5, 479.5], (1280, 960))
SWIRL = synthetic.Swirl(amplitude_px=0.3, period_px=900.0)
BIG = sf.CircleGridTarget(15, 19, 0.03, 0.007)


def _bench_models():
    """benchmarks/bench_models.py: its noisy views and its field error against a distorted truth are
    the ones the benchmark reports."""
    spec = importlib.util.spec_from_file_location("bench_models", Path(__file__).parents[1] / "benchmarks" / "bench_models.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


bm = _bench_models()


def _views(cam, target, n, seed, distortion=None, **pose_kw):
    return bm._views(cam, target, n, seed, NOISE, distortion, **pose_kw)


def _field_error(cam: sf.CameraModel, views) -> tuple[float, float]:
    """(rms px of calibrated - true projection, share of points inside the stated 95 % ellipse) over a 20 px
    grid of the pixels within 30 px of a detection, the camera frames aligned by a fitted rotation."""
    return bm.field_error(cam, TRUTH, SWIRL, views)


@pytest.fixture(scope="module")
def swirl():
    views = _views(TRUTH, BIG, 30, 3, SWIRL, distance=(0.2, 0.45), full=False)
    kb = sf.calibrate_camera(views, BIG, decentering=False)
    spl = sf.calibrate_camera(views, BIG, model="kannala_brandt_spline", spline_grid=10)
    return views, kb, spl


def test_swirl_is_recovered_where_kb_cannot(swirl):
    views, kb, spl = swirl
    e_kb, _ = _field_error(kb.camera, views)
    e_spl, cover = _field_error(spl.camera, views)
    assert e_kb >= 0.2  # a radial polynomial cannot represent a swirl
    assert e_spl <= 0.03
    # the residuals are at the noise (rms of a 2-D Gaussian error: sqrt(2) sigma), KB's are not
    assert spl.rms < 1.02 * np.sqrt(2) * NOISE < kb.rms
    # the stated uncertainty covers the true error: one calibration's grid is one draw of a smooth error
    # field (its points are not independent), so only the lower end of the 90-98 % target is asserted here;
    # benchmarks/bench_models.py measures it over several draws
    assert cover >= 0.90


def test_prior_is_in_the_fit_and_the_covariance(swirl):
    _, _, spl = swirl
    cam = spl.camera
    lens = cam.lens
    H, g, cost = lens.prior(cam.params)
    np.testing.assert_allclose(g, H @ np.where(np.arange(lens.n_params) >= lens._i_coef, cam.params, 0.0))
    assert cost > 0
    # the domain is never fitted (like the gauge mu): zero row and column in the covariance
    i = lens.param_names.index("spline_extent")
    assert cam.covariance[i, i] == 0 and cam.covariance[lens.param_names.index("mu")].max() == 0
    # a control value no ray reaches (the corner of the square, beyond theta = T) is fixed by the prior alone:
    # finite, and its posterior variance at most the prior's (s2 times the prior-only inverse)
    j = lens.param_names.index("sx0_0")
    prior_var = spl.info["s2"] * np.linalg.inv(H[lens._i_coef:lens._i_coef + lens.n_coef,
                                                 lens._i_coef:lens._i_coef + lens.n_coef])[0, 0]
    assert np.isfinite(cam.covariance[j, j]) and 0 < cam.covariance[j, j] <= prior_var * (1 + 1e-6)
    # a well-seen control value (the middle of the grid) is fixed by the data: far below its prior variance
    m = lens.param_names.index(f"sx{lens.grid // 2}_{lens.grid // 2}")
    assert cam.covariance[m, m] < 0.1 * prior_var


def test_camera_file_round_trip(swirl, tmp_path):
    _, _, spl = swirl
    sf.save_camera(spl.camera, tmp_path / "spline.json")
    back = sf.load_camera(tmp_path / "spline.json")
    assert back == spl.camera and back.model == "kannala_brandt_spline"
    np.testing.assert_array_equal(back.covariance, spl.camera.covariance)
    v = TRUTH.unproject(np.array([[100.0, 100.0], [640.0, 480.0], [1100.0, 800.0]]))
    np.testing.assert_allclose(back.project(v), spl.camera.project(v), atol=1e-12)


def test_export_says_what_the_format_cannot_hold(swirl, tmp_path):
    _, _, spl = swirl
    res = sf.export_camera(spl.camera, "opencv", tmp_path / "cam.yml")
    assert not res.exact and res.fit[0]["from"] == "kannala_brandt_spline"
    assert any("cannot hold the kannala_brandt_spline correction field" in n for n in res.notes)
    assert np.isfinite(res.fit[0]["rms_px"]) and res.fit[0]["rms_px"] > 0


def test_auto_keeps_the_plain_model_on_a_plain_lens():
    cam = synthetic.classic_camera("equisolid", 185.0)
    target = sf.CircleGridTarget(7, 9, 0.04, 0.01)
    views = _views(cam, target, 10, 1)
    cal = sf.calibrate_camera(views, target, model="auto")
    ch = cal.info["model_choice"]
    assert cal.camera.model == ch["chosen"] == "kannala_brandt"
    assert all(np.isfinite(ch[m]) for m in ("kannala_brandt", "kannala_brandt_decentered", "kannala_brandt_spline"))
    assert cal.camera.meta["calibration"]["model_choice"] == ch


def test_auto_takes_the_spline_only_where_its_halves_agree(swirl):
    """model="auto" on the swirl: the spline's held-out error is about half the plain model's, and its
    fits to the even and the odd views agree, so it is taken.  When the odd views come from a lens with
    twice the swirl (0.6 px), the spline still wins held out (it fits the mean field) but its two halves
    fit two different fields, far beyond their stated uncertainty: it is not determined by the data and
    the plain model is kept (the real right GMSL camera sits near this boundary; this case does not)."""
    views, _, _ = swirl
    spline = "kannala_brandt_spline"
    cal = sf.calibrate_camera(views, BIG, model="auto", spline_grid=10)
    ch = cal.info["model_choice"]
    assert cal.camera.model == ch["chosen"] == spline
    assert ch[spline] < 0.7 * ch["kannala_brandt"]
    assert ch["split_halves"][spline]["agree"] is True and ch["split_halves"][spline]["frac_within_95"] > 0.9
    other = _views(TRUTH, BIG, 30, 3, synthetic.Swirl(amplitude_px=0.6, period_px=900.0), distance=(0.2, 0.45),
                   full=False)
    two = [v if i % 2 == 0 else w for i, (v, w) in enumerate(zip(views, other))]
    cal2 = sf.calibrate_camera(two, BIG, model="auto", spline_grid=10)
    ch2 = cal2.info["model_choice"]
    assert ch2[spline] < 0.7 * ch2["kannala_brandt"]  # what the held-out error alone would take
    h = ch2["split_halves"][spline]
    assert h["agree"] is False and h["frac_within_95"] < 0.5, h
    assert cal2.camera.model == ch2["chosen"] != spline


def test_halves_agree_tells_one_lens_from_two():
    """The determinacy check of model="auto" (calibrate.camera._halves_agree): the even and the odd
    views of one lens agree within their stated uncertainty; when the odd views come from a lens whose
    focal length is 0.3 % longer (~0.5 px at 150 px off centre: no rotation absorbs it), they do not."""
    from stereo_fisheye.calibrate.camera import _calibrate_mono, _finish_mono, _halves_agree, _opts, _prepare
    from stereo_fisheye.models.registry import get_model

    cam = synthetic.classic_camera("equisolid", 185.0)
    other = sf.CameraModel(cam.model, cam.params * np.where(np.arange(len(cam.params)) == 0, 1.003, 1.0),
                           cam.image_size)
    target = sf.CircleGridTarget(7, 9, 0.04, 0.01)
    one = _views(cam, target, 12, 11)
    two = [v if i % 2 == 0 else w for i, (v, w) in enumerate(zip(one, _views(other, target, 12, 12)))]
    opts = _opts("huber", 5.0, 6, 2.0)  # calibrate_camera's defaults
    lens = get_model("kannala_brandt")
    res = {}
    for name, views in (("one", one), ("two", two)):
        vw = _prepare(views, target, None, None)
        full = _finish_mono(_calibrate_mono(vw, target, lens, (), None, None, opts), target, opts)
        res[name] = _halves_agree(vw, target, lens, (), full.camera, opts)
    assert res["one"]["agree"] is True and res["one"]["frac_within_95"] >= 0.95, res
    assert res["two"]["agree"] is False and res["two"]["rms_px"] > 3 * res["one"]["rms_px"], res
    few = _prepare(one[:5], target, None, None)
    assert _halves_agree(few, target, lens, (), cam, opts) == {"agree": False, "why": "only 5 views (3 per half are needed)"}


def test_bad_options_raise():
    target = sf.CircleGridTarget(7, 9, 0.04, 0.01)
    views = _views(synthetic.classic_camera("equisolid", 185.0), target, 4, 2)
    with pytest.raises(sf.InputError, match="not parameters of any model"):
        sf.calibrate_camera(views, target, model="auto", fix=["bogus"])
    with pytest.raises(sf.InputError, match="spline_grid must be one of"):
        sf.calibrate_camera(views, target, model="kannala_brandt_spline", spline_grid=7)
    lens = sf.get_model("kannala_brandt_spline")
    p = lens.example_params()
    p[lens._i_coef + 1] = 0.5  # a control value far from its neighbours: the map folds over
    with pytest.raises(sf.ModelError, match="too steep"):
        lens.check_params(p)


def test_rig_auto_keeps_the_plain_model():
    """calibrate_rig(model="auto") on a plain synthetic rig: both sides choose, the plain model is kept."""
    rig = synthetic.make_rig("equisolid", 185.0, baseline=0.12, seed=2)
    target = sf.CircleGridTarget(7, 9, 0.04, 0.01)
    ds = synthetic.make_dataset(rig, target, 8, render=False, seed=4)
    rng = np.random.default_rng(5)
    sides = {"left": [], "right": []}
    for i in range(8):
        for side, cam in (("left", rig.left), ("right", rig.right)):
            q, vis = ds.true_points(i, side)
            sides[side].append(sf.Detection(q[vis] + rng.normal(0, NOISE, (int(vis.sum()), 2)), np.flatnonzero(vis),
                                            cam.image_size))
    rc = sf.calibrate_rig(sides["left"], sides["right"], target, model="auto")
    assert rc.rig.left.model == rc.rig.right.model == "kannala_brandt"
    assert rc.info["model_choice"]["left"]["chosen"] == "kannala_brandt"
    assert abs(np.linalg.norm(rc.rig.t) - 0.12) < 1e-3


def test_measure_through_a_spline_rig():
    """Triangulation through a rig of spline cameras (it only calls project / unproject): exact distances."""
    lens = sf.get_model("kannala_brandt_spline")
    cam = sf.CameraModel(lens.name, lens.example_params(), (1280, 960))
    rig = sf.StereoRig(cam, cam.with_params(cam.params), sf.rodrigues([0.002, -0.003, 0.001]),
                       np.array([-0.12, 0.0, 0.0]))
    R = sf.rodrigues([0.2, -0.1, 0.05])
    X = BIG.points() @ R.T + np.array([0.05, 0.02, 0.6]) - R @ BIG.points().mean(0)
    ql, qr = rig.left.project(X), rig.right.project(rig.to_right(X))
    Y = sf.triangulate(rig, ql, qr, method="optimal")
    np.testing.assert_allclose(np.linalg.norm(Y[1:] - Y[:-1], axis=1), np.linalg.norm(X[1:] - X[:-1], axis=1),
                               atol=1e-7)


BABEL = Path(__file__).resolve().parents[2] / "shared" / "data" / "babelcalib_ov_plane"


@pytest.mark.real
@pytest.mark.slow
@pytest.mark.skipif(not BABEL.is_dir(), reason=f"real data set not found at {BABEL}")
def test_babelcalib_spline_with_board_warp_removes_the_structure():
    """A real ~185 degree lens, every supplied corner (OpenCV's calibrator fails on them), BabelCalib's
    protocol on the 7 test views (intrinsics frozen, each view's pose fitted): plain KB leaves a residual
    field with structure and a test rms of ~0.475 px; KB + spline with the board's deflection fitted
    reaches <= 0.40 px with no cell of the residual field beyond 4 standard errors."""
    target, sets = bm.read_babel(BABEL)
    kw = dict(decentering=False, max_rms=None, outlier_k=1e9)  # every corner: none is rejected
    n_train, n_test = (sum(len(d) for d in sets[k]) for k in ("train", "test"))
    kb = sf.calibrate_camera(sets["train"], target, **kw)
    spl = sf.calibrate_camera(sets["train"], target, model="kannala_brandt_spline", board_warp=True, **kw)
    for cal in (kb, spl):
        assert sum(v["n"] for v in cal.per_view) == n_train
    test_kb, m_kb = bm.frozen_test_rms(kb.camera, sets["test"], target)
    test_spl, m_spl = bm.frozen_test_rms(spl.camera, sets["test"], target, spl.info["board_deflection"])
    assert m_kb == m_spl == n_test
    assert test_spl <= 0.40 and test_kb > 0.45
    field_kb, field_spl = kb.residual_field(), spl.residual_field()
    assert field_kb.structured and field_kb.n_significant >= 18
    assert field_spl.n_significant == 0 and not field_spl.structured
