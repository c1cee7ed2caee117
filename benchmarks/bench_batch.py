"""Batch measurement on Dask: pairs per second for 1 and 2 workers, scaling, and the batch overhead.

Renders a survey of ``--pairs`` synthetic pairs once (185 deg equisolid rig, 9x7 circle grid, small
images) into a cache folder, then measures it in ``--rounds`` interleaved rounds (every round-th
pair), each round

* directly: ``sf.measure_pair`` in a loop in this process — the baseline;
* with ``sf.measure_batch`` on a fresh local cluster of 1, then of 2 worker processes (one thread
  each), after a warm-up batch of 4 pairs (cluster start and the workers' imports are fixed costs,
  printed apart, not per-pair costs);
* once more with the same batch, which finds every result valid and measures nothing (the cost of
  resuming);
* with a plain ``multiprocessing`` pool of 1 and 2 processes (no Dask, no result files): the scaling
  the cores themselves allow at that moment, against which the batch's scaling is judged.

Interleaving makes a change of the machine's load hit the three alike. It prints pairs/s, the
speed-up and scaling efficiency of 2 workers over 1, and the per-pair overhead of the batch (1
worker) over the direct call, in wall time and in CPU time of all processes (the batch's CPU
includes its scheduler, client, workers and their background threads). Every process is
single-threaded (OpenCV and BLAS) so that 1 worker = 1 core; the load average is printed — other
processes on the cores disturb the figures.

Targets: 2 workers >= 1.8x one worker on a 2-core machine (issue 15; issue 9 asked 1.7x); overhead
<= 10 % of the single-pair time.  Each round is one batch of ``pairs / rounds`` pairs on a fresh
cluster: short batches pay their start and their last task more; ``--rounds 1`` measures one batch of
every pair.

Run:  python benchmarks/bench_batch.py [--pairs 200] [--size 480x360] [--cache DIR] [--rounds 4]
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
    from stereo_fisheye.synthetic.render import make_dataset, make_rig

    rig = make_rig("equisolid", 185, size, 0.12, seed=seed)
    make_dataset(rig, sf.CircleGridTarget(*TARGET_ARGS), n, out_dir=Path(folder) / f"part_{part:02d}",
                     seed=seed + 1 + part, distance=(0.3, 0.6))


def survey(cache: Path, n: int, size: tuple[int, int], seed: int = 11):
    """The cached survey folder (rendered on the first run, in parallel), its rig and target."""
    from concurrent.futures import ProcessPoolExecutor

    import stereo_fisheye as sf
    from stereo_fisheye.measure.batch.cluster import default_workers
    from stereo_fisheye.synthetic.render import make_rig

    folder = cache / f"{n}_{size[0]}x{size[1]}_s{seed}"
    target = sf.CircleGridTarget(*TARGET_ARGS)
    rig = make_rig("equisolid", 185, size, 0.12, seed=seed)
    done = folder / "rig.json"
    if not done.exists() or len(list((folder / "right").glob("*.png"))) != n:
        if folder.exists():
            shutil.rmtree(folder)
        t0 = time.perf_counter()
        print(f"rendering {n} pairs of {size[0]}x{size[1]} into {folder} (once) ...", flush=True)
        parts = [(k, min(CHUNK, n - k * CHUNK)) for k in range((n + CHUNK - 1) // CHUNK)]
        with ProcessPoolExecutor(default_workers()) as ex:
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


_POOL: dict = {}


def _pool_init(rig_dict: dict, target_args: tuple) -> None:
    import cv2

    import stereo_fisheye as sf

    cv2.setNumThreads(1)
    _POOL["rig"] = sf.StereoRig.from_dict(rig_dict)
    _POOL["target"] = sf.CircleGridTarget(*target_args)


def _pool_measure(pair: tuple[str, str]) -> bool:
    import stereo_fisheye as sf

    try:
        sf.measure_pair(_POOL["rig"], pair[0], pair[1], _POOL["target"])
        return True
    except sf.StereoFisheyeError:
        return False


def pool_rate(nproc: int, rig, pairs: list[tuple[str, str]]) -> float:
    """Wall seconds for measuring ``pairs`` with a plain process pool of ``nproc`` (no Dask, no
    result files): what the machine itself allows."""
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(nproc, _pool_init, (rig.to_dict(), TARGET_ARGS)) as pool:
        pool.map(_pool_measure, pairs[: 2 * nproc], chunksize=1)  # imports and warm-up
        t0 = time.perf_counter()
        pool.map(_pool_measure, pairs, chunksize=1)
        return time.perf_counter() - t0


def load() -> str:
    la = os.getloadavg()
    return f"{la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f}"


def memory_run(n: int, cache: Path) -> int:
    """The client's memory over a batch of ``n`` small pairs (the same rendered pair, hard-linked)."""
    import resource

    import psutil

    import stereo_fisheye as sf
    from stereo_fisheye.synthetic.render import make_dataset, make_rig

    size = (320, 240)
    src = cache / "memory_pair"
    rig = make_rig("equisolid", 185, size, 0.12, seed=5)
    target = sf.CircleGridTarget(*TARGET_ARGS)
    if not (src / "right" / "0000.png").is_file():
        make_dataset(rig, target, 1, out_dir=src, seed=6, distance=(0.3, 0.45))
    work = Path(tempfile.mkdtemp(prefix="bench_batch_mem_"))
    try:
        for side in ("left", "right"):
            (work / "survey" / side).mkdir(parents=True)
            for i in range(n):
                os.link(src / side / "0000.png", work / "survey" / side / f"{i:05d}.png")
        me = psutil.Process()
        samples: list[tuple[int, float]] = []
        marks = {max(1, round(n * f)) for f in (0.1, 0.25, 0.5, 0.75, 1.0)}

        def progress(state):
            k = state.done + state.failed
            if not samples and k == 0:
                print(f"  peak RSS when the batch starts measuring: "
                      f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB", flush=True)
            if any(m <= k for m in marks):  # the first report at or past each mark (tasks hold several pairs)
                marks.difference_update({m for m in marks if m <= k})
                samples.append((k, me.memory_info().rss / 2**20))

        peak0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        t0 = time.perf_counter()
        res = sf.measure_batch(rig, work / "survey", target, out_dir=work / "out", workers=2, progress=progress)
        wall = time.perf_counter() - t0
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"{n} pairs of {size[0]}x{size[1]}, 2 workers: {res.counts['ok']} ok, {res.counts['failed']} failed, "
              f"{wall:.1f} s ({n / wall:.1f} pairs/s); load {load()}")
        print("client resident memory as the batch goes: " +
              ", ".join(f"{k} pairs {mb:.0f} MiB" for k, mb in samples))
        if len(samples) >= 2:
            print(f"growth from {samples[0][0]} to {samples[-1][0]} pairs: {samples[-1][1] - samples[0][1]:+.1f} MiB "
                  f"({1024 * (samples[-1][1] - samples[0][1]) / max(samples[-1][0] - samples[0][0], 1):+.1f} KiB/pair); "
                  f"peak RSS of the client {peak:.0f} MiB ({peak0:.0f} MiB before the batch)")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=200, help="pairs in the survey (default 200)")
    ap.add_argument("--size", default="480x360", help="image size WxH (default 480x360)")
    ap.add_argument("--cache", type=Path, default=default_cache(), help=f"cache folder (default {default_cache()})")
    ap.add_argument("--rounds", type=int, default=4,
                    help="the survey is measured in this many interleaved rounds (direct, 1 worker, 2 workers "
                    "on every round-th pair), so that a change of load hits all three alike (default 4)")
    ap.add_argument("--memory", type=int, metavar="N",
                    help="instead: measure N small pairs (links to one rendered 320x240 pair) with 2 workers and "
                    "print the client's resident memory as the batch goes (results are streamed to disk: it "
                    "should stay flat) and its peak")
    args = ap.parse_args(argv)
    if args.memory:
        return memory_run(args.memory, args.cache)

    import cv2

    cv2.setNumThreads(1)
    import stereo_fisheye as sf
    from stereo_fisheye.io.pairs import pair_files
    from stereo_fisheye.measure.batch.cluster import _cuda_available, default_workers, local_cluster
    from stereo_fisheye.synthetic.render import parse_size

    size = parse_size(args.size)
    folder, rig, target = survey(args.cache, args.pairs, size)
    pairs = pair_files(folder / "left", folder / "right").pairs
    n = len(pairs)
    ncores = default_workers()
    print(f"\nsurvey: {n} pairs {size[0]}x{size[1]} in {folder}; cores available: {ncores}; "
          f"load average before: {load()}")
    print("(batch figures exclude cluster start and a warm-up batch of 4 pairs per cluster: fixed costs, "
          "printed apart)\n")

    sf.measure_pair(rig, str(pairs[0][0]), str(pairs[0][1]), target)  # imports, caches
    work = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    wall = {"direct": 0.0, 1: 0.0, 2: 0.0, "pool1": 0.0, "pool2": 0.0}
    cpu = {"direct": 0.0, 1: 0.0, 2: 0.0}
    fixed = {1: [], 2: []}
    rerun = {1: 0.0, 2: 0.0}
    fails = 0
    for k in range(args.rounds):
        sub = pairs[k::args.rounds]
        t0, c0 = time.perf_counter(), time.process_time()
        for a, b in sub:
            try:
                sf.measure_pair(rig, str(a), str(b), target)
            except sf.StereoFisheyeError:
                fails += 1
        w_round = {"direct": time.perf_counter() - t0}
        wall["direct"] += w_round["direct"]
        cpu["direct"] += time.process_time() - c0
        strs = [(str(a), str(b)) for a, b in sub]
        for nw in (1, 2):
            wall[f"pool{nw}"] += pool_rate(nw, rig, strs)
            t0 = time.perf_counter()
            cluster, client = local_cluster(nw)
            t_start = time.perf_counter() - t0
            try:
                t0 = time.perf_counter()
                sf.measure_batch(rig, pairs[:4], target, client, out_dir=work / f"warm{nw}_{k}")
                fixed[nw].append((t_start, time.perf_counter() - t0))
                out = work / f"batch{nw}_{k}"
                t0, c0 = time.perf_counter(), cpu_seconds()
                res = sf.measure_batch(rig, sub, target, client, out_dir=out)
                w_round[nw] = time.perf_counter() - t0
                cpu[nw] += cpu_seconds() - c0  # workers, nannies, scheduler and client together
                t0 = time.perf_counter()
                again = sf.measure_batch(rig, sub, target, client, out_dir=out)
                rerun[nw] += time.perf_counter() - t0
            finally:
                client.close()
                cluster.close()
            assert res.counts["total"] == len(sub) and res.counts["failed"] == sum(
                1 for r in res.rows if r["status"] != "ok")
            assert again.counts["measured"] == 0 and again.counts["skipped"] == len(sub)
            wall[nw] += w_round[nw]
        print(f"round {k + 1}/{args.rounds}: {len(sub)} pairs; direct {len(sub) / w_round['direct']:.2f}, "
              f"1 worker {len(sub) / w_round[1]:.2f}, 2 workers {len(sub) / w_round[2]:.2f} pairs/s "
              f"(2 vs 1: {w_round[1] / w_round[2]:.2f}x); load {load()}", flush=True)

    print(f"\n{'':24s}{'pairs/s':>9s}{'ms/pair wall':>14s}{'ms/pair CPU':>13s}")
    print(f"{'direct measure_pair':24s}{n / wall['direct']:9.2f}{1e3 * wall['direct'] / n:14.1f}"
          f"{1e3 * cpu['direct'] / n:13.1f}   ({fails} of {n} pairs without a measurement: recorded failures)")
    for nw in (1, 2):
        st = sum(f[0] for f in fixed[nw]) / len(fixed[nw])
        wu = sum(f[1] for f in fixed[nw]) / len(fixed[nw])
        print(f"{'measure_batch, %d worker%s' % (nw, 's' if nw > 1 else ''):24s}{n / wall[nw]:9.2f}"
              f"{1e3 * wall[nw] / n:14.1f}{1e3 * cpu[nw] / n:13.1f}   (CPU of all processes; cluster start {st:.1f} s, "
              f"warm-up {wu:.1f} s; rerun with all reused {1e3 * rerun[nw] / n:.1f} ms/pair)")
    for nw in (1, 2):
        print(f"{'process pool, %d proc%s' % (nw, 's' if nw > 1 else ''):24s}{n / wall[f'pool{nw}']:9.2f}"
              f"{1e3 * wall[f'pool{nw}'] / n:14.1f}{'':13s}   (multiprocessing, no Dask, no files: the machine's own "
              "scaling)")
    speedup = wall[1] / wall[2]
    ov = wall[1] / wall["direct"] - 1
    ov_cpu = cpu[1] / cpu["direct"] - 1
    print(f"\n2 workers vs 1 worker:       {speedup:.2f}x, scaling efficiency {100 * speedup / 2:.0f} %  "
          f"(target >= 1.8x; batches of {n // args.rounds} pairs); a plain process pool: {wall['pool1'] / wall['pool2']:.2f}x on the same cores "
          f"-> Dask keeps {100 * speedup / (wall['pool1'] / wall['pool2']):.0f} % of it")
    print(f"batch overhead per pair:     {100 * ov:+.1f} % wall, {100 * ov_cpu:+.1f} % CPU "
          f"({1e3 * (cpu[1] - cpu['direct']) / n:+.1f} ms) of the direct measure_pair, 1 worker  (target <= 10 %)")
    print(f"                             {100 * (cpu[2] / cpu['direct'] - 1):+.1f} % CPU with 2 workers")
    if _cuda_available():  # the rectified images, on the CPU (OpenCV) and on the GPU (torch, 8 pairs a call)
        sub = pairs[: min(n, 64)]
        cluster, client = local_cluster(2)
        try:
            rate = {}
            for dev in ("cpu", "cuda"):
                sf.measure_batch(rig, pairs[:8], target, client, out_dir=work / f"rwarm_{dev}", rectified=True,
                                 device=dev)
                t0 = time.perf_counter()
                sf.measure_batch(rig, sub, target, client, out_dir=work / f"rect_{dev}", rectified=True, device=dev)
                rate[dev] = len(sub) / (time.perf_counter() - t0)
        finally:
            client.close()
            cluster.close()
        print(f"with --rectified, 2 workers: {rate['cpu']:.2f} pairs/s on the CPU (OpenCV), {rate['cuda']:.2f} "
              f"pairs/s with --device cuda (torch, batches of 8) -> {rate['cuda'] / rate['cpu']:.2f}x")
    else:
        print("GPU (batched torch rectification, --rectified --device cuda): no CUDA device here")
    busy = os.getloadavg()[0] > 0.5 * ncores
    print(f"load average after: {load()}" + ("  <- other work shared the cores: the figures are disturbed" if busy
                                             else ""))
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
