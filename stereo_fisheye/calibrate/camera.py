"""Calibration of one fisheye camera or a stereo rig from views of a planar target (Zhao 2019 §4.2-4.4).

Pipeline (Zhao 2019 §4.2-4.4)
------------------------
1. **Seed** (paper §4.2-4.3, automatic, no user guess for 120-200 degree lenses): principal point
   at the image centre, pixel scale from the image size and a field-of-view guess (eq 18), k1, k2
   fitted to r = f theta over 0-75 degrees; per view a homography (2-D DLT, eq 19) on the ~9
   centres nearest the principal point, lifted to rays through the seed model and decomposed to a
   pose.  Several field-of-view guesses are tried; the one whose poses fit best wins.  A view
   whose seed fits tens of times worse than the others (the planar tilt ambiguity of a small
   patch) is seeded again from all its points and the tilt-mirrored twins; the best is kept.
2. **Refine**: Levenberg-Marquardt over intrinsics and every board pose (and, for a rig, the rig
   transform) with analytic Jacobians (the registry's ``project_jacobians`` chained with the pose
   derivatives) and the sparse block structure; staged poses -> core (first radial parameter, mv,
   u0, v0) -> distortion; a robust loss (IRLS) in the stages, then k-sigma rejection (points are
   judged anew each round, views that do not fit are taken out for good), then a plain
   least-squares fit on the inliers, whose normal matrix (Schur complement of the pose blocks)
   gives the formal covariance of the intrinsics and the rig transform.
3. **Uncertainty**: the formal covariance assumes independent residuals; real ones are
   correlated within a view (board flatness, blur, model misfit where the view lies), and the
   views scatter more than it says.  The stated covariance (``.covariance``, and the camera's and
   the rig's) is the formal one enlarged along the directions where the views (pairs, for a rig)
   disagree more than it predicts, from the view-clustered sandwich estimate
   (:func:`calib_core.uncertainty`: one pass at the solution, no refit); ``.covariance_formal``
   keeps the formal one and ``info["uncertainty"]`` the inflation (largest variance ratio,
   standard-deviation ratio per parameter).  A rig calibration states all of it at once as well
   (``RigCalibration.joint_covariance``, carried by the rig as ``rig.joint_covariance``): both
   cameras and the rig transform with their cross-terms, which triangulation propagates.
4. **Gauge**: only ``k_i * mu`` (and ``f * mu``) is observable, so ``mu`` is held fixed at its seed
   value; its row and column of the covariance are zero.
5. **Detect <-> calibrate**: when images are given, they are detected again with the calibrated
   camera (bias-corrected centres) and the calibration is refined again while that lowers the
   error.

Bad input raises :class:`~stereo_fisheye.errors.InputError` (wrong types, sizes, ids beyond the
target) or :class:`~stereo_fisheye.errors.CalibrationError` (fewer than 3 usable views, all views
fronto-parallel, the data do not fit); views and points that do not fit are dropped and listed
with the reason in ``.rejected``.  A calibration is never returned silently bad.

Example
-------
>>> import numpy as np, stereo_fisheye as sf
>>> from stereo_fisheye import synthetic
>>> cam = synthetic.classic_camera("equisolid", 185.0)          # the truth
>>> target = sf.CircleGridTarget(7, 9, 0.04, 0.01)
>>> ds = synthetic.make_dataset(cam, target, 8, render=False, seed=1)
>>> views = []
>>> for i in range(8):
...     q, vis = ds.true_points(i)
...     views.append(sf.Detection(q[vis], np.flatnonzero(vis), cam.image_size))
>>> cal = sf.calibrate_camera(views, target)                      # no guess needed
>>> bool(cal.rms < 1e-3), cal.camera.model, len(cal.per_view)
(True, 'kannala_brandt', 8)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from ..camera import CameraModel, provenance
from ..errors import CalibrationError, InputError, ModelError
from ..models.base import LensModel
from ..models.radial import RadialModel
from ..models.registry import get_model
from ..targets import PlanarTarget
from .fit import _Problem, _reseed_outlier_views, _seed_fov, _seed_state
from ..models.spline import SPLINE
from .options import (
    DECENTERED,
    _check_board_warp,
    _check_fix,
    _check_warp_views,
    _convert_seed,
    _lens_for,
    _observations,
    _Opts,
    _opts,
    _stages,
    _start_warp,
    _sub,
)
from .outliers import residual_norms, residuals, robust_sigma
from .problem import State
from .results import CameraCalibration, _block, _deflection_info, _inflation
from .solver import levenberg_marquardt
from .uncertainty import Uncertainty, uncertainty
from .views import _check_target, _prepare, _redetect, _validate, _Views


@dataclass
class _Mono:
    prob: _Problem
    lens: LensModel
    image_size: tuple[int, int]
    views: _Views
    pose_of_view: dict[int, int]
    seed_fov: float | None


def _calibrate_mono(views: _Views, target: PlanarTarget, lens: LensModel, fix: tuple[str, ...],
                    initial: CameraModel | None, fov_guesses, opts: _Opts, side: str | None = None) -> _Mono:
    dets = views.dets
    rejected = list(views.rejected)
    pose_of_view: dict[int, int] = {}
    for i, d in enumerate(dets):
        if d is None:
            continue
        if len(d) < opts.min_points:
            rejected.append({"view": views.names[i], "index": i, "side": side,
                             "reason": f"only {len(d)} points (at least {opts.min_points} are needed)", "ids": None})
            continue
        pose_of_view[i] = len(pose_of_view)
    _require_views(len(pose_of_view), views.names, rejected, side)
    obs = _observations(dets, target, 0, pose_of_view)
    nb = len(pose_of_view)
    seed_fov = None
    if initial is None and lens.fixed_params:  # a regularised extension (spline): seeded from the plain KB fit
        kb_lens = _lens_for("kannala_brandt", 5)
        kb = _calibrate_mono(views, target, kb_lens, tuple(f for f in fix if f in kb_lens.param_names), None,
                             fov_guesses, opts, side)
        initial = CameraModel(kb_lens, kb.prob.st.intr[0].copy(), views.image_size,
                              meta={"calibration": {"theta_max_observed_deg": _observed_theta_max(kb.prob, 0)}})
        seed_fov = kb.seed_fov
    if initial is not None:
        if not isinstance(initial, CameraModel):
            raise InputError(f"initial must be a CameraModel, got {type(initial).__name__}")
        if tuple(initial.image_size) != tuple(views.image_size):
            raise InputError(f"initial camera is for images of {initial.image_size}, the views are {views.image_size}")
        if initial.model == lens.name and initial.lens.n_params == lens.n_params:
            params = initial.params.copy()
        elif initial.model in ("kannala_brandt", DECENTERED) or isinstance(initial.lens, RadialModel):
            params = _from_camera(lens, initial)
        else:
            params = _convert_seed(lens, _kb_from_camera(initial), 5)
        st, ok = _seed_state(lens, params, obs, nb, initial.lens, initial.params)
    else:
        best = _seed_fov(views, obs, nb, fov_guesses, opts)
        if best is None:
            raise CalibrationError(
                f"{side + ': ' if side else ''}no field-of-view guess gives a pose for 3 views; are these views of "
                f"{target!r}?")
        _, seed_fov, kb, st_kb, ok = best
        params = _convert_seed(lens, kb, 5)
        st = State([lens], [params], [np.zeros(lens.n_params, dtype=bool)], st_kb.R_pose.copy(),
                        st_kb.t_pose.copy(), ok.copy())
    for i, b in pose_of_view.items():
        if not ok[b]:
            rejected.append({"view": views.names[i], "index": i, "side": side,
                             "reason": "no pose: the central points are collinear or do not unproject", "ids": None})
    prob = _Problem(st, obs, [views.names], opts, sides=(side,))
    prob.exclude(~ok[obs.pose])
    prob.rejected = rejected
    stages = _stages(lens, fix)
    prob.fit([stages[0]], robust=True, ftol=1e-7, max_iter=8)
    if _reseed_outlier_views(prob, target):
        prob.fit([stages[0]], robust=True, ftol=1e-7, max_iter=8)
    prob.reject_mirrored(target)
    prob.refine([[s] for s in stages[1:]])
    if opts.board_warp:  # the board's deflection, once the lens is close
        _start_warp(prob.st, target)
        prob.refine([stages[-1:]])
    _require_views(len(prob.usable_views(0)), views.names, prob.rejected, side)
    return _Mono(prob, lens, views.image_size, views, pose_of_view, seed_fov)


def _from_camera(lens: LensModel, cam: CameraModel) -> np.ndarray:
    """Parameters of ``lens`` taken over from a camera of a related model (by name, zero otherwise)."""
    p = np.zeros(lens.n_params)
    for j, n in enumerate(lens.param_names):
        if n in cam.param_names:
            p[j] = cam.param(n)
    if p[0] == 0:
        p[0] = cam.params[0]
    if hasattr(lens, "complete_seed"):  # the spline: control values zero, the domain from the data's reach
        seen = (cam.meta.get("calibration") or {}).get("theta_max_observed_deg") if isinstance(cam.meta, dict) else None
        p = lens.complete_seed(p, cam.image_size, np.radians(seen) if isinstance(seen, (int, float)) else None)
    return p


def _kb_from_camera(cam: CameraModel) -> np.ndarray:
    fx, _ = cam.focal_pixels()
    mu = cam.param("mu")
    return np.array([fx / mu, 0, 0, 0, 0, mu, cam.param("mv"), cam.param("u0"), cam.param("v0")])


def _check_auto_fix(fix) -> tuple[str, ...]:
    """``fix`` for ``model="auto"``: names of any of the candidate models."""
    names = set().union(*(_lens_for(m, 5).param_names for m in AUTO_MODELS))
    fix = (fix,) if isinstance(fix, str) else tuple(fix or ())
    bad = [f for f in fix if f not in names]
    if bad:
        raise InputError(f"fix: {bad} are not parameters of any model model='auto' chooses from {AUTO_MODELS}")
    return fix


def _require_views(n: int, names: list[str], rejected: list[dict], side: str | None) -> None:
    if n >= 3:
        return
    why = "; ".join(f"{r['view']}: {r['reason']}" for r in rejected if r.get("ids") is None) or "no views given"
    raise CalibrationError(
        f"{side + ' camera: ' if side else ''}only {n} usable view(s) of {len(names)}; at least 3 are needed "
        f"(and more, tilted by 20-50 degrees and reaching the image edges, for a good calibration). "
        f"Rejected: {why}")


def _check_observable(prob: _Problem, c: int, side: str | None) -> None:
    """CalibrationError when every board is fronto-parallel or the focal length is undetermined."""
    o = prob.opts
    tilts = []
    for b in _view_poses(prob, c).values():
        R, _ = prob._pose_in_cam(b, c)
        tilts.append(np.degrees(np.arccos(min(1.0, abs(R[2, 2])))))
    if tilts and max(tilts) < o.fronto_deg:
        raise CalibrationError(
            f"{side + ' camera: ' if side else ''}all {len(tilts)} views are fronto-parallel (largest board tilt "
            f"{max(tilts):.2f} degrees): the focal length is unobservable; tilt the board by 20-50 degrees in "
            "some views")


def _view_poses(prob: _Problem, c: int) -> dict[int, int]:
    """View -> board pose of camera ``c``'s active observations (the first observation's, per view)."""
    m = prob.active & (prob.obs.cam == c)
    views, first = np.unique(prob.obs.view[m], return_index=True)
    return {int(v): int(b) for v, b in zip(views, prob.obs.pose[m][first])}


def _observed_theta_max(prob: _Problem, c: int) -> float:
    m = prob.active & (prob.obs.cam == c)
    if not m.any():
        return float("nan")
    p = (prob.st.R_pose[prob.obs.pose[m]] @ prob.obs.X[m][:, :, None])[:, :, 0] + prob.st.t_pose[prob.obs.pose[m]]
    if c == 1:
        p = p @ prob.st.R_rig.T + prob.st.t_rig
    return float(np.degrees(np.max(np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2]))))


def _camera_result(prob: _Problem, c: int, unc: Uncertainty, views: _Views,
                   target: PlanarTarget, image_size, extra_info: dict, res=None) -> CameraCalibration:
    """``res``: :func:`residuals` of the problem at its solution when already at hand."""
    lens = prob.st.lenses[c]
    params = prob.st.intr[c].copy()
    cols = unc.layout.intr_cols[c]
    cov = _block(unc.stated, cols)
    cov_formal = _block(unc.formal, cols)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    e_all, norms, valid = residuals(prob.st, prob.obs) if res is None else res
    m = prob.active & valid & (prob.obs.cam == c)
    rms = float(np.sqrt(np.mean(norms[m] ** 2))) if m.any() else float("nan")
    per_view, poses, resid = [], [None] * len(views.names), [None] * len(views.names)
    vp = _view_poses(prob, c)
    for v in sorted(vp):
        s = m & (prob.obs.view == v)
        e = norms[s]
        per_view.append({"view": views.names[v], "index": v, "n": int(s.sum()),
                         "rms": float(np.sqrt(np.mean(e * e))), "max": float(e.max())})
        poses[v] = prob._pose_in_cam(vp[v], c)
        resid[v] = (prob.obs.ids[s].copy(), e_all[s].copy())
    sigma = robust_sigma(norms[m]) if m.any() else float("nan")
    rejected = [r for r in prob.all_rejected if r.get("side") == prob.sides[c]]
    info = {"theta_max_observed_deg": _observed_theta_max(prob, c), "s2": unc.s2,
            "convergence": getattr(prob, "convergence", None),
            "uncertainty": _inflation(cov_formal, cov, lens.param_names, unc), **extra_info}
    if prob.st.warp is not None:
        info["board_deflection"] = _deflection_info(prob.st, unc)
    # the camera itself, with provenance
    cam = CameraModel(get_model(lens.name, n_params=lens.n_params), params, image_size, covariance=cov)
    cal = CameraCalibration(cam, rms, per_view, cov, std, rejected, poses, list(views.names), sigma,
                            list(views.dets), resid, info, cov_formal)
    cam.meta = provenance(calibration={**cal.summary(), "target": target.to_dict(), "model": lens.name})
    try:
        cam.meta["calibration"]["residual_field"] = cal.residual_field().summary()
    except InputError:
        pass
    return cal


def _check_quality(cal: CameraCalibration, opts: _Opts, side: str | None) -> None:
    who = f"{side} camera: " if side else ""
    if opts.max_rms is not None and not cal.rms <= opts.max_rms:
        raise CalibrationError(
            f"{who}the views do not fit the model (rms {cal.rms:.3g} px > max_rms={opts.max_rms:g} px): wrong "
            f"target geometry, a lens outside the model ({cal.camera.model}), or bad detections; worst view "
            f"{cal.worst_view()['view'] if cal.per_view else '-'}")
    k0 = cal.camera.params[0]
    # observability of the focal length: the formal covariance (a systematic error is no reason)
    rel = cal.param_std_formal[0] / abs(k0) if k0 else np.inf
    if opts.max_rms is not None and not rel <= opts.max_focal_rel_std:
        raise CalibrationError(
            f"{who}the focal length is not determined by these views (relative std {rel:.2g}); use more views, "
            "tilted by 20-50 degrees, covering the whole image")


def calibrate_camera(
    views: Sequence,
    target: PlanarTarget,
    model: str = "kannala_brandt",
    n_terms: int = 5,
    image_size: tuple[int, int] | None = None,
    *,
    names: Sequence[str] | None = None,
    fix: Sequence[str] = (),
    initial: CameraModel | None = None,
    fov_guess: float | Sequence[float] | None = None,
    loss: str = "huber",
    outlier_k: float = 5.0,
    min_points: int = 6,
    max_rms: float | None = 2.0,
    decentering: bool | str = "auto",
    redetect: bool = True,
    detector: Callable | None = None,
    progress: Callable | None = None,
    skip_bad_input: bool = False,
    board_warp: bool = False,
    spline_grid: int | None = None,
) -> CameraCalibration:
    """Calibrate one camera from views of a planar target.

    Parameters
    ----------
    views : sequence of images ((H, W) / (H, W, 3) arrays or paths) or :class:`Detection`
        One entry per view; ``None`` entries (nothing detected) are allowed and reported.  Images
        are detected with :func:`stereo_fisheye.detection.detect` (or ``detector``).
    target : CircleGridTarget or CheckerboardTarget
        Detection ids index ``target.points()``; partial boards are fine.
    model : str
        A registry name: ``kannala_brandt`` (default, eq 9), ``kannala_brandt_decentered``,
        ``kannala_brandt_spline`` (KB plus a regularised B-spline correction field, seeded from the
        plain KB fit), one of the five classic projections, or ``pinhole_brown`` (the classic model,
        for comparison); or ``"auto"``: the simplest of plain KB, KB + decentring and KB + spline
        whose 5-fold cross-validated held-out error (over views) is within noise of the best; the
        choice and the held-out errors are ``info["model_choice"]`` and go into the camera file.
    n_terms : int
        Polynomial terms of ``kannala_brandt`` (1-5).
    image_size : (width, height), optional
        Checked against the detections (default: theirs).
    names : sequence of str, optional
        View names for the reports (default: file names or ``view i``).
    fix : sequence of str
        Parameters held at their starting value (``mu`` always is: the scale gauge).
    initial : CameraModel, optional
        A starting camera.  Never required: the default seed is automatic (paper §4.2-4.3).
    fov_guess : float or sequence of float, optional
        Field-of-view guesses in degrees for the seed (default: 100, 130, 160, 190, 220; the one
        whose poses fit best is kept).
    loss : {"huber", "cauchy", "soft_l1", "linear"}
        Robust loss of the staged fits (the last fit is plain least squares on the inliers).
    outlier_k : float
        Points with an error above ``outlier_k`` robust sigmas are rejected; views with more than
        a quarter of such points are rejected whole.
    min_points : int
        Fewest points a view must keep.
    max_rms : float or None
        Pixels; a final rms above it, or a focal length determined worse than 2 % (one sigma),
        raises :class:`CalibrationError`.  None turns these quality gates off (e.g. to look at
        how a wrong model fails).
    decentering : bool or "auto"
        Use ``kannala_brandt_decentered`` (True), plain ``kannala_brandt`` (False), or let
        cross-validation over the views decide ("auto", the default: kept only when it lowers the
        held-out error by more than 2 %; the choice and the held-out errors are in
        ``info["model_choice"]`` and the camera file).  Only for ``model="kannala_brandt"``.
    redetect : bool
        With images: detect again with the calibrated camera and refine while the error drops.
    detector : callable (image, target, camera) -> Detection or None, optional
    progress : callable wrapping an iterable, optional
        E.g. ``tqdm``; wraps the detection loop.
    skip_bad_input : bool
        Leave out, each with its reason in ``.rejected``, files that cannot be read and views of
        another image size than the majority, instead of raising (what the CLI does on a folder).
        Duplicated views (identical image content or detections) are always used once and listed.
    board_warp : bool
        Also fit a deflection of the board shared by all views, ``z = c_x (1 - u^2) + c_y (1 -
        v^2)`` in the board frame (:func:`calib_core.warp_basis`; z points into the board, so
        ``c > 0`` puts the middle behind the edges), once the lens is close.  The fitted (c_x,
        c_y) in mm with its standard deviation is ``info["board_deflection"]`` and goes into the
        camera's ``meta``; the camera itself is an ordinary one and the target is unchanged.
        Needs at least 4 views.  Default False: a flat board.
    spline_grid : int, optional
        Control values per axis of ``kannala_brandt_spline`` (10 or 16; default 16).

    Returns
    -------
    CameraCalibration

    Raises
    ------
    InputError
        Views not a sequence, unreadable images, different image sizes, ids beyond the target,
        bad options (``board_warp`` not a bool, or True with fewer than 4 views with detections).
    CalibrationError
        Fewer than 3 usable views, all views fronto-parallel, an undetermined focal length, or a
        final rms above ``max_rms``; the message names the views and reasons.
    """
    target = _check_target(target)
    opts = _opts(loss, outlier_k, min_points, max_rms)
    opts.board_warp = _check_board_warp(board_warp)
    if decentering not in (True, False, "auto"):
        raise InputError(f"decentering must be True, False or 'auto', got {decentering!r}")
    if decentering is True and model == "kannala_brandt":
        model = DECENTERED
    lens = _lens_for("kannala_brandt" if model == "auto" else model, n_terms, spline_grid)
    fix = _check_fix(lens, fix) if model != "auto" else _check_auto_fix(fix)
    vw = _prepare(views, target, image_size, names, detector=detector, progress=progress, skip_bad=skip_bad_input)
    _check_warp_views(opts, vw)
    mono = _calibrate_mono(vw, target, lens, tuple(f for f in fix if f in lens.param_names), initial, fov_guess, opts)
    cal = _finish_mono(mono, target, opts)
    if redetect and any(s is not None for s in vw.sources):  # the model is chosen on the final detections
        cal = _redetect_loop(cal, vw, target, cal.camera.lens, fix, opts, detector, None)
    rounds = cal.info.get("redetect_rounds")
    mono = cal.info["_mono"]
    if model == "auto":
        cal = _choose_model(cal, mono, mono.views, target, n_terms, fix, opts, spline_grid=spline_grid)
    elif decentering == "auto" and model == "kannala_brandt":
        cal = _choose_decentering(cal, mono, mono.views, target, n_terms, fix, opts)
    if rounds is not None:
        cal.info["redetect_rounds"] = rounds
        cal.camera.meta["calibration"]["redetect_rounds"] = rounds
    cal.info.pop("_mono", None)  # the solver's internals
    return cal


def _finish_mono(mono: _Mono, target: PlanarTarget, opts: _Opts, side: str | None = None,
                 extra: dict | None = None) -> CameraCalibration:
    prob = mono.prob
    _check_observable(prob, 0, side)
    # a side of a rig: the joint fit states the covariances, this one's formal part is enough
    prob.require_convergence(f"{side} camera" if side else "camera")
    unc = uncertainty(prob.st, prob.obs, prob.active.astype(float), clustered=side is None)
    info = {"seed_fov_deg": mono.seed_fov, **(extra or {})}
    cal = _camera_result(prob, 0, unc, mono.views, target, mono.image_size, info)
    cal.info["_mono"] = mono
    _check_quality(cal, opts, side)
    return cal


def _redetect_loop(cal: CameraCalibration, vw: _Views, target, lens, fix, opts, detector, side,
                   rounds: int = 2) -> CameraCalibration:
    """Detect again with the current camera (bias-corrected centres) while that lowers the error."""
    n_done = 0
    raw = list(vw.dets)  # the first, camera-free detections: later rounds correct them through the camera
    for _ in range(rounds):
        dets = []
        for i, src in enumerate(vw.sources):
            if src is None:
                dets.append(vw.dets[i])
                continue
            dets.append(_redetect(raw[i], src, target, cal.camera, detector))
        try:
            vw2 = _validate(dets, vw.names, vw.sources, target, vw.image_size, side + " " if side else "",
                            notes=vw.notes)
            mono = _calibrate_mono(vw2, target, lens, fix, cal.camera, None, opts, side)
            new = _finish_mono(mono, target, opts, side)
        except CalibrationError:
            break
        if not new.rms < cal.rms:
            break
        n_done += 1
        cal, vw = new, vw2
    cal.info["redetect_rounds"] = n_done
    cal.camera.meta["calibration"]["redetect_rounds"] = n_done
    return cal


CV_FTOL = 1e-6  # relative cost change that ends a cross-validation fold's fit


def _holdout_rms(mono: _Mono, lens: LensModel, params: np.ndarray, fix, opts: _Opts, k: int = 5) -> float:
    """K-fold cross-validation over views: fit on the others, fit only the poses of the held-out views."""
    per_view = _holdout_errors(mono, lens, params, fix, opts, k)
    if not per_view:
        return float("nan")
    sq, n = (sum(x[i] for x in per_view.values()) for i in (0, 1))
    return float(np.sqrt(sq / max(n, 1)))


def _warm_state(prob: _Problem, lens: LensModel, params: np.ndarray, free: np.ndarray) -> State:
    """``lens`` with ``params`` (``free`` fitted) on a fit's board poses and (fitted) board deflection."""
    st = State([lens], [params.copy()], [free.copy()], prob.st.R_pose.copy(), prob.st.t_pose.copy(),
               prob.st.free_pose.copy())
    if prob.st.warp is not None:  # every view sees the same board
        st.warp, st.warp_frame, st.free_warp = prob.st.warp.copy(), prob.st.warp_frame, True
    return st


def _holdout_errors(mono: _Mono, lens: LensModel, params: np.ndarray, fix, opts: _Opts,
                    k: int = 5) -> dict[int, tuple[float, int]]:
    """Per held-out view: (sum of squared errors px^2, number of points) of :func:`_holdout_rms`."""
    prob = mono.prob
    views = sorted(_view_poses(prob, 0))
    if len(views) < 4:
        return {}
    k = min(k, len(views))
    folds = [views[i::k] for i in range(k)]
    out: dict[int, tuple[float, int]] = {}
    stages = _stages(lens, fix)
    for fold in folds:
        test = np.isin(prob.obs.view, fold) & prob.active
        train = ~np.isin(prob.obs.view, fold) & prob.active
        st = _warm_state(prob, lens, params, stages[-1])
        # warm-started from the fit on every view; a held-out rms needs no more than 1e-6 of the cost
        st_tr, _ = levenberg_marquardt(st, _sub(prob.obs, train), None, opts.max_iter, CV_FTOL)
        st_te = st_tr.copy()
        st_te.free_intr = [np.zeros(lens.n_params, dtype=bool)]
        st_te.free_warp = False
        o_te = _sub(prob.obs, test)
        st_te, _ = levenberg_marquardt(st_te, o_te, None, opts.max_iter)
        norms, valid = residual_norms(st_te, o_te)
        for v in fold:
            m = valid & (o_te.view == v)
            out[v] = (float(np.sum(norms[m] ** 2)), int(m.sum()))
    return out


AUTO_MODELS = ("kannala_brandt", DECENTERED, SPLINE)  # simplest first


def _choose_model(cal: CameraCalibration, mono: _Mono, vw: _Views, target, n_terms, fix, opts,
                  side: str | None = None, spline_grid: int | None = None) -> CameraCalibration:
    """``model="auto"``: the simplest of :data:`AUTO_MODELS` whose held-out error is within noise of the
    best, among the models the data determine.

    Within noise: its held-out rms is at most 2 % above the best's, or the excess is not significant
    (the paired per-view differences of squared errors sum to less than twice their standard error).
    Determined: a model more flexible than plain Kannala-Brandt is taken only when its fits to the even
    and to the odd views agree within their stated uncertainty (:func:`_halves_agree`); where they do
    not, the flexible parts follow the noise of the views each half holds, and the choice is made again
    without that model.
    """
    errs = {}
    for name in AUTO_MODELS:
        lens = mono.lens if name == "kannala_brandt" else _lens_for(name, n_terms, spline_grid)
        params = cal.camera.params if name == cal.camera.model else _from_camera(lens, cal.camera)
        errs[name] = (lens, _holdout_errors(mono, lens, params, tuple(f for f in fix if f in lens.param_names), opts))
    rms = {n: (float(np.sqrt(sum(a for a, _ in e.values()) / max(sum(b for _, b in e.values()), 1))) if e else
               float("nan")) for n, (_, e) in errs.items()}
    eligible = [n for n in AUTO_MODELS if np.isfinite(rms[n])]
    chosen, halves = "kannala_brandt", {}
    while eligible:
        chosen = _within_noise(eligible, errs, rms)
        if chosen == "kannala_brandt":
            break
        lens = errs[chosen][0]
        halves[chosen] = _halves_agree(vw, target, lens, tuple(f for f in fix if f in lens.param_names), cal.camera,
                                       opts)
        if halves[chosen]["agree"]:
            break
        eligible.remove(chosen)
        chosen = "kannala_brandt"
    choice = {"criterion": "5-fold cross-validation over views (held-out rms, px): the simplest model within "
                           "noise of the best (within 2 %, or the paired per-view excess below 2 standard errors); "
                           "a model beyond kannala_brandt only where its fits to the even and the odd views agree "
                           "within their stated uncertainty",
              **rms, "chosen": chosen}
    if halves:
        choice["split_halves"] = halves
    new = cal
    if chosen != cal.camera.model:
        lens = errs[chosen][0]
        mono_c = _calibrate_mono(vw, target, lens, tuple(f for f in fix if f in lens.param_names), cal.camera, None,
                                 opts, side)
        new = _finish_mono(mono_c, target, opts, side)
    new.info["model_choice"] = choice
    new.camera.meta["calibration"]["model_choice"] = choice
    return new


def _within_noise(names: list[str], errs: dict, rms: dict) -> str:
    """The first (simplest) of ``names`` whose held-out error is within noise of the best's (the best
    itself at the latest)."""
    best = min(names, key=lambda n: rms[n])

    def within(name: str) -> bool:
        eb, en = errs[best][1], errs[name][1]
        d = np.array([en[v][0] - eb[v][0] for v in sorted(set(eb) & set(en))])
        se = float(np.sqrt(len(d)) * d.std(ddof=1)) if len(d) > 1 else np.inf
        return name == best or rms[name] <= 1.02 * rms[best] or not d.sum() > 2 * se

    return next(name for name in names if within(name))


def _halves_agree(vw: _Views, target, lens: LensModel, fix, initial: CameraModel, opts: _Opts) -> dict:
    """Fit ``lens`` to the even and to the odd views apart (from ``initial``) and compare the two
    cameras over the field both saw (:func:`stereo_fisheye.compare_cameras`, the rotation fitted, as
    :func:`stereo_fisheye.split_halves` does): ``agree`` when they differ within their stated
    uncertainty (:meth:`CameraComparison.within_uncertainty`); False, with ``why``, when a half cannot
    be fitted (fewer than 3 views, or its fit fails) or the two cannot be compared."""
    from .compare import compare_cameras

    seen = [i for i, d in enumerate(vw.dets) if d is not None]
    if len(seen) < 6:
        return {"agree": False, "why": f"only {len(seen)} views (3 per half are needed)"}
    cams = []
    for half in (seen[0::2], seen[1::2]):
        sub = _Views([d if i in half else None for i, d in enumerate(vw.dets)], vw.names, [None] * len(vw.dets), [],
                     vw.image_size)
        try:
            cams.append(_finish_mono(_calibrate_mono(sub, target, lens, fix, initial, None, opts), target, opts))
        except (CalibrationError, ModelError) as exc:
            return {"agree": False, "why": f"a half could not be fitted: {exc}"}
    tmax = min(c.info["theta_max_observed_deg"] for c in cams)
    try:
        c = compare_cameras(cams[0].camera, cams[1].camera, fit_rotation=True, theta_max_deg=tmax)
    except InputError as exc:  # no ray both halves can project
        return {"agree": False, "why": f"the halves cannot be compared: {exc}"}
    return {"agree": bool(c.within_uncertainty()), "rms_px": c.rms, "p95_px": c.p95,
            "expected_median_px": c.consistency.get("median_sigma_px"),
            "frac_within_95": c.consistency.get("frac_within_95")}


DECENTERING_GAIN = 0.98  # the decentred model is kept when its held-out rms is below this share of the plain's
# ... and cross-validation is run only when decentring lowers even the in-sample rms below this share:
# a real decentring's held-out gain was at most about twice its in-sample gain (synthetic decentring
# 1e-4 - 6e-4 on 160 - 200 degree lenses, the GMSL sets), so a quarter of the 2 % leaves a margin of
# two; no decentring at all gains ~0.05 % in-sample (two parameters' worth of fitted noise)
DECENTERING_SCREEN = 0.995


def _in_sample_rms(mono: _Mono, lens: LensModel, params: np.ndarray, fix, opts: _Opts) -> float:
    """Rms (px) of ``lens`` fitted to the plain fit's points, warm-started from its poses."""
    prob = mono.prob
    st = _warm_state(prob, lens, params, _stages(lens, fix)[-1])
    o = _sub(prob.obs, prob.active)
    st, _ = levenberg_marquardt(st, o, None, opts.max_iter, CV_FTOL)
    norms, valid = residual_norms(st, o)
    return float(np.sqrt(np.mean(norms[valid] ** 2))) if valid.any() else float("nan")


def _choose_decentering(cal: CameraCalibration, mono: _Mono, vw: _Views, target, n_terms, fix, opts,
                        side: str | None = None):
    """Decentring kept only where 5-fold cross-validation over views says it pays (by 2 %).

    Screened first on the fitted points themselves: where decentring lowers even their rms by less
    than 0.5 % (:data:`DECENTERING_SCREEN`), the plain model is kept without the cross-validation's
    ten refits.
    """
    lens_p = mono.lens
    lens_d = _lens_for(DECENTERED, n_terms)
    params_d = _from_camera(lens_d, cal.camera)
    in_plain = cal.rms  # the plain fit's rms over its active, valid points
    in_dec = _in_sample_rms(mono, lens_d, params_d, fix, opts)
    screen = {"kannala_brandt": in_plain, DECENTERED: in_dec}
    if np.isfinite(in_plain) and not in_dec < DECENTERING_SCREEN * in_plain:
        choice = {"criterion": "in-sample rms (px) of the decentred fit not 0.5 % below the plain fit's: "
                               "cross-validation (2 % held-out gain needed) not run",
                  "in_sample": screen, "chosen": "kannala_brandt"}
        cal.info["model_choice"] = choice
        cal.camera.meta["calibration"]["model_choice"] = choice
        return cal
    h_plain = _holdout_rms(mono, lens_p, cal.camera.params, fix, opts)
    h_dec = _holdout_rms(mono, lens_d, params_d, fix, opts)
    choice = {"criterion": "5-fold cross-validation over views (held-out rms, px)",
              "kannala_brandt": h_plain, DECENTERED: h_dec, "in_sample": screen}
    if np.isfinite(h_dec) and h_dec < DECENTERING_GAIN * h_plain:
        mono_d = _calibrate_mono(vw, target, lens_d, fix, cal.camera, None, opts, side)
        new = _finish_mono(mono_d, target, opts, side)
        choice["chosen"] = DECENTERED
        new.info["model_choice"] = choice
        new.camera.meta["calibration"]["model_choice"] = choice
        return new
    choice["chosen"] = "kannala_brandt"
    cal.info["model_choice"] = choice
    cal.camera.meta["calibration"]["model_choice"] = choice
    return cal


def fit_projections(views: Sequence, target: PlanarTarget,
                    models: Sequence[str] = ("perspective", "stereographic", "equidistant", "equisolid",
                                             "orthographic", "pinhole_brown", "kannala_brandt"),
                    **kw: Any) -> list[dict]:
    """Calibrate the same views with each model: which classic projection the lens resembles.

    Returns one dict per model, best first: ``model``, ``rms`` (px), ``n_points``, ``n_rejected``
    (views and points dropped), ``camera`` — or ``error`` when the model cannot be fitted at all.
    The quality gates are off (``max_rms=None``) so that failing models show how badly they fail.
    Images are detected once and the Detections reused.  Keyword arguments go to
    :func:`calibrate_camera`.
    """
    target = _check_target(target)
    kw = {**kw, "max_rms": None}
    vw = _prepare(views, target, kw.pop("image_size", None), kw.get("names"), detector=kw.pop("detector", None))
    kw.setdefault("names", vw.names)
    kw["redetect"] = False
    out = []
    for m in models:
        try:
            cal = calibrate_camera(vw.dets, target, model=m, **kw)
            out.append({"model": m, "rms": cal.rms, "n_points": int(sum(v["n"] for v in cal.per_view)),
                        "n_rejected": len(cal.rejected) - len(vw.rejected), "camera": cal.camera})
        except (CalibrationError, ModelError) as exc:
            out.append({"model": m, "rms": float("inf"), "error": str(exc)})
    return sorted(out, key=lambda d: d["rms"])
