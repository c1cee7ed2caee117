"""Every registered lens model (and every variant) through every public path.

Parametrised over ``sf.list_models()`` and ``sf.model_variants(name)``: a model added to the
registry is covered here without editing this file.  Each case builds a camera from the model's
``example_params()`` (a 1280x960 camera), scaled to a 640x480 image to keep the rendering cheap.
"""

from __future__ import annotations

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.synthetic import RenderOptions, render_view


def _entries():
    out = []
    for name in sf.list_models():
        variants = sf.model_variants(name)
        lenses = list(variants.values()) if variants else [sf.get_model(name)]
        for lens in lenses:
            out.append(pytest.param(lens, id=f"{name}-{lens.n_params}"))
    return out


ENTRIES = _entries()
SIZE = (640, 480)
TARGET = sf.CircleGridTarget(rows=5, cols=7, pitch=0.04, radius=0.01)


def _camera(lens) -> sf.CameraModel:
    """The model's example camera scaled from 1280x960 to 640x480 (pixel scales and centre halved)."""
    p = lens.example_params().astype(float).copy()
    names = lens.param_names
    for n in ("mu", "mv", "u0", "v0"):
        i = names.index(n)
        p[i] = p[i] / 2 if n in ("mu", "mv") else (p[i] + 0.5) / 2 - 0.5
    return sf.CameraModel(lens.name, p, SIZE)


def _rays(cam, n=400, seed=0, frac=0.9):
    """Unit rays inside the camera's valid field and image."""
    rng = np.random.default_rng(seed)
    q = np.stack([rng.uniform(5, SIZE[0] - 6, 4 * n), rng.uniform(5, SIZE[1] - 6, 4 * n)], -1)
    v, ok = cam.unproject_valid(q)
    th = np.arccos(np.clip(v[:, 2], -1, 1))
    ok &= th <= frac * cam.theta_max
    return v[ok][:n]


def _rig(cam, baseline=0.12) -> sf.StereoRig:
    R = sf.rodrigues([0.002, -0.003, 0.001])
    return sf.StereoRig(cam, cam.with_params(cam.params), R, np.array([-baseline, 0.0, 0.0]))


@pytest.mark.parametrize("lens", ENTRIES)
def test_interface_is_complete(lens):
    cam = _camera(lens)
    lo, hi = lens.param_bounds()
    assert lo.shape == hi.shape == (lens.n_params,) and np.all(lo < hi)
    assert len(lens.param_names) == lens.n_params == len(set(lens.param_names))
    p = cam.params
    assert np.all((lo < p) & (p < hi))
    d = lens.to_dict(p)
    assert list(d) == list(lens.param_names)
    np.testing.assert_array_equal(lens.from_dict(d), p)
    with pytest.raises(sf.ModelError):
        lens.from_dict({**d, "bogus": 1.0})
    bad = p.copy()
    bad[lens.param_names.index("mu")] = -1.0
    with pytest.raises(sf.ModelError):
        lens.check_params(bad)
    fx, fy = cam.focal_pixels()
    assert fx > 0 and fy > 0
    r = cam.image_circle_radius()
    assert np.isfinite(r) and r > 0
    # focal_pixels is the scale at the axis: a small angle dt moves the pixel by fx dt
    dt = 1e-6
    q = cam.project(np.array([[0.0, 0.0, 1.0], [np.sin(dt), 0.0, np.cos(dt)]]))
    assert abs((q[1, 0] - q[0, 0]) / dt - fx) < 1e-4 * fx


@pytest.mark.parametrize("lens", ENTRIES)
def test_round_trip_and_jacobians(lens):
    cam = _camera(lens)
    v = _rays(cam)
    assert len(v) >= 100
    q = cam.project(v)
    np.testing.assert_allclose(cam.unproject(q), v, atol=1e-9)
    q1, Jp, Jk, ok = cam.project_jacobians(v)
    q2, Jp2, Jk2, ok2 = cam.project_jacobians(v, with_params=False)
    assert Jk2 is None and np.array_equal(ok, ok2)
    np.testing.assert_allclose(Jp2, Jp, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(q1, q, atol=1e-9)
    h = 1e-6
    for j in range(3):  # d q / d p by central differences
        e = np.zeros(3)
        e[j] = h
        num = (cam.project(v + e) - cam.project(v - e)) / (2 * h)
        np.testing.assert_allclose(Jp[:, :, j], num, rtol=1e-5, atol=1e-4)
    for j, name in enumerate(cam.param_names):  # d q / d params
        hp = 1e-6 * max(1.0, abs(cam.params[j]))
        a, b = cam.params.copy(), cam.params.copy()
        a[j] += hp
        b[j] -= hp
        num = (cam.with_params(a).project(v) - cam.with_params(b).project(v)) / (2 * hp)
        np.testing.assert_allclose(Jk[:, :, j], num, rtol=1e-4, atol=1e-4, err_msg=name)


@pytest.mark.parametrize("lens", ENTRIES)
def test_save_load_and_compare(lens, tmp_path):
    cam = _camera(lens)
    sf.save_camera(cam, tmp_path / "c.json")
    back = sf.load_camera(tmp_path / "c.json")
    assert back == cam
    c = sf.compare_cameras(cam, back, fit_rotation=False, uncertainty=False)
    assert c.max < 1e-9


@pytest.mark.parametrize("lens", ENTRIES)
def test_triangulate_both_methods(lens):
    cam = _camera(lens)
    rig = _rig(cam)
    rng = np.random.default_rng(1)
    v = _rays(cam, 200, frac=0.7)
    X = v * rng.uniform(0.8, 2.0, len(v))[:, None]
    ql, qr = rig.left.project(X, nan_ok=True), rig.right.project(rig.to_right(X), nan_ok=True)
    ok = np.all(np.isfinite(ql), 1) & np.all(np.isfinite(qr), 1)
    assert ok.sum() >= 50
    for method in ("midpoint", "optimal"):
        Y = sf.triangulate(rig, ql[ok], qr[ok], method=method)
        np.testing.assert_allclose(Y, X[ok], atol=1e-6)
        t = sf.triangulate(rig, ql[ok], qr[ok], method=method, return_covariance=True, pixel_sigma=0.1,
                           full_output=True)
        np.testing.assert_allclose(t.points, X[ok], atol=1e-6)
        assert t.covariance is not None and np.all(np.isfinite(t.covariance[t.valid]))


@pytest.mark.parametrize("lens", ENTRIES)
def test_rectify_correct_and_export(lens, tmp_path):
    cam = _camera(lens)
    rig = _rig(cam)
    img = (np.indices(SIZE[::-1]).sum(0) % 64 * 4).astype(np.uint8)
    for kind in ("perspective", "latlon"):
        rect = sf.rectify_rig(rig, kind=kind, fov=60.0 if kind == "perspective" else None)
        left, right = rect.remap(img, img)
        assert left.shape == right.shape and left.size > 0
    out = sf.correct_image(img, cam, "perspective", 60.0)
    assert out is not None
    for fmt in ("opencv", "kalibr", "colmap", "ros"):
        try:
            res = sf.export_camera(cam, fmt, tmp_path / f"{fmt}-{lens.n_params}.txt")
        except sf.InputError as exc:
            assert cam.model in str(exc) or "cannot" in str(exc), str(exc)  # says what the format cannot hold
        else:
            assert res is not None


@pytest.mark.slow
@pytest.mark.parametrize("lens", ENTRIES)
def test_measure_pair_rendered_through_the_model(lens):
    cam = _camera(lens)
    rig = _rig(cam, baseline=0.06)
    R = sf.rodrigues([0.15, -0.1, 0.05])
    c = TARGET.points().mean(0)
    t = np.array([0.03, 0.0, 0.45]) - R @ c
    opt = RenderOptions(noise_sigma=1.0, edge_supersample=4)
    left = render_view(rig.left, TARGET, R, t, opt, seed=1)
    right = render_view(rig.right, TARGET, rig.R @ R, rig.R @ t + rig.t, opt, seed=2)
    m = sf.measure_pair(rig, left, right, TARGET)
    s = m.to_dict()["summary"]
    assert s["n_points"] >= 0.8 * TARGET.rows * TARGET.cols
    assert s["distances"]["mean_abs_mm"] < 0.5


@pytest.mark.slow
@pytest.mark.parametrize("name", ["kannala_brandt_decentered", "kannala_brandt"])
def test_every_cli_verb_with_the_rig(name, tmp_path, capsys):
    """A rig of this model through every verb that takes a rig or camera (the decentred model once
    crashed measurement with a TypeError)."""
    from stereo_fisheye.cli import main

    cam = _camera(sf.get_model(name))
    rig = _rig(cam, baseline=0.06)
    sf.save_rig(rig, tmp_path / "rig.json")
    sf.save_camera(cam, tmp_path / "cam.json")
    sf.save_target(TARGET, tmp_path / "target.yaml")
    pairs = tmp_path / "pairs"
    for side in ("left", "right"):
        (pairs / side).mkdir(parents=True)
    R = sf.rodrigues([0.15, -0.1, 0.05])
    t = np.array([0.03, 0.0, 0.45]) - R @ TARGET.points().mean(0)
    opt = RenderOptions(noise_sigma=1.0, edge_supersample=4)
    for k in range(2):
        Rk = sf.rodrigues([0.0, 0.1 * k, 0.0]) @ R
        sf.write_image(pairs / "left" / f"{k:04d}.png", render_view(rig.left, TARGET, Rk, t, opt, seed=k))
        sf.write_image(pairs / "right" / f"{k:04d}.png",
                       render_view(rig.right, TARGET, rig.R @ Rk, rig.R @ t + rig.t, opt, seed=10 + k))
    L, Rr = str(pairs / "left" / "0000.png"), str(pairs / "right" / "0000.png")
    rigf, tgt = str(tmp_path / "rig.json"), str(tmp_path / "target.yaml")
    runs = [
        ["measure", "--rig", rigf, "--target", tgt, L, Rr, "--json", str(tmp_path / "m.json")],
        ["report", "--rig", rigf, "--target", tgt, "--pairs", str(pairs), "-o", str(tmp_path / "r.html")],
        ["measure-batch", "--rig", rigf, "--target", tgt, "--pairs", str(pairs), "--out", str(tmp_path / "batch"),
         "--workers", "1"],
        ["rectify", "--rig", rigf, L, Rr, "-o", str(tmp_path / "rect")],
        ["rectify", "--rig", rigf, L, Rr, "-o", str(tmp_path / "rect-ll"), "--kind", "latlon"],
        ["correct", "--camera", str(tmp_path / "cam.json"), L, "-o", str(tmp_path / "corrected.png")],
        ["compare", str(tmp_path / "cam.json"), str(tmp_path / "cam.json")],
        ["detect", L, "--target", tgt, "--json", str(tmp_path / "d.json")],
    ]
    for argv in runs:
        rc = main(argv)
        out = capsys.readouterr()
        assert rc == 0, (argv[0], out.err[-500:])
        assert "Traceback" not in out.err
    rc = main(["export", "--format", "opencv", rigf, "-o", str(tmp_path / "rig-opencv.yaml")])
    err = capsys.readouterr().err
    assert rc == 0 or (rc == 2 and err.count("\n") == 1 and "Traceback" not in err), err
    assert sf.read_json(tmp_path / "m.json")["summary"]["n_points"] >= 28
