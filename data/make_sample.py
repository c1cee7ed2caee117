"""Make the embedded sample data set (deterministic): ``python data/make_sample.py``.

Writes ``data/sample/``: a few stereo pairs of the 9x7 circle grid (40 mm pitch) seen by a synthetic
185-degree equisolid rig with a 12 cm baseline at 800x600 pixels, plus ``truth.json`` (the true
rig, board poses and the true image of every circle centre) and ``target.yaml``.  The images are
rendered by ``stereo_fisheye.synthetic`` with blur, noise, vignetting and a small decentring
distortion, so no sample is exactly the model that is fitted to it.

With ``--calibration DIR`` it also renders a separate calibration set (not committed: it is
regenerated on demand) that ``stereo-fisheye calibrate-rig`` turns into
``calibration/rigs/sample_rig.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stereo_fisheye import save_rig
from stereo_fisheye.synthetic.render import Decentering, RenderOptions, make_dataset, make_rig
from stereo_fisheye.targets import load_target, save_target

HERE = Path(__file__).resolve().parent
TARGET = HERE.parent / "calibration" / "targets" / "circle_grid_9x7_40mm.yaml"
SIZE = (800, 600)
OPTIONS = dict(noise_sigma=2.0, blur_sigma=0.7, vignetting=0.3, light_gradient=0.2,
               decentering=Decentering(1e-5, -1e-5))


def sample_rig():
    return make_rig("equisolid", 185.0, SIZE, 0.12, seed=2026)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE / "sample"))
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--calibration", help="also render a calibration set of --calibration-pairs pairs here")
    ap.add_argument("--calibration-pairs", type=int, default=14)
    args = ap.parse_args()
    rig = sample_rig()
    target = load_target(TARGET)
    out = Path(args.out)
    make_dataset(rig, target, args.pairs, out_dir=out, options=RenderOptions(**OPTIONS), seed=1,
                 distance=(0.3, 0.6), max_tilt=45)
    save_target(target, out / "target.yaml")
    save_rig(rig, out / "true_rig.json", made_by="data/make_sample.py (ground truth, not a calibration)")
    print(f"wrote {args.pairs} sample pairs to {out}")
    if args.calibration:
        make_dataset(rig, target, args.calibration_pairs, out_dir=Path(args.calibration),
                     options=RenderOptions(**OPTIONS), seed=2, distance=(0.25, 0.6), max_tilt=55)
        print(f"wrote {args.calibration_pairs} calibration pairs to {args.calibration}")


if __name__ == "__main__":
    main()
