"""``stereo-fisheye measure-batch``: measure every pair of a survey folder on a Dask cluster, resumably."""

from __future__ import annotations

import argparse
import sys
import time

from .common import LINE_EVERY_S, phase, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "measure-batch",
        help="measure many image pairs (a survey) on a Dask cluster; resumable",
        description="Measure every pair of DIR/left and DIR/right (detection, triangulation, checks) on a "
        "local Dask cluster sized to the machine, or on an existing one (--scheduler). Writes one result "
        "per pair (OUT/pairs/<id>.json, atomically), OUT/summary.json, OUT/summary.csv and OUT/report.html. "
        "A rerun skips the pairs already measured with the same rig, target and unchanged images; a pair "
        "that fails is recorded with its reason and does not stop the batch. Exit status 0 when every "
        "pair was measured, 1 when some failed, 2 on bad input.",
    )
    p.add_argument("--rig", required=True, help="rig file (JSON)")
    p.add_argument("--target", required=True, help="target file (YAML or JSON)")
    p.add_argument("--pairs", required=True, metavar="DIR", help="folder holding left/ and right/")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--workers", type=int, help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask scheduler at ADDRESS (tcp://host:port)")
    p.add_argument("--scheduler-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for --scheduler to answer (default 10)")
    p.add_argument("--ply", action="store_true", help="also write each pair's point cloud (OUT/pairs/<id>.ply)")
    p.add_argument("--full", action="store_true",
                   help="also write each pair's whole measurement (covariances, every distance and line) as "
                   "OUT/pairs/<id>.measurement.json; the result file holds the figures and 3-D points anyway")
    p.add_argument("--rectified", action="store_true",
                   help="also write each pair's rectified images (OUT/rectified/left|right/<id>.png)")
    p.add_argument("--device", default="auto",
                   help="where the rectified images are made: auto (a GPU if present), cpu, cuda, cuda:N")
    p.add_argument("--force", action="store_true", help="replace results of another rig in --out")
    p.add_argument("--retry-failed", action="store_true",
                   help="measure again the pairs that failed by their own fault (corrupt file, no target)")
    p.add_argument("--skip-unmatched", action="store_true",
                   help="measure the pairs found even if some images have no partner (listed in the summary)")
    p.add_argument("--reuse-other-versions", action="store_true",
                   help="keep results measured by another version of stereo-fisheye (default: measured again)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import BatchProgress, InputError, measure_batch

    if args.workers is not None and args.scheduler:
        raise InputError("--workers sizes the local cluster; it cannot be combined with --scheduler")
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers must be at least 1")
    bar = None
    last = [0.0]

    def on_progress(s: BatchProgress) -> None:
        nonlocal bar
        if args.quiet:
            return
        if not sys.stderr.isatty():  # a log: one line every few seconds and at the end
            now = time.monotonic()
            if now - last[0] >= LINE_EVERY_S or s.remaining == 0:
                last[0] = now
                print(f"pairs: {s.done + s.failed}/{s.total} (done {s.done}, failed {s.failed}, reused {s.skipped})",
                      file=sys.stderr, flush=True)
            return
        if bar is None:
            from tqdm import tqdm

            bar = tqdm(total=s.total, desc="pairs", file=sys.stderr, leave=False)
        bar.n = s.done + s.failed
        bar.set_postfix(done=s.done, failed=s.failed, remaining=s.remaining, refresh=False)
        bar.refresh()

    if not args.quiet:
        phase("looking at earlier results; then, for the pairs left to measure, " +
              ("connecting to the scheduler" if args.scheduler else "starting a local Dask cluster"))
    try:
        res = measure_batch(
            args.rig, args.pairs, args.target, out_dir=args.out, scheduler=args.scheduler,
            workers=args.workers, ply=args.ply, full=args.full, rectified=args.rectified, device=args.device, force=args.force,
            overwrite=args.overwrite, check_plausible=not args.allow_implausible,
            reuse_other_versions=args.reuse_other_versions,
            retry_failed=args.retry_failed, allow_unmatched=args.skip_unmatched,
            scheduler_timeout=args.scheduler_timeout, progress=on_progress,
            made_by=f"stereo-fisheye measure-batch ({' '.join(sys.argv[1:])})" if sys.argv else None,
        )
    finally:
        if bar is not None:
            bar.close()
    c = res.counts
    rate = f"{res.pairs_per_s:.2f}" if res.pairs_per_s else "-"
    print(table([[c["total"], c["ok"], c["failed"], c["measured"], c["skipped"], res.workers, rate]],
                header=["pairs", "ok", "failed", "measured now", "reused", "workers", "pairs/s"]))
    for r in res.failures[:20]:
        print(f"failed: {r['pair']}: {r.get('failure_type')}: {r.get('reason')}")
    if len(res.failures) > 20:
        print(f"... and {len(res.failures) - 20} more failures (see {res.files['summary_csv']})")
    flagged = res.flagged
    for r in flagged[:20]:
        print(f"flagged: {r['pair']}: {r.get('pair_check.reasons')}")
    if len(flagged) > 20:
        print(f"... and {len(flagged) - 20} more flagged pairs (see {res.files['summary_csv']})")
    um = res.unmatched
    if um["left"] or um["right"]:
        print(f"without a partner, not measured: left {um['left']}, right {um['right']}")
    print(f"wrote {res.out_dir}/pairs/, {res.files['summary_json']}, {res.files['summary_csv']}, "
          f"{res.files['report_html']}")
    return 0 if res.all_ok else 1
