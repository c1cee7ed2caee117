"""Stereo measurement: the checks against known geometry, honest uncertainties, exports, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.geometry.so3 import rodrigues
from stereo_fisheye.imaging.read import write_image
from stereo_fisheye.synthetic.render import make_rig, random_board_poses, true_projections

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample"
TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.012)


@pytest.fixture(scope="module")
def rig():
    return make_rig("equisolid", 185, seed=1)


@pytest.fixture(scope="module")
def poses(rig):
    return random_board_poses(TARGET, 12, rig, seed=2)


def _truth(rig, R, t, target=TARGET):
    ql, vl = true_projections(rig.left, target, R, t)
    qr, vr = true_projections(rig.right, target, rig.R @ R, rig.R @ t + rig.t)
    return ql, qr, vl, vr


def _dets(rig, R, t, sigma=0.0, rng=None, target=TARGET):
    ql, qr, vl, vr = _truth(rig, R, t, target)
    if sigma:
        ql = ql + rng.normal(0, sigma, ql.shape)
        qr = qr + rng.normal(0, sigma, qr.shape)
    ids = np.arange(target.n_points)
    return (sf.Detection(ql[vl], ids[vl], rig.left.image_size), sf.Detection(qr[vr], ids[vr], rig.right.image_size))


def test_truth_is_measured_exactly(rig, poses):
    dl, dr = _dets(rig, *poses[0])
    m = sf.measure_pair(rig, dl, dr, TARGET, pixel_sigma=0.05)
    assert isinstance(m, sf.Measurement) and len(m) == 63 and not m.rejected
    assert m.distances["error_m"].size == 63 * 62 // 2
    assert np.abs(m.distances["error_m"]).max() < 1e-9
    np.testing.assert_allclose(m.distances["true_m"].max(), np.hypot(0.32, 0.24), rtol=1e-12)
    assert m.summary["straightness"]["worst_mm"] < 1e-6
    assert m.planarity["rms_mm"] < 1e-6 and m.shape["max_mm"] < 1e-6
    # the fitted board pose is the true one
    R, t = poses[0]
    np.testing.assert_allclose(m.shape["board_in_left"]["R"], R, atol=1e-9)
    np.testing.assert_allclose(m.shape["board_in_left"]["t"], t, atol=1e-9)
    assert len(m.lines) == 7 + 9
    # the paper's collinearity: rows of the true camera corrected to the central projection are straight
    if m.collinearity.get("available", True):
        for side in ("left", "right"):
            c = m.collinearity[side]
            if "rows_px" in c:
                assert c["rows_px"] < 1e-6 and c["cols_px"] < 1e-6
                assert c["expected_rows_px"] > 0


def test_uncertainty_is_honest_under_known_pixel_noise(rig, poses):
    """Over > 20 000 distances (12 board poses), the share of errors inside the reported 95 %
    interval is 90-98 %, and straightness, planarity and shape match what noise alone predicts."""
    rng = np.random.default_rng(3)
    sigma = 0.1
    e, s = [], []
    ratios = {"straightness": [], "planarity": [], "shape": []}
    for R, t in poses:
        dl, dr = _dets(rig, R, t, sigma, rng)
        m = sf.measure_pair(rig, dl, dr, TARGET, pixel_sigma=sigma)
        e.append(m.distances["error_m"])
        s.append(m.distances["sigma_m"])
        st = m.summary["straightness"]
        ratios["straightness"].append((st["rms_mm"] / st["expected_rms_mm"]) ** 2)
        ratios["planarity"].append((m.planarity["rms_mm"] / m.planarity["expected_rms_mm"]) ** 2)
        ratios["shape"].append((m.shape["rms_mm"] / m.shape["expected_rms_mm"]) ** 2)
    e, s = np.concatenate(e), np.concatenate(s)
    assert e.size > 20000
    coverage = np.mean(np.abs(e) <= 1.96 * s)
    assert 0.90 <= coverage <= 0.98, coverage
    assert 0.85 < np.sqrt(np.mean((e / s) ** 2)) < 1.15
    # mean-square ratios of observed to expected (a chi-square-like statistic; 1 when honest)
    for k, v in ratios.items():
        assert 0.7 < np.mean(v) < 1.4, (k, v)


def test_estimated_noise(rig, poses):
    rng = np.random.default_rng(4)
    sig = []
    e, s = [], []
    for R, t in poses[:4]:
        dl, dr = _dets(rig, R, t, 0.2, rng)
        m = sf.measure_pair(rig, dl, dr, TARGET)
        assert m.summary["pixel_sigma_estimated"]
        sig.append(m.summary["pixel_sigma_px"])
        e.append(m.distances["error_m"])
        s.append(m.distances["sigma_m"])
    assert 0.15 < np.mean(sig) < 0.25  # 63 degrees of freedom per pair
    e, s = np.concatenate(e), np.concatenate(s)
    assert 0.88 <= np.mean(np.abs(e) <= 1.96 * s) <= 0.99


def test_uncertainty_with_calibration_covariance(rig, poses):
    """Calibration errors drawn from the covariance the (wrong) rig carries: pooled normalised
    distance errors have unit RMS."""
    pl, pr = len(rig.left.params), len(rig.right.params)
    sd = np.concatenate([[2e-4, 0, 0.05, 0.1, 0.1], [2e-4, 0, 0.05, 0.1, 0.1], [1e-4] * 3, [1e-4] * 3])
    Sig = np.diag(sd**2)
    rng = np.random.default_rng(5)
    z2 = []
    for k in range(40):
        R, t = poses[k % len(poses)]
        dl, dr = _dets(rig, R, t, 0.02, rng)
        d = rng.normal(size=sd.size) * sd
        L = rig.left.with_params(rig.left.params + d[:pl], covariance=Sig[:pl, :pl])
        Rc = rig.right.with_params(rig.right.params + d[pl : pl + pr], covariance=Sig[pl : pl + pr, pl : pl + pr])
        wrong = sf.StereoRig(L, Rc, rodrigues(d[pl + pr : pl + pr + 3]) @ rig.R, rig.t + d[pl + pr + 3 :],
                             covariance=Sig[pl + pr :, pl + pr :])
        m = sf.measure_pair(wrong, dl, dr, TARGET, pixel_sigma=0.02, collinearity=False)
        assert m.summary["calibration_covariance"]
        z2.append(np.mean((m.distances["error_m"] / m.distances["sigma_m"]) ** 2))
    assert 0.7 < np.sqrt(np.mean(z2)) < 1.3, np.sqrt(np.mean(z2))


def test_outlier_is_rejected(rig, poses):
    rng = np.random.default_rng(6)
    dl, dr = _dets(rig, *poses[1], 0.05, rng)
    pts = dr.points.copy()
    pts[10] += [0.0, 4.0]  # 4 px across the epipolar line
    dr = sf.Detection(pts, dr.ids, dr.image_size)
    m = sf.measure_pair(rig, dl, dr, TARGET)
    assert [r["id"] for r in m.rejected] == [int(dr.ids[10])] and "outlier" in m.rejected[0]["reason"]
    assert len(m) == 62 and m.summary["n_common"] == 63
    z = np.abs(m.distances["error_m"] / m.distances["sigma_m"])
    assert z.max() < 5
    assert 0.03 < m.summary["pixel_sigma_px"] < 0.07  # the outlier does not inflate the noise estimate
    m2 = sf.measure_pair(rig, dl, dr, TARGET, reject_outliers=False)
    assert len(m2) == 63 and m2.summary["pixel_sigma_px"] > 0.2
    assert m2.summary["distances"]["max_abs_mm"] > m.summary["distances"]["max_abs_mm"]


def test_partial_view_and_checkerboard(rig, poses):
    board = sf.CheckerboardTarget(6, 9, 0.025)
    R, t = random_board_poses(board, 1, rig, seed=7)[0]
    dl, dr = _dets(rig, R, t, target=board)
    keep = np.arange(len(dr)) % 3 != 0  # the right camera sees only some corners
    dr = dr.subset(keep)
    m = sf.measure_pair(rig, dl, dr, board, pixel_sigma=0.05)
    assert len(m) == keep.sum() and np.abs(m.distances["error_m"]).max() < 1e-9


def test_injected_detector(rig, poses):
    dl, dr = _dets(rig, *poses[2])
    calls = []

    def detector(left, right, target, rig_):
        calls.append((left.shape, right.shape))
        return dl, dr

    blank = np.zeros((960, 1280), np.uint8)
    m = sf.measure_pair(rig, blank, blank + 1, TARGET, detector=detector, pixel_sigma=0.05)  # not one image twice
    assert calls == [((960, 1280), (960, 1280))] and len(m) == 63
    assert m.info["detection"] == "detector"


def test_sample_pair_end_to_end():
    """The embedded sample pair, detected by the real detector and measured with the sample rig."""
    rig = sf.load_rig(ROOT / "calibration" / "rigs" / "sample_rig.json")
    target = sf.load_target(SAMPLE / "target.yaml")
    m = sf.measure_pair(rig, SAMPLE / "left" / "0000.png", SAMPLE / "right" / "0000.png", target)
    assert len(m) >= 55
    d = m.summary["distances"]
    assert d["mean_abs_mm"] < 0.5 and d["max_abs_mm"] < 3.0
    assert 0.8 <= d["coverage_95"] <= 1.0
    assert m.names == (str(SAMPLE / "left" / "0000.png"), str(SAMPLE / "right" / "0000.png"))


def test_point_cloud_ply_and_json(rig, poses, tmp_path):
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(8)
    dl, dr = _dets(rig, *poses[3], 0.1, rng)
    m = sf.measure_pair(rig, dl, dr, TARGET)
    pc = m.to_point_cloud()
    assert isinstance(pc, o3d.geometry.PointCloud)
    np.testing.assert_allclose(np.asarray(pc.points), m.points)
    cols = np.asarray(pc.colors)
    assert cols.shape == (63, 3) and cols.min() >= 0 and cols.max() <= 1
    # the worst point gets the top of the colour map, the best one the bottom
    top = np.array(__import__("matplotlib").colormaps["viridis"](1.0)[:3])
    np.testing.assert_allclose(cols[np.argmax(m.point_error)], top, atol=1e-12)
    path = m.save_ply(tmp_path / "pts.ply")
    back = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(back.points), m.points, atol=1e-12)
    np.testing.assert_allclose(np.asarray(back.colors), cols, atol=0.5 / 255 + 1e-9)
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "property float error_mm" in header and "element vertex 63" in header
    jp = m.save_json(tmp_path / "m.json")
    d = json.loads(jp.read_text())
    assert d["format"] == "stereo-fisheye/measurement" and d["summary"]["n_points"] == 63
    assert len(d["distances"]["error_m"]) == 1953 and len(d["points"]["xyz_m"]) == 63
    assert d["meta"]["tool"].startswith("stereo-fisheye")
    np.testing.assert_allclose(d["points"]["covariance_m2"], m.covariance)
    assert m.to_dict()["summary"] == m.summary
    rows = m.summary_rows()
    assert any(r[0].strip() == "mean |error|" for r in rows)
    with pytest.raises(sf.InputError, match="vmax"):
        m.colors(vmax=-1.0)


def test_bad_input_messages_name_the_file(rig, poses, tmp_path):
    good_l, good_r = _dets(rig, *poses[0])
    # image of another size than the rig's
    small = tmp_path / "small.png"
    write_image(small, np.zeros((480, 640), np.uint8))
    full = tmp_path / "full.png"
    write_image(full, np.full((960, 1280), 90, np.uint8))
    with pytest.raises(sf.InputError, match=r"small\.png.*640x480.*1280x960"):
        sf.measure_pair(rig, small, full, TARGET)
    # target not in view on one side (a plain grey image)
    full2 = tmp_path / "full2.png"
    write_image(full2, np.full((960, 1280), 91, np.uint8))
    with pytest.raises(sf.MeasurementError, match=r"full\.png: the target is not in view"):
        sf.measure_pair(rig, full, full2, TARGET)
    # one image given as both sides (by name, or by its pixels)
    with pytest.raises(sf.MeasurementError, match=r"full\.png: given as both the left and the right image"):
        sf.measure_pair(rig, full, full, TARGET)
    with pytest.raises(sf.MeasurementError, match=r"the left and right images are identical"):
        sf.measure_pair(rig, sf.read_image(full), sf.read_image(full), TARGET)
    # a corrupt file
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(sf.FileFormatError, match=r"corrupt\.png"):
        sf.measure_pair(rig, bad, full, TARGET)
    with pytest.raises(sf.FileFormatError, match=r"missing\.png"):
        sf.measure_pair(rig, tmp_path / "missing.png", full, TARGET)
    # too few common circles
    few = good_r.subset(np.arange(len(good_r)) < 4)
    with pytest.raises(sf.MeasurementError, match="only 4 target features are seen in both"):
        sf.measure_pair(rig, good_l, few, TARGET, names=("L.png", "R.png"))
    # right side found but labels not matched: the detector's reason is passed on
    def unmatched(left, right, target, rig_):
        d = sf.Detection(good_l.points, good_l.ids, good_l.image_size, info={"pair": "labels could not be matched"})
        return d, None

    img = np.zeros((960, 1280), np.uint8)
    with pytest.raises(sf.MeasurementError, match="right image.*labels could not be matched"):
        sf.measure_pair(rig, img, img + 1, TARGET, detector=unmatched)
    # Detection of another image size
    other = sf.Detection(good_l.points, good_l.ids, (640, 480))
    with pytest.raises(sf.InputError, match="640x480"):
        sf.measure_pair(rig, other, good_r, TARGET)
    with pytest.raises(sf.MeasurementError, match="ids up to"):
        sf.measure_pair(rig, good_l, good_r, sf.CircleGridTarget(3, 3, 0.04, 0.012))
    with pytest.raises(sf.InputError, match="both sides"):
        sf.measure_pair(rig, good_l, img, TARGET)
    with pytest.raises(sf.InputError, match="StereoRig"):
        sf.measure_pair(rig.left, good_l, good_r, TARGET)
    with pytest.raises(sf.InputError, match="target"):
        sf.measure_pair(rig, good_l, good_r, "target.yaml")
    with pytest.raises(sf.InputError, match="min_common"):
        sf.measure_pair(rig, good_l, good_r, TARGET, min_common=2)
    with pytest.raises(sf.InputError, match="max_pairs"):
        sf.measure_pair(rig, good_l, good_r, TARGET, max_pairs=0)
    with pytest.raises(sf.InputError, match="expected an image array"):
        sf.measure_pair(rig, 3, good_r, TARGET)
    with pytest.raises(sf.InputError, match="not a Detection"):
        sf.measure_pair(rig, img, img + 1, TARGET, detector=lambda *a: ([1], [2]))


def test_max_pairs_subset(rig, poses):
    dl, dr = _dets(rig, *poses[0])
    m = sf.measure_pair(rig, dl, dr, TARGET, pixel_sigma=0.1, max_pairs=100, collinearity=False)
    assert m.distances["error_m"].size == 100 and "collinearity" in m.summary
    m2 = sf.measure_pair(rig, dl, dr, TARGET, pixel_sigma=0.1, max_pairs=100, collinearity=False)
    np.testing.assert_array_equal(m.distances["id_a"], m2.distances["id_a"])  # seeded


def test_cli_measure(tmp_path, capsys):
    from stereo_fisheye.cli import main

    rig = ROOT / "calibration" / "rigs" / "sample_rig.json"
    target = ROOT / "calibration" / "targets" / "circle_grid_9x7_40mm.yaml"
    left, right = SAMPLE / "left" / "0001.png", SAMPLE / "right" / "0001.png"
    ply, js = tmp_path / "out" / "p.ply", tmp_path / "out" / "m.json"
    rc = main(["measure", "--rig", str(rig), "--target", str(target), str(left), str(right), "--ply", str(ply),
               "--json", str(js)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "centres measured" in out and "mean |error|" in out and "in 95% interval" in out
    d = json.loads(js.read_text())
    assert f"{d['summary']['distances']['mean_abs_mm']:.3f} mm" in out
    assert ply.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0")
    # bad input: a clear one-line message naming the file, exit status 2
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"junk")
    assert main(["measure", "--rig", str(rig), "--target", str(target), str(left), str(bad)]) == 2
    assert "bad.png" in capsys.readouterr().err
    assert main(["measure", "--rig", str(rig), "--target", str(target), str(left), str(right), "--json", str(left)]) == 2
    assert "one of the inputs" in capsys.readouterr().err
    assert main(["measure", "--rig", str(rig), "--target", str(target), str(left), str(right), "--pixel-sigma", "-1"]) == 2
    assert "--pixel-sigma" in capsys.readouterr().err


def test_right_labels_turned_by_the_grid_symmetry_are_matched(rig, poses):
    dl, dr = _dets(rig, *poses[4])
    r, c = np.divmod(dr.ids, TARGET.cols)
    turned = (TARGET.rows - 1 - r) * TARGET.cols + (TARGET.cols - 1 - c)
    o = np.argsort(turned)
    bad = sf.Detection(dr.points[o], turned[o], dr.image_size)
    m = sf.measure_pair(rig, dl, bad, TARGET, pixel_sigma=0.05)
    assert m.info["labels"]["right_relabelled"] and np.abs(m.distances["error_m"]).max() < 1e-9
    m0 = sf.measure_pair(rig, dl, dr, TARGET, pixel_sigma=0.05)
    assert not m0.info["labels"]["right_relabelled"]
    # without the check the turned labels pair wrong centres: errors of centimetres and more
    m1 = sf.measure_pair(rig, dl, bad, TARGET, pixel_sigma=0.05, check_labels=False, reject_outliers=False)
    assert np.abs(m1.distances["error_m"]).max() > 0.01


def _true_ellipses(cam, R, t, target=TARGET, k=48):
    """(n, 5) ellipses fitted to the projected rims of every circle (its true image outline)."""
    from stereo_fisheye.detect.circles.blobs import ellipse_params, fit_conics

    a = np.arange(k) * 2 * np.pi / k
    rim = target.points()[:, None, :] + target.radius * np.stack([np.cos(a), np.sin(a), 0 * a], -1)[None]
    q = cam.project(rim.reshape(-1, 3) @ R.T + t, nan_ok=True).reshape(-1, k, 2)
    c, A, _, ok = fit_conics(np.nan_to_num(q), np.isfinite(q[..., 0]).astype(float))
    return ellipse_params(c, A)


def test_anisotropic_centre_noise_is_modelled_from_the_ellipses(rig, poses):
    """Centres noisier along their ellipse's major axis and on small circles (the detector's
    errors, measured on rendered images): with the ellipses, each centre gets its own covariance
    shape and the pair's residuals its scale -- the distances' uncertainty is then honest."""
    rng = np.random.default_rng(5)
    s2 = 0.2**2  # edge-noise variance (px^2 per pixel of edge)
    e, s, e_iso, s_iso, scale = [], [], [], [], []
    for R, t in poses:
        ql, qr, vl, vr = _truth(rig, R, t)
        ids = np.arange(TARGET.n_points)
        dets, plain = [], []
        for q, v, cam, Rc, tc in ((ql, vl, rig.left, R, t), (qr, vr, rig.right, rig.R @ R, rig.R @ t + rig.t)):
            ell = _true_ellipses(cam, Rc, tc)[v]
            d0 = sf.Detection(q[v], ids[v], cam.image_size, ellipses=ell)
            L = np.linalg.cholesky(s2 * d0.centre_covariance())
            noisy = q[v] + np.einsum("nij,nj->ni", L, rng.normal(size=(int(v.sum()), 2)))
            dets.append(sf.Detection(noisy, ids[v], cam.image_size, ellipses=ell))
            plain.append(sf.Detection(noisy, ids[v], cam.image_size))
        m = sf.measure_pair(rig, *dets, TARGET, collinearity=False)
        mi = sf.measure_pair(rig, *plain, TARGET, collinearity=False)
        e.append(m.distances["error_m"])
        s.append(m.distances["sigma_m"])
        e_iso.append(mi.distances["error_m"])
        s_iso.append(mi.distances["sigma_m"])
        scale.append(m.summary["pixel_sigma_estimated"])
    e, s, e_iso, s_iso = (np.concatenate(x) for x in (e, s, e_iso, s_iso))
    assert all(scale)
    cov = np.mean(np.abs(e) <= 1.96 * s)
    z = np.sqrt(np.mean((e / s) ** 2))
    z_iso = np.sqrt(np.mean((e_iso / s_iso) ** 2))
    assert 0.92 <= cov <= 0.98, cov  # 94.3 % measured (23 436 distances)
    assert 0.9 < z < 1.1, z  # 1.02
    # one isotropic sigma per pair misses it (z 1.24, 89 % inside the 95 % interval)
    assert abs(z - 1) < abs(z_iso - 1), (z, z_iso)


def test_collinearity_reference_uses_each_centres_own_covariance():
    """Unequal per-centre noise (a quarter of the centres 4x noisier): the 'noise alone' reference
    matches a Monte Carlo of the collinearity figure within its sampling error; one sigma for all
    (the first centre's, as before) misses it by far."""
    from stereo_fisheye.geometry.so3 import rodrigues
    from stereo_fisheye.measure.checks import _collinearity_expected
    from stereo_fisheye.rectify.collinearity import collinearity
    from stereo_fisheye.synthetic import classic_camera, true_projections

    cam = classic_camera("equisolid", 185.0, (1280, 960))
    R = rodrigues(np.radians([20.0, -15.0, 5.0]))
    t = np.array([0.0, 0.0, 0.45]) - R @ np.array([0.16, 0.12, 0.0])
    q, vis = true_projections(cam, TARGET, R, t)
    ids = np.flatnonzero(vis)
    q = q[vis]
    rng = np.random.default_rng(4)
    sig = np.where(rng.random(len(q)) < 0.25, 0.4, 0.1)
    sig[0] = 0.1
    ang = rng.uniform(0, np.pi, len(q))
    Rk = np.stack([np.stack([np.cos(ang), -np.sin(ang)], 1), np.stack([np.sin(ang), np.cos(ang)], 1)], 1)
    C = Rk @ (np.eye(2) * np.stack([sig**2, (0.5 * sig) ** 2], 1)[:, None, :]) @ np.swapaxes(Rk, 1, 2)
    det = sf.Detection(q, ids, cam.image_size)
    out_cam = collinearity(cam, det, TARGET).output_camera
    rows_exp, _, _ = _collinearity_expected(cam, out_cam, det, TARGET, C)
    rows_one, _, _ = _collinearity_expected(cam, out_cam, det, TARGET, float(sig[0]))
    L = np.linalg.cholesky(C)
    trials = 300
    r2 = []
    for _ in range(trials):
        noisy = q + np.einsum("kij,kj->ki", L, rng.normal(size=q.shape))
        r2.append(collinearity(cam, sf.Detection(noisy, ids, cam.image_size), TARGET, out_cam).rows ** 2)
    dof = sum(len([i for i in line if i in set(ids.tolist())]) - 2 for line in TARGET.lines()[: TARGET.rows])
    tol = 4 * np.sqrt(2.0 / (dof * trials))  # 4 standard errors of a mean of chi-square / dof
    assert abs(np.mean(r2) / rows_exp**2 - 1) < tol + 0.03  # + the linearisation
    assert abs(np.mean(r2) / rows_one**2 - 1) > 0.5  # the first centre's sigma for all: far off


def test_model_accuracy_floor_from_the_calibration_residuals():
    """No point is known better in pixels than the rig's calibration reproduced real features: with a
    calibration residual of 0.5 px per axis the stated uncertainty grows to match; without one in the
    file (or with model_error=False) the pair's own noise is used."""
    rig = sf.load_rig(ROOT / "calibration" / "rigs" / "sample_rig.json")
    target = sf.load_target(SAMPLE / "target.yaml")
    pair = (SAMPLE / "left" / "0000.png", SAMPLE / "right" / "0000.png")
    own = sf.measure_pair(rig, *pair, target, model_error=False)
    rig.meta["calibration"].update(rms_left_px=0.5 * np.sqrt(2), rms_right_px=0.5 * np.sqrt(2))
    floored = sf.measure_pair(rig, *pair, target)
    assert floored.summary["model_sigma_px"] == pytest.approx([0.5, 0.5])
    assert floored.summary["pixel_sigma_used_px"] == pytest.approx(0.5, rel=0.02)
    assert own.summary["pixel_sigma_used_px"] < 0.05
    # the pair's own noise estimate (what the pair check uses) is unchanged
    assert floored.summary["pixel_sigma_px"] == pytest.approx(own.summary["pixel_sigma_px"])
    ratio = np.median(floored.point_std() / own.point_std())
    assert 5 < ratio < 100  # the stated uncertainty follows the pixel floor (0.5 px vs ~0.01 px)
