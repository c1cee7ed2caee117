"""Batch measurement on Dask: every pair measured once, results reusable, failures recorded, interruptions
(SIGINT of the command, SIGKILL of a worker) lose nothing, bad input refused clearly."""

from __future__ import annotations

import functools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import stereo_fisheye as sf
from stereo_fisheye.cli import main as cli_main
from stereo_fisheye.errors import InputError, MeasurementError
from stereo_fisheye.imaging.read import read_image, write_image
from stereo_fisheye.io.files import write_text
from stereo_fisheye.measure.batch.cluster import connect, default_workers, local_cluster
from stereo_fisheye.measure.batch.records import FINAL_FAILURES, LOCK, rig_fingerprint
from stereo_fisheye.measure.batch.run import _chunks, measure_batch
from stereo_fisheye.measure.batch.worker import _WORKER_INPUTS, _failure, _figures, _Job
from stereo_fisheye.synthetic.render import make_rig

distributed = pytest.importorskip("distributed")

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.012)
SIZE = (64, 48)


# -- a stand-in for measure_pair: reads both images (so corrupt files fail as they would), and its
# figures are known functions of the pixels -------------------------------------------------------


class FakeMeasurement:
    def __init__(self, d: dict):
        self._d = d

    def to_dict(self) -> dict:
        return self._d

    def save_ply(self, path) -> None:
        pts = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]])
        body = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in pts)
        write_text(path, f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\n"
                       f"property float y\nproperty float z\nend_header\n{body}\n")


def expected_figures(left, right) -> dict:
    a = read_image(left, grey=True).astype(float)
    b = read_image(right, grey=True).astype(float)
    return {"mean_left": float(a.mean()), "mean_right": float(b.mean()),
            "distances": {"rms_mm": float(abs(a.mean() - b.mean()))}, "n_points": int(a.size)}


def fake_measure(rig, left, right, target, delay: float = 0.0):
    assert isinstance(rig, sf.StereoRig) and isinstance(target, sf.CircleGridTarget)
    if (Path(left).parent / "EXPLODE").exists():
        raise RuntimeError("an unexpected bug")
    if (Path(left).parent / f"CRASH-{Path(left).stem}").exists():
        os._exit(3)  # the worker process dies
    a = read_image(left, grey=True)
    if a.std() < 1:
        raise MeasurementError(f"{left}: no target in view")
    if delay:
        time.sleep(delay)
    return FakeMeasurement(expected_figures(left, right))


def _rig(seed=3):
    return make_rig("equisolid", 185, SIZE, 0.12, seed=seed)


def _pairs(folder: Path, n: int, seed: int = 0, start: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    for i in range(start, start + n):
        for side in ("left", "right"):
            img = rng.integers(0, 255, size=(SIZE[1], SIZE[0]), dtype=np.uint8)
            write_image(folder / side / f"{i:04d}.png", img)
    return folder


@pytest.fixture(scope="module")
def cluster_client():
    import dask

    # the scheduler gives up on a task at the first death of its worker, so that a pair that kills its
    # worker ends fast (and the batch's own retry of lost pairs is what brings the others through)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        cluster, cl = local_cluster(2)
    yield cluster, cl
    cl.close()
    cluster.close()


@pytest.fixture
def client(cluster_client):
    return cluster_client[1]


def _two_workers(cluster_client):
    """Make sure both workers run (after tests that killed some)."""
    cluster, cl = cluster_client
    cluster.scale(2)
    cl.wait_for_workers(2, timeout=120)
    return cl


def run(rig, pairs, out, client, **kw):
    kw.setdefault("measure_fn", fake_measure)
    return sf.measure_batch(rig, pairs, TARGET, client, out_dir=out, **kw)


def _results(out: Path) -> dict[str, dict]:
    """The pair records of an output folder (not the measurement files beside them)."""
    return {f.stem: json.loads(f.read_text()) for f in sorted((out / "pairs").glob("*.json"))
            if not f.name.endswith(".measurement.json")}


def _measurement(out: Path, pid: str) -> dict:
    return json.loads((out / "pairs" / f"{pid}.measurement.json").read_text())


# -- the normal run ------------------------------------------------------------------------------


def test_every_pair_measured_once_with_summary_csv_and_report(tmp_path, client):
    pairs = _pairs(tmp_path / "survey", 6)
    rig = _rig()
    seen = []
    res = run(rig, pairs, tmp_path / "out", client, ply=True, full=True, progress=lambda s: seen.append(
        (s.done, s.failed, s.remaining)))
    assert res.counts == {"total": 6, "ok": 6, "failed": 0, "measured": 6, "skipped": 0}
    assert seen[0] == (0, 0, 6) and seen[-1] == (6, 0, 0)
    got = _results(tmp_path / "out")
    assert sorted(got) == [f"{i:04d}" for i in range(6)]
    for pid, rec in got.items():
        want = expected_figures(pairs / "left" / f"{pid}.png", pairs / "right" / f"{pid}.png")
        assert rec["status"] == "ok" and _measurement(tmp_path / "out", pid) == want
        assert rec["figures"] == {"mean_left": want["mean_left"], "mean_right": want["mean_right"],
                                  "distances.rms_mm": want["distances"]["rms_mm"], "n_points": want["n_points"]}
        assert rec["rig_fingerprint"] == rig_fingerprint(rig)
        assert rec["inputs"]["left"]["size"] == (pairs / "left" / f"{pid}.png").stat().st_size
        ply = tmp_path / "out" / rec["outputs"]["ply"]["path"]
        assert ply.read_text().startswith("ply\n")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["counts"]["ok"] == 6 and summary["pairing_rule"] == "equal names"
    assert [r["pair"] for r in summary["pairs"]] == [f"{i:04d}" for i in range(6)]
    assert res.rows == summary["pairs"] and res.failures == [] and res.flagged == []
    lines = (tmp_path / "out" / "summary.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert len(lines) == 7 and "distances.rms_mm" in header and "mean_left" in header
    row = dict(zip(header, lines[3].split(",")))
    assert float(row["mean_left"]) == pytest.approx(got["0002"]["figures"]["mean_left"])
    html = (tmp_path / "out" / "report.html").read_text()
    assert "0005" in html and "distances.rms_mm" in html and html.rstrip().endswith("</html>")
    man = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert man["rig_fingerprint"] == rig_fingerprint(rig) and sf.StereoRig.from_dict(man["rig"]).baseline > 0
    # no temporary files, no lock left behind
    assert not list((tmp_path / "out").rglob(".*"))


def test_summary_rows_are_spooled_not_kept(tmp_path):
    """The client's share of a batch is flat in the number of pairs: the rows go to a spool on disk
    (read back in any order, the file gone on close) and the summaries' statistics keep 8 bytes per
    figure, not the rows; the streamed summary files equal the ones made from a list of the rows."""
    import tracemalloc

    from stereo_fisheye.io.files import JsonSpool
    from stereo_fisheye.measure.batch.records import (RowStats, _csv_chunks, _csv_text, report_html,
                                                      report_html_chunks, summary_json_chunks)

    def row(i):
        r = {"pair": f"{i:05d}", "status": "ok" if i % 50 else "failed", "left": f"{i:05d}.png", "elapsed_s": 0.1}
        r.update({f"figure.{k}": float(i + k) for k in range(60)})
        return r

    n = 3000
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    spool = JsonSpool(tmp_path, "rows")
    for i in reversed(range(n)):
        spool.put(f"{i:05d}", row(i))
    stats = RowStats(spool.iter(f"{i:05d}" for i in range(n)))
    held = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    # a row is ~9 KB as a Python dict; what stays is the offsets, 60 figures x 8 bytes and the failures
    print(f"held {held / n:.0f} B per row")
    assert held < n * (60 * 8 + 400) + len(stats.failed) * 12000, held
    assert spool.get("00007") == row(7) and len(stats.failed) == n // 50
    rows = [row(i) for i in range(n)]
    head = {"counts": {"total": n}}
    ids = [f"{i:05d}" for i in range(n)]
    assert json.loads("".join(summary_json_chunks(head, spool.iter(ids)))) == {**head, "pairs": rows}
    assert "".join(_csv_chunks(stats.columns, spool.iter(ids))) == _csv_text(rows)
    assert "".join(report_html_chunks(head, stats, spool.iter(ids))) == report_html({**head, "pairs": rows})
    path = spool.path
    assert path.name.startswith(".rows.") and path.name.endswith(".part")  # a killed run's leftover is removed
    spool.close()
    assert not path.exists()


def test_rig_fingerprint_ignores_provenance_but_not_numbers(tmp_path):
    rig = _rig()
    sf.save_rig(rig, tmp_path / "a.json", note="first")
    again = sf.load_rig(tmp_path / "a.json")
    assert again.meta and rig_fingerprint(again) == rig_fingerprint(rig)
    other = sf.StereoRig(rig.left, rig.right, rig.R, rig.t * 1.0001)
    assert rig_fingerprint(other) != rig_fingerprint(rig)


def test_rerun_reuses_complete_results_and_redoes_stale_ones(tmp_path, client):
    pairs = _pairs(tmp_path / "survey", 6)
    out = tmp_path / "out"
    rig = _rig()
    run(rig, pairs, out, client, ply=True, full=True)
    before = _results(out)
    res = run(rig, pairs, out, client, ply=True, full=True)
    assert res.counts["measured"] == 0 and res.counts["skipped"] == 6 and res.counts["ok"] == 6
    assert _results(out) == before  # not rewritten
    # a changed image, a lost PLY, a truncated result, a stray temporary from a killed write
    img = read_image(pairs / "left" / "0001.png")
    write_image(pairs / "left" / "0001.png", 255 - img)
    (out / "pairs" / "0002.ply").unlink()
    p3 = out / "pairs" / "0003.json"
    p3.write_text(p3.read_text()[:50])
    (out / "pairs" / ".0004.json.abc.part").write_text("{")
    (out / "pairs" / "0005.measurement.json").unlink()
    res = run(rig, pairs, out, client, ply=True, full=True)
    assert res.counts["measured"] == 4 and res.counts["skipped"] == 2
    after = _results(out)
    assert _measurement(out, "0001") == expected_figures(pairs / "left" / "0001.png", pairs / "right" / "0001.png")
    assert after["0001"]["figures"] != before["0001"]["figures"]
    for pid in ("0000", "0004"):
        assert after[pid] == before[pid]
    assert (out / "pairs" / "0002.ply").exists() and after["0003"]["status"] == "ok"
    assert _measurement(out, "0005") == expected_figures(pairs / "left" / "0005.png", pairs / "right" / "0005.png")
    assert not list(out.rglob(".*.part"))
    # asking for a PLY that was not made before re-measures; other measurement options too
    res = run(rig, pairs, tmp_path / "out2", client)
    assert run(rig, pairs, tmp_path / "out2", client, ply=True).counts["measured"] == 6
    assert run(rig, pairs, tmp_path / "out2", client, measure_kw={"delay": 0.0}).counts["measured"] == 6


def test_a_finished_batch_run_again_starts_no_cluster(tmp_path, client, monkeypatch):
    """A rerun with nothing to do decides from the result files alone: no cluster is started (it
    used to cost ~3 s), no scheduler contacted, and the results are reused."""
    from stereo_fisheye.measure.batch import run as batch_run

    pairs = _pairs(tmp_path / "survey", 3)
    out = tmp_path / "out"
    rig = _rig()
    run(rig, pairs, out, client)

    def no_cluster(*a, **k):
        raise AssertionError("a cluster was started for a batch with nothing to do")

    monkeypatch.setattr(batch_run, "local_cluster", no_cluster)
    monkeypatch.setattr(batch_run, "connect", no_cluster)
    res = sf.measure_batch(rig, pairs, TARGET, out_dir=out, measure_fn=fake_measure)
    assert res.counts["measured"] == 0 and res.counts["skipped"] == 3 and res.workers == 0
    res = sf.measure_batch(rig, pairs, TARGET, out_dir=out, measure_fn=fake_measure, scheduler="tcp://127.0.0.1:1")
    assert res.counts["skipped"] == 3
    write_image(pairs / "left" / "0001.png", 255 - read_image(pairs / "left" / "0001.png"))  # now there is work
    with pytest.raises(AssertionError, match="a cluster was started"):
        sf.measure_batch(rig, pairs, TARGET, out_dir=out, measure_fn=fake_measure)


def test_failing_pairs_are_recorded_and_do_not_stop_the_batch(tmp_path, client):
    pairs = _pairs(tmp_path / "survey", 5)
    (pairs / "left" / "0001.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")  # corrupt
    write_image(pairs / "left" / "0002.png", np.full((SIZE[1], SIZE[0]), 128, np.uint8))  # no target
    (pairs / "right" / "0003.png").write_bytes(b"")  # empty
    out = tmp_path / "out"
    res = run(_rig(), pairs, out, client)
    assert res.counts == {"total": 5, "ok": 2, "failed": 3, "measured": 5, "skipped": 0}
    fails = {r["pair"]: r for r in res.failures}
    assert sorted(fails) == ["0001", "0002", "0003"]
    assert fails["0001"]["failure_type"] == "FileFormatError" and "0001.png" in fails["0001"]["reason"]
    assert fails["0002"]["failure_type"] == "MeasurementError" and "no target" in fails["0002"]["reason"]
    assert fails["0003"]["failure_type"] == "FileFormatError" and "empty" in fails["0003"]["reason"]
    assert all(r["failure_kind"] == "input" for r in fails.values())
    assert "no target in view" in (out / "report.html").read_text()
    assert "MeasurementError" in (out / "summary.csv").read_text()
    # their own fault: not retried for unchanged inputs, unless asked
    assert run(_rig(), pairs, out, client).counts["measured"] == 0
    assert run(_rig(), pairs, out, client, retry_failed=True).counts["measured"] == 3
    # an unexpected exception is recorded as "error" and retried by the next run
    (pairs / "left" / "EXPLODE").write_text("")
    res = run(_rig(), pairs, tmp_path / "out2", client)
    assert {r["failure_kind"] for r in res.failures} == {"error"} and res.counts["failed"] == 5
    assert "RuntimeError" in _results(tmp_path / "out2")["0000"]["failure"]["traceback"]
    (pairs / "left" / "EXPLODE").unlink()
    res = run(_rig(), pairs, tmp_path / "out2", client)
    assert res.counts["measured"] == 5 and res.counts["ok"] == 2


def test_a_pair_that_kills_its_worker_is_recorded_as_worker_lost(tmp_path, client):
    pairs = _pairs(tmp_path / "survey", 3)
    (pairs / "left" / "CRASH-0001").write_text("")
    res = run(_rig(), pairs, tmp_path / "out", client)
    assert res.counts["ok"] == 2
    (fail,) = res.failures
    assert fail["pair"] == "0001" and fail["failure_kind"] == "worker-lost" and fail["failure_type"] == "KilledWorker"
    (pairs / "left" / "CRASH-0001").unlink()
    res = run(_rig(), pairs, tmp_path / "out", client)  # retried
    assert res.counts["measured"] == 1 and res.all_ok


def test_sigkill_of_a_worker_mid_batch_loses_and_duplicates_nothing(tmp_path, cluster_client):
    n = 16
    pairs = _pairs(tmp_path / "survey", n)
    out = tmp_path / "out"
    client = _two_workers(cluster_client)
    box: dict = {}

    def go():
        try:
            box["res"] = run(_rig(), pairs, out, client, measure_kw={"delay": 0.15})
        except BaseException as exc:  # pragma: no cover - reported below
            box["exc"] = exc

    th = threading.Thread(target=go)
    th.start()
    deadline = time.time() + 30
    while len(list((out / "pairs").glob("*.json"))) < 3 and time.time() < deadline:
        time.sleep(0.02)
    victim = sorted(client.run(os.getpid).values())[0]
    os.kill(victim, signal.SIGKILL)
    th.join(60)
    assert not th.is_alive() and "exc" not in box, box.get("exc")
    # the killed worker's pair was either re-run on another worker or recorded as lost: rerun finishes it
    res = run(_rig(), pairs, out, client, measure_kw={"delay": 0.15})
    assert res.counts["ok"] == n and res.counts["total"] == n
    got = _results(out)
    assert sorted(got) == [f"{i:04d}" for i in range(n)]  # exactly one result per pair
    assert all(r["status"] == "ok" for r in got.values())
    assert not list(out.rglob(".*.part"))
    assert victim not in client.run(os.getpid).values()


SAMPLE = Path(__file__).resolve().parent.parent / "data" / "sample"


def _sample_copies(folder: Path, copies: int) -> Path:
    """The embedded sample pairs (800x600, 185 deg equisolid rig) copied ``copies`` times."""
    import shutil

    k = 0
    for _ in range(copies):
        for i in range(4):
            for side in ("left", "right"):
                (folder / side).mkdir(parents=True, exist_ok=True)
                shutil.copy(SAMPLE / side / f"{i:04d}.png", folder / side / f"{k:04d}.png")
            k += 1
    return folder


@pytest.fixture(scope="module")
def sample_rig():
    return sf.load_rig(SAMPLE / "true_rig.json")


def test_real_measure_pair_in_the_batch_equals_calling_it_directly(tmp_path, client, sample_rig):
    target = sf.load_target(SAMPLE / "target.yaml")
    blank = tmp_path / "blank.png"
    write_image(blank, np.full((600, 800), 200, np.uint8))
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes((SAMPLE / "right" / "0003.png").read_bytes()[:3000])  # truncated
    pairs = [(SAMPLE / "left" / "0000.png", SAMPLE / "right" / "0000.png"),
             (SAMPLE / "left" / "0001.png", SAMPLE / "right" / "0001.png"),
             (blank, SAMPLE / "right" / "0002.png"),
             (SAMPLE / "left" / "0003.png", corrupt)]
    res = sf.measure_batch(sample_rig, pairs, target, client, out_dir=tmp_path / "out", ply=True, full=True)
    assert res.counts == {"total": 4, "ok": 2, "failed": 2, "measured": 4, "skipped": 0}
    fails = {r["pair"]: r for r in res.failures}
    assert fails["blank"]["failure_type"] == "MeasurementError" and "not in view" in fails["blank"]["reason"]
    assert fails["0003"]["failure_type"] == "FileFormatError" and "corrupt.png" in fails["0003"]["reason"]
    for pid in ("0000", "0001"):
        m = sf.measure_pair(sample_rig, str(SAMPLE / "left" / f"{pid}.png"), str(SAMPLE / "right" / f"{pid}.png"),
                            target)
        want = _figures(m.to_dict())
        row = next(r for r in res.rows if r["pair"] == pid)
        for k, v in want.items():
            assert row[k] == (pytest.approx(v, rel=1e-9, abs=1e-12) if isinstance(v, float) else v), k
        assert row["distances.mean_abs_mm"] < 0.5  # the true rig measures the board to a fraction of a mm
        stored = _measurement(tmp_path / "out", pid)
        assert stored["format"] == "stereo-fisheye/measurement"
        assert np.allclose(stored["points"]["xyz_m"], m.points, rtol=0, atol=1e-12)
        pts = _results(tmp_path / "out")[pid]["points"]
        assert pts["ids"] == m.ids.tolist() and np.allclose(pts["xyz_m"], m.points, rtol=0, atol=1e-12)
        assert np.allclose(pts["std_m"], m.point_std(), rtol=1e-9)
        ply = (tmp_path / "out" / "pairs" / f"{pid}.ply").read_bytes()
        assert ply.startswith(b"ply") and f"element vertex {len(m)}".encode() in ply


def test_rectified_images_are_the_rigs_rectification(tmp_path, client, sample_rig):
    target = sf.load_target(SAMPLE / "target.yaml")
    pairs = [(SAMPLE / "left" / f"{i:04d}.png", SAMPLE / "right" / f"{i:04d}.png") for i in (0, 1)]
    kw = {"measure_fn": fake_measure, "device": "cpu", "rectified": True}
    res = sf.measure_batch(sample_rig, pairs, target, client, out_dir=tmp_path / "cv", **kw)
    assert res.all_ok
    rect = sf.rectify_rig(sample_rig)
    for pid, (lp, rp) in zip(("0000", "0001"), pairs):
        a, b = rect.remap(read_image(lp), read_image(rp))
        assert np.array_equal(read_image(tmp_path / "cv" / "rectified" / "left" / f"{pid}.png"), a)
        assert np.array_equal(read_image(tmp_path / "cv" / "rectified" / "right" / f"{pid}.png"), b)
    # other rectification options make the rectified images stale, not the measurements
    assert sf.measure_batch(sample_rig, pairs, target, client, out_dir=tmp_path / "cv", **kw).counts["skipped"] == 2
    res = sf.measure_batch(sample_rig, pairs, target, client, out_dir=tmp_path / "cv", rectify_kw={"fov": 90.0}, **kw)
    assert res.counts["measured"] == 2
    assert read_image(tmp_path / "cv" / "rectified" / "left" / "0000.png").shape != a.shape
    kw.pop("device")
    with pytest.raises(InputError, match="no CUDA device"):
        sf.measure_batch(sample_rig, pairs, target, client, out_dir=tmp_path / "gpu", device="cuda", **kw)
    with pytest.raises(InputError, match="rectify_backend"):
        sf.measure_batch(sample_rig, pairs, target, client, out_dir=tmp_path / "x", rectify_backend="vulkan", **kw)


@pytest.mark.slow  # imports torch in the workers
def test_batched_torch_rectification_agrees_with_opencv(tmp_path, client, sample_rig):
    pytest.importorskip("kornia")
    target = sf.load_target(SAMPLE / "target.yaml")
    pairs = [(SAMPLE / "left" / f"{i:04d}.png", SAMPLE / "right" / f"{i:04d}.png") for i in (0, 1)]
    # both pairs in one task, resampled in one call of the torch path, as on a GPU (here on the CPU)
    res = sf.measure_batch(sample_rig, pairs, target, client, out_dir=tmp_path / "torch", rectify_backend="torch",
                           chunk_size=2, measure_fn=fake_measure, device="cpu", rectified=True)
    assert res.all_ok
    rect = sf.rectify_rig(sample_rig)
    for pid, (lp, rp) in zip(("0000", "0001"), pairs):
        for side, cv in zip(("left", "right"), rect.remap(read_image(lp), read_image(rp))):
            th = read_image(tmp_path / "torch" / "rectified" / side / f"{pid}.png").astype(int)
            ok = rect.valid[side]
            assert cv.shape == th.shape and np.abs(cv.astype(int) - th)[ok].max() <= 1  # interpolation tolerance
            assert np.abs(cv.astype(int) - th)[ok].mean() < 0.1


def test_sigint_of_the_command_mid_batch_then_rerun_completes(tmp_path, client, sample_rig):
    n = 16  # the interrupt lands mid-batch (a pair takes ~0.1 s)
    pairs = _sample_copies(tmp_path / "survey", n // 4)
    out = tmp_path / "out"
    argv = ["measure-batch", "--rig", str(SAMPLE / "true_rig.json"), "--target", str(SAMPLE / "target.yaml"),
            "--pairs", str(pairs), "--out", str(out), "--workers", "1"]
    code = "import sys; from stereo_fisheye.cli import main; sys.exit(main(sys.argv[1:]))"
    # the default SIGINT disposition in the child, as a user's terminal gives it: a test run started in the
    # background of a non-interactive shell ignores SIGINT, and children inherit that (Python then keeps it)
    proc = subprocess.Popen([sys.executable, "-c", code, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 60
        while len(_results(out)) < 2 and time.time() < deadline and proc.poll() is None:
            time.sleep(0.01)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:  # pragma: no cover
            proc.kill()
    assert proc.returncode == 130, err
    assert "measure-batch: interrupted" in err
    first = _results(out)
    assert 2 <= len(first) < n  # stopped half-way, and what was written is there
    assert all(r["status"] == "ok" for r in first.values())
    assert not (out / LOCK).exists()
    # rerun (here through the API on another cluster): only the rest is measured
    res = sf.measure_batch(sample_rig, pairs, sf.load_target(SAMPLE / "target.yaml"), client, out_dir=out)
    assert res.counts["skipped"] == len(first) and res.counts["measured"] == n - len(first)
    got = _results(out)
    assert sorted(got) == [f"{i:04d}" for i in range(n)] and all(r["status"] == "ok" for r in got.values())
    for pid, rec in first.items():
        assert got[pid] == rec
    assert not list(out.rglob(".*.part"))
    assert all(len(r["points"]["ids"]) == r["figures"]["n_points"] for r in got.values())


# -- the command line -----------------------------------------------------------------------------


@pytest.fixture
def cli_with_fake(monkeypatch, client):
    monkeypatch.setattr(sf, "measure_batch", functools.partial(measure_batch, measure_fn=fake_measure,
                                                              client=client))


def test_cli_measures_and_reports(tmp_path, cli_with_fake, capsys):
    pairs = _pairs(tmp_path / "survey", 3)
    write_image(pairs / "left" / "0002.png", np.zeros((SIZE[1], SIZE[0]), np.uint8))
    sf.save_rig(_rig(), tmp_path / "rig.json")
    sf.save_target(TARGET, tmp_path / "t.yaml")
    argv = ["measure-batch", "--rig", str(tmp_path / "rig.json"), "--target", str(tmp_path / "t.yaml"),
            "--pairs", str(pairs), "--out", str(tmp_path / "out"), "--ply", "--quiet"]
    assert cli_main(argv) == 1  # one pair failed
    text = capsys.readouterr().out
    assert "failed: 0002: MeasurementError" in text and "summary.csv" in text
    assert sorted(_results(tmp_path / "out")) == ["0000", "0001", "0002"]
    assert cli_main(argv) == 1  # the rerun reuses everything, and still reports the failure
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["pairs", "ok", "failed", "measured", "now", "reused", "workers", "pairs/s"]
    assert lines[2].split() == ["3", "2", "1", "0", "3", "2", "-"]


def test_cli_on_an_existing_scheduler_with_the_real_measurement(tmp_path, cluster_client, capsys):
    cluster, client = cluster_client
    pairs = tmp_path / "survey"
    for side in ("left", "right"):
        (pairs / side).mkdir(parents=True)
        (pairs / side / f"cam_{side}_07.png").write_bytes((SAMPLE / side / "0001.png").read_bytes())
    argv = ["measure-batch", "--rig", str(SAMPLE / "true_rig.json"), "--target", str(SAMPLE / "target.yaml"),
            "--pairs", str(pairs), "--out", str(tmp_path / "out"), "--scheduler", cluster.scheduler_address,
            "--ply"]
    assert cli_main(argv) == 0
    out = capsys.readouterr().out
    assert "failed" not in out.split("\n", 3)[-1] and "report.html" in out
    (rec,) = _results(tmp_path / "out").values()
    assert rec["pair"] == "cam_left_07" and rec["inputs"]["right"]["name"] == "cam_right_07.png"
    assert rec["figures"]["distances.mean_abs_mm"] < 0.5 and rec["figures"]["n_points"] > 40
    assert not (tmp_path / "out" / "pairs" / "cam_left_07.measurement.json").exists()  # without --full
    m = sf.measure_pair(sf.load_rig(SAMPLE / "true_rig.json"), str(SAMPLE / "left" / "0001.png"),
                        str(SAMPLE / "right" / "0001.png"), sf.load_target(SAMPLE / "target.yaml"))
    assert rec["points"]["ids"] == m.ids.tolist()
    assert np.allclose(rec["points"]["xyz_m"], m.points, rtol=0, atol=1e-12)
    assert rec["figures"]["distances.mean_abs_mm"] == pytest.approx(m.summary["distances"]["mean_abs_mm"], rel=1e-9)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["pairing_rule"] == "names differing only in a left/right word"
    # the batch's plugin (rig and target) left the shared cluster with the batch
    assert not [k for k in client.run(lambda: list(_WORKER_INPUTS)).values() if k]


def test_failure_kinds():
    assert _failure(sf.MeasurementError("no target"))["kind"] == "input"
    assert _failure(sf.FileFormatError("corrupt"))["kind"] == "input"
    assert _failure(PermissionError(13, "Permission denied"))["kind"] == "io"
    f = _failure(ZeroDivisionError("bug"))
    assert f["kind"] == "error" and "ZeroDivisionError" in f["traceback"]
    assert FINAL_FAILURES == ("input",)


def test_default_chunks_are_guided():
    def job(rectified, device):
        return _Job(key="k", out_dir="/tmp", rig_fp="r", settings_fp="s", ply=False, full=False,
                      rectified=rectified, device=device, rectify_backend=None, rectify_kw={}, rectify_fp="x",
                      measure_kw={}, measure_fn=None, made_by="t")

    cpu = job(True, "cpu")
    for n, threads in [(0, 2), (1, 2), (10, 2), (120, 2), (120, 1), (1000, 8), (37, 3)]:
        todo = list(range(n))
        chunks = _chunks(todo, threads, cpu)
        assert [p for c in chunks for p in c] == todo  # every pair once, in order
        sizes = [len(c) for c in chunks]
        assert all(a >= b for a, b in zip(sizes, sizes[1:])), sizes  # large first
        assert all(1 <= s <= 8 for s in sizes)
        if n:
            # at the end single pairs; a task never takes more than a (2 x threads)-th of what is left
            assert sizes[-1] == 1
            left = n - np.cumsum([0] + sizes[:-1])
            assert all(s <= max(1, r // (2 * threads)) for s, r in zip(sizes, left))
    assert [len(c) for c in _chunks(list(range(120)), 2, cpu)][:11] == [8] * 11
    assert len(_chunks(list(range(120)), 2, cpu)) < 30  # fewer tasks than 120 / 4
    assert [len(c) for c in _chunks(list(range(10)), 2, job(True, "cuda"))] == [8, 2]
    assert [len(c) for c in _chunks(list(range(10)), 2, cpu, chunk_size=3)] == [3, 3, 3, 1]
    assert _chunks(list(range(10)), 2, job(False, "cuda")) == _chunks(list(range(10)), 2, cpu)


def test_cli_bad_options(tmp_path, capsys):
    pairs = _pairs(tmp_path / "survey", 1)
    sf.save_rig(_rig(), tmp_path / "rig.json")
    sf.save_target(TARGET, tmp_path / "t.yaml")
    base = ["measure-batch", "--rig", str(tmp_path / "rig.json"), "--target", str(tmp_path / "t.yaml"),
            "--pairs", str(pairs), "--out", str(tmp_path / "out")]
    assert cli_main(base + ["--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
    assert cli_main(base + ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "cannot be combined" in capsys.readouterr().err


# -- bad input ----------------------------------------------------------------------------------


def test_unmatched_names_are_refused_or_listed(tmp_path, client):
    pairs = _pairs(tmp_path / "survey", 3)
    write_image(pairs / "left" / "0099.png", np.zeros((4, 4), np.uint8))
    with pytest.raises(InputError, match=r"3 pairs by equal names; no partner: \['0099\.png'\] \(left\)"):
        run(_rig(), pairs, tmp_path / "out", client)
    assert not (tmp_path / "out").exists()
    res = run(_rig(), pairs, tmp_path / "out", client, allow_unmatched=True)
    assert res.counts["ok"] == 3 and res.unmatched == {"left": ["0099.png"], "right": []}
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["unmatched"]["left"] == ["0099.png"]
    assert "0099.png" in (tmp_path / "out" / "report.html").read_text()


def test_pairs_folder_and_list_errors(tmp_path, client):
    (tmp_path / "nope").mkdir()
    with pytest.raises(sf.FileFormatError, match="left/ and right/"):
        run(_rig(), tmp_path / "nope", tmp_path / "out", client)
    with pytest.raises(sf.FileFormatError, match="not a folder"):
        run(_rig(), tmp_path / "missing", tmp_path / "out", client)
    with pytest.raises(InputError, match="no pairs"):
        run(_rig(), [], tmp_path / "out", client)
    a = tmp_path / "a.png"
    with pytest.raises(InputError, match="listed twice"):
        run(_rig(), [(a, a), (a, a)], tmp_path / "out", client)
    with pytest.raises(InputError, match="sequence of"):
        run(_rig(), [1, 2], tmp_path / "out", client)
    with pytest.raises(InputError, match="out_dir is needed"):
        sf.measure_batch(_rig(), [(a, a)], TARGET, client)
    with pytest.raises(InputError, match="StereoRig"):
        run(object(), [(a, a)], tmp_path / "out", client)
    with pytest.raises(InputError, match="chunk_size"):
        run(_rig(), [(a, a)], tmp_path / "out", client, chunk_size=0)
    with pytest.raises(InputError, match="device"):
        run(_rig(), [(a, a)], tmp_path / "out", client, device="tpu")
    with pytest.raises(InputError, match="not both"):
        run(_rig(), [(a, a)], tmp_path / "out", client, scheduler="tcp://127.0.0.1:1")
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="not a folder"):
        run(_rig(), [(a, a)], tmp_path / "file", client)


def test_missing_image_on_the_worker_is_a_recorded_failure(tmp_path, client):
    pairs = _pairs(tmp_path / "survey", 2)
    res = run(_rig(), [(pairs / "left" / "0000.png", pairs / "right" / "0000.png"),
                       (pairs / "left" / "0001.png", tmp_path / "gone.png")], tmp_path / "out", client)
    (fail,) = res.failures
    assert fail["pair"] == "0001" and "no such image" in fail["reason"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files without read permission")
def test_unreadable_file_is_a_recorded_failure(tmp_path, client):  # pragma: no cover - not as root
    pairs = _pairs(tmp_path / "survey", 2)
    os.chmod(pairs / "right" / "0001.png", 0)
    res = run(_rig(), pairs, tmp_path / "out", client)
    (fail,) = res.failures
    assert fail["pair"] == "0001" and fail["failure_kind"] == "io"


def test_output_folder_of_another_rig_is_refused_unless_forced(tmp_path, client):
    pairs = _pairs(tmp_path / "survey", 3)
    out = tmp_path / "out"
    run(_rig(3), pairs, out, client, ply=True)
    with pytest.raises(InputError, match="another rig.*--force"):
        run(_rig(4), pairs, out, client)
    # the manifest alone is not what is checked: the results say which rig made them
    (out / "batch.json").unlink()
    with pytest.raises(InputError, match="another rig"):
        run(_rig(4), pairs, out, client)
    res = run(_rig(4), pairs, out, client, force=True)
    assert res.counts["measured"] == 3
    fp = rig_fingerprint(_rig(4))
    assert {r["rig_fingerprint"] for r in _results(out).values()} == {fp}
    assert not list((out / "pairs").glob("*.ply"))  # the other rig's PLYs went with its results
    (out / "batch.json").write_text("{not json")
    with pytest.raises(InputError, match="unreadable batch manifest"):
        run(_rig(4), pairs, out, client)


def test_scheduler_that_does_not_answer_fails_in_bounded_time(tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    t0 = time.monotonic()
    with pytest.raises(InputError, match=f"no Dask scheduler answered at tcp://127.0.0.1:{port} within 1 s"):
        connect(f"tcp://127.0.0.1:{port}", timeout=1.0)
    assert time.monotonic() - t0 < 15
    with pytest.raises(InputError, match="scheduler address"):
        connect("", timeout=1.0)
    with pytest.raises(InputError, match="timeout"):
        connect("tcp://127.0.0.1:1", timeout=-1)


def test_scheduler_without_workers_is_refused(tmp_path):
    pairs = _pairs(tmp_path / "survey", 1)
    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address="127.0.0.1:0") as empty:
        with pytest.raises(InputError, match="has no workers \\(waited 1 s\\)"):
            run(_rig(), pairs, tmp_path / "out", None, scheduler=empty.scheduler_address, scheduler_timeout=1.0)
    assert not (tmp_path / "out" / LOCK).exists()


def test_scheduler_address_that_is_not_a_scheduler(tmp_path, capsys):
    # something answers, but not Dask: it sends garbage and keeps the connection open
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    port = srv.getsockname()[1]
    stop = threading.Event()

    def serve():
        srv.settimeout(0.2)
        conns = []
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except OSError:
                continue
            c.sendall(b"HTTP/1.0 200 OK\r\n\r\nhello" * 3)
            conns.append(c)
        for c in conns:
            c.close()

    th = threading.Thread(target=serve)
    th.start()
    try:
        pairs = _pairs(tmp_path / "survey", 1)
        sf.save_rig(_rig(), tmp_path / "rig.json")
        sf.save_target(TARGET, tmp_path / "t.yaml")
        t0 = time.monotonic()
        rc = cli_main(["measure-batch", "--rig", str(tmp_path / "rig.json"), "--target", str(tmp_path / "t.yaml"),
                       "--pairs", str(pairs), "--out", str(tmp_path / "out"), "--scheduler",
                       f"tcp://127.0.0.1:{port}", "--scheduler-timeout", "1"])
        assert time.monotonic() - t0 < 15
    finally:
        stop.set()
        th.join()
        srv.close()
    assert rc == 2
    assert f"no Dask scheduler answered at tcp://127.0.0.1:{port}" in capsys.readouterr().err
    assert not (tmp_path / "out" / LOCK).exists()


def test_folder_in_use_is_refused_and_a_stale_lock_taken_over(tmp_path, client):
    from stereo_fisheye.measure.batch.lock import _FolderLock

    pairs = _pairs(tmp_path / "survey", 2)
    out = tmp_path / "out"
    out.mkdir()
    held = _FolderLock(out)
    held.acquire()  # another run in this process holds the folder
    with pytest.raises(InputError, match=f"in use by another measure-batch run \\(pid {os.getpid()}"):
        run(_rig(), pairs, out, client)
    held.release()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK).write_text(json.dumps({"host": socket.gethostname(), "pid": dead.pid}))  # a crash's leftover
    assert run(_rig(), pairs, out, client).all_ok
    assert not (out / LOCK).exists()


def test_default_output_folder_and_worker_count(tmp_path, client):
    pairs = _pairs(tmp_path / "survey", 40)
    res = sf.measure_batch(_rig(), pairs, TARGET, client, measure_fn=fake_measure)
    assert res.out_dir == pairs / "batch" and res.all_ok and res.workers == sum(client.nthreads().values())
    assert sorted(_results(pairs / "batch")) == [f"{i:04d}" for i in range(40)]  # chunks of several pairs
    assert len({r["run"] for r in _results(pairs / "batch").values()}) == 1
    for bad in (0, 2.5, True):
        with pytest.raises(InputError, match="workers must be a whole number"):
            sf.measure_batch(_rig(), pairs, TARGET, workers=bad, measure_fn=fake_measure)
    assert not (pairs / "batch" / LOCK).exists()
    assert default_workers() >= 1
