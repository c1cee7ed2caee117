"""The refined line-based correction and its model choice against ground truth that the project did not
make: grids rendered by ``benchmarks/line_truth.py`` (inverse mapping through a lens written out
there), errors computed there over radii against the true mapping, and the oracle fit of a model
(the best that model can do on the lens).  Also the division model of ``LineCorrection``."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.lines.extraction import extract_lines
from stereo_fisheye.lines.model import LineCorrection
from stereo_fisheye.synthetic.lines import render_line_grid, sample_lines


def _line_truth():
    spec = importlib.util.spec_from_file_location("line_truth", Path(__file__).parents[1] / "benchmarks" / "line_truth.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


lt = _line_truth()
SIZE = (400, 300)
GRID = {"spacing": 28.0, "noise": 2.0, "blur": 0.7, "supersample": 3}


@pytest.fixture(scope="module")
def grids():
    out = {}
    for fam, st in (("polynomial", 1.45), ("equidistant", 60.0), ("stereographic", 70.0)):
        img, F, Rc = lt.render(fam, st, SIZE, **GRID)
        out[fam] = (img, F, Rc)
    return out


@pytest.fixture(scope="module")
def refined(grids):
    return {fam: sf.estimate_line_correction(img) for fam, (img, _, _) in grids.items()}


# -- the independent reference itself -------------------------------------------------------------


def test_oracle_is_zero_for_a_model_that_holds_the_lens_and_not_otherwise():
    Rc = 250.0
    F = lt.true_mapping("stereographic", 70.0, Rc)  # r_u = r_d / (1 - r_d^2 / 4 f^2): one division term
    assert max(lt.oracle("division", 1, F, Rc)) < 1e-12
    assert min(lt.oracle("polynomial", 2, F, Rc)) > 1e-3
    # a correction that is exactly the truth up to scale has no error; 1 % too strong at the corner has
    G = lt.true_mapping("polynomial", 1.45, Rc)
    assert max(lt.errors(lambda r: 3.0 * G(r) / r, G, Rc)) < 1e-12
    ea, em = lt.errors(lambda r: G(r) / r * (1 + 0.01 * (r / Rc) ** 2), G, Rc)
    assert 0.001 < ea < 0.005 and em == pytest.approx(0.005, rel=0.05)


# -- extraction -----------------------------------------------------------------------------------


def test_ridge_samples_are_sub_pixel_and_each_line_is_one_true_line(grids):
    img, F, _ = grids["equidistant"]
    lines, weights = extract_lines(img, detector="ridge", return_weights=True)
    labels = [lt.grid_labels(p, F, SIZE, GRID["spacing"]) for p in lines]
    d = np.concatenate([dist for _, dist in labels])
    # noise 2 grey levels on a contrast of 200: a few hundredths of a pixel, no sample off its line
    assert np.median(d) < 0.08 and np.percentile(d, 99.9) < 0.6 and d.max() < 1.5
    for lab, _ in labels:  # no line merged with another
        assert np.mean(lab == np.bincount(lab - lab.min()).argmax() + lab.min()) >= 0.99
    # every long true line is found: the grid has ~ (W + H) / spacing lines
    assert len(lines) >= 0.9 * (SIZE[0] + SIZE[1]) / GRID["spacing"]
    w = np.concatenate(weights)
    assert np.all(w > 0) and np.median(w) == pytest.approx(1.0, rel=0.2)
    # the paper's grey minima are integer pixels: the ridge samples are much closer to the lines
    mins = extract_lines(img, 120.0)  # halfway between paper and ink
    dm = np.concatenate([lt.grid_labels(p, F, SIZE, GRID["spacing"])[1] for p in mins])
    assert np.median(d) < 0.5 * np.median(dm)


def test_ridge_samples_are_not_pixel_locked():
    """On a noise-free grid rendered finely enough (12 x 12 sub-samples: the edges snap to 1/12 px),
    the ridge samples lie within a few hundredths of a pixel of the true lines, and the Newton steps
    on the interpolated derivatives matter: without them the samples are locked towards pixel
    centres and lie twice as far off."""
    import stereo_fisheye.lines.extraction as ex

    size = (280, 210)  # small: a 12 x 12 supersampled render is slow
    img, F, _ = lt.render("polynomial", 1.45, size, spacing=GRID["spacing"], noise=0.0, blur=0.7, supersample=12)
    d_newton = np.concatenate([lt.grid_labels(p, F, size, GRID["spacing"])[1] for p in extract_lines(img, detector="ridge")])
    steps = ex.RIDGE_NEWTON_STEPS
    try:
        ex.RIDGE_NEWTON_STEPS = 0
        d_taylor = np.concatenate([lt.grid_labels(p, F, size, GRID["spacing"])[1]
                                   for p in extract_lines(img, detector="ridge")])
    finally:
        ex.RIDGE_NEWTON_STEPS = steps
    rms_n, rms_t = np.sqrt(np.mean(d_newton**2)), np.sqrt(np.mean(d_taylor**2))
    assert rms_n < 0.03 and rms_n < 0.6 * rms_t, (rms_n, rms_t)


# -- the refined estimate at the limit of its model ----------------------------------------------


@pytest.mark.parametrize("fam", ["polynomial", "equidistant", "stereographic"])
def test_refined_error_is_the_models_not_the_estimators(fam, grids, refined):
    img, F, Rc = grids[fam]
    c = refined[fam]
    ea, em = lt.errors(c.factor, F, Rc)
    oa, om = lt.oracle(c.model, c.n_terms, F, Rc)
    # the samples' noise (~0.05 px) allows ~1e-4 of the radius; beyond it, the model's own limit
    assert ea <= 1.5 * oa + 1.5e-4 and em <= 1.5 * om + 1e-3, (c.model, c.n_terms, ea, em, oa, om)
    # far below what the paper's model (2-term polynomial) can reach on a fisheye at all
    pa, pm = lt.oracle("polynomial", 2, F, Rc)
    if fam != "polynomial":
        assert ea < 0.3 * pa and em < 0.5 * pm
    # the paper's slope method on the paper's samples is worse than the refined one
    s = sf.estimate_line_correction(img, "slope", threshold=120.0)
    assert lt.errors(s.factor, F, Rc)[0] > ea


@pytest.mark.parametrize("fam,strength", [("division", 1.45), ("equisolid", 70.0)])
def test_refined_on_exact_points_reaches_the_model_limit(fam, strength):
    # exact points of the true lines (no image): what is left is the model's limit alone
    lines, F, Rc = lt.exact_lines(fam, strength, SIZE, spacing=28.0, step=3.0)
    c = sf.estimate_line_correction(lines, image_size=SIZE)
    ea, em = lt.errors(c.factor, F, Rc)
    oa, om = lt.oracle(c.model, c.n_terms, F, Rc)
    # straightness and EA are not the same criterion: on a lens no candidate holds exactly, the
    # straightest model is not the EA-optimal one, but within 2x of it (EM, the worst radius, is
    # further: straightness weighs where the lines are, EM the corner they do not reach)
    assert ea <= 2.0 * oa + 1e-9, (c.model, c.n_terms, ea, em, oa, om)
    assert ea < 0.05 * lt.oracle("polynomial", 2, F, Rc)[0]  # the paper's model cannot come near
    if fam == "division":
        assert (c.model, c.n_terms) == ("division", 1) and ea < 1e-9


def test_model_choice_finds_the_family_that_holds_the_lens(refined):
    # the polynomial lens is the paper's 2-term polynomial; the stereographic one is one division term;
    # the equidistant one is the fisheye family's first term (the perspective view of theta = r / f)
    assert (refined["polynomial"].model, refined["polynomial"].n_terms) == ("polynomial", 2)
    assert (refined["stereographic"].model, refined["stereographic"].n_terms) == ("division", 1)
    assert (refined["equidistant"].model, refined["equidistant"].n_terms) == ("fisheye", 1)
    for c in refined.values():
        info = c.info
        # the held-out lines are straight to the samples' precision (a few hundredths of a pixel)
        assert 0.01 < info["held_out_rms_px"] < 0.1
        cands = {(t["model"], t["n_terms"]): t["held_out_rms_px"] for t in info["candidates"]}
        assert cands[(c.model, c.n_terms)] == pytest.approx(info["held_out_rms_px"]) == c.held_out_rms_px
        # a one-term polynomial cannot straighten these lenses: its held-out lines stay bent
        assert cands[("polynomial", 1)] > 3 * info["held_out_rms_px"]
        assert "warning" not in info


def test_refined_fixed_model_on_exact_points_recovers_the_coefficients():
    _, truth = render_line_grid("polynomial", "medium", (320, 240), spacing=24)
    lines = sample_lines(truth, step=2.0)
    c = sf.estimate_line_correction(lines, model="polynomial", n_terms=2, image_size=(320, 240))
    p = truth.params
    np.testing.assert_allclose(c.info["normalised_k"], [p["c2"], p["c4"]], rtol=1e-4)
    assert c.info["held_out_rms_px"] is None and c.method == "refined"
    # weights are honoured: one line weighted 1e-6 has the influence of none
    w = [np.ones(len(q)) for q in lines]
    bent = lines[0] + [[0.0, 3.0]] * np.linspace(-1, 1, len(lines[0]))[:, None] ** 2
    cw = sf.estimate_line_correction([bent] + lines[1:], model="polynomial", n_terms=2, image_size=(320, 240),
                                     weights=[w[0] * 1e-6] + w[1:])
    np.testing.assert_allclose(cw.info["normalised_k"], c.info["normalised_k"], rtol=1e-3)


def test_refined_coefficient_covariance_is_honest():
    """The refined fit's coefficient covariance against the truth: 40 sets of 14 noisy lines (0.3 px)
    under an exactly representable 2-term polynomial; each error's Mahalanobis distance is chi-square
    with 2 degrees of freedom, so their sum over the sets is chi-square(80) and 95 % ellipses hold the
    truth as often as a binomial with p = 0.95 allows."""
    from scipy.stats import binom, chi2

    w, h = 640, 480
    R = np.hypot(w / 2, h / 2)
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    k_true = np.array([0.12, 0.03])  # normalised: tC = 1 + k1 s + k2 s^2, s = (r / R)^2

    def distort(u):  # undistorted -> distorted, normalised, by Newton on rho tC(rho) = |u|
        ru = np.hypot(*u.T)
        rd = ru.copy()
        for _ in range(30):
            s2 = rd * rd
            rd = rd - (rd * (1 + k_true[0] * s2 + k_true[1] * s2 * s2) - ru) / (1 + 3 * k_true[0] * s2 + 5 * k_true[1] * s2 * s2)
        return u * (rd / np.maximum(ru, 1e-12))[:, None]

    rng = np.random.default_rng(1)
    d2 = []
    for _ in range(40):
        lines = []
        for _ in range(14):
            ang, off = rng.uniform(0, np.pi), rng.uniform(0.15, 0.7)
            nrm = np.array([np.cos(ang), np.sin(ang)])
            u = off * nrm + np.linspace(-1.2, 1.2, 120)[:, None] * np.array([-nrm[1], nrm[0]])
            p = distort(u) * R + c
            inside = (p[:, 0] > 0) & (p[:, 0] < w - 1) & (p[:, 1] > 0) & (p[:, 1] < h - 1)
            if inside.sum() > 20:
                lines.append(p[inside] + rng.normal(0, 0.3, (inside.sum(), 2)))
        corr = sf.estimate_line_correction(lines, "refined", image_size=(w, h), model="polynomial", n_terms=2,
                                           center=tuple(c))
        e = np.array(corr.info["normalised_k"]) - k_true
        d2.append(e @ np.linalg.solve(np.array(corr.info["covariance_normalised_k"]), e))
    d2 = np.array(d2)
    assert chi2.ppf(0.0005, 80) < d2.sum() < chi2.ppf(0.9995, 80), d2.sum()
    k = int(np.sum(d2 < chi2.ppf(0.95, 2)))
    assert binom.cdf(k, 40, 0.95) > 1e-3, k


def test_straight_edges_of_a_checkerboard():
    # no dark lines at all: the edges between the squares are the straight lines
    img, F, Rc = lt.render_checkerboard("equidistant", 60.0, (640, 480), square=40.0, supersample=3)
    lines = extract_lines(img, detector="edge")
    d = np.concatenate([lt.grid_labels(p, F, (640, 480), 40.0)[1] for p in lines])
    assert np.median(d) < 0.08 and np.percentile(d, 99) < 0.5
    c = sf.estimate_line_correction(img, detector="edge")
    ea, em = lt.errors(c.factor, F, Rc)
    oa, om = lt.oracle(c.model, c.n_terms, F, Rc)
    assert ea <= 1.5 * oa + 1.5e-4 and em <= 1.5 * om + 1e-3, (c.model, c.n_terms, ea, em, oa, om)
    # one true edge line per extracted line, whatever the polarity of its pieces
    for p in lines:
        lab = lt.grid_labels(p, F, (640, 480), 40.0)[0]
        assert np.mean(lab == np.bincount(lab - lab.min()).argmax() + lab.min()) >= 0.97


def test_pieces_of_one_line_are_joined():
    _, truth = render_line_grid("equidistant", "medium", (320, 240), spacing=24)
    lines = sample_lines(truth, step=2.0)
    long_i = int(np.argmax([len(q) for q in lines]))
    q = lines[long_i]
    pieces = [q[: len(q) // 3], q[2 * len(q) // 3:]]  # a gap of a third of the line
    c = sf.estimate_line_correction(lines[:long_i] + pieces + lines[long_i + 1:], model="division", n_terms=3,
                                    image_size=(320, 240))
    assert c.info["lines_merged"] >= 1


def test_distortion_centre_is_estimated():
    # a fisheye whose centre is 9 px right of and 6 px above the image centre
    img, F, Rc = lt.render("equidistant", 60.0, SIZE, center_offset=(9.0, -6.0), **GRID)
    fixed = sf.estimate_line_correction(img, n_terms=2)
    est = sf.estimate_line_correction(img, n_terms=2, center="estimate")
    true_c = np.array([(SIZE[0] - 1) / 2 + 9.0, (SIZE[1] - 1) / 2 - 6.0])
    # ~0.05 px samples on ~15 lines fix the centre to a small fraction of a pixel
    assert np.hypot(*(est.center - true_c)) < 0.5
    assert est.info["center_initial"] == [(SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2]
    # at the wrong centre no radial model straightens the lines; at the estimated one they are
    assert fixed.info["held_out_rms_px"] > 3 * est.info["held_out_rms_px"]
    assert est.info["held_out_rms_px"] < 0.1
    with pytest.raises(sf.InputError, match="refined"):
        sf.estimate_line_correction(img, "slope", center="estimate")
    with pytest.raises(sf.InputError, match="center"):
        sf.estimate_line_correction(img, center="middle")


def test_refined_bad_arguments():
    x = np.arange(20.0, 300.0, 4.0)
    two = [np.stack([x, 30.0 + 1e-4 * (x - 160) ** 2], -1), np.stack([x, 200.0 - 1e-4 * (x - 160) ** 2], -1)]
    for kwargs, match in (
        ({"model": "rational"}, "model"),
        ({"method": "slope", "model": "division"}, "division"),
        ({"weights": [np.ones(3)]}, "weights"),
        ({"weights": [np.ones(len(x)), -np.ones(len(x))]}, "positive"),
        ({"folds": 1}, "folds"),
    ):
        with pytest.raises(sf.InputError, match=match):
            sf.estimate_line_correction(two, image_size=(320, 240), **kwargs)
    with pytest.raises(sf.InputError, match="weights are for point lists"):
        sf.estimate_line_correction(np.full((60, 80), 200, np.uint8), weights=[np.ones(3)])
    with pytest.raises(sf.InputError, match="detector"):
        extract_lines(np.full((60, 80), 200, np.uint8), detector="canny")


# -- the division model ---------------------------------------------------------------------------


def test_division_model_formula_round_trip_and_pole():
    c = LineCorrection([0.9, -2e-6, 1e-12], image_size=(640, 480), model="division")
    rng = np.random.default_rng(4)
    d = rng.uniform([0, 0], [639, 479], (300, 2))
    x = d - c.center
    r = np.hypot(*x.T)
    np.testing.assert_allclose(c.undistort_points(d), c.center + (0.9 / (1 - 2e-6 * r**2 + 1e-12 * r**4))[:, None] * x,
                               atol=1e-9)
    np.testing.assert_allclose(c.distort_points(c.undistort_points(d)), d, atol=1e-7)
    assert c.zoom == 0.9 and list(c.tk) == [1.0, -2e-6, 1e-12]
    # 1 - 4e-6 r^2 vanishes at r = 500 px: the model ends there
    pole = LineCorrection([1.0, -4e-6], image_size=(640, 480), model="division")
    assert pole.valid_radius == pytest.approx(500.0, rel=1e-9)
    with pytest.raises(sf.ModelError, match="model"):
        LineCorrection([1.0], image_size=(64, 48), model="rational")


def test_fisheye_family_formula_round_trip_and_limit():
    # q alone: the perspective view of an equidistant lens, r_u = k0 f tan(r / f) with q = 1 / f^2
    f = 300.0
    c = LineCorrection([0.9, 1 / f**2], image_size=(640, 480), model="fisheye")
    r = np.linspace(0.5, 460.0, 200)
    np.testing.assert_allclose(c.radius(r), 0.9 * f * np.tan(r / f), rtol=1e-12)
    assert c.valid_radius == pytest.approx(np.pi / 2 * f, rel=1e-9)  # theta = 90 degrees
    d = np.random.default_rng(5).uniform([0, 0], [639, 479], (300, 2))
    np.testing.assert_allclose(c.distort_points(c.undistort_points(d)), d, atol=1e-7)
    # q < 0 is the tanh branch, b2 and b4 the angle's series: against the formula written out
    g = LineCorrection([1.1, -2e-6, 3e-7, -1e-12], image_size=(640, 480), model="fisheye")
    a = np.sqrt(2e-6)
    theta = a * r * (1 + 3e-7 * r**2 - 1e-12 * r**4)
    np.testing.assert_allclose(g.factor(r), 1.1 * np.tanh(theta) / (a * r), rtol=1e-12)
    h = 1e-4  # the radius derivative the inverse polishes with
    np.testing.assert_allclose(g._radius_derivative(r), (g.radius(r + h) - g.radius(r - h)) / (2 * h), rtol=1e-7)
    back = LineCorrection.from_dict(json.loads(json.dumps(g.to_dict())))
    assert back.model == "fisheye" and np.array_equal(back.k, g.k) and g.to_dict()["k_names"] == ["k0", "q", "b2", "b4"]


def test_fisheye_family_holds_an_equidistant_lens_exactly():
    lines, F, Rc = lt.exact_lines("equidistant", 60.0, SIZE, spacing=28.0, step=3.0)
    c = sf.estimate_line_correction(lines, image_size=SIZE)
    assert (c.model, c.n_terms) == ("fisheye", 1)
    assert max(lt.errors(c.factor, F, Rc)) < 1e-9
    f = Rc / np.radians(60.0)  # the lens's focal length (px): q = 1 / f^2
    assert c.k[1] == pytest.approx(1 / f**2, rel=1e-6)


def test_saved_corrections_load_old_and_new():
    div = LineCorrection([0.95, -1e-6], (300.0, 200.0), (640, 480), method="refined", model="division")
    back = LineCorrection.from_dict(json.loads(json.dumps(div.to_dict())))
    assert back.model == "division" and np.array_equal(back.k, div.k)
    # a file written before the division model existed (no "family"): the polynomial, as before
    old = {"format": "stereo-fisheye/line-correction", "k": [0.95, 1e-6, 2e-12], "center": [300.0, 200.0],
           "image_size": [640, 480], "method": "slope", "n_terms": 2, "info": {}}
    c = LineCorrection.from_dict(old)
    assert c.model == "polynomial"
    r = 100.0
    assert c.factor(r) == pytest.approx(0.95 + 1e-6 * r**2 + 2e-12 * r**4)


def test_cli_default_is_refined(tmp_path, grids):
    from stereo_fisheye.cli import main
    from stereo_fisheye.imaging.read import write_image

    img, F, Rc = grids["stereographic"]
    src = tmp_path / "grid.png"
    write_image(src, img)
    js = tmp_path / "c.json"
    assert main(["correct-lines", str(src), "-o", str(tmp_path / "out.png"), "--json", str(js)]) == 0
    d = json.loads(js.read_text())
    c = LineCorrection.from_dict(d)
    assert d["family"] == c.model == "division" and c.method == "refined"
    assert d["info"]["held_out_rms_px"] < 0.1
    assert lt.errors(c.factor, F, Rc)[0] < 2e-4
    # the centre is given or estimated, not both: one line, exit status 2, nothing written
    out2 = tmp_path / "out2.png"
    assert main(["correct-lines", str(src), "-o", str(out2), "--center", "200", "150", "--estimate-center"]) == 2
    assert not out2.exists()
