"""Rectification and image correction against scenes with known answers (stereo_fisheye.rectify)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.geometry.so3 import rodrigues
from stereo_fisheye.models.latlon import LATLON_MODEL
from stereo_fisheye.rectify.maps import DEFAULT_TOL, build_map, splat
from stereo_fisheye.synthetic.render import classic_camera, make_rig, random_board_poses, true_projections

SIZE = (480, 360)
TARGET = sf.CircleGridTarget(6, 8, 0.04, 0.012)


# -- scenes --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rig():
    return make_rig("equisolid", 185, SIZE, seed=3)


@pytest.fixture(scope="module")
def rect_p(rig):
    return sf.rectify_rig(rig, "perspective")


@pytest.fixture(scope="module")
def rect_ll(rig):
    return sf.rectify_rig(rig, "latlon")


def _texture(rays_left):
    """A smooth directional texture: a scene at infinity, so both rectified views must agree."""
    x, y, z = rays_left[..., 0], rays_left[..., 1], rays_left[..., 2]
    return 128 + 90 * np.sin(5 * x + 1) * np.cos(4 * y + 2 * z)


def _render_texture(cam, R_cam_left):
    """Image of the texture through ``cam`` (``X_cam = R_cam_left @ X_left``), smooth past the image circle."""
    ext = sf.CameraModel(cam.model, cam.params, cam.image_size)  # no fov cap: the texture goes on past the rim
    w, h = cam.image_size
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    rays = ext.unproject(np.stack([uu.ravel(), vv.ravel()], -1), nan_ok=True)
    return np.nan_to_num(_texture(rays @ R_cam_left)).reshape(h, w).astype(np.float32)


def _pixel_rays(cam):
    w, h = cam.image_size
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    return cam.unproject(np.stack([uu.ravel(), vv.ravel()], -1), nan_ok=True).reshape(h, w, 3)


def _facing_pose(direction, distance, roll=0.3):
    """Board pose (board in left frame) with its centre along ``direction``, facing the camera."""
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    a = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    bx = np.cross(a, d)
    bx /= np.linalg.norm(bx)
    by = np.cross(d, bx)
    R = np.stack([bx, by, d], axis=1) @ rodrigues(np.array([0.0, 0.0, roll]))
    t = d * distance - R @ TARGET.center()
    return R, t


def _pairs(rig, poses):
    """True centres (left, right) and 3-D points (left frame) for board poses."""
    ql, qr, P = [], [], []
    for R, t in poses:
        ql.append(true_projections(rig.left, TARGET, R, t)[0])
        qr.append(true_projections(rig.right, TARGET, rig.R @ R, rig.R @ t + rig.t)[0])
        P.append(TARGET.points() @ R.T + t)
    return np.concatenate(ql), np.concatenate(qr), np.concatenate(P)


def _theta_deg(P):
    return np.degrees(np.arctan2(np.hypot(P[:, 0], P[:, 1]), P[:, 2]))


# -- the lat-lon lens model ----------------------------------------------------------------------------


def test_latlon_model_round_trip_including_behind_the_camera():
    p = LATLON_MODEL.example_params()
    rng = np.random.default_rng(0)
    v = rng.normal(size=(3000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v[np.hypot(v[:, 1], v[:, 2]) > 1e-3]  # away from the poles, where lon is undefined
    q, ok = LATLON_MODEL.project(v * rng.uniform(0.1, 10, (len(v), 1)), p)
    assert ok.all()
    v2, ok2 = LATLON_MODEL.unproject(q, p)
    assert ok2.all()
    assert np.max(np.abs(v2 - v)) < 1e-12
    assert np.sum(v[:, 2] < 0) > 1000  # rays behind the camera are part of it


def test_latlon_rows_are_planes_through_the_x_axis():
    cam = sf.CameraModel("latlon", [100.0, 120.0, 200.0, 150.0], (400, 300))
    plane_normal = np.array([0.0, np.cos(0.4), -np.sin(0.4)])  # plane through x at lon = 0.4
    s = np.linspace(-1.5, 1.5, 50)
    rays = np.stack([np.sin(s), np.cos(s) * np.sin(0.4), np.cos(s) * np.cos(0.4)], -1)
    assert np.allclose(rays @ plane_normal, 0, atol=1e-15)
    q = cam.project(rays)
    assert np.allclose(q[:, 1], 150 + 120 * 0.4, atol=1e-9)


def test_latlon_jacobians_match_finite_differences():
    p = LATLON_MODEL.example_params()
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(200, 3))
    q, Jp, Jk, ok = LATLON_MODEL.project_jacobians(pts, p)
    assert ok.all()
    h = 1e-6
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        num = (LATLON_MODEL.project(pts + d, p)[0] - LATLON_MODEL.project(pts - d, p)[0]) / (2 * h)
        assert np.allclose(Jp[:, :, j], num, rtol=1e-6, atol=1e-5)
    for j in range(4):
        dp = np.zeros(4)
        dp[j] = 1e-6 * max(1.0, abs(p[j]))
        num = (LATLON_MODEL.project(pts, p + dp)[0] - LATLON_MODEL.project(pts, p - dp)[0]) / (2 * dp[j])
        assert np.allclose(Jk[:, :, j], num, rtol=1e-6, atol=1e-6)


def test_latlon_invalid_pixels_and_points_are_nan():
    cam = sf.CameraModel("latlon", [100.0, 100.0, 200.0, 150.0], (400, 300))
    v = cam.unproject([[200 + 100 * 1.6, 150.0], [200.0, 150 + 100 * 3.2]], nan_ok=True)
    assert np.isnan(v).all()
    assert np.isnan(cam.project([[0.0, 0.0, 0.0]], nan_ok=True)).all()
    with pytest.raises(sf.ModelError):
        sf.CameraModel("latlon", [0.0, 100.0, 200.0, 150.0], (400, 300))


def test_latlon_camera_saves_and_loads(tmp_path, rect_ll):
    sf.save_camera(rect_ll.output_camera, tmp_path / "ll.json")
    back = sf.load_camera(tmp_path / "ll.json")
    assert back == rect_ll.output_camera


# -- rectification geometry ------------------------------------------------------------------------------


def test_rectifying_rotations_align_the_baseline(rig, rect_p):
    Rl, Rr = rect_p.R_rect["left"], rect_p.R_rect["right"]
    for R in (Rl, Rr):
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    c = Rl @ rig.right_center_in_left  # right centre in the rectified frame
    assert np.allclose(c, [rig.baseline, 0, 0], atol=1e-12)
    # X_rect_right = X_rect_left - (B, 0, 0) for any point
    P = np.random.default_rng(0).normal(size=(10, 3))
    assert np.allclose(rig.to_right(P) @ Rr.T, P @ Rl.T - [rect_p.baseline, 0, 0], atol=1e-12)


def test_perspective_vertical_disparity_of_true_centres(rig, rect_p):
    poses = random_board_poses(TARGET, 12, rig, distance=(0.4, 1.0), max_theta=40, seed=5)
    ql, qr, P = _pairs(rig, poses)
    pl, pr = rect_p.rectify_points("left", ql), rect_p.rectify_points("right", qr)
    w, h = rect_p.output_camera.image_size
    inside = np.all(np.isfinite(pl) & np.isfinite(pr), 1) & (pl[:, 0] >= 0) & (pl[:, 0] <= w - 1) \
        & (pl[:, 1] >= 0) & (pl[:, 1] <= h - 1)
    assert inside.sum() > 200
    dv = pl[inside, 1] - pr[inside, 1]
    rms = np.sqrt(np.mean(dv**2))
    assert rms <= 0.01 and rms < 1e-9  # target 0.01 px; the geometry is exact
    assert np.all(pl[inside, 0] - pr[inside, 0] > 0)  # points in front: positive disparity
    # the unrectified vertical disparity is far from zero, so the test can fail
    assert np.sqrt(np.mean((ql[:, 1] - qr[:, 1]) ** 2)) > 1.0


def test_latlon_vertical_disparity_whole_field_beyond_90_degrees(rig, rect_ll):
    poses = random_board_poses(TARGET, 10, rig, distance=(0.4, 1.0), seed=6)
    # boards beyond 90 degrees off the axis, up, down and towards the baseline directions
    for th, ph in ((91.0, 90.0), (91.5, -90.0), (90.5, 60.0), (91.0, 180.0 + 45.0), (89.0, 10.0), (90.5, 170.0)):
        t, p = np.radians(th), np.radians(ph)
        poses.append(_facing_pose([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], 0.8))
    ql, qr, P = _pairs(rig, poses)
    both = np.all(np.isfinite(ql) & np.isfinite(qr), 1)
    pl, pr = rect_ll.rectify_points("left", ql[both]), rect_ll.rectify_points("right", qr[both])
    assert np.all(np.isfinite(pl)) and np.all(np.isfinite(pr))
    th = _theta_deg(P[both])
    assert np.sum(th > 90) >= 40 and th.max() > 91.5
    dv = pl[:, 1] - pr[:, 1]
    assert np.sqrt(np.mean(dv**2)) <= 0.01
    assert np.sqrt(np.mean(dv[th > 90] ** 2)) < 1e-9
    # every point within 60 degrees of latitude (of the plane perpendicular to the baseline) is inside
    # the lat-lon image, beyond 90 degrees too (module docstring)
    w, h = rect_ll.output_camera.image_size
    Pr = P[both] @ rect_ll.R_rect["left"].T
    lat = np.degrees(np.arcsin(Pr[:, 0] / np.linalg.norm(Pr, axis=1)))
    inside = (pl[:, 0] >= 0) & (pl[:, 0] <= w - 1) & (pl[:, 1] >= 0) & (pl[:, 1] <= h - 1)
    band = (np.abs(lat) <= 60) & (th > 90)
    assert band.sum() >= 20 and inside[band].all()


@pytest.mark.parametrize("kind", ["perspective", "latlon"])
def test_points_from_disparity_recover_the_3d_points(rig, rect_p, rect_ll, kind):
    rect = rect_p if kind == "perspective" else rect_ll
    rng = np.random.default_rng(7)
    if kind == "perspective":
        th = np.radians(rng.uniform(0, 60, 400))
    else:  # the whole field, beyond 90 degrees too
        th = np.radians(np.r_[rng.uniform(0, 92, 300), rng.uniform(90, 92.4, 100)])
    ph = rng.uniform(-np.pi, np.pi, 400)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    d = d[np.abs(d[:, 0]) < 0.95]  # not along the baseline, where depth is undefined
    P = d * rng.uniform(0.3, 20, (len(d), 1))
    ql, qr, disp = rect.disparity_of_points(P)
    assert np.allclose(ql[:, 1], qr[:, 1], atol=1e-9)
    X = rect.points_from_disparity(ql, disp)
    assert np.max(np.linalg.norm(X - P, axis=1) / np.linalg.norm(P, axis=1)) < 1e-9
    Xr = rect.points_from_disparity(ql, disp, frame="rectified")
    assert np.allclose(Xr, P @ rect.R_rect["left"].T, atol=1e-9 * 20)
    if kind == "latlon":
        assert np.sum(_theta_deg(P) > 90) > 10
    # negative disparity: the rays diverge, no point
    assert np.isnan(rect.points_from_disparity(ql[:3], -np.abs(disp[:3]) - 1)).all()


def test_perspective_q_matrix_matches_points_from_disparity(rect_p):
    rng = np.random.default_rng(8)
    w, h = rect_p.output_camera.image_size
    q = np.stack([rng.uniform(0, w - 1, 50), rng.uniform(0, h - 1, 50)], -1)
    d = rng.uniform(1, 60, 50)
    X = rect_p.points_from_disparity(q, d, frame="rectified")
    H = np.c_[q, d, np.ones(50)] @ rect_p.Q.T
    assert np.allclose(H[:, :3] / H[:, 3:], X, rtol=1e-10)


@pytest.mark.parametrize("kind", ["perspective", "latlon"])
def test_unrectify_inverts_rectify(rig, rect_p, rect_ll, kind):
    rect = rect_p if kind == "perspective" else rect_ll
    w, h = rect.output_camera.image_size
    rng = np.random.default_rng(9)
    q = np.stack([rng.uniform(0, w - 1, 500), rng.uniform(0, h - 1, 500)], -1)
    for side in ("left", "right"):
        f = rect.unrectify_points(side, q)
        ok = np.all(np.isfinite(f), 1)
        assert ok.mean() > 0.9
        assert np.max(np.abs(rect.rectify_points(side, f[ok]) - q[ok])) < 1e-8


# -- maps ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["perspective", "latlon"])
def test_fast_maps_match_exact_maps(rig, rect_p, rect_ll, kind):
    rect = rect_p if kind == "perspective" else rect_ll
    for side in ("left", "right"):
        mx, my = rect.maps[side]
        ex, ey, ok, _ = build_map(rect.output_camera, rect.source_camera(side), rect.R_rect[side].T,
                                               exact=True)
        assert np.array_equal(ok, rect.valid[side])
        err = np.maximum(np.abs(mx - ex), np.abs(my - ey))[ok]
        assert err.max() <= DEFAULT_TOL + 2e-4  # tolerance + float32 rounding
        assert rect.info["maps"][side]["max_check_error"] < DEFAULT_TOL


def test_maps_agree_with_unrectify_points(rect_ll):
    w, h = rect_ll.output_camera.image_size
    vv, uu = np.mgrid[0:h:7, 0:w:5]
    q = np.stack([uu.ravel(), vv.ravel()], -1).astype(float)
    for side in ("left", "right"):
        f = rect_ll.unrectify_points(side, q)
        mx, my = rect_ll.maps[side]
        m = np.stack([mx[vv, uu].ravel(), my[vv, uu].ravel()], -1)
        ok = rect_ll.valid[side][vv, uu].ravel()
        assert np.max(np.abs(m[ok] - f[ok])) < 1.2e-3
        # invalid map pixels are exactly those outside the image or the lens's field
        assert np.all(~np.all(np.isfinite(f[~ok]), 1) | (f[~ok, 0] < -0.5) | (f[~ok, 1] < -0.5)
                      | (f[~ok, 0] > SIZE[0] - 0.5) | (f[~ok, 1] > SIZE[1] - 0.5))


def test_map_equals_opencv_fisheye_map():
    K = np.array([[140.0, 0, 241.3], [0, 141.0, 178.9], [0, 0, 1]])
    D = np.array([0.02, -0.004, 0.0006, -0.00003])
    cam = sf.CameraModel.from_opencv_fisheye(K, D, SIZE)
    out = sf.CameraModel("perspective", [1.0, 150.0, 150.0, 239.5, 179.5], SIZE)
    R = rodrigues(np.radians([1.0, -2.0, 0.5]))  # rectified -> camera
    mx, my, ok, _ = build_map(out, cam, R)
    P = np.array([[150.0, 0, 239.5], [0, 150.0, 179.5], [0, 0, 1]])
    cx, cy = cv2.fisheye.initUndistortRectifyMap(K, D, R.T, P, SIZE, cv2.CV_32FC1)  # OpenCV's R: camera -> rectified
    assert ok.all()
    assert np.max(np.abs(mx - cx)) < 1.5e-3 and np.max(np.abs(my - cy)) < 1.5e-3


def test_maps_have_no_empty_pixel_in_perspective(rect_p):
    for side in ("left", "right"):
        assert rect_p.valid[side].all()
        assert np.all(np.isfinite(rect_p.maps[side][0]))


def test_latlon_covers_both_fields(rig, rect_ll):
    info = rect_ll.info
    assert info["lat_range_deg"] == [-90.0, 90.0]  # a 185 degree lens sees the baseline direction
    lo, hi = info["lon_range_deg"]
    assert lo < -92.5 and hi > 92.5  # beyond 90 degrees up and down
    assert rect_ll.valid["left"].mean() > 0.9


# -- images ---------------------------------------------------------------------------------------------------


def _interior(mask, r=3):
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)


@pytest.mark.parametrize("kind", ["perspective", "latlon"])
def test_rectified_pair_of_a_scene_at_infinity(rig, rect_p, rect_ll, kind):
    rect = rect_p if kind == "perspective" else rect_ll
    left = _render_texture(rig.left, np.eye(3))
    right = _render_texture(rig.right, rig.R)
    a, b = rect.remap(left, right)
    truth = _texture(_pixel_rays(rect.output_camera) @ rect.R_rect["left"])
    m = _interior(rect.valid["left"] & rect.valid["right"])
    assert m.mean() > 0.85
    assert np.abs(a - truth)[m].mean() < 0.1 and np.abs(a - truth)[m].max() < 2.0
    assert np.abs(a - b)[m].mean() < 0.1 and np.abs(a - b)[m].max() < 3.0
    if kind == "latlon":
        assert np.isnan(a[~rect.valid["left"]]).all()  # float images: NaN outside the field
        a8, _ = rect.remap(left.astype(np.uint8), right.astype(np.uint8))
        assert a8.dtype == np.uint8 and np.all(a8[~rect.valid["left"]] == 0)


def test_remap_keeps_channels_and_batches(rig, rect_p):
    left = _render_texture(rig.left, np.eye(3)).astype(np.uint8)
    right = _render_texture(rig.right, rig.R).astype(np.uint8)
    a, _ = rect_p.remap(left, right)
    col, _ = rect_p.remap(np.dstack([left] * 3), np.dstack([right] * 3))
    assert col.shape == a.shape + (3,) and np.array_equal(col[..., 1], a)
    batch, _ = rect_p.remap(np.stack([left, left]), np.stack([right, right]))
    assert batch.shape == (2,) + a.shape and np.array_equal(batch[1], a)


def test_torch_backend_on_the_cpu_uses_opencvs_kernel_with_the_same_results(rig, rect_ll):
    torch = pytest.importorskip("torch")
    pytest.importorskip("kornia")
    left = _render_texture(rig.left, np.eye(3))
    right = _render_texture(rig.right, rig.R)
    a, b = rect_ll.remap(left, right)
    ta, tb = rect_ll.remap(np.stack([left, left]), right, backend="torch")
    assert np.array_equal(ta[1], a, equal_nan=True) and np.array_equal(tb, b, equal_nan=True)
    l8 = left.astype(np.uint8)
    a8, _ = rect_ll.remap(l8, l8)
    for t in (torch.from_numpy(l8), torch.from_numpy(np.stack([l8, l8])), torch.from_numpy(np.stack([l8, l8]))[:, None]):
        out, _ = rect_ll.remap(t, torch.from_numpy(right), backend="torch")
        assert isinstance(out, torch.Tensor) and out.dtype == torch.uint8 and out.shape[-2:] == a8.shape
        assert np.array_equal(out.reshape(-1, *a8.shape)[-1].numpy(), a8)
    with pytest.raises(sf.InputError, match="kernel"):
        rect_ll.remap(left, right, backend="torch", kernel="fast")


@pytest.mark.parametrize("kernel", ["grid_sample", "auto"])
def test_torch_backend_equals_opencv_within_interpolation_tolerance(rig, rect_ll, kernel):
    """``grid_sample`` is the kernel a GPU runs: tested here on the CPU against OpenCV's."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("kornia")
    left = _render_texture(rig.left, np.eye(3))
    right = _render_texture(rig.right, rig.R)
    for interp, tol in (("bicubic", 0.06), ("bilinear", 0.06)):
        a, b = rect_ll.remap(left, right, interpolation=interp)
        ta, tb = rect_ll.remap(np.stack([left, left * 0.5, left]), np.stack([right, right, right]),
                               interpolation=interp, backend="torch", kernel=kernel)
        assert ta.shape == (3,) + a.shape and ta.dtype == np.float32
        ok = rect_ll.valid["left"]
        assert np.array_equal(np.isnan(ta[0]), np.isnan(a))
        # OpenCV rounds coordinates to 1/32 px: the texture's gradient (< 1 grey / px) times 1/32
        assert np.max(np.abs(ta[0] - a)[ok]) < tol and np.max(np.abs(ta[2] - a)[ok]) < tol
        assert np.max(np.abs(tb[1] - b)[rect_ll.valid["right"]]) < tol
        # the batch really holds different images
        assert np.max(np.abs(ta[1] - 0.5 * a)[ok]) < tol
    # uint8 in, uint8 out; torch tensors in, tensors out (N, C, H, W)
    l8, r8 = left.astype(np.uint8), right.astype(np.uint8)
    a8, _ = rect_ll.remap(l8, r8)
    t8, _ = rect_ll.remap(l8, r8, backend="torch", kernel=kernel)
    assert t8.dtype == np.uint8 and np.max(np.abs(t8.astype(int) - a8)) <= 1
    tt, _ = rect_ll.remap(torch.from_numpy(np.stack([left, left]))[:, None], torch.from_numpy(right)[None, None],
                          backend="torch", device="cpu", kernel=kernel)
    a, _ = rect_ll.remap(left, right)  # bicubic
    assert isinstance(tt, torch.Tensor) and tuple(tt.shape) == (2, 1) + a.shape
    assert np.max(np.abs(tt[1, 0].numpy() - a)[rect_ll.valid["left"]]) < 0.06


def test_correct_image_indirect_and_direct_against_the_truth():
    cam = classic_camera("equidistant", 190, SIZE)
    img = _render_texture(cam, np.eye(3))
    for kind, fov in (("perspective", 120.0), ("latlon", None)):
        ind, ocam = sf.correct_image(img, cam, kind=kind, fov=fov)
        dirc, ocam2 = sf.correct_image(img, cam, kind=kind, fov=fov, method="direct")
        assert ocam == ocam2 and ind.shape == dirc.shape == ocam.image_size[::-1]
        truth = _texture(_pixel_rays(ocam))
        m = _interior(np.isfinite(ind))
        assert m.mean() > (0.97 if kind == "perspective" else 0.7)
        assert np.abs(ind - truth)[m].mean() < 0.1
        assert np.abs(dirc - truth)[m].mean() < 1.0  # splatting smooths: a low-pass of the source
        assert np.all(np.isfinite(dirc[m]))
    # the direct method leaves holes where the view magnifies the source; they are filled
    cmap = sf.rectify.correction_map(cam, "perspective", 150.0)
    out, holes, frac = splat(img, cam, cmap.output_camera, domain=cmap.valid)
    assert frac > 0.01 and np.all(np.isfinite(out[cmap.valid]))
    truth = _texture(_pixel_rays(cmap.output_camera))
    assert np.abs(out - truth)[holes & _interior(cmap.valid)].mean() < 3.0


def test_correct_image_keeps_the_centre_resolution_and_lines_straight():
    cam = classic_camera("equisolid", 185, SIZE)
    img = np.zeros(SIZE[::-1], np.uint8)
    out, pcam = sf.correct_image(img, cam, fov=90)
    fx = cam.focal_pixels()[0]
    assert pcam.model == "perspective" and pcam.params[1] == pytest.approx(fx, rel=0.01)
    assert out.shape == pcam.image_size[::-1]
    # a straight 3-D line is straight in the perspective view
    P = np.stack([np.linspace(-0.5, 0.5, 20), np.full(20, 0.2), np.full(20, 1.0)], -1)
    q = pcam.project(cam.unproject(cam.project(P)))
    c = q - q.mean(0)
    assert np.linalg.svd(c, compute_uv=False)[-1] < 1e-9


def test_default_perspective_fov_is_reduced_to_what_the_lenses_cover():
    rig = make_rig("equisolid", 110, SIZE, seed=1)
    rect = sf.rectify_rig(rig, "perspective")
    assert rect.info["fov_deg"] < 100 and "reduced" in rect.info["fov_rule"]
    assert rect.valid["left"].all() and rect.valid["right"].all()
    with pytest.raises(sf.InputError, match="largest that is covered"):
        sf.rectify_rig(rig, "perspective", fov=rect.info["fov_deg"] + 3)
    sf.rectify_rig(rig, "perspective", fov=rect.info["fov_deg"])  # the reported largest fov works


# -- collinearity ------------------------------------------------------------------------------------------


def _detection(cam, poses, noise_corrected=0.0, seed=0):
    """Detections of the true centres; with noise added in the corrected (central-projection) image."""
    rng = np.random.default_rng(seed)
    fx, fy = cam.focal_pixels()
    pcam = sf.CameraModel("perspective", [1.0, fx, fy, *cam.principal_point], cam.image_size)
    out = []
    for R, t in poses:
        P = TARGET.points() @ R.T + t
        qc = pcam.project(P, nan_ok=True) + rng.normal(0, noise_corrected, (len(P), 2))
        q = cam.project(pcam.unproject(qc, nan_ok=True), nan_ok=True)
        ok = np.all(np.isfinite(q), 1)
        out.append((sf.Detection(q[ok], TARGET.ids[ok], cam.image_size), qc[ok], TARGET.ids[ok]))
    return out


def test_collinearity_of_true_centres_is_exact():
    cam = classic_camera("equisolid", 185, (640, 480))
    poses = random_board_poses(TARGET, 4, cam, max_theta=50, seed=2)
    for det, _, _ in _detection(cam, poses):
        c = sf.collinearity(cam, det, TARGET)
        assert c.rows <= 0.01 and c.rows < 1e-8 and c.cols < 1e-8 and c.overall < 1e-8
        assert c.row_std.shape == (TARGET.rows,) and c.col_std.shape == (TARGET.cols,)
        assert c.n_points == TARGET.n_points and c.n_excluded == 0


def test_collinearity_reports_the_line_fit_std():
    cam = classic_camera("equisolid", 185, (640, 480))
    poses = random_board_poses(TARGET, 3, cam, max_theta=40, seed=3)
    for det, qc, ids in _detection(cam, poses, noise_corrected=0.2, seed=4):
        c = sf.collinearity(cam, det, TARGET)
        # independent line fit of the noisy corrected points, row by row
        for r in range(TARGET.rows):
            p = qc[ids // TARGET.cols == r]
            ev = np.linalg.eigvalsh(np.cov((p - p.mean(0)).T, bias=True) * len(p))[0]
            assert c.row_std[r] == pytest.approx(np.sqrt(ev / (len(p) - 2)), rel=1e-6)
        assert 0.1 < c.rows < 0.35  # about the noise (0.2 px)


def test_collinearity_detects_a_wrong_lens_model():
    true = classic_camera("equisolid", 185, (640, 480))
    poses = random_board_poses(TARGET, 3, true, max_theta=60, seed=4)
    wrong = sf.CameraModel("stereographic", true.params, true.image_size, fov=185)
    for det, _, _ in _detection(true, poses):
        assert sf.collinearity(wrong, det, TARGET).rows > 0.03  # a few times the 0.01 px of the target


def test_collinearity_excludes_points_without_a_central_projection():
    cam = classic_camera("equisolid", 185, (640, 480))
    R, t = _facing_pose([np.sin(np.radians(89.0)), 0.0, np.cos(np.radians(89.0))], 0.5, roll=0.0)
    P = TARGET.points() @ R.T + t
    q = cam.project(P, nan_ok=True)
    seen = np.all(np.isfinite(q), 1)
    n_beyond = int(np.sum(_theta_deg(P[seen]) >= 90))
    assert n_beyond > 0
    det = sf.Detection(q[seen], TARGET.ids[seen], cam.image_size)
    c = sf.collinearity(cam, det, TARGET)
    assert c.n_excluded == n_beyond and c.n_points == seen.sum() - n_beyond
    assert c.rows < 1e-8  # the usable rest is still exact


# -- bad input -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fov", [180.0, 200.0, 0.0, -5.0, float("nan"), "wide"])
def test_unrepresentable_perspective_fov_raises(rig, fov):
    with pytest.raises(sf.InputError):
        sf.rectify_rig(rig, "perspective", fov=fov)
    with pytest.raises(sf.InputError):
        sf.correct_image(np.zeros(SIZE[::-1], np.uint8), rig.left, fov=fov)


def test_bad_kind_size_method_interpolation_raise(rig):
    img = np.zeros(SIZE[::-1], np.uint8)
    with pytest.raises(sf.InputError, match="kind"):
        sf.rectify_rig(rig, "fisheye")
    with pytest.raises(sf.InputError, match="size"):
        sf.rectify_rig(rig, "latlon", size=(0, 10))
    with pytest.raises(sf.InputError, match="size"):
        sf.correct_image(img, rig.left, size=(100.5, 20))
    with pytest.raises(sf.InputError, match="method"):
        sf.correct_image(img, rig.left, method="magic")
    with pytest.raises(sf.InputError, match="interpolation"):
        sf.correct_image(img, rig.left, interpolation="cubic")
    with pytest.raises(sf.InputError, match="StereoRig"):
        sf.rectify_rig(rig.left)
    with pytest.raises(sf.InputError, match="CameraModel"):
        sf.correct_image(img, rig)


def test_images_that_disagree_with_the_rig_raise(rig, rect_p):
    good = np.zeros(SIZE[::-1], np.uint8)
    bad = np.zeros((SIZE[1], SIZE[0] + 2), np.uint8)
    with pytest.raises(sf.InputError, match="image_size"):
        rect_p.remap(good, bad)
    with pytest.raises(sf.InputError, match="image_size"):
        rect_p.remap(bad, good, backend="torch")
    with pytest.raises(sf.InputError, match="image_size"):
        sf.correct_image(bad, rig.left)
    with pytest.raises(sf.InputError, match="dtype"):
        rect_p.remap(good.astype(np.int64), good)
    with pytest.raises(sf.InputError, match="dtype"):
        rect_p.remap(good.astype(bool), good)
    with pytest.raises(sf.InputError, match="backend"):
        rect_p.remap(good, good, backend="cuda")
    with pytest.raises(sf.InputError, match="interpolation"):
        rect_p.remap(good, good, interpolation="lanczos", backend="torch")


def test_non_finite_maps_raise():
    img = np.zeros((20, 30), np.float32)
    mx, my = np.meshgrid(np.arange(30, dtype=np.float32), np.arange(20, dtype=np.float32))
    assert np.array_equal(sf.rectify.remap_image(img + 3, mx, my), img + 3)
    mx[4, 5] = np.nan
    with pytest.raises(sf.InputError, match="non-finite"):
        sf.rectify.remap_image(img, mx, my)
    out = sf.rectify.remap_image(img, mx, my, allow_invalid=True)
    assert np.isnan(out[4, 5]) and np.isfinite(out[0, 0])
    with pytest.raises(sf.InputError, match="shape"):
        sf.rectify.remap_image(img, mx, my[:5])


def test_bad_points_and_sides_raise(rect_p, rect_ll):
    with pytest.raises(sf.InputError, match="side"):
        rect_p.rectify_points("middle", [[1.0, 2.0]])
    with pytest.raises(sf.InputError):
        rect_p.rectify_points("left", [[1.0, 2.0, 3.0]])
    with pytest.raises(sf.InputError, match="disparity"):
        rect_p.points_from_disparity([[1.0, 2.0], [3.0, 4.0]], [1.0])
    with pytest.raises(sf.InputError, match="frame"):
        rect_p.points_from_disparity([[1.0, 2.0]], [1.0], frame="right")
    with pytest.raises(sf.InputError, match="perspective"):
        _ = rect_ll.Q
    # NaN input rows give NaN output rows, not errors
    assert np.isnan(rect_p.rectify_points("left", [[np.nan, 1.0]])).all()


def test_cameras_looking_along_the_baseline_raise():
    cam = classic_camera("equisolid", 185, SIZE)
    rig = sf.StereoRig(cam, cam, np.eye(3), [0.0, 0.0, -0.1])  # right camera straight ahead
    with pytest.raises(sf.InputError, match="baseline"):
        sf.rectify_rig(rig)


def test_collinearity_bad_input_raises():
    cam = classic_camera("equisolid", 185, (640, 480))
    det = sf.Detection([[1.0, 2.0]], [0], (640, 480))
    with pytest.raises(sf.InputError, match="3 or more"):
        sf.collinearity(cam, det, TARGET)
    with pytest.raises(sf.InputError, match="image"):
        sf.collinearity(cam, sf.Detection([[1.0, 2.0]], [0], (320, 240)), TARGET)
    with pytest.raises(sf.InputError, match="Detection"):
        sf.collinearity(cam, np.zeros((3, 2)), TARGET)
    with pytest.raises(sf.InputError, match="grid target"):
        sf.collinearity(cam, det, object())


# -- command line --------------------------------------------------------------------------------------------


def test_cli_rectify_and_correct(tmp_path, rig, capsys):
    from stereo_fisheye.cli import main
    from stereo_fisheye.imaging.read import read_image, write_image
    from stereo_fisheye.io.files import read_json

    left = _render_texture(rig.left, np.eye(3)).astype(np.uint8)
    right = _render_texture(rig.right, rig.R).astype(np.uint8)
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)
    sf.save_rig(rig, tmp_path / "rig.json")
    out = tmp_path / "out"
    rc = main(["rectify", "--rig", str(tmp_path / "rig.json"), str(tmp_path / "l.png"), str(tmp_path / "r.png"),
               "-o", str(out), "--kind", "latlon"])
    assert rc == 0
    rect = sf.rectify_rig(rig, "latlon")
    a = read_image(out / "left_rect.png")
    assert a.shape == rect.output_camera.image_size[::-1]
    assert np.array_equal(a, rect.remap(left, right)[0])
    sbs = read_image(out / "side_by_side.png")
    assert sbs.shape == (a.shape[0], 2 * a.shape[1] + 4, 3)
    assert np.all(sbs[16, :, 1] == 255) and np.all(sbs[16, :, 0] == 0)  # a green guide line
    info = read_json(out / "rectification.json")
    assert info["kind"] == "latlon" and info["baseline"] == pytest.approx(rig.baseline)
    # correct
    sf.save_camera(rig.left, tmp_path / "cam.json")
    rc = main(["correct", "--camera", str(tmp_path / "cam.json"), str(tmp_path / "l.png"), "-o",
               str(tmp_path / "c.png"), "--fov", "90"])
    assert rc == 0
    ocam = sf.load_camera(tmp_path / "c.camera.json")
    assert read_image(tmp_path / "c.png").shape == ocam.image_size[::-1]
    # bad input: clean error, exit status 2
    rc = main(["correct", "--camera", str(tmp_path / "cam.json"), str(tmp_path / "l.png"), "-o",
               str(tmp_path / "c2.png"), "--fov", "190"])
    assert rc == 2 and "180" in capsys.readouterr().err
    small = tmp_path / "small.png"
    write_image(small, left[:100, :100])
    rc = main(["rectify", "--rig", str(tmp_path / "rig.json"), str(small), str(tmp_path / "r.png"), "-o", str(out)])
    assert rc == 2 and "already exists; pass --overwrite" in capsys.readouterr().err  # nothing replaced unasked
    rc = main(["rectify", "--rig", str(tmp_path / "rig.json"), str(small), str(tmp_path / "r.png"), "-o", str(out),
               "--overwrite"])
    assert rc == 2 and "image_size" in capsys.readouterr().err


def test_collinearity_of_detected_centres_with_a_calibrated_camera():
    """The paper's figure (0.4157 px on its real data) on the embedded sample set: detected centres,
    camera calibrated from the same four views.  The calibrated camera straightens the rows as well
    as the true camera does; what is left is detection noise."""
    from pathlib import Path

    from stereo_fisheye.imaging.read import read_image
    from stereo_fisheye.io.files import list_images

    root = Path(__file__).resolve().parents[1] / "data" / "sample"
    if not (root / "left").is_dir():
        pytest.skip("the embedded sample data set is not present")
    target = sf.load_target(root / "target.yaml")
    images = [read_image(p, grey=True) for p in list_images(root / "left")]
    cal = sf.calibrate_camera(images, target)
    true_cam = sf.load_rig(root / "true_rig.json").left

    def pooled(cam):
        ss = dof = 0.0
        for det in cal.detections:
            c = sf.collinearity(cam, det, target)
            n = np.array([np.sum(np.isin(det.ids, ids)) for ids in target.lines()[: target.rows]])
            ok = np.isfinite(c.row_std)
            ss += np.sum(c.row_std[ok] ** 2 * (n[ok] - 2))
            dof += np.sum(n[ok] - 2)
        return float(np.sqrt(ss / dof))

    got, ideal = pooled(cal.camera), pooled(true_cam)
    assert got < 0.4157 / 2  # well below the paper's 0.4157 px
    assert abs(got - ideal) < 0.1 * ideal
