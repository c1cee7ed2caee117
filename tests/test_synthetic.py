"""The ground-truth renderer puts features where the models say, and its truth files are consistent."""

from __future__ import annotations

import json

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.cli import main as cli_main
from stereo_fisheye.synthetic.render import (
    TRUTH_FORMAT,
    Decentering,
    RenderOptions,
    classic_camera,
    load_truth,
    make_dataset,
    make_rig,
    random_board_poses,
    render_view,
    true_projections,
)

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.012)


def _centroids(img, q, half):
    """Intensity-weighted centroids of dark blobs around the given pixels."""
    inv = np.clip(255.0 * 0.88 - img.astype(float), 0, None)
    out = []
    for p in q:
        x0, y0 = int(round(p[0])), int(round(p[1]))
        win = inv[y0 - half : y0 + half + 1, x0 - half : x0 + half + 1]
        yy, xx = np.mgrid[y0 - half : y0 + half + 1, x0 - half : x0 + half + 1]
        out.append([(win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()])
    return np.array(out)


@pytest.mark.parametrize("kind,fov", [("equidistant", 180.0), ("perspective", 90.0), ("stereographic", 200.0)])
def test_circle_centres_land_where_project_says(kind, fov):
    cam = classic_camera(kind, fov, (640, 480))
    # fronto-parallel board, centred on the optical axis, close enough for big circles
    R = np.eye(3)
    t = -TARGET.center() + [0, 0, 0.25]
    img = render_view(cam, TARGET, R, t, RenderOptions(noise_sigma=0, blur_sigma=0.5, supersample=4, bit_depth=16))
    img = img / 257.0  # 16 bits: no rounding bias at the symmetric centre
    q, vis = true_projections(cam, TARGET, R, t)
    assert vis.all()
    radius_px = TARGET.radius / 0.25 * cam.focal_pixels()[0]
    c = _centroids(img, q, int(radius_px * 1.4) + 2)
    err = np.linalg.norm(c - q, axis=1)
    centre = 3 * 9 + 4  # the circle on the optical axis: no bias by symmetry
    assert err[centre] < 0.01
    # elsewhere the blob centroid is biased (not the image of the centre) but by a fraction of a pixel
    assert err.max() < 0.4


@pytest.mark.parametrize("supersample", [2, 3])
def test_pixels_integrate_light_over_their_area(supersample):
    # a perspective camera and a fronto-parallel board: every circle images as an exact circle about
    # the projection of its centre, so the darkness centroid of an area-integrating pixel grid is that
    # projection (board offset by odd fractions of a pixel: every sub-pixel phase occurs)
    cam = classic_camera("perspective", 90.0, (640, 480))
    R, t = np.eye(3), -TARGET.center() + [0.0123, -0.0071, 0.45]
    q, vis = true_projections(cam, TARGET, R, t)
    assert vis.all()
    half = int(1.4 * TARGET.radius / 0.45 * cam.focal_pixels()[0]) + 2

    def centroid_rms(**kw):
        opt = RenderOptions(noise_sigma=0, blur_sigma=0, supersample=supersample, bit_depth=16, **kw)
        img = render_view(cam, TARGET, R, t, opt).astype(float) / 257.0
        return float(np.sqrt(np.mean(np.sum((_centroids(img, q, half) - q) ** 2, axis=1))))

    ours = centroid_rms()
    assert ours < 0.004  # 6 px radius circles; ~0.002 px measured
    # a regular grid alone quantises each edge's coverage coherently along the edge
    assert centroid_rms(edge_supersample=0) > 3 * ours


def test_stereo_truth_is_consistent_with_the_rig(tmp_path):
    rig = make_rig("equisolid", 185, (640, 480), 0.12, seed=5)
    ds = make_dataset(rig, TARGET, 3, out_dir=tmp_path, seed=9, render=False)
    truth = json.loads((tmp_path / "truth.json").read_text())
    assert truth["format"] == TRUTH_FORMAT
    back = sf.StereoRig.from_dict(truth["rig"])
    for i, view in enumerate(truth["views"]):
        R = np.array(view["board_in_cam"]["R"])
        t = np.array(view["board_in_cam"]["t"])
        p_left = np.array(view["centers_3d"])
        assert np.allclose(p_left, TARGET.points() @ R.T + t)
        ql = np.array(view["left"]["points"], dtype=float)
        qr = np.array(view["right"]["points"], dtype=float)
        assert np.allclose(ql, back.left.project(p_left), atol=1e-9)
        assert np.allclose(qr, back.right.project(back.to_right(p_left)), atol=1e-9)
        assert all(view["left"]["visible"]) and all(view["right"]["visible"])  # full boards by default
        assert np.allclose(ds.true_points(i, "right")[0], qr)


def test_decentering_is_in_the_truth_and_invertible():
    cam = classic_camera("equisolid", 185, (640, 480))
    dec = Decentering(2e-5, -1e-5)
    q = np.random.default_rng(0).uniform([50, 50], [590, 430], (200, 2))
    assert np.allclose(dec.remove(cam, dec.apply(cam, q)), q, atol=1e-9)
    shift = np.linalg.norm(dec.apply(cam, q) - q, axis=1)
    assert 0 < shift.max() < 0.5  # small, but not nothing
    R, t = random_board_poses(TARGET, 1, cam, seed=1)[0]
    q0, _ = true_projections(cam, TARGET, R, t)
    q1, _ = true_projections(cam, TARGET, R, t, dec)
    assert np.allclose(q1, dec.apply(cam, q0))


def test_partial_boards_and_poses_in_view():
    cam = classic_camera("equidistant", 200, (640, 480))
    poses = random_board_poses(TARGET, 5, cam, full=True, seed=3)
    for R, t in poses:
        _, vis = true_projections(cam, TARGET, R, t)
        assert vis.all()
    partial = random_board_poses(TARGET, 5, cam, full=False, seed=4, max_theta=95)
    fractions = [true_projections(cam, TARGET, R, t)[1].mean() for R, t in partial]
    assert min(fractions) >= 0.6


def test_rendering_is_reproducible_and_16_bit():
    cam = classic_camera("equisolid", 185, (160, 120))
    R, t = random_board_poses(TARGET, 1, cam, seed=2, distance=(0.3, 0.4))[0]
    a = render_view(cam, TARGET, R, t, seed=11)
    b = render_view(cam, TARGET, R, t, seed=11)
    assert a.dtype == np.uint8 and np.array_equal(a, b)
    c = render_view(cam, TARGET, R, t, RenderOptions(bit_depth=16, vignetting=0.3, light_gradient=0.3), seed=11)
    assert c.dtype == np.uint16 and c.max() > 255
    # outside the image circle the image is black
    assert a[0, 0] < 10 and a[-1, -1] < 10


def test_checkerboard_renders_with_corners_at_truth():
    board = sf.CheckerboardTarget(5, 7, 0.03)
    cam = classic_camera("perspective", 70, (320, 240))
    R = np.eye(3)
    t = -board.center() + [0, 0, 0.4]
    img = render_view(cam, board, R, t, RenderOptions(noise_sigma=0, blur_sigma=0.0, supersample=4))
    q, vis = true_projections(cam, board, R, t)
    assert vis.all()
    centre = q[2 * 7 + 3]  # the inner corner on the optical axis: four squares meet there
    u, v = int(round(centre[0])), int(round(centre[1]))
    quad = [img[v - 3, u - 3], img[v - 3, u + 3], img[v + 3, u - 3], img[v + 3, u + 3]]
    assert (quad[0] > 128) == (quad[3] > 128) and (quad[1] > 128) == (quad[2] > 128)
    assert (quad[0] > 128) != (quad[1] > 128)


def test_unreachable_poses_are_a_clear_error():
    cam = classic_camera("perspective", 40, (320, 240))
    with pytest.raises(sf.InputError, match="board poses in view"):
        random_board_poses(TARGET, 2, cam, distance=(0.05, 0.06), max_tries=200)
    with pytest.raises(sf.InputError, match="cannot have"):
        classic_camera("perspective", 190, (320, 240))


def test_synth_cli_writes_a_data_set_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["synth", "--out", str(out), "--size", "240x180", "--pairs", "2", "--seed", "3", "--distance", "0.3,0.5"]
    assert cli_main(args) == 0
    assert sorted(p.name for p in (out / "left").iterdir()) == ["0000.png", "0001.png"]
    rig = sf.load_rig(out / "rig.json")
    truth = load_truth(out / "truth.json")
    assert np.allclose(sf.StereoRig.from_dict(truth["rig"]).t, rig.t)
    assert sf.load_target(out / "target.yaml") == TARGET
    assert cli_main(args) == 2
    assert "0000.png already exists; pass --overwrite" in capsys.readouterr().err
    assert cli_main(["synth", "--out", str(tmp_path / "m"), "--size", "240x180", "--pairs", "1", "--mono"]) == 0
    assert sf.load_camera(tmp_path / "m" / "camera.json").model == "equisolid"
    assert cli_main(["synth", "--out", str(tmp_path / "x"), "--size", "big"]) == 2


def test_embedded_sample_data_matches_its_generator():
    from pathlib import Path

    root = Path(__file__).parents[1] / "data" / "sample"
    truth = load_truth(root / "truth.json")
    rig = sf.StereoRig.from_dict(truth["rig"])
    assert rig.left.image_size == (800, 600)
    names = sorted(p.name for p in (root / "left").iterdir())
    assert names == sorted(p.name for p in (root / "right").iterdir()) == [v["name"] for v in truth["views"]]
    img = sf.read_image(root / "left" / names[0])
    assert img.shape == (600, 800)


def test_occluder_covers_part_of_the_board():
    cam = classic_camera("equisolid", 185, (320, 240))
    R, t = random_board_poses(TARGET, 1, cam, seed=2, distance=(0.3, 0.4))[0]
    clean = render_view(cam, TARGET, R, t, RenderOptions(noise_sigma=0), seed=4)
    occluded = render_view(cam, TARGET, R, t, RenderOptions(noise_sigma=0, occlusion=1.0), seed=4)
    changed = np.abs(occluded.astype(int) - clean.astype(int)) > 20
    assert 20 < changed.sum() < 0.2 * changed.size
