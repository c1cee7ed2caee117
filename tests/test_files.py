"""Cameras, rigs and targets: round trips through their files, and malformed or hostile files."""

from __future__ import annotations

import json

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.synthetic.render import classic_camera, make_rig


@pytest.fixture
def camera():
    return sf.CameraModel("kannala_brandt", [1.0, -0.03, 0.002, -1e-4, 2e-6, 301.5, 302.25, 640.7, 479.3],
                          (1280, 960), fov=190.0, covariance=np.diag(np.arange(1, 10) * 1e-6))


def test_camera_dict_and_file_round_trip(tmp_path, camera):
    d = camera.to_dict()
    assert json.loads(json.dumps(d)) == d  # plain JSON types
    again = sf.CameraModel.from_dict(d)
    assert again == camera
    assert np.array_equal(again.covariance, camera.covariance)
    path = tmp_path / "cam.json"
    sf.save_camera(camera, path)
    loaded = sf.load_camera(path)
    assert loaded == camera
    assert loaded.meta["tool"].startswith("stereo-fisheye")
    assert "created" in loaded.meta
    pts = np.random.default_rng(0).normal(size=(100, 3)) + [0, 0, 2]
    assert np.array_equal(loaded.project(pts), camera.project(pts), equal_nan=True)


def test_camera_file_written_atomically_leaves_no_temporary(tmp_path, camera):
    sf.save_camera(camera, tmp_path / "cam.json")
    assert [p.name for p in tmp_path.iterdir()] == ["cam.json"]


def test_opencv_round_trip_is_exact(camera):
    K, D = camera.to_opencv_fisheye()
    back = sf.CameraModel.from_opencv_fisheye(K, D, camera.image_size)
    pts = np.random.default_rng(1).normal(size=(500, 3)) + [0, 0, 1.5]
    pts = pts[pts[:, 2] > 0.1]
    assert np.max(np.abs(back.project(pts) - camera.project(pts))) < 1e-9


def test_opencv_conversion_refuses_other_models_and_bad_k():
    cam = sf.CameraModel("equisolid", [1, 300, 300, 640, 480], (1280, 960))
    with pytest.raises(sf.ModelError, match="only kannala_brandt"):
        cam.to_opencv_fisheye()
    with pytest.raises(sf.ModelError, match="skew"):
        sf.CameraModel.from_opencv_fisheye([[300, 1, 640], [0, 300, 480], [0, 0, 1]], [0, 0, 0, 0], (1280, 960))
    with pytest.raises(sf.InputError, match="4 fisheye coefficients"):
        sf.CameraModel.from_opencv_fisheye(np.eye(3), [0, 0, 0], (1280, 960))


def test_rig_round_trip(tmp_path):
    rig = make_rig("equisolid", 185, (640, 480), 0.12, seed=3)
    rig.covariance = np.eye(6) * 1e-8
    path = tmp_path / "rig.json"
    sf.save_rig(rig, path)
    back = sf.load_rig(path)
    assert back.left == rig.left and back.right == rig.right
    assert np.allclose(back.R, rig.R, atol=1e-15) and np.array_equal(back.t, rig.t)
    assert np.array_equal(back.covariance, rig.covariance)
    assert back.meta["tool"].startswith("stereo-fisheye") and back.meta["made_by"] == "synthetic.make_rig"
    assert back.baseline == pytest.approx(0.12, abs=0.005)
    p = np.array([[0.1, -0.2, 0.7]])
    assert np.allclose(back.to_left(back.to_right(p)), p, atol=1e-15)


def test_rig_convention_x_right_from_x_left():
    cam = classic_camera("equidistant", 180, (640, 480))
    R = np.eye(3)
    rig = sf.StereoRig(cam, cam, R, [-0.1, 0, 0])  # right camera 10 cm to the right of the left one
    assert np.allclose(rig.right_center_in_left, [0.1, 0, 0])
    assert np.allclose(rig.to_right([[0.1, 0, 1]]), [[0, 0, 1]])


@pytest.mark.parametrize(
    "R, t, match",
    [
        (np.eye(3) * 2, [0.1, 0, 0], "not a rotation"),
        (np.diag([1, 1, -1]), [0.1, 0, 0], "not a rotation"),
        (np.eye(2), [0.1, 0, 0], "3x3"),
        (np.eye(3), [0, 0, 0], "baseline"),
        (np.eye(3), [np.nan, 0, 0], "finite"),
        (np.eye(3), [0.1, 0], "3 finite"),
    ],
)
def test_rig_bad_transform(R, t, match):
    cam = classic_camera("equidistant", 180, (640, 480))
    with pytest.raises(sf.InputError, match=match):
        sf.StereoRig(cam, cam, R, t)


def test_rig_needs_cameras():
    cam = classic_camera("equidistant", 180, (640, 480))
    with pytest.raises(sf.InputError, match="CameraModel"):
        sf.StereoRig(cam, "right.json", np.eye(3), [0.1, 0, 0])


@pytest.mark.parametrize(
    "content, match",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2, 3]", "must be a mapping"),
        ('{"format": "stereo-fisheye/camera"}', "missing"),
        ('{"format": "stereo-fisheye/rig"}', "not a camera"),
        ('{"model": "equidistant", "image_size": [640, 480], "params": {"f": "1"}}', "not numbers"),
        ('{"model": "nope", "image_size": [640, 480], "params": {"f": 1}}', "unknown lens model"),
        ('{"model": "equidistant", "image_size": [-640, 480], '
         '"params": {"f": 1, "mu": 1, "mv": 1, "u0": 1, "v0": 1}}', "image_size"),
        ("[" * 100000 + "]" * 100000, "not valid JSON"),
        ("", "not valid JSON"),
    ],
)
def test_malformed_camera_files(tmp_path, content, match):
    p = tmp_path / "cam.json"
    p.write_text(content)
    with pytest.raises(sf.FileFormatError, match=match):
        sf.load_camera(p)


def test_binary_and_missing_files(tmp_path):
    p = tmp_path / "cam.json"
    p.write_bytes(b"\xff\xfe\x00garbage\x9c")
    with pytest.raises(sf.FileFormatError, match="not UTF-8"):
        sf.load_camera(p)
    with pytest.raises(sf.FileFormatError, match="no such"):
        sf.load_rig(tmp_path / "missing.json")


def test_rig_file_with_camera_content(tmp_path, camera):
    p = tmp_path / "rig.json"
    sf.save_camera(camera, p)
    with pytest.raises(sf.FileFormatError, match="not a rig"):
        sf.load_rig(p)


# -- targets -------------------------------------------------------------------------------------


def test_circle_grid_geometry():
    t = sf.CircleGridTarget(7, 9, 0.04, 0.012)
    pts = t.points()
    assert pts.shape == (63, 3)
    # id = row * cols + col, centre at (col * pitch, row * pitch, 0)
    assert np.allclose(pts[2 * 9 + 5], [5 * 0.04, 2 * 0.04, 0])
    assert len(t.lines()) == 7 + 9
    assert np.array_equal(t.lines()[1], np.arange(9, 18))


def test_shipped_target_files_load():
    from pathlib import Path

    files = sorted((Path(__file__).parents[1] / "calibration" / "targets").glob("*.yaml"))
    assert files, "calibration/targets holds the target definitions"
    for f in files:
        t = sf.load_target(f)
        assert t.n_points >= 4


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_target_round_trip(tmp_path, suffix):
    t = sf.CircleGridTarget(7, 9, 0.04, 0.012)
    p = tmp_path / f"t{suffix}"
    if suffix == ".json":
        p.write_text(json.dumps(t.to_dict()))
    else:
        sf.save_target(t, p)
    assert sf.load_target(p) == t
    c = sf.CheckerboardTarget(6, 9, 0.025)
    sf.save_target(c, tmp_path / "c.yaml")
    assert sf.load_target(tmp_path / "c.yaml") == c


@pytest.mark.parametrize(
    "content, match",
    [
        ("type: circle_grid\nrows: 7\ncols: 9\npitch: 0.04\n", "missing \\['radius'\\]"),
        ("type: circle_grid\nrows: 7\ncols: 9\npitch: 0.04\nradius: 0.03\n", "radius"),
        ("type: circle_grid\nrows: 7.5\ncols: 9\npitch: 0.04\nradius: 0.01\n", "integer"),
        ("type: circle_grid\nrows: 100000\ncols: 9\npitch: 0.04\nradius: 0.01\n", "integer in 2..200"),
        ("type: circle_grid\nrows: 7\ncols: 9\npitch: -1\nradius: 0.01\n", "positive length"),
        ("type: circle_grid\nrows: 7\ncols: 9\npitch: .inf\nradius: 0.01\n", "positive length"),
        ("type: circle_grid\nrows: 7\ncols: 9\npitch: '0.04'\nradius: 0.01\n", "positive length"),
        ("type: star\nrows: 7\n", "unknown target type"),
        ("type: circle_grid\nrows: 7\ncols: 9\npitch: 0.04\nradius: 0.01\nevil: 1\n", "unknown \\['evil'\\]"),
        ("- 1\n- 2\n", "must be a mapping"),
        ("!!python/object/apply:os.system ['echo hacked']\n", "not valid YAML"),
        ("a: &a [1]\n" + "".join(f"b{i}: &b{i} [*a, *a]\n" for i in range(2000)), "aliases"),
        ("type: circle_grid\n  rows: [\n", "not valid YAML"),
    ],
)
def test_malformed_or_hostile_target_files(tmp_path, content, match):
    p = tmp_path / "t.yaml"
    p.write_text(content)
    with pytest.raises(sf.FileFormatError, match=match):
        sf.load_target(p)


def test_detection_type_validates():
    d = sf.Detection([[1.0, 2.0], [3.0, 4.0]], [5, 7], (640, 480))
    assert len(d) == 2 and np.allclose(d.lookup([7, 9]), [[3, 4], [np.nan, np.nan]], equal_nan=True)
    e = sf.Detection([[0.0, 0.0], [9.0, 9.0]], [7, 8], (640, 480))
    ids, a, b = d.common(e)
    assert ids.tolist() == [7] and a.tolist() == [[3, 4]] and b.tolist() == [[0, 0]]
    assert sf.Detection.from_dict(d.to_dict()).ids.tolist() == [5, 7]
    with pytest.raises(sf.InputError, match="unique"):
        sf.Detection([[1.0, 2.0], [3.0, 4.0]], [5, 5], (640, 480))
    with pytest.raises(sf.InputError, match="shape"):
        sf.Detection([[1.0, 2.0, 3.0]], [5], (640, 480))
    with pytest.raises(sf.InputError, match="finite"):
        sf.Detection([[np.nan, 2.0]], [5], (640, 480))
    with pytest.raises(sf.InputError, match="integers"):
        sf.Detection([[1.0, 2.0]], [0.5], (640, 480))


def test_image_io(tmp_path):
    from stereo_fisheye.imaging.read import read_image, write_image
    from stereo_fisheye.io.guard import check_output

    img = (np.arange(64 * 48) % 251).astype(np.uint8).reshape(48, 64)
    write_image(tmp_path / "a.png", img)
    assert np.array_equal(read_image(tmp_path / "a.png"), img)
    img16 = (np.arange(64 * 48) * 13).astype(np.uint16).reshape(48, 64)
    write_image(tmp_path / "b.png", img16)
    assert np.array_equal(read_image(tmp_path / "b.png"), img16)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    with pytest.raises(sf.FileFormatError, match="bad.png: not a readable image"):
        read_image(tmp_path / "bad.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(sf.FileFormatError, match="empty"):
        read_image(tmp_path / "empty.png")
    with pytest.raises(sf.InputError, match="one of the inputs"):
        check_output(tmp_path / "a.png", [tmp_path / "a.png"])


def test_every_registered_model_loads_in_a_fresh_process(tmp_path):
    """A saved camera of any model (e.g. a rectified lat-lon view) loads without importing its module first."""
    import subprocess
    import sys

    from stereo_fisheye.models.registry import get_model, list_models

    for name in list_models():
        m = get_model(name)
        cam = sf.CameraModel(name, m.example_params(), (1280, 960))
        sf.save_camera(cam, tmp_path / f"{name}.json")
    code = (
        "import sys, stereo_fisheye as sf\n"
        "for p in sys.argv[1:]:\n"
        "    sf.load_camera(p)\n"
    )
    files = [str(p) for p in sorted(tmp_path.glob("*.json"))]
    r = subprocess.run([sys.executable, "-c", code, *files], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_every_public_name_resolves():
    for name in sf.__all__:
        assert getattr(sf, name) is not None, name
    with pytest.raises(AttributeError):
        sf.no_such_function  # noqa: B018


def test_one_error_type_per_fault():
    """The same fault raises the same type in every module (the table in stereo_fisheye.errors)."""
    img = np.zeros((480, 640), np.uint8)
    for call in (lambda: sf.detect_checkerboard(img, sf.CircleGridTarget(4, 5, 0.03, 0.01)),
                 lambda: sf.detect_circle_grid(img, sf.CheckerboardTarget(6, 9, 0.025))):
        with pytest.raises(sf.InputError):  # the wrong target type
            call()
    for bad in ({}, {"points": [[1, 2]], "ids": [0]}, {"points": "x", "ids": [0], "image_size": [640, 480]}, 3):
        with pytest.raises(sf.FileFormatError):
            sf.Detection.from_dict(bad)
    from stereo_fisheye.synthetic import make_rig

    rig = make_rig("equisolid", 185, (1280, 960), 0.12)
    small = np.zeros((60, 80), np.uint8)
    with pytest.raises(sf.InputError, match="80x60"):  # an image of another size: measure and rectify alike
        sf.measure_pair(rig, small, small + 1, sf.CircleGridTarget(7, 9, 0.04, 0.012))
    with pytest.raises(sf.InputError):
        sf.rectify_rig(rig, "perspective").remap(small, small)
