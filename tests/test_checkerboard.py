"""detect_checkerboard: labels, sub-pixel accuracy against rendered truth, partial boards, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.detect import detect
from stereo_fisheye.detect.checkerboard.detector import detect_checkerboard_verbose
from stereo_fisheye.detect.detection import Detection
from stereo_fisheye.detect.labels import align_pair_labels
from stereo_fisheye.geometry.so3 import rodrigues
from stereo_fisheye.synthetic.render import RenderOptions, render_view, true_projections

SIZE = (400, 280)
FAST = RenderOptions(supersample=2)


@pytest.fixture(scope="module")
def cam():
    # a strong fisheye (equidistant, 200 degrees) whose image circle is cut by both image sides
    return sf.CameraModel("equidistant", [1.0, 150.0, 150.0, 199.5, 139.5], SIZE, fov=200)


def _half_turn(ids, target):
    r, c = np.divmod(np.asarray(ids), target.cols)
    return (target.rows - 1 - r) * target.cols + (target.cols - 1 - c)


def _pose_facing(target, dist, yaw_deg=0.0, roll_deg=0.0, tilt_deg=0.0, offset=(0.0, 0.0)):
    """Board centre at ``offset`` (m, in x/y) and ``dist`` ahead, turned by roll about the axis."""
    R = rodrigues(np.radians([tilt_deg, yaw_deg, 0.0])) @ rodrigues(np.radians([0.0, 0.0, roll_deg]))
    t = np.array([offset[0], offset[1], dist]) - R @ target.center()
    return R, t


class Scene:
    def __init__(self, cam, target, R, t, seed=0, options=FAST):
        self.target, self.R, self.t = target, R, t
        self.image = render_view(cam, target, R, t, options, seed=seed)
        self.q, self.visible = true_projections(cam, target, R, t, margin_px=4)


def _errors(det, q, target):
    """Pixel errors of a detection against the truth, under the labelling it chose (the truth's or
    the board's half turn), and which one it was."""
    e = det.points - q[det.ids]
    if np.all(np.isfinite(e)) and np.abs(e).max() < 2:
        return e, "same"
    return det.points - q[_half_turn(det.ids, target)], "half-turn"


BOARD = sf.CheckerboardTarget(5, 7, 0.025)  # rows + cols even: symmetric under a half turn
ODD = sf.CheckerboardTarget(4, 5, 0.025)  # rows + cols odd


@pytest.fixture(scope="module")
def random_scenes(cam):
    """Three tilted boards well off the axis, where the lens bends the board's lines."""
    specs = [dict(dist=0.14, yaw_deg=35, roll_deg=20, offset=(0.1, 0.02)),
             dict(dist=0.13, tilt_deg=-35, roll_deg=-25, offset=(-0.04, 0.05)),
             dict(dist=0.15, yaw_deg=-40, roll_deg=160, offset=(-0.12, -0.03))]
    return [Scene(cam, BOARD, *_pose_facing(BOARD, sp.pop("dist"), **sp), seed=k, options=RenderOptions())
            for k, sp in enumerate(specs)]


@pytest.fixture(scope="module")
def rolled(cam):
    """The symmetric board rolled by 12, 167 and -97 degrees (edges off the pixel axes: the
    renderer's 2 x 2 supersampling would bias axis-aligned edges)."""
    return {roll: Scene(cam, BOARD, *_pose_facing(BOARD, 0.22, roll_deg=roll), seed=2)
            for roll in (12.0, 167.0, -97.0)}


def test_full_board_accuracy_beats_opencv_subpix(random_scenes):
    ours, theirs = [], []
    for k, sc in enumerate(random_scenes):
        det = sf.detect_checkerboard(sc.image, BOARD)
        assert det is not None and len(det) >= BOARD.n_points - 1
        e, _ = _errors(det, sc.q, BOARD)
        assert np.abs(e).max() < 0.2
        ours.append(e)
        # OpenCV's own sub-pixel refinement from (perturbed) true positions
        start = sc.q[det.ids] + np.random.default_rng(k).uniform(-0.5, 0.5, (len(det), 2))
        c = cv2.cornerSubPix(sc.image, start.astype(np.float32).reshape(-1, 1, 2), (5, 5), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)).reshape(-1, 2)
        theirs.append(c - sc.q[det.ids])
    rms = np.sqrt(np.mean(np.concatenate(ours) ** 2) * 2)
    rms_cv = np.sqrt(np.mean(np.concatenate(theirs) ** 2) * 2)
    assert rms < 0.03
    assert rms < 0.6 * rms_cv


def test_camera_patch_refinement_matches_truth(cam, random_scenes):
    sc = random_scenes[0]
    det = sf.detect_checkerboard(sc.image, BOARD, camera=cam)
    assert det is not None
    e, _ = _errors(det, sc.q, BOARD)
    assert np.sqrt(np.mean(e**2) * 2) < 0.03
    assert "saddle fit" in det.info["refinement"]


def test_undistorted_patches_remove_curvature_bias(cam, random_scenes):
    """The saddle fit on a camera-undistorted patch and on the board-frame patch beat the same
    fit on the raw image, where the lens bends the edges inside the window."""
    from stereo_fisheye.detect.checkerboard.lattice import _Lattice, _local_spacing
    from stereo_fisheye.detect.checkerboard.refine import _CameraMap, _LatticeMap, _refine

    err = {"image": [], "camera": [], "board": []}
    for k, sc in enumerate(random_scenes):
        smooth = cv2.GaussianBlur(sc.image.astype(np.float32), (0, 0), 1.0)
        start = sc.q + np.random.default_rng(k).uniform(-0.4, 0.4, sc.q.shape)
        r, c = np.divmod(np.arange(BOARD.n_points), BOARD.cols)
        lat = _Lattice(np.stack([c, r], 1), start, "truth")
        keep = sc.visible
        lat = _Lattice(lat.ij[keep], lat.pts[keep], "truth")
        sp = _local_spacing(lat)
        rad = np.clip(np.round(0.38 * sp), 2, 9).astype(int)
        p0, ok0, _ = _refine(smooth, lat.pts, sp, radius=np.clip(np.round(0.28 * sp), 2, 7).astype(int))
        lat0 = _Lattice(lat.ij, p0, "truth")
        for name, mapper in (("image", None), ("camera", _CameraMap(cam, p0)), ("board", _LatticeMap(lat0))):
            p, ok, _ = _refine(smooth, p0, sp, mapper, radius=rad)
            assert ok.mean() > 0.9
            err[name].append((p - sc.q[keep])[ok])
    rms = {k: np.sqrt(np.mean(np.concatenate(v) ** 2) * 2) for k, v in err.items()}
    assert rms["camera"] < 0.85 * rms["image"]
    assert rms["board"] < 0.85 * rms["image"]


@pytest.mark.parametrize("roll", [12.0, 167.0, -97.0])
def test_symmetric_board_half_turn_rule(rolled, roll):
    """Boards with rows + cols even (like 8 x 6) look the same after a half turn: the image rule
    picks the labelling whose +x axis points right in the image."""
    sc = rolled[roll]
    det = sf.detect_checkerboard(sc.image, BOARD)
    assert det is not None and len(det) == BOARD.n_points
    e, which = _errors(det, sc.q, BOARD)
    assert np.abs(e).max() < 0.2
    # the board's +x axis in the truth points right for |roll| < 90, left otherwise
    assert which == ("same" if abs(roll) < 90 else "half-turn")
    row0 = det.lookup([0, BOARD.cols - 1])
    assert row0[1, 0] > row0[0, 0]  # id 0 -> id cols-1 runs rightwards
    assert "image" in det.info["orientation"]


@pytest.mark.parametrize("roll", [187.0, 97.0])
def test_asymmetric_board_colour_fixes_labels(cam, roll):
    """With rows + cols odd the dark corner square fixes id 0 whatever the roll: labels = truth."""
    sc = Scene(cam, ODD, *_pose_facing(ODD, 0.2, roll_deg=roll), seed=3)
    det = sf.detect_checkerboard(sc.image, ODD)
    assert det is not None and len(det) == ODD.n_points
    e, which = _errors(det, sc.q, ODD)
    assert which == "same" and np.abs(e).max() < 0.2
    assert det.info["orientation"] == "colour"


def test_mirror_labelling_never_produced(random_scenes, rolled):
    # a board seen from the front: the labelling turns clockwise from +x to +y in the image
    for sc in list(random_scenes) + list(rolled.values()):
        det = sf.detect_checkerboard(sc.image, BOARD)
        p = det.lookup([0, 1, BOARD.cols])
        dx, dy = p[1] - p[0], p[2] - p[0]
        assert dx[0] * dy[1] - dx[1] * dy[0] > 0


def test_partial_board_cut_by_image_border(cam):
    # board shifted and turned so that its left columns fall off the image
    sc = Scene(cam, BOARD, *_pose_facing(BOARD, 0.14, offset=(-0.4, 0.0), yaw_deg=-50), seed=4)
    assert 12 < sc.visible.sum() < BOARD.n_points
    det, info = detect_checkerboard_verbose(sc.image, BOARD)
    assert det is not None, info
    assert info["partial"] is True
    e, _ = _errors(det, sc.q, BOARD)
    assert np.all(np.isfinite(e)) and np.abs(e).max() < 0.25
    assert len(det) >= 0.8 * sc.visible.sum()


def test_partial_board_with_ambiguous_place_is_refused(cam):
    """Only the middle of a long board is seen, both ends hidden: its place on the board is unknown."""
    long = sf.CheckerboardTarget(3, 14, 0.025)
    sc = Scene(cam, long, *_pose_facing(long, 0.08), seed=5)
    img = sc.image.copy()
    # hide all but columns 4..9 (6 x 3 = 18 corners, more than min_corners)
    u = sc.q.reshape(3, 14, 2)[1, :, 0]
    img[:, : int((u[3] + u[4]) / 2)] = 0
    img[:, int((u[9] + u[10]) / 2):] = 0
    det, info = detect_checkerboard_verbose(img, long)
    assert det is None
    assert "ambiguous" in info["reason"]
    # with the right end in view the place is fixed
    img2 = sc.image.copy()
    img2[:, : int((u[3] + u[4]) / 2)] = 0
    det2, info2 = detect_checkerboard_verbose(img2, long)
    assert det2 is not None, info2
    e, _ = _errors(det2, sc.q, long)
    assert np.abs(e).max() < 0.25


def test_wrong_target_size_is_rejected(random_scenes):
    img = random_scenes[0].image
    # the target file claims fewer corners than the board has ...
    det, info = detect_checkerboard_verbose(img, sf.CheckerboardTarget(4, 6, 0.025))
    assert det is None and "wrong target file" in info["reason"]
    # ... or more
    det, info = detect_checkerboard_verbose(img, sf.CheckerboardTarget(6, 8, 0.025))
    assert det is None and "wrong target file" in info["reason"]


def test_colour_and_16_bit_images(rolled):
    img = rolled[12.0].image
    ref = sf.detect_checkerboard(img, BOARD)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    d3 = sf.detect_checkerboard(bgr, BOARD)
    d16 = sf.detect_checkerboard(img.astype(np.uint16) * 257, BOARD)
    for d in (d3, d16):
        assert d is not None and np.array_equal(d.ids, ref.ids)
        assert np.abs(d.points - ref.points).max() < 0.02


def test_no_board_returns_none():
    board = sf.CheckerboardTarget(4, 6, 0.03)
    rng = np.random.default_rng(0)
    assert sf.detect_checkerboard(np.zeros((120, 160), np.uint8), board) is None
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.uint8), (0, 0), 2)
    det, info = detect_checkerboard_verbose(noise, board)
    assert det is None and info["reason"]


def test_bad_input_raises(cam):
    board = BOARD
    img = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    with pytest.raises(sf.InputError, match="CheckerboardTarget"):  # a wrong argument: InputError everywhere
        sf.detect_checkerboard(img, sf.CircleGridTarget(4, 5, 0.03, 0.01))
    with pytest.raises(sf.InputError, match="NumPy array"):
        sf.detect_checkerboard(img.tolist(), board)
    with pytest.raises(sf.InputError, match="shape"):
        sf.detect_checkerboard(np.zeros((10, 20, 20, 2), np.uint8), board)
    with pytest.raises(sf.InputError, match="too small"):
        sf.detect_checkerboard(np.zeros((8, 8), np.uint8), board)
    with pytest.raises(sf.InputError, match="grey-level"):
        sf.detect_checkerboard(np.zeros((50, 50), bool), board)
    with pytest.raises(sf.InputError, match="non-finite"):
        sf.detect_checkerboard(np.full((50, 50), np.nan), board)
    with pytest.raises(sf.InputError, match="image size"):
        sf.detect_checkerboard(np.zeros((100, 100), np.uint8), board, camera=cam)
    with pytest.raises(sf.InputError, match="CameraModel"):
        sf.detect_checkerboard(img, board, camera="cam.json")


def test_detect_dispatches_checkerboards(rolled):
    d = detect(rolled[12.0].image, BOARD)
    assert isinstance(d, Detection) and len(d) == BOARD.n_points


def test_align_pair_labels_flips_disagreeing_right(rolled):
    left = sf.detect_checkerboard(rolled[12.0].image, BOARD)
    # the same view labelled the other way round, as the image rule might do near the vertical
    ids = _half_turn(left.ids, BOARD)
    order = np.argsort(ids)
    right = Detection(left.points[order], ids[order], left.image_size, info=dict(left.info))
    fixed, flipped = align_pair_labels(left, right, BOARD)
    assert flipped
    assert np.array_equal(fixed.ids, left.ids) and np.allclose(fixed.points, left.points)
    same, flipped2 = align_pair_labels(left, left, BOARD)
    assert not flipped2 and same is left
    lonely = Detection(left.points[:1], left.ids[:1], left.image_size)
    with pytest.raises(sf.InputError, match="two corners"):
        align_pair_labels(left, lonely, BOARD)


def test_stereo_pair_gets_one_labelling_near_the_vertical(cam):
    """Board rows 1 degree off the vertical in the left image and, the right camera being rolled by
    2 degrees, 1 degree past it in the right: the per-image rule labels the two images differently;
    align_pair_labels makes them agree (both the truth's labelling, or both its half turn)."""
    rig = sf.StereoRig(cam, cam, rodrigues(np.radians([0.0, 0.0, 2.0])), [-0.08, 0.0, 0.0])
    R, t = _pose_facing(BOARD, 0.22, roll_deg=89.0, offset=(0.04, 0.0))
    left = Scene(cam, BOARD, R, t, seed=21)
    right = Scene(cam, BOARD, rig.R @ R, rig.R @ t + rig.t, seed=22)
    dl = sf.detect_checkerboard(left.image, BOARD)
    dr = sf.detect_checkerboard(right.image, BOARD)
    _, wl = _errors(dl, left.q, BOARD)
    _, wr = _errors(dr, right.q, BOARD)
    assert wl != wr  # the image rule alone disagrees across the pair here
    assert dl.info["orientation_margin"] < 0.1 and dr.info["orientation_margin"] < 0.1
    fixed, flipped = align_pair_labels(dl, dr, BOARD)
    assert flipped
    e, wf = _errors(fixed, right.q, BOARD)
    assert wf == wl and np.abs(e).max() < 0.25


def test_compiled_saddle_loop_matches_numpy(random_scenes, rolled):
    # the compiled loop (numba) and the numpy loop are one computation: on converged fixed points
    # (tolerance 1e-7 px) they agree to float32 sampling rounding, in the board frame and the image
    # frame; the same corners succeed
    from stereo_fisheye.detect.checkerboard import refine, saddle_jit
    from stereo_fisheye.detect.checkerboard.lattice import _Lattice, _local_spacing, _prepare

    if not saddle_jit.available():
        pytest.skip("numba is not installed: only the numpy loop exists here")
    for sc in [*random_scenes, rolled[12.0]]:
        det = sf.detect_checkerboard(sc.image, BOARD)
        grey, _ = _prepare(sc.image)
        smooth = cv2.GaussianBlur(grey, (0, 0), 1.0)
        r, c = np.divmod(det.ids, BOARD.cols)
        start = det.points + np.random.default_rng(3).uniform(-0.3, 0.3, det.points.shape)
        lat = _Lattice(np.stack([c, r], 1), start, "test")
        sp = _local_spacing(lat)
        radius = np.clip(np.round(0.38 * sp), 2, 9).astype(int)
        for mapper in (refine._LatticeMap(lat), None):
            a = refine._refine(smooth, start, sp, mapper, radius=radius, tol=1e-7, iters=60, jit=False)
            b = refine._refine(smooth, start, sp, mapper, radius=radius, tol=1e-7, iters=60, jit=True)
            assert np.array_equal(a[1], b[1]) and a[1].sum() >= len(det) - 1
            assert np.abs(a[0] - b[0]).max() < 1e-4
            assert np.allclose(a[2], b[2], rtol=1e-3)
        # the camera patch is served by numpy only
        with pytest.raises(RuntimeError):
            refine._refine(smooth, start, sp, refine._CameraMap(sf.CameraModel(
                "equidistant", [1.0, 150.0, 150.0, 199.5, 139.5], SIZE, fov=200), start), radius=radius, jit=True)


def test_numpy_loop_alone_meets_the_accuracy(random_scenes, monkeypatch):
    # where numba is absent the numpy loop serves, with the same accuracy against the truth
    from stereo_fisheye.detect.checkerboard import saddle_jit

    monkeypatch.setattr(saddle_jit, "_ENABLED", False)
    assert not saddle_jit.available()
    errs = []
    for sc in random_scenes:
        det = sf.detect_checkerboard(sc.image, BOARD)
        assert det is not None and len(det) >= BOARD.n_points - 1
        errs.append(_errors(det, sc.q, BOARD)[0])
    assert np.sqrt(np.mean(np.concatenate(errs) ** 2) * 2) < 0.03


def test_board_box_holds_the_board_and_refuses_clutter(rolled):
    from stereo_fisheye.detect.checkerboard.junctions import _board_box
    from stereo_fisheye.detect.checkerboard.lattice import _prepare

    for sc in rolled.values():
        grey, _ = _prepare(sc.image)
        box = _board_box(grey, BOARD.n_points)
        q = sc.q[sc.visible]
        assert box is not None  # the board covers a fifth of the image: a crop pays
        x0, y0, x1, y1 = box
        assert x0 <= q[:, 0].min() and x1 >= q[:, 0].max() and y0 <= q[:, 1].min() and y1 >= q[:, 1].max()
        assert (x1 - x0) * (y1 - y0) < 0.6 * grey.size
    noise = cv2.GaussianBlur(np.random.default_rng(0).uniform(0, 255, (280, 400)).astype(np.float32), (0, 0), 3)
    assert _board_box(noise, BOARD.n_points) is None or sf.detect_checkerboard(noise, BOARD) is None
    assert _board_box(np.full((280, 400), 90, np.float32), BOARD.n_points) is None


def test_numba_is_loaded_only_by_a_refinement_and_can_be_switched_off():
    # importing the tool costs no numba import; STEREO_FISHEYE_JIT=0 leaves the numpy loop
    import os
    import subprocess
    import sys

    code = ("import sys, stereo_fisheye.cli.calibrate; from stereo_fisheye.detect.checkerboard import saddle_jit; "
            "print('numba' in sys.modules, saddle_jit.available())")
    for env, want in (({}, "False "), ({"STEREO_FISHEYE_JIT": "0"}, "False False")):
        out = subprocess.run([sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True,
                             text=True, check=True).stdout.strip()
        assert out.startswith(want), out


def _grid_points(rows, cols, step=20.0, bend=0.004):
    """A rows x cols lattice of junctions bent like a lens bends a board (pixels), and its cells."""
    i, j = np.indices((rows, cols)).reshape(2, -1)
    u, v = (j - cols / 2) * step, (i - rows / 2) * step
    r2 = (u * u + v * v) / step ** 2
    pts = np.stack([200 + u * (1 - bend * r2), 140 + v * (1 - bend * r2)], 1)
    return pts, np.stack([i, j], 1)


def _nearest_distance(a, b):
    from scipy.spatial import cKDTree

    return cKDTree(b).query(a)[0]


def _junctions(pts):
    from stereo_fisheye.detect.checkerboard.junctions import _Junctions

    return _Junctions(np.asarray(pts, float), 20.0, (280, 400))


def test_junction_lattice_links_a_whole_board_or_nothing():
    from stereo_fisheye.detect.checkerboard.junctions import _junction_lattice, most_missing

    rows, cols = BOARD.rows, BOARD.cols
    pts, cells = _grid_points(rows, cols)
    order = np.random.default_rng(0).permutation(len(pts))  # the junctions come in no order
    lat = _junction_lattice(_junctions(pts[order]), BOARD)
    assert lat is not None and len(lat.pts) == BOARD.n_points
    # every lattice step joins two neighbours of the true grid
    truth = {tuple(np.round(p, 6)): tuple(c) for p, c in zip(pts, cells)}
    ij_true = np.array([truth[tuple(np.round(p, 6))] for p in lat.pts])
    a, b = np.nonzero(np.abs(lat.ij[:, None] - lat.ij[None]).sum(2) == 1)
    assert np.all(np.abs(ij_true[a] - ij_true[b]).sum(1) == 1)
    # corners that show no junction (at most most_missing: 2 of this board's 35) are placed where
    # their neighbours say
    assert most_missing(BOARD) == 2 and most_missing(sf.CheckerboardTarget(6, 8, 0.03)) == 4
    assert most_missing(sf.CheckerboardTarget(3, 3, 0.03)) == 0
    gone = [0, 17, 9, len(pts) - 1][:most_missing(BOARD)]
    lat = _junction_lattice(_junctions(np.delete(pts, gone, 0)), BOARD)
    assert lat is not None and len(lat.pts) == BOARD.n_points
    assert np.max(_nearest_distance(lat.pts, pts)) < 0.1 * 20.0  # well within the refinement's window
    # one more missing, or a board of another size: left to OpenCV's search
    assert _junction_lattice(_junctions(np.delete(pts, gone + [20], 0)), BOARD) is None
    assert _junction_lattice(_junctions(_grid_points(rows + 1, cols)[0]), BOARD) is None
    # a stray junction where a corner is expected could be taken for it: not for the shortcut
    stray = pts[cells.tolist().index([0, 3])] + [3.0, 1.5]
    assert _junction_lattice(_junctions(np.vstack([pts, stray])), BOARD) is None
    # the lattice's rows and columns must be smooth: a lens's bend and the junctions' pixel error
    # pass, a kink (a stray taken at a border cell, as a wrong step can do) does not
    from stereo_fisheye.detect.checkerboard.junctions import _is_smooth

    grid = np.full((rows, cols, 2), np.nan)
    grid[cells[:, 0], cells[:, 1]] = pts + np.random.default_rng(1).uniform(-1, 1, pts.shape)
    assert _is_smooth(grid) and _is_smooth(grid.transpose(1, 0, 2))
    grid[0, 3] += [0.0, -12.0]  # 0.6 of a step off its row
    assert not _is_smooth(grid.transpose(1, 0, 2))


def test_junction_lattice_and_opencv_lattice_give_one_detection(random_scenes, rolled, monkeypatch):
    # the shortcut serves every rendered whole board; forced off, OpenCV's lattice gives the same
    # corners and ids (the refinement starts from either)
    from stereo_fisheye.detect.checkerboard import detector

    scenes = [*random_scenes, *rolled.values()]
    fast = [detect_checkerboard_verbose(sc.image, BOARD) for sc in scenes]
    assert all(info["method"] == "junctions" for _, info in fast)
    monkeypatch.setattr(detector, "_junction_lattice", lambda found, target: None)
    for (d, _), sc in zip(fast, scenes):
        slow, info = detect_checkerboard_verbose(sc.image, BOARD)
        assert info["method"] != "junctions"  # OpenCV's, or our grower's where OpenCV fails
        assert np.array_equal(slow.ids, d.ids)
        assert np.abs(slow.points - d.points).max() < 0.05
        assert np.abs(_errors(d, sc.q, BOARD)[0]).max() < 0.2


def test_percentiles_from_one_partition_are_numpys():
    # the ring test's and the image-circle mask's percentiles come from one partial sort
    from stereo_fisheye.detect.checkerboard.lattice import _percentiles_last_axis

    a = np.random.default_rng(0).normal(size=(7, 48)).astype(np.float32)
    for got, q in zip(_percentiles_last_axis(a, (0, 10, 90, 99, 100)), (0, 10, 90, 99, 100)):
        assert np.allclose(got, np.percentile(a.astype(np.float64), q, axis=-1), rtol=0, atol=1e-12)
    assert float(_percentiles_last_axis(a[0], (50,))[0]) == float(np.median(a[0].astype(np.float64)))
