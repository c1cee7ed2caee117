"""Accuracy reports: aggregation, failures listed, self-contained HTML checked in a real browser, CLI."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.cli import main
from stereo_fisheye.imaging.read import read_image, to_grey, write_image
from stereo_fisheye.synthetic.render import random_board_poses, true_projections

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample"
RIG_FILE = ROOT / "calibration" / "rigs" / "sample_rig.json"
TARGET_FILE = SAMPLE / "target.yaml"


def _chromium() -> str | None:
    for c in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(c)
        if p:
            return p
    return "/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None


def _fake_calibration(rig, target, n=3, seed=0):
    """A duck-typed calibration result (per view residuals and detections) for the figures."""
    rng = np.random.default_rng(seed)
    poses = random_board_poses(target, n, rig, seed=seed)
    sides = {}
    for side, cam in (("left", rig.left), ("right", rig.right)):
        dets, res, per_view = [], [], []
        for k, (R, t) in enumerate(poses):
            Rs, ts = (R, t) if side == "left" else (rig.R @ R, rig.R @ t + rig.t)
            q, vis = true_projections(cam, target, Rs, ts)
            ids = np.flatnonzero(vis)
            dets.append(sf.Detection(q[vis], ids, cam.image_size))
            e = rng.normal(0, 0.05, (ids.size, 2))
            res.append((ids, e))
            per_view.append({"view": f"{k:04d}.png", "index": k, "n": int(ids.size), "rms": float(np.sqrt(np.mean(np.sum(e**2, 1))))})
        sides[side] = SimpleNamespace(camera=cam, detections=dets, residuals=res, per_view=per_view, rms=0.07)
    per_view = [{"view": f"{k:04d}.png", "index": k, "rms_left": sides["left"].per_view[k]["rms"],
                 "rms_right": sides["right"].per_view[k]["rms"]} for k in range(n)]
    return SimpleNamespace(left=sides["left"], right=sides["right"], per_view=per_view, rms=0.07,
                           rig_std=np.full(6, 1e-4))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """Two sample pairs from files, one truth pair (a Measurement), and two bad pairs."""
    rig = sf.load_rig(RIG_FILE)
    target = sf.load_target(TARGET_FILE)
    d = tmp_path_factory.mktemp("pairs")
    bad = d / "corrupt.png"
    bad.write_bytes(b"not an image")
    small = d / "small.png"
    write_image(small, np.zeros((60, 80), np.uint8))
    R, t = random_board_poses(target, 1, rig, seed=4)[0]
    ql, vl = true_projections(rig.left, target, R, t)
    qr, vr = true_projections(rig.right, target, rig.R @ R, rig.R @ t + rig.t)
    ids = np.arange(target.n_points)
    m_truth = sf.measure_pair(rig, sf.Detection(ql[vl], ids[vl], rig.left.image_size),
                              sf.Detection(qr[vr], ids[vr], rig.right.image_size), target, pixel_sigma=0.05,
                              names=("truth-left", "truth-right"))
    pairs = [(SAMPLE / "left" / "0001.png", SAMPLE / "right" / "0001.png"), (bad, SAMPLE / "right" / "0002.png"),
             (small, small), m_truth]
    rep = sf.accuracy_report(rig, pairs, target, calibration=_fake_calibration(rig, target))
    html_path = rep.save_html(d / "report.html")
    json_path = rep.save_json(d / "report.json")
    return SimpleNamespace(rep=rep, html=html_path, json=json_path, dir=d, truth=m_truth, rig=rig, target=target)


def test_aggregation_and_failures(report):
    rep = report.rep
    assert isinstance(rep, sf.Report)
    assert rep.summary["n_pairs"] == 4 and rep.summary["n_measured"] == 2 and rep.summary["n_failed"] == 2
    assert [Path(f["pair"]).name for f in rep.failures] == ["corrupt.png", "small.png"]
    assert "corrupt.png" in rep.failures[0]["error"] and rep.failures[0]["type"] == "FileFormatError"
    assert "80x60" in rep.failures[1]["error"] and rep.failures[1]["type"] == "InputError"
    # the overall figures are those of the pooled distances
    err = np.concatenate([m.distances["error_m"] for m in rep.measurements])
    d = rep.summary["distances"]
    assert d["n"] == err.size
    np.testing.assert_allclose(d["mean_abs_mm"], 1e3 * np.abs(err).mean())
    np.testing.assert_allclose(d["p95_abs_mm"], 1e3 * np.percentile(np.abs(err), 95))
    assert rep.names[-1] == "truth-left" and rep.measurements[-1] is report.truth
    assert len(rep.per_pair) == 2 and rep.per_pair[-1]["max_abs_mm"] < 1.5
    assert rep.calibration["rms_px"] == 0.07 and len(rep.calibration["per_view"]) == 3


def test_figures(report):
    figs = report.rep.build_figures()
    for name in ("histogram", "predicted_vs_observed", "error_vs_length", "per_pair", "projections",
                 "calibration_per_view", "residual_map", "rectified", "board_3d"):
        png, caption = figs[name]
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000 and caption, name
        img = __import__("cv2").imdecode(np.frombuffer(png, np.uint8), 0)
        assert img is not None and img.shape[0] > 200 and img.std() > 5, name


def test_json(report):
    d = json.loads(report.json.read_text())
    assert d["format"] == "stereo-fisheye/accuracy-report"
    assert d["summary"]["n_measured"] == 2 and len(d["failures"]) == 2 and len(d["per_pair"]) == 2
    assert "histogram" in d["figures"] and d["meta"]["tool"].startswith("stereo-fisheye")
    assert d["rig"]["baseline_m"] == pytest.approx(report.rig.baseline)
    # the sample rig carries its joint calibration covariance, and the report says so
    assert d["calibration"]["rig_has_joint_covariance"] is True and report.rig.joint_covariance is not None


def test_html_is_self_contained(report):
    text = report.html.read_text()
    imgs = re.findall(r"<img [^>]*src='([^']*)'", text)
    assert len(imgs) == len(report.rep.figures) >= 9
    assert all(s.startswith("data:image/png;base64,") for s in imgs)
    # nothing that would need the network or another file
    assert not re.search(r"(src|href)\s*=\s*['\"]?(https?:|//|file:)", text)
    assert "url(" not in text and "@import" not in text
    assert "corrupt.png" in text and "small.png" in text  # the failures are listed


PROBE = ("<script>window.addEventListener('load',function(){var im=document.querySelectorAll('img');var ok=0;"
         "im.forEach(function(i){var g=i.complete&&i.naturalWidth>0&&i.naturalHeight>0;"
         "i.setAttribute('data-loaded',g?'yes':'no');if(g)ok++;});document.body.setAttribute('data-images',im.length);"
         "document.body.setAttribute('data-images-loaded',ok);});</script>")


def _browser(args: list[str], tmp: Path) -> subprocess.CompletedProcess:
    exe = _chromium()
    prof = tmp / f"profile{len(list(tmp.glob('profile*')))}"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--no-first-run", "--disable-extensions", f"--user-data-dir={prof}", *args]
    return subprocess.run(cmd, capture_output=True, timeout=120, text=True)


def _loaded(html: str, tmp: Path, name: str) -> tuple[int, int]:
    probe = tmp / name
    probe.write_text(html.replace("</body>", PROBE + "</body>"))
    r = _browser(["--dump-dom", "--virtual-time-budget=15000", probe.as_uri()], tmp)
    m = re.search(r'<body[^>]*data-images="(\d+)"[^>]*data-images-loaded="(\d+)"', r.stdout)
    assert m, (r.returncode, r.stdout[-500:], r.stderr[-2000:])
    return int(m.group(1)), int(m.group(2))


@pytest.mark.skipif(_chromium() is None, reason="chromium is not installed")
def test_html_in_headless_chromium(report, tmp_path):
    """Every figure decodes in a real browser, and the page renders (screenshot)."""
    text = report.html.read_text()
    n, ok = _loaded(text, tmp_path, "probe.html")
    assert n == len(report.rep.figures) and ok == n
    # the probe can fail: a figure with a broken payload is reported as not loaded
    broken = text.replace("src='data:image/png;base64,iVBOR", "src='data:image/png;base64,AAAA", 1)
    n2, ok2 = _loaded(broken, tmp_path, "broken.html")
    assert n2 == n and ok2 == n - 1
    shot = tmp_path / "shot.png"
    r = _browser([f"--screenshot={shot}", "--window-size=1200,2600", "--hide-scrollbars", report.html.as_uri()], tmp_path)
    assert shot.exists(), r.stderr[-2000:]
    img = read_image(shot)
    assert img.shape[:2] == (2600, 1200)
    grey = to_grey(img)
    # a rendered report: mostly white page, with text and plots (many distinct grey levels)
    assert np.median(grey) > 200 and len(np.unique(grey)) > 100 and grey.std() > 20
    if os.environ.get("SF_KEEP_SCREENSHOT"):
        shutil.copy(shot, os.environ["SF_KEEP_SCREENSHOT"])


def test_report_bad_input(report):
    rig, target = report.rig, report.target
    with pytest.raises(sf.InputError, match="StereoRig"):
        sf.accuracy_report(rig.left, [], target)
    with pytest.raises(sf.InputError, match="target"):
        sf.accuracy_report(rig, [], "t.yaml")
    with pytest.raises(sf.InputError, match="sequence"):
        sf.accuracy_report(rig, 5, target)
    with pytest.raises(sf.InputError, match="names"):
        sf.accuracy_report(rig, [report.truth], target, names=["a", "b"])
    with pytest.raises(sf.InputError, match="pair 0"):
        sf.accuracy_report(rig, [42], target)
    empty = sf.accuracy_report(rig, [], target)
    assert empty.summary["n_measured"] == 0 and "No pair could be measured" in empty.html()


def test_cli_report(tmp_path, capsys):
    d = tmp_path / "cap"
    (d / "left").mkdir(parents=True)
    (d / "right").mkdir()
    shutil.copy(SAMPLE / "left" / "0003.png", d / "left" / "left0003.png")
    shutil.copy(SAMPLE / "right" / "0003.png", d / "right" / "right0003.png")
    (d / "left" / "left0005.png").write_bytes(b"garbage")
    shutil.copy(SAMPLE / "right" / "0001.png", d / "right" / "right0005.png")
    shutil.copy(SAMPLE / "left" / "0001.png", d / "left" / "left0009.png")  # no partner
    out = tmp_path / "rep.html"
    rc = main(["report", "--rig", str(RIG_FILE), "--target", str(TARGET_FILE), "--pairs", str(d), "-o", str(out),
               "--no-rectified", "--no-collinearity"])
    cap = capsys.readouterr()
    assert rc == 0
    assert "2 pairs by names differing only in a left/right word" in cap.out and "left0009.png" in cap.out
    assert "1 of 2 pairs measured" in cap.out
    assert "skipped" in cap.err and "left0005.png" in cap.err
    assert out.exists() and (tmp_path / "rep.json").exists()
    d2 = json.loads((tmp_path / "rep.json").read_text())
    assert d2["pairing"]["unmatched_left"] == ["left0009.png"] and d2["summary"]["n_failed"] == 1
    # a folder without left/ and right/
    rc = main(["report", "--rig", str(RIG_FILE), "--target", str(TARGET_FILE), "--pairs", str(tmp_path), "-o",
               str(tmp_path / "x.html")])
    assert rc == 2 and "left/ and right/" in capsys.readouterr().err
    # refuses to write over an input
    rc = main(["report", "--rig", str(RIG_FILE), "--target", str(TARGET_FILE), "--pairs", str(d), "-o", str(RIG_FILE)])
    assert rc == 2 and "one of the inputs" in capsys.readouterr().err
