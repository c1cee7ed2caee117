"""Stereo rig calibration (Zhao 2019 §4.4 extended to a pair): both cameras alone, the rig transform
from their board poses, the pairs that do not fit flagged, then one joint refinement with the joint
covariance."""

from __future__ import annotations

import os
from typing import Callable, Sequence

import numpy as np

from ..camera import provenance
from ..errors import CalibrationError, InputError
from ..geometry.so3 import rotation_vector
from ..models.registry import get_model
from ..rig import StereoRig
from ..targets import PlanarTarget
from .camera import (
    _calibrate_mono,
    _camera_result,
    _check_auto_fix,
    _check_observable,
    _choose_decentering,
    _choose_model,
    _finish_mono,
    _require_views,
)
from .fit import _Problem
from ..models.spline import SPLINE
from .options import (
    DECENTERED,
    GAUGE,
    _check_board_warp,
    _check_fix,
    _check_warp_views,
    _lens_for,
    _Opts,
    _opts,
    _stages,
    _start_warp,
    _sub,
)
from .outliers import residuals
from .pairs import (
    CHI2_6_PAIR,
    _pair_reason,
    _pair_test,
    _poses_alone,
    _poses_alone_cams,
    _relative_poses,
    _relative_with_cov,
    _resolve_symmetry,
    _robust_rig,
)
from .problem import Observations, State
from .results import CameraCalibration, RigCalibration, _block, _inflation, _joint_columns
from .uncertainty import uncertainty
from .views import _check_target, _detect_pairs, _load, _run_forked, _validate, _Views


def calibrate_rig(
    left_views: Sequence,
    right_views: Sequence,
    target: PlanarTarget,
    model: str = "kannala_brandt",
    n_terms: int = 5,
    image_size: tuple[int, int] | None = None,
    *,
    names: Sequence[str] | None = None,
    fix: Sequence[str] = (),
    fov_guess: float | Sequence[float] | None = None,
    decentering: bool | str = "auto",
    board_warp: bool = False,
    loss: str = "huber",
    outlier_k: float = 5.0,
    min_points: int = 6,
    max_rms: float | None = 2.0,
    redetect: bool = True,
    detector: Callable | None = None,
    skip_bad_input: bool = False,
    progress: Callable | None = None,
    spline_grid: int | None = None,
) -> RigCalibration:
    """Calibrate a stereo rig: both cameras' intrinsics, the rig transform and every board pose.

    Each camera is first calibrated alone (:func:`calibrate_camera`'s pipeline); the rig transform
    is seeded by a robust mean of the per-pair relative poses; then one joint adjustment runs over
    both cameras' intrinsics, ``X_right = R X_left + t`` and every board pose in the left frame,
    each camera's residuals weighted by its inverse noise variance.  Pairs where only one side sees
    the board still constrain that camera.  A pair whose relative pose disagrees with the rig
    (board moved between exposures, labels inconsistent between sides) keeps its two views as
    independent boards and is listed in ``.rejected``.

    Parameters
    ----------
    left_views, right_views : sequences of equal length
        Pair i is ``(left_views[i], right_views[i])``: images, paths, Detections or None.
    target, model, n_terms, names, fix, fov_guess, loss, outlier_k, min_points, max_rms, redetect,
    detector, progress, skip_bad_input, board_warp
        As :func:`calibrate_camera` (one deflection for the board both cameras see, in
        ``info["board_deflection"]``, each camera's and the rig's ``meta``) (``fix`` applies to both cameras; with ``skip_bad_input`` an
        unreadable file or an image of a minority size loses only its own side of the pair, with
        the reason in ``.rejected``).
    decentering : bool or "auto"
        As :func:`calibrate_camera` (default "auto"): each camera's cross-validation is run and the
        decentred model is used for both cameras when either needs it.
    model="auto", spline_grid
        As :func:`calibrate_camera`; each camera chooses by its own cross-validation and both cameras
        get the more flexible of the two choices (``info["model_choice"]``: per side).
    image_size : (width, height) or ((w, h), (w, h)), optional
        Checked against the detections.

    Returns
    -------
    RigCalibration

    Raises
    ------
    InputError
        Sequences of different lengths, bad views, bad options (as :func:`calibrate_camera`).
    CalibrationError
        Either camera has fewer than 3 usable views, or the joint fit does not meet ``max_rms``.
    """
    target = _check_target(target)
    opts = _opts(loss, outlier_k, min_points, max_rms)
    opts.board_warp = _check_board_warp(board_warp)
    if decentering not in (True, False, "auto"):
        raise InputError(f"decentering must be True, False or 'auto', got {decentering!r}")
    if decentering is True and model == "kannala_brandt":
        model = DECENTERED
    auto = decentering == "auto" and model == "kannala_brandt"
    try:
        nl, nr = len(left_views), len(right_views)
    except TypeError:
        raise InputError("left_views and right_views must be sequences of images or Detections") from None
    if nl != nr:
        raise InputError(f"left_views has {nl} views but right_views has {nr}: pair i is (left[i], right[i])")
    sizes: list = [image_size, image_size]
    if image_size is not None and len(image_size) == 2 and not np.isscalar(image_size[0]):
        sizes = [tuple(image_size[0]), tuple(image_size[1])]
    lens = _lens_for("kannala_brandt" if model == "auto" else model, n_terms, spline_grid)
    fix = _check_fix(lens, fix) if model != "auto" else _check_auto_fix(fix)
    notes_l: dict = {}
    notes_r: dict = {}
    items_l, names_l, src_l = _load(left_views, names, "left ", skip_bad_input, notes_l)
    # the right camera's results carry the right files' names when the views are files
    right_is_files = all(isinstance(v, (str, os.PathLike)) for v in right_views) if isinstance(right_views, Sequence) else False
    items_r, names_r, src_r = _load(right_views, None if right_is_files else names, "right ", skip_bad_input, notes_r)
    _refuse_same_sides(src_l, src_r, names_l)
    dl, dr = _detect_pairs(items_l, items_r, src_l, src_r, target, detector, None, progress)
    raw = (list(dl), list(dr))  # camera-free: each later round corrects these through the refined rig
    vl = _validate(dl, names_l, src_l, target, sizes[0], "left ", skip_bad_input, notes_l)
    vr = _validate(dr, names_r, src_r, target, sizes[1], "right ", skip_bad_input, notes_r)
    _check_warp_views(opts, vl, "left ")
    _check_warp_views(opts, vr, "right ")
    images = redetect and any(s is not None for s in src_l + src_r)
    auto_model = spline_grid if model == "auto" else False
    choose = auto or auto_model is not False
    # with images the model is chosen once the detections are final (bias-corrected through the rig)
    rc = _rig_pipeline(vl, vr, target, lens, fix, fov_guess, opts, None, auto and not images, n_terms,
                       False if images else auto_model)
    lens = get_model(rc.rig.left.model, n_params=rc.rig.left.params.size)  # the model chosen
    rounds = 0
    if images:
        for _ in range(2):
            dl, dr = _detect_pairs(items_l, items_r, src_l, src_r, target, detector, rc.rig, raw=raw)
            try:
                vl2 = _validate(dl, names_l, src_l, target, sizes[0], "left ", skip_bad_input, notes_l)
                vr2 = _validate(dr, names_r, src_r, target, sizes[1], "right ", skip_bad_input, notes_r)
                new = _rig_pipeline(vl2, vr2, target, lens, fix, None, opts, (rc.rig.left, rc.rig.right))
            except CalibrationError:
                break
            if not new.rms < rc.rms:
                break
            rc, rounds, vl, vr = new, rounds + 1, vl2, vr2
        if choose:
            rc = _rig_pipeline(vl, vr, target, lens, fix, None, opts, (rc.rig.left, rc.rig.right), auto, n_terms,
                               auto_model)
    rc.info["redetect_rounds"] = rounds
    rc.rig.meta["calibration"]["redetect_rounds"] = rounds
    problem = rc.rig.implausible()
    if problem:
        raise CalibrationError(f"the calibrated rig is implausible: {problem}")
    return rc


def _refuse_same_sides(items_l: list, items_r: list, names: list) -> None:
    """The same image given for both sides of a pair: a rig of one camera twice, refused up front."""
    same = [names[i] for i, (a, b) in enumerate(zip(items_l, items_r))
            if isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape and np.array_equal(a, b)]
    if same and len(same) * 2 > len(items_l):
        raise InputError(f"the left and right images of {len(same)} of {len(items_l)} pairs are identical (e.g. "
                         f"{same[0]}): the same folder given for both sides? give the right camera's images")
    if same:
        raise InputError(f"pair {', '.join(same[:5])}: the left and right images are identical; remove the pair")


def _rig_pipeline(vl: _Views, vr: _Views, target, lens, fix, fov_guess, opts: _Opts, initial,
                  auto_decentering: bool = False, n_terms: int = 5, auto_model=False) -> RigCalibration:
    """Each camera alone (optionally choosing the decentring terms, or with ``auto_model`` -- False, or
    the spline grid, None for the default -- the model), then the joint adjustment."""
    il, ir = initial if initial is not None else (None, None)
    fix_l = tuple(f for f in fix if f in lens.param_names)

    def side_job(v: _Views, init, side: str):
        """One camera alone, with its own model choice: independent of the other side."""
        def job():
            cal = _finish_mono(_calibrate_mono(v, target, lens, fix_l, init, fov_guess, opts, side), target, opts,
                               side)
            ch = None
            if auto_model is not False:
                ch = _choose_model(cal, cal.info["_mono"], v, target, n_terms, fix, opts, side, auto_model)
            elif auto_decentering:
                ch = _choose_decentering(cal, cal.info["_mono"], v, target, n_terms, fix, opts, side=side)
            final = cal if ch is None else ch
            final.info["_pose_covs"] = _mono_pose_covs(final)  # the pair test's input, while the other side runs
            if os.getpid() != parent:  # in a child: the views stay with the parent
                for c in (cal, ch):
                    if c is not None:
                        c.info["_mono"].views = None
            return cal, ch
        return job

    parent = os.getpid()
    # the two cameras at once, each in its own process where there are two cores
    (cal_l, ch_l), (cal_r, ch_r) = _run_forked([side_job(vl, il, "left"), side_job(vr, ir, "right")])
    for c, v in ((cal_l, vl), (ch_l, vl), (cal_r, vr), (ch_r, vr)):
        if c is not None:
            c.info["_mono"].views = v
    choice = None
    if auto_model is not False:  # model="auto": each side's choice; both sides get the more flexible one
        choice = {"left": ch_l.info["model_choice"], "right": ch_r.info["model_choice"]}
        order = [c.camera.model for c in (cal_l, ch_l, ch_r)]
        best = max(order, key=lambda m: (m == DECENTERED) + 2 * (m == SPLINE))
        lens = _lens_for(best, n_terms, auto_model)
        fix = tuple(f for f in fix if f in lens.param_names)
        cal_l, cal_r = [c if c.camera.model == best else _finish_mono(
            _calibrate_mono(v, target, lens, fix, c.camera, None, opts, side), target, opts, side)
            for c, v, side in ((ch_l, vl, "left"), (ch_r, vr, "right"))]
    elif auto_decentering:
        choice = {"left": ch_l.info["model_choice"], "right": ch_r.info["model_choice"]}
        if DECENTERED in (ch_l.camera.model, ch_r.camera.model):
            lens = _lens_for(DECENTERED, n_terms)
            cal_l = ch_l if ch_l.camera.model == DECENTERED else _finish_mono(
                _calibrate_mono(vl, target, lens, fix, cal_l.camera, None, opts, "left"), target, opts, "left")
            cal_r = ch_r if ch_r.camera.model == DECENTERED else _finish_mono(
                _calibrate_mono(vr, target, lens, fix, cal_r.camera, None, opts, "right"), target, opts, "right")
    rc = _joint(cal_l, cal_r, vl, vr, target, lens, fix, opts)
    if choice is not None:
        rc.info["model_choice"] = choice
        rc.rig.meta["calibration"]["model_choice"] = choice
    return rc


def _mono_pose_covs(cal: CameraCalibration) -> dict[int, tuple]:
    """Per used view: its board pose fitted alone with the camera's own calibration, with covariance."""
    prob = cal.info["_mono"].prob
    lens, params = prob.st.lenses[0], prob.st.intr[0]
    views, subsets, inits = [], [], []
    for i, p in enumerate(cal.poses):
        if p is None:
            continue
        m = prob.active & (prob.obs.view == i)
        if m.sum() < 4:
            continue
        views.append(i)
        subsets.append(_sub(prob.obs, m))
        inits.append((p[0], p[1]))
    fitted = _poses_alone(lens, params, subsets, inits, cal.sigma)
    return {i: f for i, f in zip(views, fitted) if f[2] is not None}


def _joint_retest(prob: "_Problem", pose_l: dict, pose_r: dict, sigmas, scale: float) -> dict[int, tuple]:
    """Pairs still sharing a board pose, tested again against the refitted rig and intrinsics.

    Each view's pose is fitted alone with its camera's current intrinsics; the relative poses are
    held against the current rig (:func:`_pair_test` without re-estimating the rig), with the
    covariance scale of the first test.
    """
    st, obs = prob.st, prob.obs
    n_img = np.bincount(obs.view[prob.base] * 2 + obs.cam[prob.base], minlength=2 * len(prob.names[0]))
    pairs = [(i, b) for i, b in pose_l.items() if pose_r.get(i) == b and n_img[2 * i] >= 4 and n_img[2 * i + 1] >= 4]
    local = np.full(len(prob.names[0]), -1, dtype=np.int64)  # view -> its board in the refit
    local[[i for i, _ in pairs]] = np.arange(len(pairs))
    jobs = []
    for c in (0, 1):  # every view of both cameras in one adjustment, each pose in its own camera's frame
        o = _sub(obs, prob.base & (obs.cam == c) & (local[obs.view] >= 0))
        o.pose = local[o.view]
        jobs.append((st.lenses[c], st.intr[c], o, [prob._pose_in_cam(b, c) for _, b in pairs], sigmas[c]))
    fitted = _poses_alone_cams(jobs)
    rel = {}
    for k, (i, _) in enumerate(pairs):
        sides = (fitted[0][k], fitted[1][k])
        if sides[0][2] is not None and sides[1][2] is not None:
            rel[i] = _relative_with_cov(*sides)
    if not rel:
        return {}
    _, _, bad, _ = _pair_test(rel, st.R_rig, st.t_rig, refit=False, scale=scale)
    return bad


def _joint(cal_l: CameraCalibration, cal_r: CameraCalibration, vl: _Views, vr: _Views, target, lens, fix,
           opts: _Opts) -> RigCalibration:
    rel = _relative_poses(cal_l, cal_r)
    if not rel:
        raise CalibrationError("no pair has the board detected in both cameras: the rig transform is unobservable")
    R_rig, t_rig, bad0 = _robust_rig(rel)  # a robust start
    relabelled = _resolve_symmetry(bad0, cal_r, target, R_rig, t_rig, rel)
    mono_l, mono_r = cal_l.info["_mono"], cal_r.info["_mono"]
    pl, pr = mono_l.prob, mono_r.prob
    for i, perm in relabelled.items():  # the right view's labels turned to agree with the left
        m = pr.obs.view == i
        pr.obs.ids[m] = perm[pr.obs.ids[m]]
        pr.obs.X[m] = target.points()[pr.obs.ids[m]]
    # the pair test proper: relative poses with their covariances from the two monocular fits
    cl = cal_l.info.get("_pose_covs") or _mono_pose_covs(cal_l)
    cr = _mono_pose_covs(cal_r) if relabelled or "_pose_covs" not in cal_r.info else cal_r.info["_pose_covs"]
    relc = {i: _relative_with_cov(cl[i], cr[i]) for i in rel if i in cl and i in cr}
    bad: dict = {}
    scale = 1.0
    if len(relc) >= 3:
        R_rig, t_rig, bad, scale = _pair_test(relc, R_rig, t_rig)
    else:  # too few pairs to scale covariances: the robust start's verdict
        bad = {i: (da, dt, float("nan")) for i, (da, dt) in bad0.items()}
    rejected: list[dict] = []
    names = vl.names
    for i in sorted(bad):
        rejected.append({"view": names[i], "right": vr.names[i], "index": i, "side": "pair", "ids": None,
                         "reason": _pair_reason(*bad[i])})
    # board poses in the left frame: one per pair, two for a split pair
    n = len(names)
    pose_l: dict[int, int] = {}
    pose_r: dict[int, int] = {}
    Rs, ts = [], []
    for i in range(n):
        has_l = cal_l.poses[i] is not None
        has_r = cal_r.poses[i] is not None
        if has_l:
            pose_l[i] = len(Rs)
            Rs.append(cal_l.poses[i][0])
            ts.append(cal_l.poses[i][1])
        if has_r:
            if has_l and i not in bad:
                pose_r[i] = pose_l[i]
            else:
                Rr, tr = cal_r.poses[i]
                pose_r[i] = len(Rs)
                Rs.append(R_rig.T @ Rr)
                ts.append(R_rig.T @ (tr - t_rig))
    if not Rs:  # pragma: no cover - the monocular fits guarantee views
        raise CalibrationError("no usable pair")

    def side_obs(prob: _Problem, cam: int, pose_of: dict[int, int]):
        m = prob.base & np.isin(prob.obs.view, list(pose_of))  # outlier points are judged again
        o = _sub(prob.obs, m)
        o.cam = np.full(o.n, cam, dtype=np.int64)
        o.pose = np.array([pose_of[int(v)] for v in o.view], dtype=np.int64)
        return o

    obs = Observations.concat([side_obs(pl, 0, pose_l), side_obs(pr, 1, pose_r)])
    free = [_stages(lens, fix)[-1], _stages(lens, fix)[-1]]
    st = State([lens, lens], [pl.st.intr[0].copy(), pr.st.intr[0].copy()], free,
                    np.array(Rs), np.array(ts), np.ones(len(Rs), dtype=bool), R_rig, t_rig, True)
    if opts.board_warp:  # one board for both cameras: start from the mean of the two monocular fits
        _start_warp(st, target, 0.5 * (pl.st.warp + pr.st.warp))
    sig = (cal_l.sigma, cal_r.sigma)
    w_cam = np.array([1.0 / max(sig[0], 1e-4) ** 2, 1.0 / max(sig[1], 1e-4) ** 2])
    prob = _Problem(st, obs, [vl.names, vr.names], opts, w_cam, sides=("left", "right"))
    prob.rejected = [r for r in cal_l.rejected + cal_r.rejected if r.get("ids") is None] + rejected

    def split(found: dict) -> None:
        for i, (da, dt, ns) in sorted(found.items()):
            b_new = prob.st.R_pose.shape[0]
            Rr, tr = prob._pose_in_cam(pose_r[i], 1)
            prob.st.R_pose = np.concatenate([prob.st.R_pose, (prob.st.R_rig.T @ Rr)[None]])
            prob.st.t_pose = np.concatenate([prob.st.t_pose, (prob.st.R_rig.T @ (tr - prob.st.t_rig))[None]])
            prob.st.free_pose = np.concatenate([prob.st.free_pose, [True]])
            prob.obs.pose[(prob.obs.view == i) & (prob.obs.cam == 1)] = b_new
            pose_r[i] = b_new
            prob.rejected.append({"view": names[i], "right": vr.names[i], "index": i, "side": "pair", "ids": None,
                                  "reason": _pair_reason(da, dt, ns, " after refitting the rig")})

    # refit the rig on the agreeing pairs and test the pairs again until none is left over
    settled = False
    for _ in range(3):
        prob.fit(free, robust=True, ftol=1e-7)
        found = _joint_retest(prob, pose_l, pose_r, sig, scale)
        if not found:
            settled = True
            break
        split(found)
    prob.refine([] if settled else [free], last_rounds=1)  # settled: the robust fit is the one just done
    found = _joint_retest(prob, pose_l, pose_r, sig, scale)
    if found:
        split(found)
        prob.refine([free], last_rounds=1)
    for c, side in ((0, "left"), (1, "right")):
        _require_views(len(prob.usable_views(c)), names, prob.rejected, side)
        _check_observable(prob, c, side)
    prob.require_convergence("rig")
    unc = uncertainty(prob.st, prob.obs, prob.active * w_cam[prob.obs.cam])
    s2 = unc.s2
    res = residuals(prob.st, prob.obs)  # one evaluation for both cameras' results and the rms
    left = _camera_result(prob, 0, unc, vl, target, vl.image_size, {"seed_fov_deg": cal_l.info.get("seed_fov_deg")},
                          res)
    right = _camera_result(prob, 1, unc, vr, target, vr.image_size, {"seed_fov_deg": cal_r.info.get("seed_fov_deg")},
                           res)
    rcols = unc.layout.rig_col + np.arange(6)
    cov_rig = _block(unc.stated, rcols)
    cov_rig_formal = _block(unc.formal, rcols)
    # everything at once, in the order triangulation uses: the layout's rig block is over the
    # LM's left-multiplied rotation increment, R <- exp(dw) R, as triangulation's rig.w_* is
    jcols = _joint_columns(unc.layout)
    cov_joint = _block(unc.stated, jcols)
    cov_joint_formal = _block(unc.formal, jcols)
    rig_names = ("rx", "ry", "rz", "tx", "ty", "tz")
    unc_rig = _inflation(cov_rig_formal, cov_rig, rig_names, unc)
    unc_rig["max_variance_ratio_joint"] = float(max(unc.ratios[0], 1.0)) if unc.ratios.size else 1.0
    _, norms, valid = res
    m = prob.active & valid
    rms = float(np.sqrt(np.mean(norms[m] ** 2)))
    per_view, poses = [], [None] * n
    for i in range(n):
        row = {"view": names[i], "right": vr.names[i], "index": i}
        any_ = False
        for c, side in ((0, "left"), (1, "right")):
            s = m & (prob.obs.view == i) & (prob.obs.cam == c)
            row[f"n_{side}"] = int(s.sum())
            row[f"rms_{side}"] = float(np.sqrt(np.mean(norms[s] ** 2))) if s.any() else None
            any_ |= bool(s.any())
        if any_:
            per_view.append(row)
            if i in pose_l and (m & (prob.obs.view == i) & (prob.obs.cam == 0)).any():
                b = pose_l[i]
            else:
                b = int(prob.obs.pose[(prob.obs.view == i) & (prob.obs.cam == 1)][0])
            poses[i] = (prob.st.R_pose[b].copy(), prob.st.t_pose[b].copy())
    summary = {"rms_px": rms, "rms_left_px": left.rms, "rms_right_px": right.rms, "n_pairs": len(per_view),
               "per_view": per_view, "rejected": prob.all_rejected, "target": target.to_dict(), "model": lens.name,
               "rig_std": {"rotation_deg": np.degrees(np.sqrt(np.diag(cov_rig)[:3])).tolist(),
                           "translation_mm": (1000 * np.sqrt(np.diag(cov_rig)[3:])).tolist()},
               "gauge": f"{GAUGE} held fixed in both cameras", "uncertainty": unc_rig,
               "convergence": getattr(prob, "convergence", None),
               # what a later pair is held against (measure's pose test): the same chi-square(6) test
               # with the covariance scale these pairs showed and the pixel noise their poses assumed;
               # none where too few pairs estimated the scale (the test would be the formal one's)
               "pair_test": {"covariance_scale": float(scale), "pixel_sigma_px": [float(sig[0]), float(sig[1])],
                             "threshold_chi2_6": CHI2_6_PAIR, "n_pairs": len(relc)} if len(relc) >= 3 else None}
    if prob.st.warp is not None:
        summary["board_deflection"] = left.info["board_deflection"]
    rig = StereoRig(left.camera, right.camera, prob.st.R_rig, prob.st.t_rig, covariance=cov_rig,
                    joint_covariance=cov_joint, meta=provenance(calibration=summary))
    for cal in (left, right):
        cal.info.pop("_mono", None)
    if opts.max_rms is not None and not rms <= opts.max_rms:
        raise CalibrationError(f"the rig does not fit (rms {rms:.3g} px > max_rms={opts.max_rms:g} px)")
    info = {"s2": s2, "rig_rotvec": rotation_vector(prob.st.R_rig), "uncertainty": unc_rig,
            "relabelled_right": {names[i]: "turned by a symmetry of the grid to agree with the left labels"
                                 for i in relabelled}}
    if "board_deflection" in summary:
        info["board_deflection"] = summary["board_deflection"]
    if relabelled:
        rig.meta["calibration"]["relabelled_right"] = info["relabelled_right"]
    return RigCalibration(rig, rms, left, right, cov_rig, per_view, prob.all_rejected, poses, list(names), info,
                          cov_rig_formal, cov_joint, cov_joint_formal)
