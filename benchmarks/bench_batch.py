"""Batch measurement on Dask: pairs per second for 1 and 2 workers, scaling, and the batch overhead.

Renders a survey of ``--pairs`` synthetic pairs once (185 deg equisolid rig, 9x7 circle grid, small
images) into a cache folder, then measures it

* directly: ``sf.measure_pair`` in a loop in this process (and once more with ``save_json``, what a
  hand-written loop that keeps its results would do) — the baseline;
* with ``sf.measure_batch`` on a local cluster of 1 and of 2 worker processes (one thread each),
  each after a warm-up batch (so that the workers' imports are not counted per pair);
* a rerun of the 2-worker batch, which finds every result valid and measures nothing (the cost of
  resuming).

and prints pairs/s, the speed-up and scaling efficiency of 2 workers over 1, and the per-pair
overhead of the batch machinery (1 worker) over the direct call. Every process is single-threaded
(OpenCV and BLAS) so that 1 worker = 1 core; the machine's load average is printed before and after
— other processes on the cores disturb the figures.

Targets (issue 9): 2 workers >= 1.7x one worker on a 2-core machine; overhead <= 10 % of the
single-pair time.

Run:  python benchmarks/bench_batch.py [--pairs 200] [--size 480x360] [--cache DIR]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy is imported
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def default_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "stereo-fisheye" / "bench_batch"


TARGET_ARGS = (7, 9, 0.04, 0.012)
CHUNK = 20


def _render_part(folder: str, size: tuple[int, int], seed: int, part: int, n: int) -> None:
    """Render ``n`` pairs (poses from seed ``seed + part``) into ``folder/part_NN``."""
    import stereo_fisheye as sf
    from stereo_fisheye import synthetic as syn

    rig = syn.make_rig("equisolid", 185, size, 0.12, seed=seed)
    syn.make_dataset(rig, sf.CircleGridTarget(*TARGET_ARGS), n, out_dir=Path(folder) / f"part_{part:02d}",
                     seed=seed + 1 + part, distance=(0.3, 0.6))


def survey(cache: Path, n: int, size: tuple[int, int], seed: int = 11):
    """The cached survey folder (rendered on the first run, in parallel), its rig and target."""
    from concurrent.futures import ProcessPoolExecutor

    import stereo_fisheye as sf
    from stereo_fisheye import batch as B
    from stereo_fisheye import synthetic as syn

    folder = cache / f"{n}_{size[0]}x{size[1]}_s{seed}"
    target = sf.CircleGridTarget(*TARGET_ARGS)
    rig = syn.make_rig("equisolid", 185, size, 0.12, seed=seed)
    done = folder / "rig.json"
    if not done.exists() or len(list((folder / "right").glob("*.png"))) != n:
        if folder.exists():
            shutil.rmtree(folder)
        t0 = time.perf_counter()
        print(f"rendering {n} pairs of {size[0]}x{size[1]} into {folder} (once) ...", flush=True)
        parts = [(k, min(CHUNK, n - k * CHUNK)) for k in range((n + CHUNK - 1) // CHUNK)]
        with ProcessPoolExecutor(B.default_workers()) as ex:
            list(ex.map(_render_part, *zip(*[(str(folder), size, seed, k, m) for k, m in parts])))
        i = 0
        for k, m in parts:
            for j in range(m):
                for side in ("left", "right"):
                    (folder / side).mkdir(parents=True, exist_ok=True)
                    os.replace(folder / f"part_{k:02d}" / side / f"{j:04d}.png", folder / side / f"{i:04d}.png")
                i += 1
            shutil.rmtree(folder / f"part_{k:02d}")
        sf.save_rig(rig, done)
        print(f"  rendered in {time.perf_counter() - t0:.0f} s", flush=True)
    return folder, sf.load_rig(done), target


def cpu_seconds() -> float:
    """CPU time (user + system) of this process and all its descendants (nannies, workers) so far."""
    import psutil

    me = psutil.Process()
    total = 0.0
    for p in [me, *me.children(recursive=True)]:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.Error:
            pass
    return total


def load() -> str:
    la = os.getloadavg()
    return f"{la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=200, help="pairs in the survey (default 200)")
    ap.add_argument("--size", default="480x360", help="image size WxH (default 480x360)")
    ap.add_argument("--cache", type=Path, default=default_cache(), help=f"cache folder (default {default_cache()})")
    ap.add_argument("--direct", type=int, default=None,
                    help="pairs timed for the direct baseline (default: all of them)")
    args = ap.parse_args(argv)

    import cv2

    cv2.setNumThreads(1)
    import stereo_fisheye as sf
    from stereo_fisheye import batch as B
    from stereo_fisheye.pairs import pair_files
    from stereo_fisheye.synthetic import parse_size

    size = parse_size(args.size)
    folder, rig, target = survey(args.cache, args.pairs, size)
    pairs = pair_files(folder / "left", folder / "right").pairs
    n = len(pairs)
    ncores = B.default_workers()
    print(f"\nsurvey: {n} pairs {size[0]}x{size[1]} in {folder}; cores available: {ncores}; "
          f"load average before: {load()}")

    # -- direct ---------------------------------------------------------------------------------
    nd = n if args.direct is None else min(n, args.direct)
    sf.measure_pair(rig, str(pairs[0][0]), str(pairs[0][1]), target)  # imports, caches
    work = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    t0, c0 = time.perf_counter(), time.process_time()
    fails = 0
    for a, b in pairs[:nd]:
        try:
            sf.measure_pair(rig, str(a), str(b), target)
        except sf.StereoFisheyeError:
            fails += 1
    t_direct = (time.perf_counter() - t0) / nd
    c_direct = (time.process_time() - c0) / nd
    t0 = time.perf_counter()
    for i, (a, b) in enumerate(pairs[:nd]):
        try:
            sf.measure_pair(rig, str(a), str(b), target).save_json(work / f"direct_{i}.json")
        except sf.StereoFisheyeError:
            pass
    t_direct_json = (time.perf_counter() - t0) / nd
    print(f"direct measure_pair: {1 / t_direct:.2f} pairs/s ({1e3 * t_direct:.0f} ms/pair wall, "
          f"{1e3 * c_direct:.0f} ms/pair CPU; {fails}/{nd} pairs without a measurement); with save_json "
          f"{1e3 * t_direct_json:.0f} ms/pair wall")

    # -- batch ----------------------------------------------------------------------------------
    warm = pairs[: min(8, n)]
    results, cpu = {}, {}
    for nw in (1, 2):
        t0 = time.perf_counter()
        cluster, client = B.local_cluster(nw)
        t_start = time.perf_counter() - t0
        try:
            t0 = time.perf_counter()
            sf.measure_batch(rig, warm, target, client, out_dir=work / f"warm{nw}")
            t_warm = time.perf_counter() - t0
            out = work / f"batch{nw}"
            t0, c0 = time.perf_counter(), cpu_seconds()
            res = sf.measure_batch(rig, pairs, target, client, out_dir=out)
            t_batch = time.perf_counter() - t0
            cpu[nw] = (cpu_seconds() - c0) / n  # workers, nannies, scheduler and client together
            t0 = time.perf_counter()
            again = sf.measure_batch(rig, pairs, target, client, out_dir=out)
            t_rerun = time.perf_counter() - t0
        finally:
            client.close()
            cluster.close()
        assert again.counts["measured"] == 0 and again.counts["skipped"] == n
        results[nw] = t_batch
        print(f"batch, {nw} worker{'s' if nw > 1 else ' '}: {n / t_batch:6.2f} pairs/s ({1e3 * t_batch / n:.0f} ms/pair"
              f" wall, {1e3 * cpu[nw]:.0f} ms/pair CPU in all processes; {res.counts['failed']} failed) | cluster start {t_start:.1f} s, warm-up of {len(warm)} pairs "
              f"{t_warm:.1f} s, rerun (all {n} reused) {t_rerun:.2f} s = {1e3 * t_rerun / n:.1f} ms/pair")

    speedup = results[1] / results[2]
    overhead = (results[1] / n - t_direct) / t_direct
    overhead_json = (results[1] / n - t_direct_json) / t_direct_json
    print(f"\n2 workers vs 1:            {speedup:.2f}x  (scaling efficiency {100 * speedup / 2:.0f} %; target >= 1.70x)")
    print(f"batch (1 worker) vs direct: {results[1] / n / t_direct:.3f}x wall time per pair -> overhead "
          f"{100 * overhead:+.1f} % of measure_pair (target <= 10 %); {100 * overhead_json:+.1f} % against "
          "measure_pair + save_json")
    print(f"  in CPU time (insensitive to other load): {1e3 * (cpu[1] - c_direct):+.1f} ms/pair = "
          f"{100 * (cpu[1] - c_direct) / c_direct:+.1f} % (1 worker), {100 * (cpu[2] - c_direct) / c_direct:+.1f} % "
          "(2 workers)")
    gpu = B._cuda_available()
    print(f"GPU (batched torch rectification): {'available - run with --rectified --device cuda' if gpu else 'none here'}")
    print(f"load average after: {load()}" + (
        "  <- the cores were shared with other work; the figures are disturbed" if os.getloadavg()[0] > 0.5 * ncores
        else ""))
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
