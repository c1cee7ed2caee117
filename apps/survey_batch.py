"""A survey run on the public API: measure every pair of a folder on Dask, then read the results back.

With ``--demo OUT`` it first renders a small synthetic survey (185 deg equisolid rig, 9x7 circle grid)
into ``OUT/survey`` and measures that; otherwise it measures ``--pairs DIR`` with ``--rig`` and
``--target``. Either way the results go to ``OUT/results`` (or ``--out``): run it twice and the second
run reuses everything; interrupt it (Ctrl-C) and the next run measures only what is left.

    python apps/survey_batch.py --demo /tmp/survey-demo [--n 12] [--workers 2]
    python apps/survey_batch.py --rig rig.json --target target.yaml --pairs DIR --out DIR \
        [--scheduler tcp://host:8786]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, metavar="OUT", help="render a synthetic survey into OUT and measure it")
    ap.add_argument("--n", type=int, default=12, help="pairs of the demo survey (default 12)")
    ap.add_argument("--rig")
    ap.add_argument("--target")
    ap.add_argument("--pairs", type=Path)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--workers", type=int)
    ap.add_argument("--scheduler")
    args = ap.parse_args(argv)

    import stereo_fisheye as sf
    from stereo_fisheye import read_batch_result as read_result
    from stereo_fisheye.synthetic import make_dataset, make_rig

    if args.demo:
        survey = args.demo / "survey"
        if not (survey / "rig.json").exists():
            rig = make_rig("equisolid", 185, (480, 360), 0.12, seed=4)
            target = sf.CircleGridTarget(7, 9, 0.04, 0.012)
            print(f"rendering {args.n} pairs into {survey} ...", flush=True)
            make_dataset(rig, target, args.n, out_dir=survey, seed=4, distance=(0.3, 0.6))
            sf.save_rig(rig, survey / "rig.json")
            sf.save_target(target, survey / "target.yaml")
        rig_path, target_path, pairs, out = survey / "rig.json", survey / "target.yaml", survey, args.demo / "results"
    else:
        if not (args.rig and args.target and args.pairs):
            ap.error("give --demo OUT, or --rig, --target and --pairs")
        rig_path, target_path, pairs = args.rig, args.target, args.pairs
        out = args.out or args.pairs / "batch"

    from tqdm import tqdm

    bar = tqdm(total=None, desc="pairs", file=sys.stderr)

    def progress(s):
        bar.total = s.total
        bar.n = s.done + s.failed
        bar.set_postfix(done=s.done, failed=s.failed, remaining=s.remaining)

    try:
        res = sf.measure_batch(rig_path, pairs, target_path, out_dir=out, workers=args.workers,
                               scheduler=args.scheduler, progress=progress)
    finally:
        bar.close()
    c = res.counts
    print(f"{c['total']} pairs: {c['ok']} measured, {c['failed']} failed; {c['measured']} measured now, "
          f"{c['skipped']} reused; {res.workers} workers" +
          (f", {res.pairs_per_s:.2f} pairs/s" if res.pairs_per_s else ""))

    # the results are files: read them back, e.g. the three worst pairs by mean distance error
    ok = [r for r in res.rows if r["status"] == "ok" and r.get("distances.mean_abs_mm") is not None]
    for r in sorted(ok, key=lambda r: -r["distances.mean_abs_mm"])[:3]:
        rec = read_result(res.result_path(r["pair"]))
        print(f"  {r['pair']}: mean |error| {r['distances.mean_abs_mm']:.3f} mm over {r['distances.n']} distances, "
              f"{len(rec['points']['ids'])} points, reprojection rms {rec['figures']['reprojection_rms_px']:.3f} px")
    for r in res.failures:
        print(f"  failed {r['pair']}: {r['reason']}")
    print(f"summary: {res.files['summary_csv']}, report: {res.files['report_html']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
