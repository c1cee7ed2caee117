"""Circle-grid detection: every circle found, labelled right (or not at all), centres to hundredths."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import stereo_fisheye as sf
import stereo_fisheye.detect.labels as labels_module
from stereo_fisheye.cli import main as cli_main
from stereo_fisheye.detect.circles.detector import detect_circle_grid, detect_circle_grid_explain
from stereo_fisheye.detect.draw import draw_detection
from stereo_fisheye.detect.labels import _relabel, detect_circle_grid_pair, grid_symmetries
from stereo_fisheye.synthetic.render import (
    RenderOptions,
    classic_camera,
    make_rig,
    random_board_poses,
    render_view,
    true_projections,
)

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.012)
SQUARE = sf.CircleGridTarget(6, 6, 0.04, 0.012)
SIZE = (640, 480)
LENSES = [("equisolid", 185.0), ("equidistant", 200.0), ("stereographic", 160.0)]


def _render(cam, target, R, t, seed=0, **opt):
    kw = dict(noise_sigma=2.0, supersample=2)
    kw.update(opt)
    return render_view(cam, target, R, t, RenderOptions(**kw), seed=seed)


def _occlude(img, centre, radius, level, seed=0):
    """Paint a plain disc over part of the image (an occluder), then re-add noise there."""
    out = img.astype(float)
    cv2.circle(out, (int(centre[0]), int(centre[1])), int(radius), float(level), -1)
    rng = np.random.default_rng(seed)
    out = out + rng.normal(0, 2.0, out.shape) * (np.abs(out - img) > 0)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _min_minor_axis(cam, target, R, t) -> float:
    """Smallest imaged circle's minor axis (pixels)."""
    a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    rim = target.points()[:, None, :] + target.radius * np.stack([np.cos(a), np.sin(a), 0 * a], -1)[None]
    q = cam.project(rim.reshape(-1, 3) @ R.T + t).reshape(target.n_points, 32, 2)
    d = q - q.mean(1, keepdims=True)
    C = np.einsum("nki,nkj->nij", d, d) / 32
    return float(np.min(2 * np.sqrt(2 * np.linalg.eigvalsh(C)[:, 0])))


def _match(det, q, target=TARGET):
    """(symmetry index, per-point errors) of the symmetric relabelling that fits the truth best."""
    best = None
    for k, perm in enumerate(grid_symmetries(target)):
        e = np.linalg.norm(det.points - q[perm[det.ids]], axis=1)
        e = np.nan_to_num(e, nan=1e9)
        if best is None or np.median(e) < np.median(best[1]):
            best = (k, e)
    return best


@pytest.fixture(scope="module")
def full_views():
    """Full boards, tilted up to 60 degrees, through three fisheye lenses (640 x 480)."""
    out = []
    for k, (kind, fov) in enumerate(LENSES):
        cam = classic_camera(kind, fov, SIZE)
        poses = random_board_poses(TARGET, 6, cam, distance=(0.22, 0.45), max_tilt=60, seed=10 + k)
        # every circle at least 3 px across (the detectability limit the docstring states)
        poses = [p for p in poses if _min_minor_axis(cam, TARGET, *p) >= 3.0][:2]
        for j, (R, t) in enumerate(poses):
            img = _render(cam, TARGET, R, t, seed=j, vignetting=0.3 * j, light_gradient=0.2)
            q, vis = true_projections(cam, TARGET, R, t)
            assert vis.all()
            out.append((cam, img, q))
    return out


@pytest.fixture(scope="module")
def edge_view():
    """A board near the rim of a 200-degree image circle, seen at a steep angle: strong bias."""
    cam = classic_camera("equidistant", 200.0, SIZE)
    poses = random_board_poses(TARGET, 1, cam, distance=(0.15, 0.2), max_tilt=50, max_theta=70, seed=1)
    R, t = poses[0]
    return cam, _render(cam, TARGET, R, t, seed=3), true_projections(cam, TARGET, R, t)[0]


def test_full_boards_every_circle_labelled_and_bias_corrected(full_views):
    errs = []
    for cam, img, q in full_views:
        det = sf.detect_circle_grid(img, TARGET, camera=cam)
        assert det is not None
        assert len(det) == TARGET.n_points
        assert np.array_equal(det.ids, np.arange(TARGET.n_points))
        _, e = _match(det, q)
        assert e.max() < 0.15, e.max()
        assert det.info["bias_corrected"] is True
        assert det.ellipses.shape == (63, 5) and np.all((det.quality > 0) & (det.quality <= 1))
        errs.append(e)
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(e**2)) < 0.05  # small, 2x-supersampled test images; 1280x960 figures: benchmark


def test_bias_correction_removes_the_ellipse_centre_bias(edge_view):
    cam, img, q = edge_view
    raw = sf.detect_circle_grid(img, TARGET)
    cor = sf.detect_circle_grid(img, TARGET, camera=cam)
    assert raw is not None and cor is not None
    assert raw.info["bias_corrected"] is False
    _, e_raw = _match(raw, q)
    _, e_cor = _match(cor, q)
    assert np.sqrt(np.mean(e_raw**2)) > 0.15  # the ellipse centre is not the image of the centre
    assert e_raw.max() < 1.0  # the size the docstring states (order of magnitude)
    assert np.sqrt(np.mean(e_cor**2)) < 0.25 * np.sqrt(np.mean(e_raw**2))
    assert e_cor.max() < 0.15
    # the uncorrected centres are the ellipse centres
    assert np.allclose(raw.points, raw.ellipses[:, :2])


def test_symmetry_rule_columns_run_rightwards_and_turned_image_turns_labels(full_views):
    cam, img, q = full_views[0]
    det = sf.detect_circle_grid(img, TARGET)
    cr = np.stack([det.ids % 9, det.ids // 9], -1)
    X = np.column_stack([cr, np.ones(len(cr))])
    coef = np.linalg.lstsq(X, det.points, rcond=None)[0]
    assert coef[0, 0] > 0  # +u component of the column direction: the stated rule
    turned = np.ascontiguousarray(img[::-1, ::-1])
    det2 = sf.detect_circle_grid(turned, TARGET)
    w, h = SIZE
    perm180 = grid_symmetries(TARGET)[1]
    # the same physical circle: label perm180[i] in the turned image, at the turned position
    back = np.array([w - 1, h - 1]) - det2.lookup(perm180[det.ids])
    assert np.abs(back - det.points).max() < 0.02


def test_square_grid_has_four_labellings_and_the_rule_picks_one():
    cam = classic_camera("equisolid", 185.0, SIZE)
    assert len(grid_symmetries(SQUARE)) == 4
    R, t = random_board_poses(SQUARE, 1, cam, distance=(0.25, 0.35), max_tilt=40, seed=2)[0]
    img = _render(cam, SQUARE, R, t, seed=1)
    det = sf.detect_circle_grid(img, SQUARE, camera=cam)
    q = true_projections(cam, SQUARE, R, t)[0]
    assert det is not None and len(det) == 36
    _, e = _match(det, q, SQUARE)
    assert e.max() < 0.15
    ec = np.polyfit(det.ids % 6, det.points[:, 0], 1)[0]
    assert ec > 0


def test_grey_colour_16_bit_and_float_images_agree(full_views):
    cam, img, q = full_views[1]
    ref = sf.detect_circle_grid(img, TARGET)
    for other in (np.dstack([img, img, img]), np.dstack([img, img, img, np.full_like(img, 255)]),
                  img.astype(np.uint16) * 257, img / 255.0, img[..., None]):
        det = sf.detect_circle_grid(other, TARGET)
        assert det is not None and np.array_equal(det.ids, ref.ids)
        d = np.abs(det.points - ref.points).max(axis=1)
        # float rounding alone, except where an edge ray sits on the outlier threshold and is
        # dropped in one and kept in the other (a few thousandths of a pixel)
        assert np.median(d) < 1e-5 and d.max() < 3e-3


def test_rendered_16_bit_image():
    cam = classic_camera("equisolid", 185.0, SIZE)
    R, t = random_board_poses(TARGET, 1, cam, distance=(0.25, 0.4), seed=7)[0]
    img = _render(cam, TARGET, R, t, bit_depth=16)
    assert img.dtype == np.uint16
    det = sf.detect_circle_grid(img, TARGET, camera=cam)
    assert det is not None and len(det) == 63
    _, e = _match(det, true_projections(cam, TARGET, R, t)[0])
    assert e.max() < 0.15


@pytest.fixture(scope="module")
def partial_views():
    """Boards cut by the image border or by the image circle, some occluded (640 x 480)."""
    out = []
    for k, (kind, fov) in enumerate(LENSES):
        cam = classic_camera(kind, fov, SIZE)
        poses = random_board_poses(TARGET, 2, cam, distance=(0.2, 0.4), max_tilt=60, full=False, seed=40 + k)
        for j, (R, t) in enumerate(poses):
            img = _render(cam, TARGET, R, t, seed=j)
            q, vis = true_projections(cam, TARGET, R, t)
            if j == 1:  # an occluder over part of the board
                img = _occlude(img, q[vis][len(q[vis]) // 2], 40, 90, seed=j)
            out.append((cam, img, q))
    return out


def test_partial_boards_never_get_wrong_labels(partial_views):
    labelled = 0
    for cam, img, q in partial_views:
        for c in (None, cam):
            det = sf.detect_circle_grid(img, TARGET, camera=c)
            if det is None:
                continue
            labelled += len(det)
            _, e = _match(det, q)
            assert e.max() < 0.5, (e.max(), det.ids[e > 0.5])
    assert labelled > 0  # some partial boards can be labelled


@pytest.mark.parametrize("tx", [0.0, 0.1])
def test_board_edge_evidence_labels_a_board_cut_by_the_image_border(tx):
    # a fisheye whose image circle is larger than the picture: the board runs off the right border;
    # its left edge (white margin, then background) is in view, so the columns can be counted from it
    cam = classic_camera("equidistant", 180.0, SIZE, fill=2.5)
    R, t = np.eye(3), np.array([tx, -0.12, 0.25])
    img = _render(cam, TARGET, R, t)
    q, vis = true_projections(cam, TARGET, R, t)
    assert 20 < vis.sum() < 63
    for c in (None, cam):
        det = sf.detect_circle_grid(img, TARGET, camera=c)
        assert det is not None
        _, e = _match(det, q)
        assert e.max() < (0.15 if c else 0.5)
        assert len(det) >= vis.sum() - 7  # at most the column cut by the border is lost
    # the same board seen with its left edge covered by a plain grey occluder: no evidence, no labels
    covered = img.copy()
    covered[:, : int(np.nanmin(q[:, 0])) - 2] = 90
    assert sf.detect_circle_grid(covered, TARGET) is None


def test_occluded_outer_row_without_board_edge_evidence_gives_none():
    cam = classic_camera("equisolid", 185.0, SIZE)
    R, t = np.eye(3), np.array([-0.16, -0.12, 0.3])
    img = _render(cam, TARGET, R, t)
    q, vis = true_projections(cam, TARGET, R, t)
    assert vis.all()
    # cover the whole first and last columns: the visible grid (7 columns) could sit anywhere
    for col in (0, 8):
        for r in range(7):
            img = _occlude(img, q[r * 9 + col], 12, 120, seed=r)
    det = sf.detect_circle_grid(img, TARGET)
    assert det is None or (_match(det, q)[1].max() < 0.5)
    info: dict = {}
    assert detect_circle_grid_explain(img, TARGET, None, info) is None
    assert "partial" in info["reason"]


# -- stereo pairs -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pair_views():
    rig = make_rig("equisolid", 185.0, SIZE, 0.12, seed=3)
    poses = random_board_poses(TARGET, 2, rig, distance=(0.3, 0.5), max_tilt=50, seed=5)
    out = []
    for j, (R, t) in enumerate(poses):
        Rr, tr = rig.R @ R, rig.R @ t + rig.t
        left = _render(rig.left, TARGET, R, t, seed=2 * j)
        right = _render(rig.right, TARGET, Rr, tr, seed=2 * j + 1)
        out.append((left, right, true_projections(rig.left, TARGET, R, t)[0],
                    true_projections(rig.right, TARGET, Rr, tr)[0]))
    return rig, out


@pytest.mark.parametrize("use_rig", [True, False])
def test_pair_labels_agree_on_the_same_physical_circle(pair_views, use_rig):
    rig, views = pair_views
    for left, right, ql, qr in views:
        dl, dr = sf.detect_circle_grid_pair(left, right, TARGET, rig=rig if use_rig else None)
        assert dl is not None and dr is not None
        kl, el = _match(dl, ql)
        kr, er = _match(dr, qr)
        assert kl == kr  # the same relabelling of the truth in both images
        assert el.max() < (0.15 if use_rig else 0.5) and er.max() < (0.15 if use_rig else 0.5)
        assert dl.info["bias_corrected"] is use_rig


@pytest.mark.parametrize("use_rig", [True, False])
def test_pair_turns_a_right_labelling_that_disagrees(pair_views, use_rig, monkeypatch):
    rig, views = pair_views
    left, right, ql, qr = views[0]
    perm180 = grid_symmetries(TARGET)[1]
    real = detect_circle_grid
    calls = []

    def flipped(image, target, camera=None):
        det = real(image, target, camera)
        calls.append(1)
        if len(calls) == 2:  # the right image: force the other labelling
            det = _relabel(det, perm180)
        return det

    monkeypatch.setattr(labels_module, "detect_circle_grid", flipped)
    dl, dr = detect_circle_grid_pair(left, right, TARGET, rig=rig if use_rig else None)
    assert dr.info["pair"]["right_turned"] is True
    assert dr.info["pair"]["matched_by"] == ("rig" if use_rig else "directions")
    assert _match(dl, ql)[0] == _match(dr, qr)[0]


def test_pair_with_one_side_missing(pair_views):
    rig, views = pair_views
    left, right, _, _ = views[0]
    dl, dr = sf.detect_circle_grid_pair(left, np.zeros_like(right), TARGET, rig=rig)
    assert dl is not None and dr is None


# -- bad input -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("image", [
    np.zeros((0, 0), np.uint8), np.zeros((480, 0), np.uint8), [],
    np.zeros((480, 640), np.int64), np.zeros((480, 640), bool), np.zeros((480, 640), np.complex64),
    np.zeros((480, 640, 2), np.uint8), np.zeros((2, 48, 64, 3), np.uint8), np.zeros(100, np.uint8),
    np.full((480, 640), np.nan), np.zeros((8, 8), np.uint8), None, "image.png",
])
def test_bad_images_raise_input_error(image):
    with pytest.raises(sf.InputError):
        sf.detect_circle_grid(image, TARGET)


@pytest.mark.parametrize("value", [0, 255, 37])
def test_blank_images_give_none(value):
    assert sf.detect_circle_grid(np.full((480, 640), value, np.uint8), TARGET) is None
    assert sf.detect_circle_grid(np.full((480, 640), value * 257, np.uint16), TARGET) is None


def test_noise_only_and_no_target_give_none():
    rng = np.random.default_rng(0)
    assert sf.detect_circle_grid(rng.integers(0, 256, (480, 640), dtype=np.uint8), TARGET) is None
    assert sf.detect_circle_grid(rng.normal(0.5, 0.2, (480, 640)).clip(0, 1), TARGET) is None
    # dark dots scattered at random (not a grid) on a bright page, and a grid of the wrong size
    page = np.full((480, 640), 220, np.uint8)
    for _ in range(300):
        c = rng.uniform([10, 10], [630, 470])
        cv2.ellipse(page, (int(c[0]), int(c[1])), (int(rng.uniform(3, 8)), int(rng.uniform(3, 8))),
                    float(rng.uniform(0, 180)), 0, 360, 30, -1)
    assert sf.detect_circle_grid(page, TARGET) is None
    grid = np.full((480, 640), 220, np.uint8)
    for r in range(10):
        for c in range(14):  # a 10 x 14 grid is bigger than the 7 x 9 target
            cv2.circle(grid, (60 + 40 * c, 60 + 40 * r), 12, 30, -1)
    assert sf.detect_circle_grid(grid, TARGET) is None


def test_cluttered_image_is_bounded_and_gives_none():
    rng = np.random.default_rng(1)
    img = (rng.random((480, 640)) < 0.5).astype(np.uint8) * 255
    img = cv2.resize(img[::4, ::4], (640, 480), interpolation=cv2.INTER_NEAREST)  # 4 px checker noise
    assert sf.detect_circle_grid(img, TARGET) is None


def test_target_larger_than_the_image_raises_detection_error():
    with pytest.raises(sf.DetectionError, match="cannot fit"):
        sf.detect_circle_grid(np.full((100, 100), 128, np.uint8), sf.CircleGridTarget(100, 120, 0.01, 0.003))


def test_wrong_target_camera_or_rig_raise_input_error(full_views):
    cam, img, _ = full_views[0]
    with pytest.raises(sf.InputError, match="CircleGridTarget"):
        sf.detect_circle_grid(img, sf.CheckerboardTarget(6, 9, 0.025))
    with pytest.raises(sf.InputError, match="CameraModel"):
        sf.detect_circle_grid(img, TARGET, camera="cam.json")
    other = classic_camera("equisolid", 185.0, (1280, 960))
    with pytest.raises(sf.InputError, match="1280 x 960"):
        sf.detect_circle_grid(img, TARGET, camera=other)
    with pytest.raises(sf.InputError, match="StereoRig"):
        sf.detect_circle_grid_pair(img, img, TARGET, rig=cam)


def test_explain_says_why(full_views):
    info: dict = {}
    assert detect_circle_grid_explain(np.zeros((480, 640), np.uint8), TARGET, None, info) is None
    assert "contrast" in info["reason"]


def test_dispatch_through_detection_detect(full_views):
    from stereo_fisheye.detect import detect

    cam, img, q = full_views[2]
    det = detect(img, TARGET, camera=cam)
    assert det is not None and len(det) == 63


# -- CLI ---------------------------------------------------------------------------------------------------------


def test_cli_detect_writes_json_and_a_readable_overlay(tmp_path, full_views, capsys):
    cam, img, q = full_views[0]
    sf.write_image(tmp_path / "a.png", img)
    sf.write_image(tmp_path / "blank.png", np.zeros_like(img))
    sf.save_target(TARGET, tmp_path / "t.yaml")
    sf.save_camera(cam, tmp_path / "cam.json")
    rc = cli_main(["detect", str(tmp_path / "a.png"), "--target", str(tmp_path / "t.yaml"), "--camera",
                   str(tmp_path / "cam.json"), "--json", str(tmp_path / "out.json"), "--draw", str(tmp_path / "ov.png")])
    assert rc == 0
    assert "63/63" in capsys.readouterr().out
    d = json.loads((tmp_path / "out.json").read_text())
    det = sf.Detection.from_dict(d["images"][0]["detection"])
    assert len(det) == 63 and det.info["bias_corrected"]
    assert _match(det, q)[1].max() < 0.15
    ov = sf.read_image(tmp_path / "ov.png")
    assert ov.ndim == 3 and ov.shape[2] == 3 and ov.shape[0] >= 200
    # several images: overlays go to a folder; an image without a grid gives exit status 1
    rc = cli_main(["detect", str(tmp_path / "a.png"), str(tmp_path / "blank.png"), "--target",
                   str(tmp_path / "t.yaml"), "--draw", str(tmp_path / "ovs")])
    assert rc == 1
    assert (tmp_path / "ovs" / "a_detect.png").is_file() and (tmp_path / "ovs" / "blank_detect.png").is_file()


def test_cli_detect_bad_target_and_output_over_input(tmp_path, full_views):
    _, img, _ = full_views[0]
    sf.write_image(tmp_path / "a.png", img)
    (tmp_path / "cb.yaml").write_text("type: hexagons\nrows: 3\n")
    assert cli_main(["detect", str(tmp_path / "a.png"), "--target", str(tmp_path / "cb.yaml")]) == 2
    sf.save_target(TARGET, tmp_path / "t.yaml")
    assert cli_main(["detect", str(tmp_path / "a.png"), "--target", str(tmp_path / "t.yaml"),
                     "--json", str(tmp_path / "a.png")]) == 2
    assert cli_main(["detect", str(tmp_path / "missing.png"), "--target", str(tmp_path / "t.yaml")]) == 2


def test_draw_detection_marks_every_circle(full_views):
    cam, img, q = full_views[0]
    det = sf.detect_circle_grid(img, TARGET, camera=cam)
    ov = draw_detection(img, det, TARGET)
    assert ov.dtype == np.uint8 and ov.ndim == 3
    # red centre crosses are drawn at every circle (in the enlarged board region)
    red = (ov[..., 2] > 200) & (ov[..., 1] < 80) & (ov[..., 0] < 80)
    assert red.sum() > 63 * 4
    none = draw_detection(img, None)
    assert none.shape[:2] == img.shape[:2]


def test_centre_covariance_shapes_from_the_ellipses():
    from stereo_fisheye.detect.detection import centre_covariance

    # a circle of radius r: I / (pi r) (unit edge noise per pixel of edge)
    C = centre_covariance(np.array([[10.0, 20.0, 5.0, 5.0, 0.0], [0.0, 0.0, 20.0, 20.0, 37.0]]))
    np.testing.assert_allclose(C[0], np.eye(2) / (np.pi * 5), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(C[1], np.eye(2) / (np.pi * 20), rtol=1e-9, atol=1e-15)
    # a foreshortened circle is least certain along its major axis, whatever its angle
    for ang in (0.0, 30.0, 90.0, 145.0):
        Ce = centre_covariance(np.array([[0.0, 0.0, 8.0, 3.0, ang]]))[0]
        w, V = np.linalg.eigh(Ce)
        major = np.array([np.cos(np.radians(ang)), np.sin(np.radians(ang))])
        assert abs(V[:, 1] @ major) > 1 - 1e-9 and w[1] > 1.5 * w[0]
    # Detection.centre_covariance: by id, NaN where not detected, None without ellipses
    ell = np.array([[1.0, 1.0, 4.0, 4.0, 0.0], [5.0, 5.0, 6.0, 3.0, 10.0]])
    d = sf.Detection([[1.0, 1.0], [5.0, 5.0]], [3, 7], (64, 64), ellipses=ell)
    got = d.centre_covariance([7, 4, 3])
    np.testing.assert_allclose(got[0], centre_covariance(ell[1:])[0])
    assert np.isnan(got[1]).all()
    np.testing.assert_allclose(got[2], centre_covariance(ell[:1])[0])
    assert sf.Detection([[1.0, 1.0]], [0], (64, 64)).centre_covariance() is None


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_unit_image_windows_sample_as_the_full_float_image(dtype):
    """The detector samples a UnitImage (windows converted on demand): the same values, bit for bit,
    as the full normalised copy, inside the image and up to 20 px outside it (replicated border)."""
    from stereo_fisheye.detect.circles.blobs import normalise_image, unit_image
    from stereo_fisheye.imaging.sample import remap_bicubic, sample

    rng = np.random.default_rng(4)
    for _ in range(40):
        h, w = (int(v) for v in rng.integers(16, 200, 2))
        img = (rng.random((h, w)) * (255 if dtype == np.uint8 else 4000)).astype(dtype)
        _, g, _ = normalise_image(img)
        _, u, _ = unit_image(img)
        for _ in range(3):
            q = rng.uniform(0, [w - 1, h - 1]) + rng.normal(0, rng.uniform(0.5, 40), (200, 2))
            q = np.clip(q, -20, [w + 19, h + 19])
            assert np.array_equal(u.sample(q), sample(g, q, replicate=True))
            px, py = (q[:, i].astype(np.float32).reshape(20, 10) for i in (0, 1))
            assert np.array_equal(u.remap(px, py), remap_bicubic(g, px, py))


def test_image_levels_are_numpys_percentiles():
    """The robust levels come from one sort of the image sample: bit for bit ``np.percentile``
    (linear interpolation) of the sample, for 8-bit, 16-bit and float data of any size."""
    from stereo_fisheye.detect.circles.blobs import _percentiles

    rng = np.random.default_rng(7)
    for k in range(400):
        n = int(rng.integers(1, 50_000))
        x = [rng.integers(0, 256, n), rng.integers(0, 65536, n), rng.normal(0, 1, n)][k % 3].astype(np.float32)
        got = _percentiles(np.sort(x), (0.5, 99.5))
        want = np.percentile(x, [0.5, 99.5])
        assert got.dtype == want.dtype and np.array_equal(got, want)
