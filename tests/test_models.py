"""Generic tests over every entry of the lens-model registry, plus known answers (paper eqs 10-14)."""

from __future__ import annotations

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.models.radial import KB_MAX_TERMS, classic_unit_radius
from stereo_fisheye.models.registry import _VARIANTS, get_model, list_models, model_variants

ALL_MODELS = list_models()
KB_TERMS = list(range(1, KB_MAX_TERMS + 1))


def _entries():
    """Every registry entry, with every variant (parameter count) of the variable-size models."""
    out = []
    for name in ALL_MODELS:
        variants = _VARIANTS.get(name)
        if variants:
            out += [(name, n) for n in sorted(variants)]
        else:
            out.append((name, None))
    return out


ENTRIES = _entries()
IDS = [f"{n}{'' if k is None else f'-{k}p'}" for n, k in ENTRIES]


def _model(name, n_params):
    return get_model(name, n_params=n_params) if n_params else get_model(name)


def _random_rays(rng, theta_max, n=2000):
    th = rng.uniform(0, theta_max, n)
    th[:5] = [0.0, 1e-9, 1e-5, theta_max * 0.5, theta_max]  # the axis and the edge are included
    ph = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1), th


def _test_theta_max(m, p, max_radius_px=2e4):
    """The valid range, capped where the image radius exceeds any sensor (perspective near 90 deg)."""
    tl = min(m.theta_limit(p), np.pi)
    if hasattr(m, "inverse_radius"):
        cap = m.inverse_radius(np.array([max_radius_px / max(p[-4], p[-3])]), p)[0]
        if np.isfinite(cap):
            tl = min(tl, cap)
    return tl


@pytest.mark.parametrize("name,n_terms", ENTRIES, ids=IDS)
def test_round_trip_every_model(name, n_terms):
    m = _model(name, n_terms)
    p = m.example_params()
    m.check_params(p)
    rng = np.random.default_rng(1)
    tmax = _test_theta_max(m, p) * (1 - 1e-9)
    v, th = _random_rays(rng, tmax)
    scale = rng.uniform(0.1, 20.0, (len(v), 1))  # points, not only unit rays
    q, valid = m.project(v * scale, p)
    assert valid.all(), f"{name}: {np.sum(~valid)} rays within the valid range did not project"
    v2, valid2 = m.unproject(q, p)
    assert valid2.all()
    q2, _ = m.project(v2, p)
    assert np.max(np.abs(q2 - q)) < 1e-9, "pixel round trip must hold to 1e-9 px"
    assert np.allclose(np.linalg.norm(v2, axis=-1), 1.0, atol=1e-12)
    # the ray round trip is well conditioned away from where dr/dtheta vanishes
    assert np.max(np.abs(v2 - v)[th < tmax * 0.99]) < 1e-8


def test_rays_beyond_90_degrees_work():
    cam = sf.CameraModel("equidistant", [1.0, 200, 200, 640, 480], (1280, 960), fov=200)
    th = np.radians(99.0)
    q = cam.project([[np.sin(th), 0, np.cos(th)]])
    assert q[0, 0] == pytest.approx(640 + 200 * th, abs=1e-9)
    assert np.degrees(np.arccos(cam.unproject(q)[0, 2])) == pytest.approx(99.0, abs=1e-9)


@pytest.mark.parametrize("name,n_terms", ENTRIES, ids=IDS)
def test_invalid_rays_are_nan_not_sentinels(name, n_terms):
    m = _model(name, n_terms)
    p = m.example_params()
    tl = m.theta_limit(p)
    q, valid = m.project(np.array([[0.0, 0.0, 0.0]]), p)  # the centre of projection has no image
    assert not valid[0] and np.all(np.isnan(q[0]))
    if tl < np.pi - 1e-6:
        th = min(tl + 0.05, np.pi)
        q, valid = m.project(np.array([[np.sin(th), 0.0, np.cos(th)]]), p)
        assert not valid[0] and np.all(np.isnan(q))
    far = np.array([[1e7, 1e7]])
    r_edge = m.radius(np.array([tl]), p)[0] * max(p[-4], p[-3]) if hasattr(m, "radius") else 0.0
    if not r_edge > 2e7:  # models whose image of the valid range is bounded
        v, valid = m.unproject(far, p)  # far outside the image circle
        assert not valid[0] and np.all(np.isnan(v))


@pytest.mark.parametrize("name,n_terms", ENTRIES, ids=IDS)
def test_jacobians_match_finite_differences(name, n_terms):
    m = _model(name, n_terms)
    p = m.example_params()
    rng = np.random.default_rng(2)
    tmax = min(m.theta_limit(p), np.pi) * 0.95
    v, _ = _random_rays(rng, tmax, 200)
    pts = v * rng.uniform(0.5, 3.0, (len(v), 1))
    pts[0] = [0.0, 0.0, 1.3]  # on the axis
    q, Jp, Jk, valid = m.project_jacobians(pts, p)
    assert valid.all()
    q0, _ = m.project(pts, p)
    assert np.allclose(q, q0, atol=1e-12, rtol=0)
    h = 1e-6
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        num = (m.project(pts + d, p)[0] - m.project(pts - d, p)[0]) / (2 * h)
        assert np.allclose(Jp[:, :, j], num, rtol=1e-5, atol=1e-4), f"d q / d p{j}"
    for j in range(len(p)):
        hj = 1e-6 * max(1.0, abs(p[j]))
        dp = np.zeros(len(p))
        dp[j] = hj
        num = (m.project(pts, p + dp)[0] - m.project(pts, p - dp)[0]) / (2 * hj)
        assert np.allclose(Jk[:, :, j], num, rtol=1e-5, atol=1e-4 * max(1.0, np.abs(num).max())), m.param_names[j]


# eqs 10-14: Taylor coefficients of r(theta)/f, odd powers theta^3, theta^5, theta^7
TAYLOR = {
    "perspective": [1 / 3, 2 / 15, 17 / 315],
    "stereographic": [1 / 12, 1 / 120, 34 / 40320],
    "equidistant": [0.0, 0.0, 0.0],
    "equisolid": [-1 / 24, 1 / 1920, -2 / 645120],
    "orthographic": [-1 / 6, 1 / 120, -1 / 5040],
}


@pytest.mark.parametrize("name", sorted(TAYLOR))
def test_taylor_coefficients_recovered_by_fitting_kannala_brandt(name):
    """Fit r = k1 t + ... + k5 t^9 to each classic projection: k_i / k1 are the series terms."""
    m = get_model(name)
    f, tm = 1.7, 0.2
    th = np.linspace(0, tm, 400)
    r = m.radius(th, np.array([f, 1, 1, 0, 0]))
    powers = 2 * np.arange(5) + 1
    A = (th[:, None] / tm) ** powers  # scaled columns keep the fit well conditioned
    k = np.linalg.lstsq(A, r, rcond=None)[0] / tm**powers
    assert k[0] == pytest.approx(f, rel=1e-10)
    got = k[1:4] / f
    want = np.array(TAYLOR[name])
    # truncation of the series beyond theta^9 limits how well the higher terms come back
    assert np.allclose(got, want, rtol=np.array([1e-7, 1e-4, 2e-3]), atol=1e-9)


def test_kannala_brandt_equals_opencv_fisheye():
    cv2 = pytest.importorskip("cv2")
    K = np.array([[290.7, 0, 399.9], [0, 290.8, 273.6], [0, 0, 1]])
    D = np.array([-0.054, 0.0082, -0.0072, 0.0016])
    cam = sf.CameraModel.from_opencv_fisheye(K, D, (800, 503))
    rng = np.random.default_rng(3)
    v, _ = _random_rays(rng, np.radians(89.5), 3000)
    pts = v * rng.uniform(0.2, 5, (len(v), 1))
    ours = cam.project(pts)
    theirs, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    assert np.max(np.abs(ours - theirs.reshape(-1, 2))) < 1e-9
    K2, D2 = cam.to_opencv_fisheye()
    assert np.allclose(K2, K, rtol=0, atol=1e-12) and np.allclose(D2, D, rtol=0, atol=1e-15)


def test_polynomial_restricted_to_its_monotonic_range():
    # r' = 1 - 1.5 t^2 vanishes at t = sqrt(2/3): beyond it the polynomial turns back
    cam = sf.CameraModel("kannala_brandt", [1.0, -0.5, 300, 300, 640, 480], (1280, 960))
    assert cam.theta_max == pytest.approx(np.sqrt(2 / 3), rel=1e-9)
    inside = np.sqrt(2 / 3) * 0.99
    outside = np.sqrt(2 / 3) * 1.05
    q = cam.project([[np.sin(inside), 0, np.cos(inside)], [np.sin(outside), 0, np.cos(outside)]])
    assert np.all(np.isfinite(q[0])) and np.all(np.isnan(q[1]))
    # pixels beyond the radius of the turning point unproject to NaN, never to the wrong root
    r_turn = 300 * (np.sqrt(2 / 3) - 0.5 * np.sqrt(2 / 3) ** 3)
    v = cam.unproject([[640 + r_turn * 0.999, 480], [640 + r_turn * 1.01, 480]])
    assert np.all(np.isfinite(v[0])) and np.all(np.isnan(v[1]))


def test_non_monotonic_polynomial_is_refused():
    with pytest.raises(sf.ModelError, match="monotonic"):
        sf.CameraModel("kannala_brandt", [-1.0, 0.1, 300, 300, 640, 480], (1280, 960))
    with pytest.raises(sf.ModelError, match="monotonic"):
        sf.CameraModel("kannala_brandt", [0.0, 0.1, 300, 300, 640, 480], (1280, 960))


def test_n_terms_selectable():
    for n in KB_TERMS:
        m = get_model("kannala_brandt", n_terms=n)
        assert m.param_names == tuple(f"k{i + 1}" for i in range(n)) + ("mu", "mv", "u0", "v0")
    with pytest.raises(sf.ModelError):
        get_model("kannala_brandt", n_terms=6)
    with pytest.raises(sf.ModelError):
        get_model("equidistant", n_terms=2)


def test_unknown_model_name():
    with pytest.raises(sf.ModelError, match="unknown lens model 'fisheye'.*known models"):
        sf.CameraModel("fisheye", [1, 2, 3, 4, 5], (100, 100))
    with pytest.raises(sf.ModelError):
        sf.CameraModel(42, [1, 2, 3, 4, 5], (100, 100))


def test_missing_or_wrong_parameters():
    with pytest.raises(sf.ModelError, match="takes 5 parameters"):
        sf.CameraModel("equidistant", [1.0, 300, 300, 640], (1280, 960))
    with pytest.raises(sf.ModelError, match="missing \\['v0'\\]"):
        sf.CameraModel("equidistant", {"f": 1, "mu": 300, "mv": 300, "u0": 640}, (1280, 960))
    with pytest.raises(sf.ModelError, match="not finite"):
        sf.CameraModel("equidistant", [1.0, np.nan, 300, 640, 480], (1280, 960))
    with pytest.raises(sf.ModelError, match="mu, mv must be > 0"):
        sf.CameraModel("equidistant", [1.0, -300, 300, 640, 480], (1280, 960))
    with pytest.raises(sf.ModelError, match="not numbers"):
        sf.CameraModel("equidistant", ["a", 300, 300, 640, 480], (1280, 960))
    with pytest.raises(sf.ModelError, match="one of"):
        sf.CameraModel("kannala_brandt", [1.0] * 10, (1280, 960))


def test_params_by_name_select_the_number_of_terms():
    cam = sf.CameraModel("kannala_brandt", {"k1": 1.0, "k2": -0.01, "mu": 300, "mv": 300, "u0": 640, "v0": 480},
                         (1280, 960))
    assert cam.n_terms == 2


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((4, 2)), "shape"),
        (np.zeros(3), None),  # a single point (3,) is accepted as (..., 3)
        (np.array([["a", "b", "c"]]), "numeric"),
        (np.array([[0, 0, np.nan]]), "not finite"),
        (np.array([[0, 0, np.inf]]), "not finite"),
        (np.array([[1 + 1j, 0, 1]]), "complex"),
    ],
)
def test_project_input_validation(bad, match):
    cam = sf.CameraModel("equisolid", [1.0, 300, 300, 640, 480], (1280, 960))
    if match is None:
        assert cam.project(bad).shape == (2,)
        return
    with pytest.raises(sf.InputError, match=match):
        cam.project(bad)


def test_nan_ok_gives_nan_rows():
    cam = sf.CameraModel("equisolid", [1.0, 300, 300, 640, 480], (1280, 960))
    q = cam.project([[0, 0, np.nan], [0, 0, 1]], nan_ok=True)
    assert np.all(np.isnan(q[0])) and np.allclose(q[1], [640, 480])
    with pytest.raises(sf.InputError, match="shape"):
        cam.unproject(np.zeros((3, 3)))
    with pytest.raises(sf.InputError, match="not finite"):
        cam.unproject([[np.nan, 1.0]])


@pytest.mark.parametrize("name", ["kannala_brandt", "kannala_brandt_decentered"])
def test_parameters_by_name_pick_the_variant(name):
    for n, m in model_variants(name).items():
        cam = sf.CameraModel(name, dict(zip(m.param_names, m.example_params())), (1280, 960))
        assert cam.lens is m and len(cam.params) == n


def test_classic_unit_radius_is_the_registry_formula():
    th = np.radians([0.0, 30.0, 89.0, 120.0])
    assert np.allclose(classic_unit_radius("equisolid", th), 2 * np.sin(th / 2))
    r = classic_unit_radius("perspective", th)
    assert np.allclose(r[:3], np.tan(th[:3])) and np.isnan(r[3])
    with pytest.raises(sf.ModelError):
        classic_unit_radius("kannala_brandt", th)


@pytest.mark.parametrize("name", ["perspective", "stereographic", "equisolid", "orthographic"])
def test_closed_form_rays_are_the_inverse_s(name):
    # these classics unproject by half-angle identities (no inverse trigonometry); the rays must be
    # those of theta = g^-1(r), valid at the same pixels, on the axis and at the end of the range
    import dataclasses

    from stereo_fisheye.models.radial import RadialModel

    m = get_model(name)
    assert m._radial.ray is not None
    by_theta = RadialModel(m.name, m.radial_names, dataclasses.replace(m._radial, ray=None))
    p = np.array([1.3, 300.0, 303.0, 641.2, 479.6])
    rng = np.random.default_rng(0)
    rim = 641.2 + 300.0 * 1.3 * float(classic_unit_radius(name, np.array([m.theta_limit(p)]))[0])
    q = np.concatenate([rng.uniform(-3000, 4000, (20_000, 2)), [[641.2, 479.6], [rim, 479.6]]])
    q = q[np.isfinite(q).all(1)]
    a, va = m.unproject(q, p)
    b, vb = by_theta.unproject(q, p)
    assert np.array_equal(va, vb) and va.sum() > 100
    assert np.abs(a - b)[va].max() < 1e-14
    assert np.allclose(a[-2], [0, 0, 1])


def test_models_pickle_as_their_registry_entries():
    """A model crosses to another process (the rig calibration's forked sides) as its registry entry; a
    memoising copy (the solver's) pickles to the entry too and never changes it."""
    import pickle

    from stereo_fisheye.calibrate.problem import fast_lens
    from stereo_fisheye.models.registry import REGISTRY, model_variants

    for name, entry in REGISTRY.items():
        for m in [entry, *model_variants(name).values()]:
            assert pickle.loads(pickle.dumps(m)) is m
            fast = fast_lens(m)
            assert fast is not m and "theta_limit" in vars(fast) and "theta_limit" not in vars(m)
            assert pickle.loads(pickle.dumps(fast)) is m
