"""Ctrl-C anywhere ends with one line and exit status 130 — measure-batch too, whose worker processes
receive the same SIGINT (it goes to the whole process group)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(sys.platform == "win32", reason="process groups")
def test_ctrl_c_during_measure_batch_is_one_line_and_130(tmp_path):
    code = "import sys; from stereo_fisheye.cli import main; sys.exit(main())"
    subprocess.run([sys.executable, "-c", code, "synth", "--out", str(tmp_path / "ds"), "--size", "320x240",
                    "--pairs", "8"], check=True, capture_output=True)
    p = subprocess.Popen([sys.executable, "-c", code, "measure-batch", "--rig", str(tmp_path / "ds" / "rig.json"),
                          "--target", str(tmp_path / "ds" / "target.yaml"), "--pairs", str(tmp_path / "ds"),
                          "--out", str(tmp_path / "out"), "--workers", "2"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    # wait until the batch is measuring (its first progress line), then Ctrl-C the whole group
    t0 = time.monotonic()
    line = ""
    while "pairs:" not in line and time.monotonic() - t0 < 60:
        line = p.stderr.readline()
    os.killpg(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.strip().splitlines()[-1] == "stereo-fisheye measure-batch: interrupted; nothing partial was left behind"
    assert not (tmp_path / "out" / ".measure-batch.lock").exists()
    assert not list((tmp_path / "out").rglob("*.part"))


@pytest.mark.skipif(sys.platform == "win32", reason="signals")
def test_ctrl_c_inside_a_dask_call_is_held_until_the_call_returns():
    # distributed prints a traceback from its loop thread when a KeyboardInterrupt lands in its
    # blocking calls before they start; the batch holds Ctrl-C back in those calls and raises after
    from stereo_fisheye.measure.batch.cluster import interrupts

    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    seen = []
    with interrupts.watching():
        with pytest.raises(KeyboardInterrupt):
            with interrupts.shielded():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)  # the handler has run by now: nothing raised inside the call
                with interrupts.shielded():  # nested calls: raised only when the outermost ends
                    pass
                seen.append("call finished")
        with interrupts.shielded(deliver=False):  # clean-up: a second Ctrl-C does not cut it short
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        seen.append("clean-up finished")
        with interrupts.shielded():  # ... and is not raised by the next call either
            pass
        with pytest.raises(KeyboardInterrupt):  # outside the calls: at once
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)
            seen.append("not reached")
    assert seen == ["call finished", "clean-up finished"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
