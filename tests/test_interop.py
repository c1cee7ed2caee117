"""export_camera / import_camera: each format read back by its own reader and projected by OpenCV."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

import stereo_fisheye as sf
from stereo_fisheye.cli import main
from stereo_fisheye.geometry.so3 import rodrigues
from stereo_fisheye.synthetic.render import classic_camera

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SIZE = (800, 503)


@pytest.fixture(scope="module")
def kb():
    return sf.CameraModel("kannala_brandt", [1.07, -0.021, 0.0031, -0.00042, 0.000021, 271.0, 272.5, 399.3, 251.7],
                          SIZE)


@pytest.fixture(scope="module")
def rig(kb):
    right = kb.with_params(kb.params + np.r_[0, 0.001, 0, 0, 0, 1.2, -0.7, 2.1, -1.3])
    R = rodrigues(np.radians([0.4, -1.1, 0.3]))
    return sf.StereoRig(kb, right, R, [-0.117, 0.0004, -0.0022])


@pytest.fixture(scope="module")
def rays():
    """Rays in front of the camera (OpenCV projects only z > 0), up to 80 degrees."""
    rng = np.random.default_rng(1)
    th = rng.uniform(0, np.radians(80), 400)
    ph = rng.uniform(-np.pi, np.pi, 400)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)


def _cv_fisheye(K, D, p):
    q, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, float),
                                     np.asarray(D, float).reshape(4, 1))
    return q.reshape(-1, 2)


def _cv_pinhole(K, D, p):
    q, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, float),
                             np.asarray(D, float))
    return q.reshape(-1, 2)


def _K(fx, fy, cx, cy):
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


# -- each format, read by its own reader ---------------------------------------------------------


def test_opencv_filestorage_round_trip(tmp_path, kb, rays):
    res = sf.export_camera(kb, "opencv", tmp_path / "cam.yml")
    assert res.exact and not res.fit
    fs = cv2.FileStorage(str(res.written[0]), cv2.FILE_STORAGE_READ)
    K, D = fs.getNode("K").mat(), fs.getNode("D").mat()
    assert fs.getNode("camera_model").string() == "fisheye"
    assert int(fs.getNode("image_width").real()) == SIZE[0]
    assert np.abs(_cv_fisheye(K, D, rays) - kb.project(rays)).max() < 1e-6
    back = sf.import_camera(res.written[0])
    assert np.abs(back.project(rays) - kb.project(rays)).max() < 1e-9


def test_kalibr_camchain_round_trip(tmp_path, rig, rays):
    res = sf.export_camera(rig, "kalibr", tmp_path / "camchain.yaml")
    assert res.exact
    d = yaml.safe_load(res.written[0].read_text())
    for key, cam in (("cam0", rig.left), ("cam1", rig.right)):
        c = d[key]
        assert c["camera_model"] == "pinhole" and c["distortion_model"] == "equidistant"
        assert c["resolution"] == list(SIZE)
        q = _cv_fisheye(_K(*c["intrinsics"]), c["distortion_coeffs"], rays)
        assert np.abs(q - cam.project(rays)).max() < 1e-6
    T = np.array(d["cam1"]["T_cn_cnm1"])
    assert np.allclose(T[:3, :3], rig.R, atol=1e-15) and np.allclose(T[:3, 3], rig.t, atol=1e-15)
    back = sf.import_camera(res.written[0])
    assert isinstance(back, sf.StereoRig)
    assert np.abs(back.right.project(rays) - rig.right.project(rays)).max() < 1e-9
    assert np.allclose(back.R, rig.R, atol=1e-12) and np.allclose(back.t, rig.t, atol=1e-15)


def test_colmap_cameras_txt_round_trip(tmp_path, rig, rays):
    res = sf.export_camera(rig, "colmap", tmp_path / "cameras.txt")
    assert res.exact
    assert any("rig transform is not exported" in n for n in res.notes)
    lines = [ln.split() for ln in res.written[0].read_text().splitlines() if not ln.startswith("#")]
    assert [ln[:4] for ln in lines] == [["1", "OPENCV_FISHEYE", "800", "503"], ["2", "OPENCV_FISHEYE", "800", "503"]]
    for ln, cam in zip(lines, (rig.left, rig.right)):
        fx, fy, cx, cy, *D = (float(x) for x in ln[4:])
        # COLMAP's pixel centres are at +0.5: its projection minus 0.5 is ours
        q = _cv_fisheye(_K(fx, fy, cx, cy), D, rays) - 0.5
        assert np.abs(q - cam.project(rays)).max() < 1e-6
    back = sf.import_camera(res.written[0], camera_id=2)
    assert np.abs(back.project(rays) - rig.right.project(rays)).max() < 1e-9
    with pytest.raises(sf.FileFormatError, match="say which"):
        sf.import_camera(res.written[0])
    with pytest.raises(sf.FileFormatError, match="no camera 7"):
        sf.import_camera(res.written[0], camera_id=7)


def test_ros_camera_info_round_trip(tmp_path, kb, rig, rays):
    res = sf.export_camera(kb, "ros", tmp_path / "cam.yaml", name="front")
    d = yaml.safe_load(res.written[0].read_text())
    assert d["distortion_model"] == "equidistant" and d["camera_name"] == "front"
    q = _cv_fisheye(np.reshape(d["camera_matrix"]["data"], (3, 3)), d["distortion_coefficients"]["data"], rays)
    assert np.abs(q - kb.project(rays)).max() < 1e-6
    assert np.abs(sf.import_camera(res.written[0]).project(rays) - kb.project(rays)).max() < 1e-9
    # a rig: two files whose rectification and projection matrices hold the transform
    res2 = sf.export_camera(rig, "ros", tmp_path / "stereo.yaml")
    assert [p.name for p in res2.written] == ["stereo-left.yaml", "stereo-right.yaml"]
    dl, dr = (yaml.safe_load(p.read_text()) for p in res2.written)
    P2 = np.reshape(dr["projection_matrix"]["data"], (3, 4))
    assert P2[0, 3] == pytest.approx(-P2[0, 0] * rig.baseline, rel=1e-9)  # Tx = -fx' * baseline
    R1 = np.reshape(dl["rectification_matrix"]["data"], (3, 3))
    R2 = np.reshape(dr["rectification_matrix"]["data"], (3, 3))
    assert np.allclose(R2.T @ R1, rig.R, atol=1e-12)
    back = sf.import_camera(res2.written)
    assert np.allclose(back.R, rig.R, atol=1e-12) and np.allclose(back.t, rig.t, atol=1e-12)
    assert np.abs(back.left.project(rays) - rig.left.project(rays)).max() < 1e-9


def test_opencv_rig_round_trip(tmp_path, rig, rays):
    res = sf.export_camera(rig, "opencv", tmp_path / "stereo.yml")
    fs = cv2.FileStorage(str(res.written[0]), cv2.FILE_STORAGE_READ)
    assert np.allclose(fs.getNode("R").mat(), rig.R, atol=1e-15)
    assert np.allclose(fs.getNode("T").mat().ravel(), rig.t, atol=1e-15)
    q = _cv_fisheye(fs.getNode("K2").mat(), fs.getNode("D2").mat(), rays)
    assert np.abs(q - rig.right.project(rays)).max() < 1e-6
    back = sf.import_camera(res.written[0])
    assert np.allclose(back.t, rig.t) and np.abs(back.right.project(rays) - rig.right.project(rays)).max() < 1e-9


# -- what the formats hold --------------------------------------------------------------------------


def test_pinhole_brown_is_exact_as_the_classic_model(tmp_path, rays):
    cam = sf.CameraModel("pinhole_brown", [1.0, -0.21, 0.04, -0.003, 4e-4, -3e-4, 410.0, 411.0, 399.2, 251.9], SIZE)
    front = rays[rays[:, 2] > np.cos(np.radians(50))]
    for fmt in ("opencv", "ros", "colmap"):
        res = sf.export_camera(cam, fmt, tmp_path / f"p_{fmt}.txt")
        assert res.exact, fmt
        back = sf.import_camera(res.written[0])
        assert back.model == "pinhole_brown"
        assert np.abs(back.project(front) - cam.project(front)).max() < 1e-9
    fs = cv2.FileStorage(str(tmp_path / "p_opencv.txt"), cv2.FILE_STORAGE_READ)
    assert fs.getNode("camera_model").string() == "pinhole"
    q = _cv_pinhole(fs.getNode("K").mat(), fs.getNode("D").mat().ravel(), front)
    assert np.abs(q - cam.project(front)).max() < 1e-6  # OpenCV's p1/p2 order is handled
    # Kalibr's radtan has no k3: the fisheye model is fitted instead, and says so
    res = sf.export_camera(cam, "kalibr")
    assert not res.exact and res.fit and "fit error" in res.describe()


@pytest.mark.parametrize("kind, fov, tol", [("equisolid", 190.0, 0.05), ("stereographic", 180.0, 0.05),
                                            ("orthographic", 170.0, 5.0)])
def test_classic_models_are_fitted_and_the_error_reported(kind, fov, tol):
    cam = classic_camera(kind, fov, SIZE)
    res = sf.export_camera(cam, "colmap")
    assert not res.exact
    (fit,) = res.fit
    assert fit["from"] == kind and fit["rms_px"] < tol
    # the reported error is what the exported model really does
    path_text = res.files["cameras.txt"]
    from stereo_fisheye.interop.colmap import _read_colmap

    back = _read_colmap(path_text, "cameras.txt", None)
    cmp = sf.compare_cameras(cam, back, fit_rotation=False, theta_max_deg=fit["theta_max_deg"] - 0.5,
                             step_px=800 / 47)
    assert cmp.max <= fit["max_px"] * 1.5 + 1e-6
    assert cmp.rms == pytest.approx(fit["rms_px"], rel=0.5, abs=1e-4)


def test_equidistant_and_zero_decentering_are_exact():
    eq = classic_camera("equidistant", 190.0, SIZE)
    assert sf.export_camera(eq, "opencv").exact
    dec = sf.CameraModel("kannala_brandt_decentered", [1.0, -0.02, 0.001, 0.0, 0.0, 0.0, 0.0, 280.0, 280.0, 399.5, 251.5],
                         SIZE)
    assert sf.export_camera(dec, "ros").exact
    dec2 = dec.with_params(dec.params + np.r_[0, 0, 0, 0, 0, 1e-4, 0, 0, 0, 0, 0])
    res = sf.export_camera(dec2, "ros")
    assert not res.exact and res.fit[0]["rms_px"] < 0.5


def test_covariance_and_wide_lens_notes(kb):
    cov = np.eye(kb.params.size) * 1e-6
    res = sf.export_camera(kb.with_params(kb.params, covariance=cov), "opencv")
    assert any("covariance" in n for n in res.notes)
    assert any("90 degrees" in n for n in res.notes)  # this polynomial is valid past 90 degrees


# -- reading other tools' files -------------------------------------------------------------------


@pytest.mark.skipif(not (DATA / "ros_gmsl_stereo").is_dir(), reason="real data set ../shared/data not present")
def test_reads_the_published_reference_calibrations():
    ref = DATA / "ros_gmsl_stereo" / "reference"
    left = sf.import_camera(ref / "left.yaml")
    # 4 coefficients labelled plumb_bob (the ROS fisheye calibrator): read as the fisheye model
    assert left.model == "kannala_brandt" and left.meta["import_notes"]
    K, D = left.to_opencv_fisheye()
    assert K[0, 0] == pytest.approx(290.738946) and D[0] == pytest.approx(-0.054041)
    with pytest.raises(sf.FileFormatError, match="image_size"):
        sf.import_camera(ref / "cam_stereo.yml")
    st = sf.import_camera(ref / "cam_stereo.yml", image_size=(800, 503))
    assert isinstance(st, sf.StereoRig) and st.baseline == pytest.approx(np.hypot(0.11703103, 0.00223873), rel=1e-5)
    pair = sf.import_camera([ref / "left.yaml", ref / "right.yaml"])
    assert pair.baseline == pytest.approx(11.405056 / 97.442957, rel=1e-6)


def test_import_our_own_json(tmp_path, kb, rig):
    sf.save_camera(kb, tmp_path / "c.json")
    sf.save_rig(rig, tmp_path / "r.json")
    assert sf.import_camera(tmp_path / "c.json") == kb
    assert isinstance(sf.import_camera(tmp_path / "r.json"), sf.StereoRig)


# -- bad input --------------------------------------------------------------------------------------


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_bad_export_input(kb):
    with pytest.raises(sf.InputError, match="unknown export format"):
        sf.export_camera(kb, "matlab")
    with pytest.raises(sf.InputError, match="CameraModel or a StereoRig"):
        sf.export_camera("camera.json", "opencv")


@pytest.mark.parametrize("name, text, match", [
    ("a.txt", "hello world\n", "not a camera file"),
    ("b.yaml", "cam0:\n  camera_model: omni\n  intrinsics: [1, 2, 3, 4, 5]\n  distortion_model: radtan\n"
               "  distortion_coeffs: [0, 0, 0, 0]\n  resolution: [10, 10]\n", "omni"),
    ("c.yaml", "cam0:\n  camera_model: pinhole\n", "lacks"),
    ("d.yaml", "camera_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\nimage_width: 10\n", "lacks"),
    ("e.yaml", "image_width: 10\nimage_height: 10\ncamera_matrix: {rows: 3, cols: 3, data: [1, 0, 5, 0, 1, 5, 0, 0, 1]}\n"
               "distortion_model: rational_polynomial\ndistortion_coefficients: {rows: 1, cols: 8, data: [1, 1, 1, 1, 1, 1, 1, 1]}\n",
     "rational_polynomial"),
    ("f.yaml", "image_width: 10\nimage_height: 10\ncamera_matrix: {rows: 3, cols: 3, data: [1, 0]}\n"
               "distortion_model: equidistant\ndistortion_coefficients: {rows: 1, cols: 4, data: [0, 0, 0, 0]}\n", "9 numbers"),
    ("g.txt", "1 OPENCV_FISHEYE 800 503 1 2 3\n", "takes 8"),
    ("h.txt", "1 THIN_PRISM_FISHEYE 800 503 1 2 3 4 5 6 7 8 9 10 11 12\n", "not supported"),
    ("i.txt", "1 FULL_OPENCV 800 503 300 300 400 250 0 0 0 0 0 0.1 0 0\n", "rational"),
    ("j.yml", "%YAML:1.0\n---\nK: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [1, 0, 5, 0, 1, 5, 0, 0, 1]\n",
     "no D"),
    ("k.yml", "%YAML:1.0\n---\nfoo: 1\n", "no K"),
    ("l.yml", "%YAML:1.0\n---\ncamera_model: cylinder\nimage_width: 10\nimage_height: 10\nK: !!opencv-matrix\n   rows: 3\n"
              "   cols: 3\n   dt: d\n   data: [1, 0, 5, 0, 1, 5, 0, 0, 1]\nD: !!opencv-matrix\n   rows: 4\n   cols: 1\n"
              "   dt: d\n   data: [0, 0, 0, 0]\n", "cylinder"),
])
def test_bad_files_raise_with_the_file_named(tmp_path, name, text, match):
    p = _write(tmp_path, name, text)
    with pytest.raises(sf.FileFormatError, match=match) as exc:
        sf.import_camera(p)
    assert name in str(exc.value)


def test_bad_import_arguments(tmp_path, kb, rig):
    with pytest.raises(sf.FileFormatError, match="no such"):
        sf.import_camera(tmp_path / "missing.yaml")
    with pytest.raises(sf.InputError, match="unknown format"):
        sf.import_camera(tmp_path / "x.yaml", format="matlab")
    with pytest.raises(sf.InputError, match="two"):
        sf.import_camera([tmp_path / "a", tmp_path / "b", tmp_path / "c"])
    # a ROS pair without projection matrices cannot give the transform
    res = sf.export_camera(kb, "ros", tmp_path / "mono.yaml")
    d = yaml.safe_load(res.written[0].read_text())
    del d["projection_matrix"]
    p = _write(tmp_path, "noP.yaml", yaml.safe_dump(d))
    with pytest.raises(sf.FileFormatError, match="projection_matrix"):
        sf.import_camera([p, p])
    # Kalibr with a broken transform
    res = sf.export_camera(rig, "kalibr", tmp_path / "chain.yaml")
    d = yaml.safe_load(res.written[0].read_text())
    d["cam1"]["T_cn_cnm1"] = [[1, 0, 0], [0, 1, 0]]
    p = _write(tmp_path, "badT.yaml", yaml.safe_dump(d))
    with pytest.raises(sf.FileFormatError, match="4 x 4"):
        sf.import_camera(p)


# -- CLI ----------------------------------------------------------------------------------------------


def test_cli_export_and_compare(tmp_path, capsys, kb, rig):
    sf.save_rig(rig, tmp_path / "rig.json")
    assert main(["export", str(tmp_path / "rig.json"), "--format", "kalibr", "-o", str(tmp_path / "chain.yaml")]) == 0
    out = capsys.readouterr().out
    assert "pinhole-equi, exact" in out and "wrote" in out
    back = sf.import_camera(tmp_path / "chain.yaml")
    assert np.allclose(back.t, rig.t)
    # refuses to write over its input
    assert main(["export", str(tmp_path / "rig.json"), "--format", "opencv", "-o", str(tmp_path / "rig.json")]) == 2
    assert "refusing" in capsys.readouterr().err
    # compare a rig side with its export: identical
    rc = main(["compare", f"{tmp_path / 'rig.json'}:right", f"{tmp_path / 'chain.yaml'}:right",
               "--json", str(tmp_path / "c.json"), "--plot", str(tmp_path / "c.png")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "rms" in out
    import json

    stats = json.loads((tmp_path / "c.json").read_text())
    assert stats["max_px"] < 1e-6
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"
    sf.save_camera(kb, tmp_path / "cam.json")
    assert main(["compare", f"{tmp_path / 'cam.json'}:left", str(tmp_path / "cam.json")]) == 2
    assert "not a rig" in capsys.readouterr().err
