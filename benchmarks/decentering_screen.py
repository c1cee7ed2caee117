"""The decentring screen of calibration against the cross-validation it saves.

``calibrate_camera(decentering="auto")`` keeps the decentred model when its 5-fold held-out rms is 2 %
below the plain model's; it runs that cross-validation only where decentring lowers even the
in-sample rms by 0.5 % (``calibrate.camera.DECENTERING_SCREEN``).  This prints, for synthetic lenses
with known decentring (0 to 6e-4, three lenses, two noise seeds) and for the GMSL sets, the in-sample
and the held-out rms ratios (decentred / plain), what the screen decides and what cross-validation
alone would have decided: the screen must never hide a decentring that cross-validation keeps.

    python benchmarks/decentering_screen.py [--no-real]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

import stereo_fisheye as sf
from stereo_fisheye.calibrate import camera as cm
from stereo_fisheye.calibrate.options import _lens_for, _opts
from stereo_fisheye.calibrate.views import _prepare
from stereo_fisheye.synthetic.render import Decentering, RenderOptions, make_dataset, make_rig

TARGET = sf.CircleGridTarget(7, 9, 0.04, 0.01)
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def ratios(dets, target) -> tuple[float, float]:
    """(in-sample, held-out) rms of the decentred model over the plain one's, on these views."""
    opts = _opts("huber", 5.0, 6, None)
    vw = _prepare(dets, target, None, None)
    lens = _lens_for("kannala_brandt", 5)
    mono = cm._calibrate_mono(vw, target, lens, (), None, None, opts)
    cal = cm._finish_mono(mono, target, opts)
    lens_d = _lens_for(cm.DECENTERED, 5)
    p_d = cm._from_camera(lens_d, cal.camera)
    norms, valid = cm.residual_norms(mono.prob.st, cm._sub(mono.prob.obs, mono.prob.active))
    in_plain = float(np.sqrt(np.mean(norms[valid] ** 2)))
    in_dec = cm._in_sample_rms(mono, lens_d, p_d, (), opts)
    h_plain = cm._holdout_rms(mono, lens, cal.camera.params, (), opts)
    h_dec = cm._holdout_rms(mono, lens_d, p_d, (), opts)
    return in_dec / in_plain, h_dec / h_plain


def line(name: str, r_in: float, r_out: float) -> bool:
    screened = not r_in < cm.DECENTERING_SCREEN
    cv_keeps = r_out < cm.DECENTERING_GAIN
    missed = screened and cv_keeps
    print(f"{name:<34}{r_in:>10.4f}{r_out:>10.4f}  {'plain (screened)' if screened else 'cross-validated':<17}"
          f"{'decentred' if cv_keeps else 'plain':<10}{'MISSED' if missed else ''}")
    return missed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-real", action="store_true", help="skip the GMSL sets")
    a = ap.parse_args(argv)
    os.environ.setdefault("STEREO_FISHEYE_WORKERS", "1")
    print(f"screen: cross-validate only where in-sample rms ratio < {cm.DECENTERING_SCREEN}; keep decentred "
          f"where held-out ratio < {cm.DECENTERING_GAIN}")
    print(f"{'case':<34}{'in-sample':>10}{'held-out':>10}  {'screen':<17}{'CV alone':<10}")
    missed = 0
    for kind, fov in (("equidistant", 200.0), ("equisolid", 185.0), ("stereographic", 160.0)):
        cam = make_rig(kind, fov).left
        for p in (0.0, 1e-4, 2e-4, 4e-4, 6e-4):
            for seed in (1, 2):
                ds = make_dataset(cam, TARGET, 10, render=False, seed=seed, distance=(0.2, 0.55), full=False,
                                  options=RenderOptions(decentering=Decentering(p1=p, p2=-0.7 * p)),
                                  max_theta=0.97 * cam.fov / 2)
                rng = np.random.default_rng(seed)
                dets = []
                for i in range(len(ds.names)):
                    q, vis = ds.true_points(i)
                    ids = np.flatnonzero(vis)
                    dets.append(sf.Detection(q[ids] + rng.normal(0, 0.05, (ids.size, 2)), ids, cam.image_size))
                missed += line(f"{kind} {fov:g} p1={p:g} seed {seed}", *ratios(dets, TARGET))
    if not a.no_real and DATA.is_dir():
        from stereo_fisheye.imaging.read import read_image

        tg = sf.load_target(Path(__file__).resolve().parents[1] / "calibration" / "targets" / "gmsl_checkerboard_8x6.yaml")
        for folder in ("ros_gmsl_mono/images", "ros_gmsl_stereo/left", "ros_gmsl_stereo/right"):
            files = sorted((DATA / folder).glob("*.png"))
            dets = [sf.detect_checkerboard(read_image(f, grey=True), tg) for f in files]
            missed += line(f"real {folder} ({len(files)})", *ratios(dets, tg))
    print(f"decentrings the screen hid from cross-validation: {missed}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
