"""Measuring the scene: textured scenes with depth truth, points along epipolar curves, dense depth.

Everything is checked against rendered scenes whose depth is known at every pixel; uncertainty
claims with binomial bounds (95 % intervals must cover between 90 % and 98 % of the errors: neither
bound may be rejected at the 0.1 % level).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import binom

import stereo_fisheye as sf
from stereo_fisheye.synthetic import RenderOptions
from stereo_fisheye.synthetic.scene import Scene, TexturedPlane, plane_facing, room_scene, textured_box

SIZE = (640, 480)
Z95 = 1.959964


@pytest.fixture(scope="module")
def rig():
    return sf.synthetic.make_rig("equisolid", 185, SIZE, baseline=0.12)


@pytest.fixture(scope="module")
def room():
    return room_scene(texel=0.006)


@pytest.fixture(scope="module")
def pair(rig, room):
    return room.render_pair(rig, RenderOptions(supersample=2), seed=3)


@pytest.fixture(scope="module")
def rect(rig):
    return sf.rectify_rig(rig, "latlon")


def _truth(scene, rig, q):
    rays = rig.left.unproject(q, nan_ok=True)
    lam = np.full(len(q), np.nan)
    ok = np.all(np.isfinite(rays), 1)
    lam[ok] = scene.cast(np.zeros(3), rays[ok])[0]
    return rays * lam[:, None]


def _coverage_ok(k: int, n: int, lo: float = 0.90, hi: float = 0.98, alpha: float = 1e-3) -> bool:
    """k of n inside: coverage not significantly below lo nor above hi."""
    return binom.cdf(k, n, lo) > alpha and binom.sf(k - 1, n, hi) > alpha


# -- ground truth ----------------------------------------------------------------------------------
def test_range_truth_of_a_plane_is_exact():
    cam = sf.synthetic.classic_camera("equidistant", 180, (200, 160))
    wall = Scene([TexturedPlane(np.eye(3), [0, 0, 1.0], (50.0, 50.0), texel=0.05)])
    P = wall.points_map(cam)
    th = cam.incidence_angle(np.stack(np.meshgrid(np.arange(200.0), np.arange(160.0)), -1).reshape(-1, 2)).reshape(160, 200)
    ok = np.isfinite(P[..., 2])
    assert ok.mean() > 0.5
    np.testing.assert_allclose(P[ok, 2], 1.0, atol=1e-9)
    np.testing.assert_allclose(wall.range_map(cam)[ok], 1 / np.cos(th[ok]), rtol=1e-9)
    # a rectangle behind the camera is not seen; a pose moves the camera
    assert np.isnan(Scene([TexturedPlane(np.eye(3), [0, 0, -1.0], (0.1, 0.1))]).points_map(cam)).all()
    Pm = wall.points_map(cam, np.eye(3), [0, 0, -0.5])  # the camera 0.5 m nearer
    np.testing.assert_allclose(Pm[np.isfinite(Pm[..., 2]), 2], 0.5, atol=1e-9)


def test_room_truth_agrees_between_the_cameras(rig, room):
    """A left pixel's true point projects into the right image where the right truth sees the same point."""
    P = room.points_map(rig.left)
    assert np.isfinite(P[..., 2]).mean() > 0.45  # every ray inside the image circle meets a wall
    rng = np.random.default_rng(0)
    ii = rng.integers(0, SIZE[1], 300), rng.integers(0, SIZE[0], 300)
    X = P[ii]
    X = X[np.all(np.isfinite(X), 1)]
    qr = rig.right.project(rig.to_right(X), nan_ok=True)
    Pr = room.points_map(rig.right, rig.R, rig.t)
    iu, iv = np.round(qr[:, 0]).astype(int), np.round(qr[:, 1]).astype(int)
    m = (iu >= 0) & (iu < SIZE[0]) & (iv >= 0) & (iv < SIZE[1])
    Xr = rig.to_left(Pr[iv[m], iu[m]])
    d = np.linalg.norm(Xr - X[m], axis=1)
    assert np.nanmedian(d) < 0.01  # within a pixel's footprint (nearest pixel) at ~1 m
    assert len(textured_box((0, 0, 1), (0.2, 0.3, 0.4))) == 6


def test_render_is_deterministic_and_textured(rig, room, pair):
    left, right = pair
    assert left.dtype == np.uint8 and left.shape == SIZE[::-1]
    again = room.render(rig.left, options=RenderOptions(supersample=2), seed=np.random.default_rng(3))
    assert np.array_equal(again, left)
    inner = left[200:280, 280:360].astype(float)
    assert inner.std() > 15  # texture, not a flat grey
    with pytest.raises(sf.InputError, match="texture"):
        TexturedPlane(np.eye(3), [0, 0, 1], (1, 1), texture="marble")
    with pytest.raises(sf.InputError, match="rotation"):
        TexturedPlane(np.ones((3, 3)), [0, 0, 1], (1, 1))
    with pytest.raises(sf.InputError, match="size"):
        TexturedPlane(np.eye(3), [0, 0, 1], (0, 1))
    with pytest.raises(sf.InputError, match="texel"):
        TexturedPlane(np.eye(3), [0, 0, 1], (100, 100), texel=0.001)
    with pytest.raises(sf.InputError, match="non-empty"):
        Scene([])


# -- points ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def measured(rig, room, pair, rect):
    rng = np.random.default_rng(11)
    q = np.stack([rng.uniform(0, SIZE[0], 1400), rng.uniform(0, SIZE[1], 1400)], -1)
    return q, sf.measure_points(rig, *pair, q, rectified=rect), _truth(room, rig, q)


def test_points_are_accurate_and_their_sigma_honest(rig, rect, measured):
    q, m, X = measured
    ok = m.ok
    assert ok.sum() > 500 and set(m.status) <= {"ok", "ambiguous", "no_match", "out_of_view"}
    assert np.all(np.isnan(m.points[~ok])) and np.all(np.isfinite(m.points[ok]))
    r_true = np.linalg.norm(X, axis=1)
    rel = np.abs(m.range - r_true)[ok] / r_true[ok]
    near = ok & (r_true > 0.8) & (r_true < 1.25)  # about 1 m, 12 cm baseline
    assert np.median(np.abs(m.range - r_true)[near] / r_true[near]) <= 0.005
    assert np.median(rel) <= 0.006
    # wrong matches among "ok": disparity more than 1 px off -- below 1 %
    _, _, d_true = rect.disparity_of_points(X)
    d = rect.rectify_points("left", q)[:, 0] - rect.rectify_points("right", m.points_right)[:, 0]
    wrong = int(np.sum(np.abs(d - d_true)[ok] > 1.0))
    assert binom.sf(wrong - 1, int(ok.sum()), 0.01) > 1e-3, wrong
    # the 95 % interval of the range covers 90-98 % of the errors (wrong matches included)
    z = (m.range - r_true)[ok] / m.range_std[ok]
    assert _coverage_ok(int(np.sum(np.abs(z) < Z95)), int(ok.sum())), np.mean(np.abs(z) < Z95)
    # and the 3-D covariance: Mahalanobis distances within the chi-square(3) 95 % bound as often
    e = (m.points - X)[ok]
    # the match moves the point along the left ray: the covariance is rank-one plus calibration, so
    # check along the ray (the range) above and that the rest of the error is tiny
    ray = X[ok] / r_true[ok, None]
    perp = e - np.sum(e * ray, 1)[:, None] * ray
    assert np.median(np.linalg.norm(perp, axis=1)) < 1e-4


def test_points_outside_and_on_flat_regions_are_not_measured(rig, pair, rect):
    left, right = pair
    flat = left.copy()
    flat[200:280, 280:360] = 128
    m = sf.measure_points(rig, flat, right, [[320, 240], [-50, 10], [2, 2], [330, 150]], names=list("abcd"),
                          rectified=rect)
    assert m.status.tolist()[:3] == ["no_match", "out_of_view", "out_of_view"] and m.status[3] == "ok"
    assert np.isnan(m.points[:3]).all() and np.isnan(m.range_std[:3]).all()
    with pytest.raises(sf.MeasurementError, match="no point could be measured"):
        sf.measure_points(rig, flat, right, [[320, 240]], rectified=rect)


def test_repeated_pattern_is_ambiguous_never_wrong(rig):
    """Stripes across the baseline repeat along every epipolar curve: matches are ambiguous, and
    any reported ok is right."""
    stripes = Scene([plane_facing((0.0, 0.0, 0.9), (0, 0, -1), (3.0, 3.0), texture="stripes", period=0.02)])
    left, right = stripes.render_pair(rig, RenderOptions(supersample=2), seed=1)
    rng = np.random.default_rng(2)
    q = np.stack([rng.uniform(220, 420, 60), rng.uniform(160, 320, 60)], -1)
    try:
        m = sf.measure_points(rig, left, right, q)
    except sf.MeasurementError:
        return  # nothing measured: nothing wrong
    X = _truth(stripes, rig, q)
    assert np.mean(m.status == "ambiguous") > 0.7
    if m.ok.any():
        err = np.abs(m.range - np.linalg.norm(X, axis=1))[m.ok]
        assert np.all(err < 5 * m.range_std[m.ok] + 1e-3)


def test_given_right_points_and_distances(rig, room, pair, rect):
    q = np.array([[250.0, 200.0], [380.0, 230.0], [300.0, 300.0]])
    X = _truth(room, rig, q)
    qr = rig.right.project(rig.to_right(X))
    m = sf.measure_points(rig, *pair, q, qr, names=["a", "b", "c"], pixel_sigma=0.05, rectified=rect)
    np.testing.assert_allclose(m.points, X, atol=1e-6)
    assert np.isnan(m.score).all() and (m.status == "ok").all()
    d, s = m.distance("a", "b")
    assert d == pytest.approx(np.linalg.norm(X[0] - X[1]), abs=1e-6) and s > 0
    assert len(m.distances()) == 3
    # searched: the distance is within its sigma bound of the truth
    ms = sf.measure_points(rig, *pair, q, names=["a", "b", "c"], rectified=rect)
    ds, ss = ms.distance("a", "b")
    assert abs(ds - np.linalg.norm(X[0] - X[1])) < 5 * ss
    with pytest.raises(sf.InputError, match="no point named"):
        ms.distance("a", "z")


def test_calibration_covariance_enters_the_points(rig, pair):
    pl, pr = len(rig.left.params), len(rig.right.params)
    sd = np.concatenate([[2e-4, 0, 0.05, 0.1, 0.1], [2e-4, 0, 0.05, 0.1, 0.1], [1e-4] * 3, [1e-4] * 3])
    assert sd.size == pl + pr + 6
    cov_rig = sf.StereoRig(rig.left, rig.right, rig.R, rig.t, joint_covariance=np.diag(sd**2))
    q = [[250.0, 200.0], [380.0, 230.0]]
    m0 = sf.measure_points(rig, *pair, q)
    m1 = sf.measure_points(cov_rig, *pair, q)
    assert not m0.info["calibration_covariance"] and m1.info["calibration_covariance"]
    np.testing.assert_allclose(m1.points, m0.points, atol=1e-9)
    extra = m1.covariance - m0.covariance
    np.testing.assert_allclose(extra, m1.triangulation.covariance_calibration, rtol=1e-6, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(extra) > -1e-12) and np.all(np.trace(extra, axis1=1, axis2=2) > 1e-8)
    assert np.all(m1.range_std > m0.range_std)


def test_point_exports(rig, pair, rect, tmp_path):
    import open3d as o3d

    m = sf.measure_points(rig, *pair, [[250.0, 200.0], [380.0, 230.0], [-10.0, 5.0]], names=["a", "b, c", "d"],
                          rectified=rect)
    m.save_csv(tmp_path / "p.csv")
    lines = (tmp_path / "p.csv").read_text().splitlines()
    assert lines[0].startswith("name,u,v,u_right,v_right,X,Y,Z,sigma_X") and lines[0].endswith("score,status")
    assert lines[2].startswith('"b, c",') and lines[3].endswith("out_of_view")
    m.save_json(tmp_path / "p.json")
    d = json.loads((tmp_path / "p.json").read_text())
    assert d["points"][2]["xyz_m"] == [None, None, None] and d["distances"][0]["a"] == "a"
    m.save_ply(tmp_path / "p.ply")
    pc = o3d.io.read_point_cloud(str(tmp_path / "p.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), m.points[m.ok], atol=1e-9)


def test_point_input_errors(rig, pair):
    left, right = pair
    for kw, msg in [({"points_left": np.zeros((0, 2))}, "empty"), ({"points_left": [[1, 2, 3]]}, "points_left"),
                    ({"names": ["a", "a"]}, "unique"), ({"names": ["a"]}, "one entry"), ({"window": 4}, "window"),
                    ({"min_score": 2}, "min_score"), ({"points_right": [[1.0, 2.0]]}, "shape"),
                    ({"min_range": 0.01}, "half the baseline"), ({"pixel_sigma": 0}, "pixel_sigma")]:
        args = {"points_left": [[250.0, 200.0], [300.0, 200.0]], **kw}
        with pytest.raises(sf.InputError, match=msg):
            sf.measure_points(rig, left, right, **args)
    with pytest.raises(sf.InputError, match="size"):
        sf.measure_points(rig, left[:100], right, [[1.0, 1.0]])
    with pytest.raises(sf.InputError, match="identical"):
        sf.measure_points(rig, left, left, [[1.0, 1.0]])
    with pytest.raises(sf.InputError, match="StereoRig"):
        sf.measure_points(rig.left, left, right, [[1.0, 1.0]])


# -- dense depth ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def depth(rig, pair, rect):
    return sf.dense_depth(rig, *pair, rectified=rect)


def _dense_truth(depth, scene):
    rect = depth.rectified
    H, W = depth.valid.shape
    vv, uu = np.mgrid[0:H, 0:W].astype(float)
    rays = rect.output_camera.unproject(np.stack([uu, vv], -1).reshape(-1, 2), nan_ok=True) @ rect.R_rect["left"]
    lam = np.full(len(rays), np.nan)
    ok = np.all(np.isfinite(rays), 1)
    lam[ok] = scene.cast(np.zeros(3), rays[ok])[0]
    return lam.reshape(H, W)


def test_dense_depth_against_truth(depth, room):
    r_true = _dense_truth(depth, room)
    v = depth.valid
    assert v.mean() > 0.6 and np.isnan(depth.points[~v]).all() and np.isfinite(depth.points[v]).all()
    np.testing.assert_allclose(np.linalg.norm(depth.points[v], axis=1), depth.range[v], rtol=1e-9)
    rel = np.abs(depth.range - r_true) / r_true
    near = v & (r_true > 0.9) & (r_true < 1.1)
    assert np.median(rel[near]) < 0.012  # 640 px images; the benchmark reports 1280 px
    # sigma coverage on pixels a window apart (neighbours share their windows: not independent)
    sub = np.zeros_like(v)
    sub[::13, ::13] = True
    s = sub & v
    z = (depth.range - r_true)[s] / depth.range_std[s]
    assert _coverage_ok(int(np.sum(np.abs(z) < Z95)), int(s.sum())), np.mean(np.abs(z) < Z95)


def test_calibration_covariance_enters_the_dense_sigma(rig, pair, rect, depth):
    """With a rig that carries a calibration covariance, each valid pixel's range variance gains the
    calibration's share, as the exact propagation at that pixel's match gives it (within the variation
    over one grid cell), and nothing else changes."""
    from stereo_fisheye.measure.scene.depth import CAL_GRID_PX

    pl, pr = len(rig.left.params), len(rig.right.params)
    sd = np.concatenate([[2e-4, 0, 0.05, 0.1, 0.1], [2e-4, 0, 0.05, 0.1, 0.1], [1e-4] * 3, [1e-4] * 3])
    assert sd.size == pl + pr + 6
    cov_rig = sf.StereoRig(rig.left, rig.right, rig.R, rig.t, joint_covariance=np.diag(sd**2))
    d1 = sf.dense_depth(cov_rig, *pair, rectified=sf.rectify_rig(cov_rig, "latlon"))
    assert not depth.info["calibration_covariance"] and d1.info["calibration_covariance"]
    assert np.array_equal(d1.valid, depth.valid)
    np.testing.assert_allclose(d1.range[d1.valid], depth.range[depth.valid], rtol=1e-12)
    extra = d1.range_std**2 - depth.range_std**2
    assert np.all(extra[d1.valid] > 0)
    # at grid pixels the calibration share is exact: check it against triangulate at their matches
    vv, uu = np.mgrid[CAL_GRID_PX // 2:d1.valid.shape[0]:CAL_GRID_PX, CAL_GRID_PX // 2:d1.valid.shape[1]:CAL_GRID_PX]
    sel = d1.valid[vv, uu]
    v, u = vv[sel][::7], uu[sel][::7]
    q = np.stack([u, v], -1).astype(float)
    ql = rect.unrectify_points("left", q)
    qr = rect.unrectify_points("right", np.stack([q[:, 0] - d1.disparity[v, u], q[:, 1]], -1))
    tri = sf.triangulate(cov_rig, ql, qr, "optimal", return_covariance=True, full_output=True, pixel_sigma=1e-9)
    X = d1.points[v, u]
    e = X / np.linalg.norm(X, axis=1, keepdims=True)
    want = np.einsum("ni,nij,nj->n", e, tri.covariance_calibration, e)
    np.testing.assert_allclose(extra[v, u], want, rtol=1e-6)


def test_disparity_scatter_measures_white_noise_about_a_plane():
    """On a plane plus white noise of known sigma (holes included) the scatter about the local plane
    is the noise: over windows that do not overlap, sum((n - 3) s^2) / sigma^2 follows chi-square
    with sum(n - 3) degrees of freedom."""
    from scipy.stats import chi2

    from stereo_fisheye.measure.scene.match import disparity_scatter

    rng = np.random.default_rng(5)
    h, w, size, sigma = 210, 252, 21, 0.07
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    d = 30.0 + 0.08 * uu - 0.03 * vv + rng.normal(0, sigma, (h, w))
    valid = rng.random((h, w)) > 0.2
    cv, cu = np.mgrid[size // 2:h - size // 2:size, size // 2:w - size // 2:size]
    valid[cv, cu] = True  # only valid pixels carry a scatter
    sc, measured = disparity_scatter(d, valid, size)
    assert measured[cv, cu].all()
    n = np.array([valid[v - 10:v + 11, u - 10:u + 11].sum() for v, u in zip(cv.ravel(), cu.ravel())])
    stat = np.sum((n - 3) * sc[cv, cu].ravel() ** 2) / sigma**2
    dof = int(np.sum(n - 3))
    assert chi2.ppf(0.0005, dof) < stat < chi2.ppf(0.9995, dof), (stat, dof)
    # a window with fewer than half its pixels valid is not measured
    sparse = rng.random((h, w)) > 0.6
    assert not disparity_scatter(d, sparse, size)[1].any()


def test_sigma_holds_on_a_texture_it_was_not_set_on():
    """Nothing in the sigma is fitted to rendered truth: on a room with half the texel size (a
    different matching error: the formula's sigma alone is several times too small) the 95 %
    intervals of dense depth and of points still cover 90-98 % of the range errors."""
    rig = sf.synthetic.make_rig("equisolid", 185, SIZE, baseline=0.12)
    rect = sf.rectify_rig(rig, "latlon")
    room = room_scene(half_size=(1.0, 0.8, 1.0), seed=0, texel=0.003)
    pair = room.render_pair(rig, RenderOptions(supersample=2), seed=0)
    depth = sf.dense_depth(rig, *pair, rectified=rect)
    assert depth.info["sigma_scatter_over_formula"] > 2
    r_true = _dense_truth(depth, room)
    sub = np.zeros_like(depth.valid)
    sub[::13, ::13] = True
    s = sub & depth.valid & np.isfinite(r_true)
    z = (depth.range - r_true)[s] / depth.range_std[s]
    assert _coverage_ok(int(np.sum(np.abs(z) < Z95)), int(s.sum())), np.mean(np.abs(z) < Z95)
    rng = np.random.default_rng(4)
    q = np.stack([rng.uniform(0, SIZE[0], 1000), rng.uniform(0, SIZE[1], 1000)], -1)
    m = sf.measure_points(rig, *pair, q, rectified=rect)
    ok = m.ok
    z = (m.range - np.linalg.norm(_truth(room, rig, q), axis=1))[ok] / m.range_std[ok]
    assert ok.sum() > 400
    assert _coverage_ok(int(np.sum(np.abs(z) < Z95)), int(ok.sum())), np.mean(np.abs(z) < Z95)


def test_latlon_keeps_at_least_twice_the_perspective_field(rig, pair, depth):
    persp = sf.dense_depth(rig, *pair, kind="perspective")
    c_ll, c_p = depth.coverage()["of_field"], persp.coverage()["of_field"]
    assert c_ll > 0.8 and c_ll >= 2 * c_p, (c_ll, c_p)
    assert persp.kind == "perspective" and "perspective" in repr(persp)


def test_depth_exports(depth, pair, tmp_path):
    import open3d as o3d

    paths = depth.save(tmp_path / "d")
    r = np.load(paths["range"])
    assert r.dtype == np.float32 and np.array_equal(np.isfinite(r), depth.valid)
    np.testing.assert_allclose(r[depth.valid], depth.range[depth.valid], rtol=1e-6)
    png = sf.read_image(paths["png"])
    assert png.shape[0] == depth.valid.shape[0] and png.shape[1] > depth.valid.shape[1]  # the scale bar
    js = json.loads(paths["json"].read_text())
    assert js["summary"]["valid_fraction"] == pytest.approx(depth.valid.mean())
    pc = o3d.io.read_point_cloud(str(paths["ply"]))
    assert len(pc.points) == int(depth.valid.sum()) and pc.has_colors()
    tiff = depth.save(tmp_path / "t", range_format="tiff")
    np.testing.assert_allclose(sf.read_image(tiff["range"])[depth.valid], depth.range[depth.valid], rtol=1e-6)
    with pytest.raises(sf.InputError, match="range_format"):
        depth.save(tmp_path / "x", range_format="exr")


def test_depth_input_errors(rig, pair, rect):
    left, right = pair
    for kw, msg in [({"kind": "fisheye"}, "kind"), ({"block": 4}, "block"), ({"window": 2}, "window"),
                    ({"sigma_floor": -1}, "sigma_floor"), ({"kind": "perspective", "rectified": rect}, "latlon")]:
        with pytest.raises(sf.InputError, match=msg):
            sf.dense_depth(rig, left, right, **kw)


# -- command line ----------------------------------------------------------------------------------------
def test_cli_measure_points_and_depth(rig, pair, tmp_path, capsys):
    from stereo_fisheye.cli import main

    sf.save_rig(rig, tmp_path / "rig.json")
    sf.write_image(tmp_path / "l.png", pair[0])
    sf.write_image(tmp_path / "r.png", pair[1])
    (tmp_path / "pts.csv").write_text("name,u,v\nbolt,250,200\ncrack,380,230\nsky,-5,3\n")
    base = ["--rig", str(tmp_path / "rig.json"), str(tmp_path / "l.png"), str(tmp_path / "r.png")]
    assert main(["measure-points", *base, "--points", str(tmp_path / "pts.csv"), "-o", str(tmp_path / "o.json"),
                 "--ply", str(tmp_path / "o.ply")]) == 0
    assert "3 points: ok 2, out_of_view 1" in capsys.readouterr().out
    d = json.loads((tmp_path / "o.json").read_text())
    assert [p["name"] for p in d["points"]] == ["bolt", "crack", "sky"]
    assert main(["measure-points", *base, "--points", str(tmp_path / "pts.csv"), "-o", str(tmp_path / "o.csv")]) == 0
    assert (tmp_path / "o.csv").read_text().splitlines()[1].startswith("bolt,250,200,")
    # refusals: one line naming the file, status 2, nothing written
    assert main(["measure-points", *base, "--points", str(tmp_path / "pts.csv"), "-o", str(tmp_path / "o.csv")]) == 2
    assert "exists" in capsys.readouterr().err
    (tmp_path / "bad.csv").write_text("a,1\n")
    assert main(["measure-points", *base, "--points", str(tmp_path / "bad.csv"), "-o", str(tmp_path / "b.csv")]) == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "line 1" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "b.csv").exists()
    assert main(["measure-points", *base, "--points", str(tmp_path / "pts.csv"), "-o", str(tmp_path / "o.txt")]) == 2
    assert ".csv or .json" in capsys.readouterr().err
    assert main(["depth", *base, "-o", str(tmp_path / "dep")]) == 0
    out = capsys.readouterr()
    assert "of the lens field" in out.out and "depth:" in out.err
    assert (tmp_path / "dep" / "range.npy").exists() and (tmp_path / "dep" / "depth.png").exists()
    assert main(["depth", *base, "-o", str(tmp_path / "dep")]) == 2
    assert "exists" in capsys.readouterr().err
