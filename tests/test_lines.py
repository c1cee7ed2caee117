"""Target-free correction from straight lines (Yang, Chen & Yin 2012): model, renderer, extraction,
the paper's three estimators against known synthetic distortions, bad input, CLI.  The refined
estimator and the division model against an independent renderer: tests/test_lines_truth.py."""

from __future__ import annotations

import json
import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.lines.estimators import (
    _critical_points_2d,
    _tls_residuals,
    _zoom_factor,
    estimate_line_correction,
)
from stereo_fisheye.lines.extraction import extract_lines
from stereo_fisheye.lines.metrics import line_correction_metrics
from stereo_fisheye.lines.model import LineCorrection
from stereo_fisheye.synthetic.lines import lens_params, render_line_grid, sample_lines

SMALL = (320, 240)


@pytest.fixture(scope="module")
def small_medium():
    out = {}
    for kind in ("polynomial", "equidistant"):
        img, truth = render_line_grid(kind, "medium", SMALL, spacing=24)
        out[kind] = (img, truth)
    return out


# -- the correction model ---------------------------------------------------------------------------


def test_contract_names_resolve_to_lines_module():
    assert sf.estimate_line_correction is estimate_line_correction
    assert sf.line_correction_metrics is line_correction_metrics
    assert sf.LineCorrection is LineCorrection


def test_correction_formula_and_round_trip():
    c = LineCorrection([0.9, 2e-6, 3e-12], image_size=(640, 480))
    rng = np.random.default_rng(3)
    d = rng.uniform([0, 0], [639, 479], (500, 2))
    u = c.undistort_points(d)
    x = d - c.center
    r = np.hypot(*x.T)
    expect = c.center + (0.9 + 2e-6 * r**2 + 3e-12 * r**4)[:, None] * x
    np.testing.assert_allclose(u, expect, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.distort_points(u), d, atol=1e-9)
    assert c.zoom == 0.9
    np.testing.assert_allclose(c.tk, [1.0, 2e-6 / 0.9, 3e-12 / 0.9])


def test_valid_radius_where_model_folds():
    # r C(r) = r - 1e-6 r^3 turns back at r = 1/sqrt(3e-6) = 577.35 px
    c = LineCorrection([1.0, -1e-6], image_size=(640, 480))
    assert c.valid_radius == pytest.approx(1 / np.sqrt(3e-6), rel=1e-9)
    far = c.center + [[600.0, 0.0]]
    assert np.all(np.isnan(c.undistort_points(far)))
    beyond = c.center + [[c.radius(c.valid_radius) + 1.0, 0.0]]
    assert np.all(np.isnan(c.distort_points(beyond)))


def test_to_dict_round_trip():
    c = LineCorrection([0.95, 1e-6, 2e-12], (300.0, 200.0), (640, 480), method="slope", info={"a": np.float64(1.5)})
    d = json.loads(json.dumps(c.to_dict()))
    c2 = LineCorrection.from_dict(d)
    np.testing.assert_array_equal(c2.k, c.k)
    np.testing.assert_array_equal(c2.center, c.center)
    assert c2.image_size == (640, 480) and c2.method == "slope"


@pytest.mark.parametrize(
    "k,err",
    [([0.0, 1e-6], sf.ModelError), ([-1.0], sf.ModelError), ([1.0, np.nan], sf.ModelError), ([1.0] * 7, sf.ModelError), ("x", sf.ModelError)],
)
def test_bad_coefficients(k, err):
    with pytest.raises(err):
        LineCorrection(k, image_size=(64, 48))


def test_correction_needs_image_size_and_centre_inside():
    with pytest.raises(sf.InputError, match="image_size"):
        LineCorrection([1.0])
    with pytest.raises(sf.InputError, match="outside"):
        LineCorrection([1.0], center=(700.0, 10.0), image_size=(640, 480))
    with pytest.raises(sf.InputError):
        LineCorrection.from_dict({"k": [1.0]})


def test_apply_is_exact_weighted_bilinear_on_a_ramp():
    # bilinear interpolation reproduces an affine image exactly, so the output must equal the
    # ramp evaluated at the source position of every output pixel
    w, h = 96, 64
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    ramp = 3.0 * uu - 2.0 * vv + 7.0
    c = LineCorrection([1.02, 3e-5], image_size=(w, h))
    out = c.apply(ramp)
    src = c.correction_map()
    expect = 3.0 * src[..., 0] - 2.0 * src[..., 1] + 7.0
    inside = (src[..., 0] >= 0) & (src[..., 0] <= w - 1) & (src[..., 1] >= 0) & (src[..., 1] <= h - 1)
    assert inside.mean() > 0.5
    np.testing.assert_allclose(out[inside], expect[inside], atol=1e-9)
    assert np.all(np.isnan(out[~inside]))
    # uint8 and colour keep dtype and shape; outside pixels get the fill
    img8 = np.dstack([np.clip(ramp, 0, 255).astype(np.uint8)] * 3)
    o8 = c.apply(img8, fill=5)
    assert o8.dtype == np.uint8 and o8.shape == img8.shape and np.all(o8[~inside] == 5)


def test_apply_moves_a_dot_where_undistort_points_says():
    w, h = 160, 120
    c = LineCorrection([0.95, 2e-5], image_size=(w, h))
    d = np.array([120.3, 30.6])
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    img = np.exp(-((uu - d[0]) ** 2 + (vv - d[1]) ** 2) / (2 * 1.2**2))
    out = np.nan_to_num(c.apply(img))
    u = c.undistort_points(d[None])[0]
    win = (np.abs(uu - u[0]) < 8) & (np.abs(vv - u[1]) < 8)
    cen = np.array([np.sum(uu * out * win), np.sum(vv * out * win)]) / np.sum(out * win)
    # the dot is stretched anisotropically by the correction; its centroid stays within 0.1 px
    assert np.hypot(*(cen - u)) < 0.1


def test_apply_rejects_wrong_image():
    c = LineCorrection([1.0], image_size=(64, 48))
    with pytest.raises(sf.InputError, match="64x48"):
        c.apply(np.zeros((40, 64)))
    with pytest.raises(sf.InputError):
        c.apply(np.zeros((48, 64, 3, 2)))


def test_zoom_minimises_the_distance_sum():
    tk = np.array([1.0, 4e-5, 1e-9])
    size = (80, 60)
    c = np.array([39.5, 29.5])
    z = _zoom_factor(tk, c, size)
    xs, ys = np.meshgrid(np.arange(80) - c[0], np.arange(60) - c[1])
    r = np.hypot(xs, ys).ravel()
    tc = 1 + 4e-5 * r**2 + 1e-9 * r**4

    def cost(zz):
        return np.sum(r * np.abs(zz * tc - 1))

    grid = np.linspace(0.5 * z, 1.5 * z, 2001)
    assert cost(z) <= min(cost(g) for g in grid) + 1e-9
    assert z < 1.0  # a barrel correction expands the image, the zoom shrinks it back


# -- the synthetic images ---------------------------------------------------------------------------


def test_truth_polynomial_and_equidistant_formulas():
    _, tp = render_line_grid("polynomial", "strong", SMALL, spacing=24)
    _, te = render_line_grid("equidistant", "strong", SMALL, spacing=24)
    r = np.linspace(1.0, 200.0, 50)
    pp = lens_params("polynomial", "strong", SMALL)
    rho = r / pp["R"]
    np.testing.assert_allclose(tp.correction_factor(r), 1 + pp["c2"] * rho**2 + pp["c4"] * rho**4, rtol=1e-12)
    f = lens_params("equidistant", "strong", SMALL)["f_px"]
    np.testing.assert_allclose(te.correction_factor(r), f * np.tan(r / f) / r, rtol=1e-9)
    # the corner of the image is at the level's incidence angle (70 degrees)
    assert np.degrees(np.hypot(*SMALL) / 2 / f) == pytest.approx(70.0)
    # both lenses have the same corner magnification by construction
    R = pp["R"]
    assert tp.correction_factor(np.array([R]))[0] == pytest.approx(te.correction_factor(np.array([R]))[0], rel=1e-9)


def test_truth_lines_are_straight_after_true_undistortion(small_medium):
    for kind, (img, truth) in small_medium.items():
        assert len(truth.lines) >= 15
        for pd, pu in zip(truth.lines, truth.lines_undistorted):
            np.testing.assert_allclose(truth.undistort_points(pd), pu, atol=1e-6)
            assert np.all(np.abs(_tls_residuals(pu)) < 1e-6)  # collinear
            # the lines are dark in the image where the truth says they are
            g = img[np.rint(pd[:, 1]).astype(int), np.rint(pd[:, 0]).astype(int)]
            assert np.median(g) < 60, kind


def test_render_bad_arguments():
    with pytest.raises(sf.InputError):
        render_line_grid("fisheye", "medium", SMALL)
    with pytest.raises(sf.InputError):
        render_line_grid("polynomial", "extreme", SMALL)
    with pytest.raises(sf.InputError):
        render_line_grid("polynomial", "medium", SMALL, spacing=3)
    with pytest.raises(sf.InputError):
        render_line_grid("polynomial", "medium", SMALL, corner_angle=90)


# -- line extraction ------------------------------------------------------------------------------


def _distance_to_polylines(P, lines):
    """Distance of points to the nearest of several densely sampled polylines (segments)."""
    from scipy.spatial import cKDTree

    allp = np.concatenate(lines)
    starts = np.cumsum([0] + [len(p) for p in lines[:-1]])
    nxt = np.concatenate([np.r_[np.arange(1, len(p)), len(p) - 1] + o for p, o in zip(lines, starts)])
    prv = np.concatenate([np.r_[0, np.arange(0, len(p) - 1)] + o for p, o in zip(lines, starts)])
    d, j = cKDTree(allp).query(P)
    for k in (nxt, prv):
        a, b = allp[j], allp[k[j]]
        ab = b - a
        t = np.clip(np.sum((P - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0, 1)
        d = np.minimum(d, np.hypot(*(P - a - t[:, None] * ab).T))
    return d, j


def test_extracted_samples_lie_on_the_true_lines(small_medium):
    for kind, (img, truth) in small_medium.items():
        lines = extract_lines(img)
        lab = np.concatenate([np.full(len(p), i) for i, p in enumerate(truth.lines)])
        w, h = truth.image_size

        def interior(p, w=w, h=h):  # lines hugging the image border are not required
            keep = (p[:, 0] >= 4) & (p[:, 0] <= w - 5) & (p[:, 1] >= 4) & (p[:, 1] <= h - 5)
            return p[keep] if keep.sum() >= 2 else p[:0]

        long_true = [i for i, p in enumerate(truth.lines) if len(interior(p)) and np.ptp(interior(p), axis=0).max() > 60]
        found = set()
        for p in lines:
            _, j = _distance_to_polylines(p, truth.lines)
            main = np.bincount(lab[j]).argmax()
            # one extracted line = one true line (crossing samples may sit on both)
            assert np.mean(lab[j] == main) > 0.97, kind
            found.add(main)
        e, _ = _distance_to_polylines(np.concatenate(lines), truth.lines)
        # integer-pixel grey minima: the pixel nearest the line, within half a pixel
        assert np.percentile(e, 99) < 0.55 and np.median(e) < 0.1, kind
        assert len(found & set(long_true)) >= 0.9 * len(long_true), kind
        # sub-pixel refinement (not in the paper) brings the samples much closer
        es, _ = _distance_to_polylines(np.concatenate(extract_lines(img, subpixel=True)), truth.lines)
        assert np.median(es) < 0.03 and np.median(es) < 0.5 * np.median(e), kind


def test_no_lines_in_a_blank_image():
    assert extract_lines(np.full((60, 80), 200, np.uint8)) == []


# -- known answers from exact points ------------------------------------------------------------


@pytest.mark.parametrize("method", ["slope", "gradient", "algebraic"])
def test_recovers_the_polynomial_distortion_exactly(method, small_medium):
    _, truth = small_medium["polynomial"]
    lines = sample_lines(truth, step=2.0)
    c = sf.estimate_line_correction(lines, method, image_size=SMALL)
    kappa = np.array(c.info["normalised_k"])
    p = truth.params
    # the normalised coefficients of the true correction, c2 and c4 (c4 = c2 / 2)
    np.testing.assert_allclose(kappa, [p["c2"], p["c4"]], atol=2e-3 * p["c2"])
    R = p["R"]
    np.testing.assert_allclose(c.tk[1:], [p["c2"] / R**2, p["c4"] / R**4], rtol=5e-3)
    m = sf.line_correction_metrics(c, truth)
    assert m.D < 0.01 and m.EA < 1e-4 and m.EM < 2e-4


def test_second_order_models_cannot_follow_a_fourth_order_lens(small_medium):
    _, truth = small_medium["polynomial"]
    lines = sample_lines(truth, step=2.0)
    m1 = sf.line_correction_metrics(sf.estimate_line_correction(lines, "gradient", n_terms=1, image_size=SMALL), truth)
    m2 = sf.line_correction_metrics(sf.estimate_line_correction(lines, "gradient", n_terms=2, image_size=SMALL), truth)
    assert m1.EA > 50 * m2.EA and m1.D > 0.2


def test_more_terms_follow_the_equidistant_fisheye(small_medium):
    _, truth = small_medium["equidistant"]
    lines = sample_lines(truth, step=2.0)
    ea = [
        sf.line_correction_metrics(sf.estimate_line_correction(lines, "gradient", n_terms=n, image_size=SMALL), truth).EA
        for n in (1, 2, 3, 4)
    ]
    assert ea[0] > ea[1] > ea[2] > ea[3] and ea[3] < 5e-4


def test_curves_that_are_not_lines_are_rejected(small_medium):
    _, truth = small_medium["polynomial"]
    lines = sample_lines(truth, step=2.0)
    t = np.linspace(0.3, 2.4, 60)[:, None]
    arc = np.array([160.0, 120.0]) + 70.0 * np.hstack([np.cos(t), np.sin(t)]) * [1.0, 0.8]  # an ellipse arc
    good = sf.estimate_line_correction(lines, "gradient", image_size=SMALL)
    mixed = sf.estimate_line_correction(lines + [arc], "gradient", image_size=SMALL, reject_outliers=True)
    assert mixed.info["lines_rejected"] == 1
    np.testing.assert_allclose(mixed.k, good.k, rtol=1e-6)
    plain = sf.estimate_line_correction(lines + [arc], "gradient", image_size=SMALL)  # default: the paper's, no rejection
    assert abs(plain.k[1] / good.k[1] - 1) > 0.01


def test_warning_when_the_correction_does_not_straighten(small_medium):
    # concentric circles about the centre are "straightened" by no radial correction
    t = np.linspace(0.2, 2.8, 80)[:, None]
    circles = [np.array([159.5, 119.5]) + r * np.hstack([np.cos(t), np.sin(t)]) for r in (40.0, 70.0, 100.0)]
    c = sf.estimate_line_correction(circles, "gradient", image_size=SMALL)
    assert "straighter" in c.info["warning"]


def test_noisy_points_slope_and_gradient_agree(small_medium):
    _, truth = small_medium["polynomial"]
    lines = sample_lines(truth, step=3.0, noise=0.2, seed=5)
    for method in ("slope", "gradient", "algebraic"):
        m = sf.line_correction_metrics(sf.estimate_line_correction(lines, method, image_size=SMALL), truth)
        assert m.EA < 0.004 and m.D < 0.1, method


def test_algebraic_critical_points_of_a_known_quartic():
    # E(a, b) = (a - 1)^2 (a + 2)^2 + (b - 0.5)^2 + 0.1 (a - 1)^2 (b - 0.5)^2: dE/db = 0 only at
    # b = 0.5, where dE/da = 2 (a - 1)(a + 2)(2 a + 1): critical points a = 1, -2, -0.5
    P = np.polynomial.polynomial
    ea = P.polymul(P.polymul([-1, 1], [-1, 1]), P.polymul([2, 1], [2, 1]))  # (a-1)^2 (a+2)^2
    E = np.zeros((5, 5))
    E[:, 0] += ea
    E[0, :3] += [0.25, -1.0, 1.0]  # (b - 0.5)^2
    qa = 0.1 * P.polymul([-1, 1], [-1, 1])  # 0.1 (a - 1)^2
    qb = np.array([0.25, -1.0, 1.0])
    E[:3, :3] += np.outer(qa, qb)
    sols, n = _critical_points_2d(E)
    got = sorted(tuple(np.round(s, 6)) for s in sols)
    assert (1.0, 0.5) in got and (-2.0, 0.5) in got and (-0.5, 0.5) in got


def test_corrected_image_has_straight_lines(small_medium):
    img, truth = small_medium["polynomial"]
    c = sf.estimate_line_correction(img, "slope")
    out = c.apply(img)
    lines = extract_lines(out)
    assert len(lines) >= 15
    rms = [np.sqrt(np.mean(_tls_residuals(p) ** 2)) for p in lines]
    # straight up to the integer sampling of the grey minima (uniform +-0.5 px: RMS 0.29)
    assert np.median(rms) < 0.35 and max(rms) < 0.5


# -- bad input -------------------------------------------------------------------------------------


def _two_lines():
    """Two bowed point lists, one above and one below the centre of a 320x240 image."""
    x = np.arange(20.0, 300.0, 4.0)
    return [np.stack([x, 30.0 + 1e-4 * (x - 160) ** 2], -1), np.stack([x, 200.0 - 1e-4 * (x - 160) ** 2], -1)]


def test_image_without_lines():
    with pytest.raises(sf.InputError, match="no lines"):
        sf.estimate_line_correction(np.full(SMALL[::-1], 220, np.uint8))


def test_single_line_is_underdetermined():
    import cv2

    img = np.full(SMALL[::-1], 220, np.uint8)
    cv2.line(img, (10, 40), (300, 60), 0, 2, cv2.LINE_AA)
    with pytest.raises(sf.InputError, match="only 1 line"):
        sf.estimate_line_correction(img)
    with pytest.raises(sf.InputError, match="only 1 line"):
        sf.estimate_line_correction(_two_lines()[:1], image_size=SMALL)
    with pytest.raises(sf.InputError, match="no lines given"):
        sf.estimate_line_correction([], image_size=SMALL)


def test_lines_through_the_centre_carry_no_information():
    c = np.array([159.5, 119.5])
    t = np.linspace(-100, 100, 50)[:, None]
    radial = [c + t * [1.0, 0.0], c + t * [0.6, 0.8], c + t * [0.0, 1.0]]
    with pytest.raises(sf.InputError, match="centre"):
        sf.estimate_line_correction(radial, image_size=SMALL)
    # one informative line is still not enough
    with pytest.raises(sf.InputError, match="at least 2"):
        sf.estimate_line_correction(radial + _two_lines()[:1], image_size=SMALL)


def test_centre_outside_the_image(small_medium):
    img, _ = small_medium["polynomial"]
    with pytest.raises(sf.InputError, match="outside"):
        sf.estimate_line_correction(img, center=(400.0, 100.0))
    with pytest.raises(sf.InputError, match="outside"):
        sf.estimate_line_correction(_two_lines(), center=(-3.0, 10.0), image_size=SMALL)


def test_lines_on_one_side_of_their_closest_point_give_no_pairs():
    # two half lines: every point is farther from the centre than the previous one
    c = np.array([159.5, 119.5])
    x = np.arange(0, 120, 3.0)
    half = [c + np.stack([x + 5, 40 + 0.001 * x**2], -1), c + np.stack([-x - 5, -50 - 0.001 * x**2], -1)]
    with pytest.raises(sf.InputError, match="equal distance.*0.3 px"):
        sf.estimate_line_correction(half, "slope", image_size=SMALL)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"method": "hough"}, "method"),
        ({"n_terms": 0}, "n_terms"),
        ({"n_terms": 5}, "n_terms"),
        ({"n_terms": 2.5}, "n_terms"),
        ({"method": "algebraic", "n_terms": 3}, "algebraic"),
        ({"samples_per_line": 2}, "samples_per_line"),
        ({"pair_tolerance": -1.0}, "pair_tolerance"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(sf.InputError, match=match):
        sf.estimate_line_correction(_two_lines(), image_size=SMALL, **kwargs)


@pytest.mark.parametrize(
    "lines,match",
    [
        ([np.zeros((5, 3)), np.zeros((5, 2))], r"shape"),
        ([np.array([[1.0, np.nan], [2, 3], [4, 5]]), np.zeros((5, 2))], "NaN"),
        ([np.zeros((2, 2)), np.zeros((5, 2))], "at least 3"),
        ([["a", "b"]], "numeric"),
    ],
)
def test_malformed_point_lists(lines, match):
    with pytest.raises(sf.InputError, match=match):
        sf.estimate_line_correction(lines, image_size=SMALL)


def test_point_lists_need_the_image_size():
    with pytest.raises(sf.InputError, match="image_size"):
        sf.estimate_line_correction(_two_lines())
    with pytest.raises(sf.InputError, match="lines must be a list"):
        sf.estimate_line_correction({"a": 1}, image_size=SMALL)


def test_bad_images():
    with pytest.raises(sf.InputError, match="too small"):
        sf.estimate_line_correction(np.zeros((5, 2)))
    with pytest.raises(sf.InputError, match="NaN"):
        sf.estimate_line_correction(np.full((40, 40), np.nan))
    with pytest.raises(sf.InputError):
        sf.estimate_line_correction(np.zeros((4, 40, 40)))
    with pytest.raises(sf.InputError, match="does not match"):
        sf.estimate_line_correction(np.zeros((48, 64), np.uint8), image_size=(64, 40))


def test_metrics_bad_input(small_medium):
    _, truth = small_medium["polynomial"]
    with pytest.raises(sf.InputError, match="LineCorrection"):
        sf.line_correction_metrics("not a correction", truth)
    with pytest.raises(sf.InputError, match="image"):
        sf.line_correction_metrics(LineCorrection([1.0], image_size=(64, 48)), truth)
    c = LineCorrection([1.0], image_size=SMALL)
    with pytest.raises(sf.InputError, match="stride"):
        sf.line_correction_metrics(c, truth, stride=0)
    with pytest.raises(sf.InputError, match="scale"):
        sf.line_correction_metrics(c, truth, scale="none")


def test_metrics_of_no_correction_measure_the_distortion(small_medium):
    _, truth = small_medium["polynomial"]
    m = sf.line_correction_metrics(LineCorrection([1.0], image_size=SMALL), truth)
    rho_corner = 1.0
    p = truth.params
    c_corner = 1 + p["c2"] * rho_corner**2 + p["c4"] * rho_corner**4
    # the largest error is at the corners: |1 - C| / C
    assert m.EM == pytest.approx((c_corner - 1) / c_corner, rel=0.02)
    assert m.D > 1.0
    best = sf.line_correction_metrics(LineCorrection([1.0], image_size=SMALL), truth, scale="best")
    assert best.EA < m.EA


# -- CLI --------------------------------------------------------------------------------------------


def test_cli_correct_lines(tmp_path, small_medium):
    from stereo_fisheye.cli import main
    from stereo_fisheye.imaging.read import read_image, write_image

    img, truth = small_medium["equidistant"]
    src = tmp_path / "in.png"
    write_image(src, img)
    out = tmp_path / "out.png"
    js = tmp_path / "params.json"
    assert main(["correct-lines", str(src), "-o", str(out), "--method", "gradient", "--json", str(js), "--reject-outliers"]) == 0
    corrected = read_image(out)
    assert corrected.shape == img.shape and corrected.dtype == np.uint8
    d = json.loads(js.read_text())
    c = LineCorrection.from_dict(d)
    assert c.method == "gradient" and "provenance" in d
    assert sf.line_correction_metrics(c, truth).D < 0.5
    np.testing.assert_array_equal(corrected, c.apply(img))
    # refuses to overwrite its input; an image without lines is a clean error
    before = src.read_bytes()
    assert main(["correct-lines", str(src), "-o", str(src)]) == 2
    assert src.read_bytes() == before
    blank = tmp_path / "blank.png"
    write_image(blank, np.full((60, 80), 210, np.uint8))
    assert main(["correct-lines", str(blank), "-o", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
    assert main(["correct-lines", str(src), "-o", str(out), "--json", str(out)]) == 2


@pytest.mark.parametrize("size", [(0, 10), (10.5, 20), (1, 1), "ab", (200000, 10)])
def test_bad_image_size(size):
    with pytest.raises(sf.InputError, match="image_size"):
        LineCorrection([1.0], image_size=size)


@pytest.mark.parametrize("center", [(1.0, 2.0, 3.0), ("a", "b"), (np.nan, 2.0)])
def test_bad_centre(center):
    with pytest.raises(sf.InputError, match="center"):
        LineCorrection([1.0], center=center, image_size=(64, 48))


def test_from_dict_needs_a_mapping():
    with pytest.raises(sf.InputError, match="mapping"):
        LineCorrection.from_dict([1.0, 2.0])


def test_symmetric_lines_cannot_fix_many_coefficients():
    # two lines mirrored about the centre give the same equations twice: rank 2 < 3 unknowns
    c = np.array([159.5, 119.5])
    x = np.arange(-140.0, 140.5, 4.0)
    top = c + np.stack([x, -60 + 2e-3 * x**2], -1)
    bottom = c + np.stack([x, 60 - 2e-3 * x**2], -1)
    with pytest.raises(sf.InputError, match="rank"):
        sf.estimate_line_correction([top, bottom], "slope", n_terms=3, image_size=SMALL)


def test_metrics_need_truth_lines_and_pixels():
    class Fake:
        center = np.array([159.5, 119.5])
        image_size = SMALL
        lines: list = []

        def correction_factor(self, r):
            return np.full_like(np.asarray(r, float), np.nan)

    c = LineCorrection([1.0], image_size=SMALL)
    with pytest.raises(sf.InputError, match="no lines"):
        sf.line_correction_metrics(c, Fake())
    f = Fake()
    f.lines = [np.array([[10.0, 10.0], [20.0, 11.0], [30.0, 12.5]])]
    with pytest.raises(sf.InputError, match="no pixel"):
        sf.line_correction_metrics(c, f)
    far = LineCorrection([1.0, -1e-4], image_size=SMALL)  # folds back at 58 px
    f.lines = [np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])]
    with pytest.raises(sf.InputError, match="survives"):
        sf.line_correction_metrics(far, f)


def test_render_rejects_bad_drawing_arguments():
    with pytest.raises(sf.InputError, match="orientations"):
        render_line_grid("polynomial", "mild", SMALL, orientations="diagonal")
    with pytest.raises(sf.InputError, match="line_width"):
        render_line_grid("polynomial", "mild", SMALL, line_width=0.0)
