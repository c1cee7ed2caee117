"""Calibration of one fisheye camera or a stereo rig from views of a planar target (Zhao 2019 §4.2-4.4).

Pipeline (METHODS.md §3)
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

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from . import calib_core as core
from . import calib_seed as seed
from .camera import CameraModel, provenance
from .detection import Detection
from .errors import CalibrationError, InputError, ModelError
from .models import LensModel, RadialModel, get_model
from .rig import StereoRig, rotation_vector
from .targets import PlanarTarget

GAUGE = "mu"  # the parameter held fixed: only k_i * mu is observable
LOSSES = ("huber", "cauchy", "soft_l1", "linear")
DECENTERED = "kannala_brandt_decentered"


# -- results ---------------------------------------------------------------------------------


@dataclass
class CameraCalibration:
    """Result of :func:`calibrate_camera` (and one side of :func:`calibrate_rig`).

    Attributes
    ----------
    camera : CameraModel
        The calibrated camera, with ``covariance`` set and provenance in ``meta``.
    rms : float
        Pixels: root mean square of each inlier point's reprojection-error length,
        ``sqrt(mean(|e|^2))`` as ``cv2.fisheye.calibrate`` reports it.
    per_view : list of dict
        One entry per view that was used: ``view`` (name), ``index``, ``n`` (points), ``rms``,
        ``max`` (px).
    covariance : (P, P) ndarray
        Stated covariance of ``camera.params`` (the gauge ``mu`` and fixed parameters have zero
        rows): the formal one, enlarged along the directions where the views disagree with each
        other more than independent pixel noise predicts (view-clustered estimate, see
        :func:`stereo_fisheye.calib_core.uncertainty`); never smaller than ``covariance_formal``.
        This is ``camera.covariance``.
    param_std : (P,) ndarray
        Standard deviations, ``sqrt(diag(covariance))``.
    covariance_formal : (P, P) ndarray
        The textbook ``s2 (J^T J)^-1`` (poses marginalised): right only when every residual is
        independent.  ``info["uncertainty"]`` says how much the stated one exceeds it.
    rejected : list of dict
        Views and points dropped, each ``{"view", "index", "reason", "ids"}`` (``ids`` None when
        the whole view was dropped).
    poses : list
        Board pose ``(R, t)`` in the camera frame (``X_cam = R X_board + t``) per input view,
        None for views not used.
    sigma : float
        Robust estimate of the detection noise per image axis (px).
    """

    camera: CameraModel
    rms: float
    per_view: list[dict]
    covariance: np.ndarray
    param_std: np.ndarray
    rejected: list[dict]
    poses: list
    names: list[str]
    sigma: float
    detections: list = field(default_factory=list, repr=False)
    residuals: list = field(default_factory=list, repr=False)  # per view (ids, (n, 2) px) or None
    info: dict = field(default_factory=dict)
    covariance_formal: np.ndarray | None = None

    @property
    def param_names(self) -> tuple[str, ...]:
        return self.camera.param_names

    @property
    def param_std_formal(self) -> np.ndarray:
        """(P,) standard deviations from the formal covariance (independent residuals)."""
        c = self.covariance if self.covariance_formal is None else self.covariance_formal
        return np.sqrt(np.clip(np.diag(c), 0, None))

    @property
    def n_views(self) -> int:
        return len(self.per_view)

    def worst_view(self) -> dict | None:
        return max(self.per_view, key=lambda v: v["rms"]) if self.per_view else None

    def summary(self) -> dict:
        """A JSON-friendly digest (what goes into the camera's ``meta``)."""
        return {
            "rms_px": self.rms,
            "sigma_px": self.sigma,
            "n_views": self.n_views,
            "n_points": int(sum(v["n"] for v in self.per_view)),
            "per_view": self.per_view,
            "rejected": self.rejected,
            "param_std": {n: float(s) for n, s in zip(self.param_names, self.param_std)},
            "param_std_formal": {n: float(s) for n, s in zip(self.param_names, self.param_std_formal)},
            "gauge": f"{GAUGE} held fixed (only k_i * mu is observable)",
            **{k: v for k, v in self.info.items() if k in ("seed_fov_deg", "theta_max_observed_deg",
                                                               "redetect_rounds", "model_choice", "uncertainty",
                                                               "board_deflection")},
        }


@dataclass
class RigCalibration:
    """Result of :func:`calibrate_rig`.

    Attributes
    ----------
    rig : StereoRig
        ``X_right = R @ X_left + t`` (metres) with its 6x6 ``covariance`` (rotation vector of a
        small left-multiplied rotation, then t), its ``joint_covariance`` (this
        ``joint_covariance``) and provenance in ``meta``.
    rms : float
        Pixels, over the inlier points of both cameras (as cv2.fisheye.stereoCalibrate).
    left, right : CameraCalibration
        Per-camera results from the joint adjustment (covariances are blocks of the joint one).
    covariance : (6, 6) ndarray
        Stated covariance of the rig transform (as the cameras': never smaller than the formal
        one, enlarged where the pairs disagree more than pixel noise predicts); ``rig.covariance``.
    covariance_formal : (6, 6) ndarray
        The formal one (independent residuals).
    per_view : list of dict
        Per pair: ``view``, ``index``, ``rms_left``, ``rms_right``, ``n_left``, ``n_right``.
    rejected : list of dict
        Views, points and pair constraints dropped, with ``side`` and the reason.
    poses : list
        Board pose in the left frame per pair (None when unused).
    joint_covariance : (P, P) ndarray
        Stated covariance of everything calibrated at once, over ``joint_names`` (=
        ``rig.calibration_names``: ``left.<param>`` for every left parameter, fixed ones such as
        the gauge ``mu`` with zero rows, then ``right.<param>``, then ``rig.w_x, w_y, w_z, t_x,
        t_y, t_z``), board poses marginalised: with the cross-terms between the two cameras and
        the rig transform (e.g. the right principal point against the rig rotation) that
        triangulation needs.  Its diagonal blocks are ``left.covariance``, ``right.covariance``
        and ``covariance``.  The rig-rotation part is over ``w`` with ``R_true = exp([w]x) R``:
        the adjustment's own update ``R <- exp(dw) R`` and the convention of
        :func:`stereo_fisheye.triangulate`.
    joint_covariance_formal : (P, P) ndarray
        The same from the formal covariance (independent residuals).
    """

    rig: StereoRig
    rms: float
    left: CameraCalibration
    right: CameraCalibration
    covariance: np.ndarray
    per_view: list[dict]
    rejected: list[dict]
    poses: list
    names: list[str]
    info: dict = field(default_factory=dict)
    covariance_formal: np.ndarray | None = None
    joint_covariance: np.ndarray | None = None
    joint_covariance_formal: np.ndarray | None = None

    @property
    def joint_names(self) -> list[str]:
        """Names of the rows of :attr:`joint_covariance` (``rig.calibration_names``)."""
        return self.rig.calibration_names

    @property
    def rig_std(self) -> np.ndarray:
        """(6,) standard deviations of (rotation vector (rad), t (m))."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))


# -- inputs ------------------------------------------------------------------------------------


@dataclass
class _Views:
    dets: list  # Detection | None per view
    names: list[str]
    sources: list  # image array or path (for re-detection) or None
    rejected: list[dict]
    image_size: tuple[int, int]
    notes: dict = field(default_factory=dict)  # view -> why it has no detection


def _view_name(v, i: int, names: Sequence[str] | None) -> str:
    if names is not None:
        return str(names[i])
    if isinstance(v, (str, os.PathLike)):
        return Path(v).name
    return f"view {i}"


def _check_target(target) -> PlanarTarget:
    if not isinstance(target, PlanarTarget):
        raise InputError(
            f"target must be a CircleGridTarget or CheckerboardTarget (sf.load_target), got {type(target).__name__}")
    return target


def _load(views, names, side: str = "", skip_bad: bool = False, notes: dict | None = None):
    """Images read (grey) or Detections taken as they are: ``(items, names, sources)``.

    With ``skip_bad`` an unreadable file becomes an empty view whose reason goes into ``notes``.
    """
    from . import io as _io
    from .errors import FileFormatError

    if isinstance(views, (str, os.PathLike, np.ndarray, Detection)) or not isinstance(views, Iterable):
        raise InputError(f"{side}views must be a sequence of images (arrays or paths) or Detections")
    views = list(views)
    if names is not None and len(names) != len(views):
        raise InputError(f"{side}names: {len(names)} names for {len(views)} views")
    items, nm, src = [], [], []
    for i, v in enumerate(views):
        name = _view_name(v, i, names)
        nm.append(name)
        img = None
        if v is None or isinstance(v, Detection):
            pass
        elif isinstance(v, (str, os.PathLike)):
            try:
                img = _io.read_image(v, grey=True)
            except FileFormatError as exc:
                if not skip_bad:
                    raise
                if notes is not None:
                    notes[i] = f"skipped, unreadable: {exc}"
                v = None
        elif isinstance(v, np.ndarray):
            if v.ndim not in (2, 3) or v.size == 0:
                raise InputError(f"{side}{name}: an image must be an (H, W) or (H, W, 3) array, got shape {v.shape}")
            img = _io.to_grey(v)
        else:
            raise InputError(f"{side}{name}: expected an image (array or path) or a Detection, got {type(v).__name__}")
        items.append(v if img is None else None)
        src.append(img)
    return items, nm, src


def _missing(dets, names, sources, side: str, notes: dict | None = None) -> list[dict]:
    out = []
    notes = notes or {}
    for i, d in enumerate(dets):
        if d is None:
            why = notes.get(i) or ("no target detected in the image" if sources[i] is not None
                                   else "no detection (None): the target was not found in this view")
            out.append({"view": names[i], "index": i, "side": side.strip() or None, "reason": why, "ids": None})
    return out


def _duplicates(dets, src, nm, notes: dict) -> list:
    """Views with the same image content or the same detection as an earlier one: used once."""
    import hashlib

    seen_img: dict = {}
    seen_det: dict = {}
    dets = list(dets)
    for i, d in enumerate(dets):
        if d is None:
            continue
        if src[i] is not None:
            a = np.ascontiguousarray(src[i])
            key = (a.shape, hashlib.sha1(a.tobytes()).hexdigest())
            if key in seen_img:
                notes[i] = f"duplicate of {nm[seen_img[key]]} (identical image content): used once"
                dets[i] = src[i] = None
                continue
            seen_img[key] = i
        key = (d.ids.tobytes(), np.round(d.points, 6).tobytes())
        if key in seen_det:
            notes[i] = f"duplicate of {nm[seen_det[key]]} (identical detections): used once"
            dets[i] = src[i] = None
            continue
        seen_det[key] = i
    return dets


def _validate(dets, nm, src, target: PlanarTarget, image_size, side: str = "", skip_bad: bool = False,
              notes: dict | None = None) -> _Views:
    """Image sizes agree (and with ``image_size``), ids within the target; None views listed.

    With ``skip_bad`` views of another size than the majority are left out with a note instead
    of raising.  Duplicated views (identical image or detections) are always used once.
    """
    notes = dict(notes or {})
    src = list(src)
    dets = _duplicates(dets, src, nm, notes)
    if skip_bad and image_size is None:
        count: dict = {}
        for d in dets:
            if d is not None:
                count[tuple(d.image_size)] = count.get(tuple(d.image_size), 0) + 1
        if len(count) > 1:
            major = max(count, key=lambda k: count[k])
            for i, d in enumerate(dets):
                if d is not None and tuple(d.image_size) != major:
                    notes[i] = (f"skipped: image size {tuple(d.image_size)} differs from the majority {major} "
                                f"({count[major]} views)")
                    dets[i] = src[i] = None
    sizes: dict = {}
    for i, d in enumerate(dets):
        if d is not None:
            sizes.setdefault(tuple(d.image_size), i)
    if image_size is not None:
        try:
            isz = (int(image_size[0]), int(image_size[1]))
        except Exception:
            raise InputError(f"image_size must be (width, height), got {image_size!r}") from None
        for i, d in enumerate(dets):
            if d is not None and tuple(d.image_size) != isz:
                raise InputError(f"{side}{nm[i]}: image size {d.image_size} differs from image_size={isz}")
    elif len(sizes) > 1:
        (s0, i0), (s1, i1) = list(sizes.items())[:2]
        raise InputError(f"{side}views have different image sizes: {nm[i0]} is {s0}, {nm[i1]} is {s1}")
    elif not sizes:
        raise CalibrationError(f"{side}no view has a detection (of {len(dets)} views); nothing to calibrate")
    else:
        isz = next(iter(sizes))
    for i, d in enumerate(dets):
        if d is None or len(d) == 0:
            continue
        if d.ids.max() >= target.n_points:
            raise InputError(
                f"{side}{nm[i]}: feature ids go up to {int(d.ids.max())} but the target {target!r} has "
                f"{target.n_points} features: wrong target (rows x cols)?")
    return _Views(list(dets), list(nm), list(src), _missing(dets, nm, src, side, notes), isz, notes)


def _prepare(views, target: PlanarTarget, image_size, names, side: str = "", detector=None,
             progress=None, skip_bad: bool = False) -> _Views:
    """Turn images / paths / Detections into Detections, validated against the target."""
    notes: dict = {}
    items, nm, src = _load(views, names, side, skip_bad, notes)
    it: Iterable = range(len(items))
    if progress is not None and any(x is not None for x in src):
        it = progress(it)
    dets = []
    for i in it:
        if src[i] is None:
            dets.append(items[i])
            continue
        d, why = _detect_explain(src[i], target, None, detector)
        if d is None and why:
            notes[i] = f"no target detected: {why}"
        dets.append(d)
    return _validate(dets, nm, src, target, image_size, side, skip_bad, notes)


def _detect_pairs(items_l, items_r, src_l, src_r, target, detector, rig: StereoRig | None, progress=None):
    """Detections of both sides; a circle grid seen in both images is labelled consistently."""
    from .targets import CircleGridTarget

    dl, dr = [], []
    it: Iterable = range(len(items_l))
    if progress is not None and any(x is not None for x in src_l + src_r):
        it = progress(it)
    for i in it:
        a = items_l[i] if src_l[i] is None else None
        b = items_r[i] if src_r[i] is None else None
        if src_l[i] is not None and src_r[i] is not None and detector is None \
                and isinstance(target, CircleGridTarget):
            from .detect import detect_circle_grid_pair

            a, b = detect_circle_grid_pair(src_l[i], src_r[i], target, rig)
        else:
            if src_l[i] is not None:
                a = _detect(src_l[i], target, rig.left if rig is not None else None, detector)
            if src_r[i] is not None:
                b = _detect(src_r[i], target, rig.right if rig is not None else None, detector)
        dl.append(a)
        dr.append(b)
    return dl, dr


def _detect_explain(img, target, camera, detector):
    """``(Detection or None, reason or None)``: the detector's own reason when nothing is found."""
    from .targets import CheckerboardTarget, CircleGridTarget

    if detector is None and isinstance(target, CheckerboardTarget):
        from .checkerboard import detect_checkerboard_verbose

        d, info = detect_checkerboard_verbose(img, target, camera)
        return d, info.get("reason")
    if detector is None and isinstance(target, CircleGridTarget):
        from .detect import detect_circle_grid_explain

        info: dict = {}
        d = detect_circle_grid_explain(img, target, camera, info)
        return d, info.get("reason")
    return _detect(img, target, camera, detector), None


def _detect(img, target, camera, detector):
    if detector is not None:
        return detector(img, target, camera)
    from .detection import detect

    return detect(img, target, camera=camera)


# -- models and stages -------------------------------------------------------------------------


def _lens_for(model: str, n_terms: int) -> LensModel:
    if not isinstance(model, str):
        raise ModelError(f"model must be a registry name (str), got {type(model).__name__}")
    if model == "kannala_brandt":
        return get_model("kannala_brandt", n_terms=n_terms)
    if model == DECENTERED:
        return get_model(DECENTERED, n_params=int(n_terms) + 6)  # k1..kn, p1, p2, mu, mv, u0, v0
    return get_model(model)


def _radial_count(lens: LensModel) -> int:
    return len(lens.radial_names) if isinstance(lens, RadialModel) else 1


def _convert_seed(lens: LensModel, kb_params: np.ndarray, n_kb: int) -> np.ndarray:
    """Seed parameters of ``lens`` from the kannala_brandt seed: same r'(0) * mu, no distortion."""
    mu, mv, u0, v0 = kb_params[n_kb: n_kb + 4]
    k = kb_params[:n_kb]
    p = np.zeros(lens.n_params)
    names = lens.param_names
    if lens.name in ("kannala_brandt", DECENTERED):
        nk = _radial_count(lens)
        p[:min(nk, n_kb)] = k[:min(nk, n_kb)]
    else:
        p[0] = k[0]  # f of a classic projection or of the pinhole: same focal length in pixels
    p[names.index("mu")], p[names.index("mv")] = mu, mv
    p[names.index("u0")], p[names.index("v0")] = u0, v0
    return p


def _stages(lens: LensModel, fix: Sequence[str]) -> list[np.ndarray]:
    """Free masks of the stages poses -> core -> distortion (the gauge and ``fix`` always fixed)."""
    names = lens.param_names
    fixed = {GAUGE, *fix}
    core_names = {names[0], "mv", "u0", "v0"}
    s0 = np.zeros(len(names), dtype=bool)
    s1 = np.array([n in core_names and n not in fixed for n in names])
    s2 = np.array([n not in fixed for n in names])
    out = [s0, s1]
    if (s2 != s1).any():
        out.append(s2)
    return out


def _check_fix(lens: LensModel, fix) -> tuple[str, ...]:
    if isinstance(fix, str):
        fix = (fix,)
    fix = tuple(fix or ())
    bad = [f for f in fix if f not in lens.param_names]
    if bad:
        raise InputError(f"fix: {bad} are not parameters of {lens.name!r} {lens.param_names}")
    return fix


@dataclass
class _Opts:
    loss: str = "huber"
    outlier_k: float = 5.0
    outlier_floor_px: float = 0.25
    view_k: float = 3.0
    min_points: int = 6
    max_rms: float | None = 2.0
    max_iter: int = 50
    fronto_deg: float = 5.0
    max_focal_rel_std: float = 0.02
    board_warp: bool = False


WARP_MIN_VIEWS = 4  # board_warp: the deflection is shared by the views; with fewer it trades off with the lens


def _warp_frame(target: PlanarTarget) -> np.ndarray:
    """``(x_mid, y_mid, half_width, half_height)`` (4,), metres, of the target's points in the board
    frame: the box that :func:`calib_core.warp_basis` normalises to ``u, v`` in [-1, 1]."""
    P = target.points()
    lo, hi = P[:, :2].min(0), P[:, :2].max(0)
    return np.r_[(lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-9)]


def _check_board_warp(board_warp) -> bool:
    if not isinstance(board_warp, (bool, np.bool_)):
        raise InputError(f"board_warp must be True or False, got {board_warp!r}")
    return bool(board_warp)


def _check_warp_views(opts: _Opts, vw: _Views, side: str = "") -> None:
    n = sum(d is not None for d in vw.dets)
    if opts.board_warp and n < WARP_MIN_VIEWS:
        raise InputError(f"{side}board_warp=True needs at least {WARP_MIN_VIEWS} views with a detected target "
                         f"(the deflection is shared by the views; with fewer it trades off with the lens "
                         f"distortion), got {n}")


def _start_warp(st: core.State, target: PlanarTarget, warp: np.ndarray | None = None) -> None:
    """Make the board deflection (c_x, c_y) in metres free in ``st``, starting flat or from ``warp``."""
    st.warp = np.zeros(2) if warp is None else np.asarray(warp, float).copy()
    st.warp_frame = _warp_frame(target)
    st.free_warp = True


def _opts(loss, outlier_k, min_points, max_rms) -> _Opts:
    if loss not in LOSSES:
        raise InputError(f"loss must be one of {LOSSES}, got {loss!r}")
    if not (isinstance(outlier_k, (int, float)) and outlier_k > 1):
        raise InputError(f"outlier_k must be a number > 1 (sigmas), got {outlier_k!r}")
    if not (isinstance(min_points, (int, np.integer)) and min_points >= 4):
        raise InputError(f"min_points must be an integer >= 4, got {min_points!r}")
    if max_rms is not None and not (isinstance(max_rms, (int, float)) and max_rms > 0):
        raise InputError(f"max_rms must be None or a positive number of pixels, got {max_rms!r}")
    return _Opts(loss=loss, outlier_k=float(outlier_k), min_points=int(min_points), max_rms=max_rms)


# -- observations --------------------------------------------------------------------------------


def _observations(dets: list, target: PlanarTarget, cam: int, pose_of_view: dict[int, int]) -> core.Observations:
    pts = target.points()
    parts = []
    for i, d in enumerate(dets):
        if d is None or i not in pose_of_view or len(d) == 0:
            continue
        n = len(d)
        parts.append(core.Observations(
            np.full(n, cam, dtype=np.int64), np.full(n, pose_of_view[i], dtype=np.int64), pts[d.ids],
            d.points.astype(float), np.full(n, i, dtype=np.int64), d.ids.copy()))
    return core.Observations.concat(parts)


def _sub(obs: core.Observations, m: np.ndarray) -> core.Observations:
    return core.Observations(obs.cam[m], obs.pose[m], obs.X[m], obs.q[m], obs.view[m], obs.ids[m])


def _merge_rejected(entries: list[dict]) -> list[dict]:
    """One entry per (view, side, whole view or points): later duplicates merged into the first.

    A view dropped whole once per outlier round, or outlier points listed again, is listed once:
    the first reason is kept (further different reasons are appended) and point ids are united.
    """
    out: list[dict] = []
    where: dict = {}
    for r in entries:
        key = (r.get("view"), r.get("index"), r.get("side"), r.get("ids") is None)
        if key not in where:
            where[key] = len(out)
            out.append(dict(r))
            continue
        e = out[where[key]]
        if r["reason"] not in e["reason"]:
            e["reason"] = f"{e['reason']}; then: {r['reason']}"
        if r.get("ids") is not None:
            e["ids"] = sorted(set(e["ids"]) | set(r["ids"]))
    return out


# -- the adjustment with rejection -------------------------------------------------------------


class _Problem:
    """Observations + state + which observations are in, with the rejection bookkeeping."""

    def __init__(self, st: core.State, obs: core.Observations, names: list[list[str]], opts: _Opts,
                 cam_weight: np.ndarray | None = None, sides: tuple[str | None, ...] = (None,)):
        self.st = st
        self.obs = obs
        self.base = np.ones(obs.n, dtype=bool)  # observations of views still in
        self.active = np.ones(obs.n, dtype=bool)  # ... that are not outliers of the current fit
        self.point_rejected: list[dict] = []  # outlier points, judged anew each round
        self.names = names  # names[cam][view]
        self.opts = opts
        self.cam_weight = np.ones(st.n_cams) if cam_weight is None else np.asarray(cam_weight, float)
        self.sides = sides
        self.rejected: list[dict] = []
        self.image = obs.view * 2 + obs.cam  # one key per image

    def _entry(self, img: int, reason: str, ids=None) -> dict:
        v, c = divmod(int(img), 2)
        return {"view": self.names[c][v], "index": v, "side": self.sides[c], "reason": reason,
                "ids": None if ids is None else [int(i) for i in ids]}

    def weights(self, robust: bool) -> np.ndarray:
        norms, valid = core.residual_norms(self.st, self.obs)
        w = self.active & valid
        base = self.cam_weight[self.obs.cam] * w
        if not robust or self.opts.loss == "linear":
            return base
        z = np.full(self.obs.n, np.nan)
        for c in range(self.st.n_cams):
            m = w & (self.obs.cam == c)
            if m.any():
                s = core.robust_sigma(norms[m])
                z[m] = norms[m] / max(s, 1e-6)
        return base * core.irls_weights(z, 3.0, self.opts.loss)

    def fit(self, free_intr: list[np.ndarray] | None = None, robust: bool = True, rounds: int = 1,
            max_iter: int | None = None, ftol: float = 1e-10) -> core.LMInfo:
        if free_intr is not None:
            self.st.free_intr = [f.copy() for f in free_intr]
        self._freeze_empty_poses()
        info = None
        for _ in range(rounds if robust and self.opts.loss != "linear" else 1):
            w = self.weights(robust)
            self.st, info = core.levenberg_marquardt(self.st, self.obs, w, max_iter or self.opts.max_iter, ftol)
        return info  # type: ignore[return-value]

    def _freeze_empty_poses(self) -> None:
        seen = np.zeros(self.st.R_pose.shape[0], dtype=bool)
        seen[self.obs.pose[self.active]] = True
        self.st.free_pose = self.st.free_pose & seen

    def image_stats(self) -> dict[int, tuple[int, float, float]]:
        norms, valid = core.residual_norms(self.st, self.obs)
        out = {}
        m = self.active & valid
        for img in np.unique(self.image[m]):
            s = m & (self.image == img)
            e = norms[s]
            out[int(img)] = (int(s.sum()), float(np.sqrt(np.mean(e * e))), float(e.max()))
        return out

    def exclude(self, mask: np.ndarray) -> None:
        """Take observations out for good (whole views)."""
        self.base &= ~mask
        self.active &= ~mask

    @property
    def all_rejected(self) -> list[dict]:
        return _merge_rejected(self.rejected + self.point_rejected)

    def reject(self) -> bool:
        """k-sigma rejection against the current fit; True when the set of inliers changed.

        Points are judged anew each round among all points of the views still in (a point
        rejected while a bad view inflated sigma comes back); a view with more than a quarter of
        its points out, too few left, or an rms far above the others is taken out for good.
        """
        o = self.opts
        norms, valid = core.residual_norms(self.st, self.obs)
        cand = self.base
        thr = np.zeros(self.st.n_cams)
        for c in range(self.st.n_cams):
            m = cand & valid & (self.obs.cam == c)
            s = core.robust_sigma(norms[m]) if m.any() else 0.0
            thr[c] = max(o.outlier_k * s, o.outlier_floor_px)
        bad_pt = cand & (~valid | (norms > thr[self.obs.cam]))
        entries = []
        for img in np.unique(self.image[cand]):
            m = cand & (self.image == img)
            n = int(m.sum())
            b = bad_pt & m
            nb = int(b.sum())
            if nb == 0:
                continue
            n_inv = int((b & ~valid).sum())
            if nb > 0.25 * n or n - nb < o.min_points:
                med = float(np.nanmedian(np.where(m & valid, norms, np.nan))) if (m & valid).any() else float("nan")
                self.rejected.append(self._entry(
                    img, f"{nb} of {n} points do not fit (median error {med:.3g} px, threshold "
                    f"{thr[img % 2]:.3g} px{f'; {n_inv} beyond the model valid range' if n_inv else ''}): "
                    + self._why_view(img, med, thr[img % 2])))
                self.base[m] = False
            else:
                parts = []
                if nb - n_inv:
                    parts.append(f"reprojection error above {thr[img % 2]:.3g} px "
                                 f"({o.outlier_k:g} sigma): " + ", ".join(
                                     f"{x:.3g}" for x in np.sort(norms[b & valid])[::-1][:5]) + " px")
                if n_inv:
                    parts.append(f"{n_inv} beyond the valid range of the model")
                entries.append(self._entry(img, f"{nb} outlier points: " + "; ".join(parts), self.obs.ids[b]))
        new_active = self.base & ~bad_pt
        changed = bool(np.any(new_active != self.active))
        self.active = new_active
        self.point_rejected = entries
        stats = self.image_stats()
        for c in range(self.st.n_cams):
            imgs = [k for k in stats if k % 2 == c]
            if len(imgs) < 3:
                continue
            med = float(np.median([stats[k][1] for k in imgs]))
            for k in imgs:
                rms = stats[k][1]
                if rms > o.view_k * med and rms > max(3 * o.outlier_floor_px, thr[c] / o.outlier_k * 2):
                    self.rejected.append(self._entry(
                        k, f"fits much worse than the other views (rms {rms:.3g} px vs median {med:.3g} px)"))
                    self.exclude(self.image == k)
                    self.point_rejected = [e for e in self.point_rejected if 2 * e["index"] + c != k]
                    changed = True
        return changed

    def _board_distance(self, img: int) -> float:
        v, c = divmod(int(img), 2)
        sel = self.image == img
        b = int(self.obs.pose[sel][0])
        R, t = self._pose_in_cam(b, c)
        return float(np.linalg.norm(R @ self.obs.X[sel].mean(0) + t))

    def _why_view(self, img: int, med: float, thr: float) -> str:
        """The likely cause of a view that does not fit, from how it does not fit."""
        if not (np.isfinite(med) and med <= 2 * thr):
            return "swapped or mislabelled ids, a wrong target or a bad detection"
        c = int(img) % 2
        others = np.unique(self.image[self.base & (self.obs.cam == c)])
        dist = self._board_distance(img)
        d_med = float(np.median([self._board_distance(k) for k in others])) if others.size else float("nan")
        sel = self.image == img
        span = np.ptp(self.obs.q[sel], axis=0)
        where = (f"; the board is close, {dist:.3g} m vs a median of {d_med:.3g} m, and spans {span[0]:.0f} x "
                 f"{span[1]:.0f} px, where blur and the board's flatness matter most" if dist < 0.6 * d_med else "")
        return ("the errors are small but systematic over the whole board (median within twice the threshold: not "
                f"mislabelled ids): a bent board or corners biased by blur{where}")

    def refine(self, stages: list[list[np.ndarray]], max_rounds: int = 5, last_rounds: int = 2) -> None:
        """Staged robust fits, k-sigma rejection rounds, then least squares on the inliers."""
        for j, free in enumerate(stages):
            last = j == len(stages) - 1
            # the early stages only warm up the last one: a few steps are enough
            self.fit(free, robust=True, rounds=last_rounds if last else 1, ftol=1e-7, max_iter=None if last else 8)
        for _ in range(max_rounds):
            if not self.reject():
                break
            self.fit(None, robust=True, ftol=1e-7)
        self.fit(None, robust=False)
        # a last check with the least-squares fit
        if self.reject():
            self.fit(None, robust=False)

    def reject_mirrored(self, target: PlanarTarget) -> None:
        """Drop images that see the board from behind when most see its front (mirrored ids)."""
        for c in range(self.st.n_cams):
            imgs = np.unique(self.image[self.active & (self.obs.cam == c)])
            if imgs.size == 0:
                continue
            side = {}
            for img in imgs:
                b = int(self.obs.pose[self.image == img][0])
                R, t = self._pose_in_cam(b, c)
                centre = R @ target.center() + t
                side[int(img)] = float(R[:, 2] @ centre) > 0
            n_front = sum(side.values())
            if n_front * 2 < len(side):
                continue  # most views see the back: a consistent mirrored labelling, keep all
            for img, front in side.items():
                if not front:
                    self.rejected.append(self._entry(
                        img, "the board is seen from behind (mirrored row/column order of the ids?)"))
                    self.exclude(self.image == img)

    def _pose_in_cam(self, b: int, c: int) -> tuple[np.ndarray, np.ndarray]:
        R, t = self.st.R_pose[b], self.st.t_pose[b]
        if c == 1:
            return self.st.R_rig @ R, self.st.R_rig @ t + self.st.t_rig
        return R, t

    def usable_views(self, c: int) -> dict[int, int]:
        m = self.active & (self.obs.cam == c)
        v, n = np.unique(self.obs.view[m], return_counts=True)
        return {int(a): int(b) for a, b in zip(v, n) if b >= self.opts.min_points}


# -- single camera -------------------------------------------------------------------------------


@dataclass
class _Mono:
    prob: _Problem
    lens: LensModel
    image_size: tuple[int, int]
    views: _Views
    pose_of_view: dict[int, int]
    seed_fov: float | None


def _seed_state(lens: LensModel, params: np.ndarray, obs: core.Observations, n_poses: int,
                pose_seed_lens: LensModel, pose_seed_params: np.ndarray):
    R = np.tile(np.eye(3), (n_poses, 1, 1))
    t = np.tile([0.0, 0.0, 1.0], (n_poses, 1))
    ok = np.zeros(n_poses, dtype=bool)
    views = [b for b in range(n_poses) if (obs.pose == b).sum() >= 4]
    ms = [obs.pose == b for b in views]
    for b, p in zip(views, seed.seed_poses([obs.q[m] for m in ms], [obs.X[m] for m in ms],
                                           pose_seed_lens, pose_seed_params)):
        if p is not None:
            R[b], t[b] = p
            ok[b] = True
    st = core.State([lens], [params.copy()], [np.zeros(lens.n_params, dtype=bool)], R, t, ok.copy())
    return st, ok


def _fov_candidates(fov_guesses) -> tuple[float, ...]:
    if fov_guesses is None:
        return seed.SEED_FOVS
    try:
        fovs = tuple(float(f) for f in np.atleast_1d(fov_guesses))
    except (TypeError, ValueError):
        raise InputError(f"fov_guess must be a number or numbers of degrees, got {fov_guesses!r}") from None
    if not fovs or any(not (10 < f < 360) for f in fovs):
        raise InputError(f"fov_guess must be in (10, 360) degrees, got {fov_guesses!r}")
    return fovs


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
        best = None
        for fov in _fov_candidates(fov_guesses):
            kb_lens, kb = seed.seed_kannala_brandt(views.image_size, fov, 5)
            # the seed polynomial is r = f theta: lift through the closed-form equidistant entry
            eq, eqp = get_model("equidistant"), np.r_[kb[0], kb[5:9]]
            st, ok = _seed_state(kb_lens, kb, obs, nb, eq, eqp)
            if ok.sum() < 3:
                continue
            prob = _Problem(st, _sub(obs, ok[obs.pose]), [views.names], opts)
            prob.fit(None, robust=True, max_iter=3, ftol=1e-4)
            norms, valid = core.residual_norms(prob.st, prob.obs)
            score = float(np.median(np.where(valid, norms, 1e6)))
            if best is None or score < best[0]:
                best = (score, fov, kb, prob.st, ok)
        if best is None:
            raise CalibrationError(
                f"{side + ': ' if side else ''}no field-of-view guess gives a pose for 3 views; are these views of "
                f"{target!r}?")
        _, seed_fov, kb, st_kb, ok = best
        params = _convert_seed(lens, kb, 5)
        st = core.State([lens], [params], [np.zeros(lens.n_params, dtype=bool)], st_kb.R_pose.copy(),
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


def _reseed_outlier_views(prob: "_Problem", target: PlanarTarget, ratio: float = 10.0, floor_px: float = 5.0) -> bool:
    """Views that fit far worse than the others after the pose-only stage get other pose seeds.

    A wrong seed shows as a median error tens of times the others' (a merely harder view under
    the still rough seed model: a few times).

    Each candidate of :func:`calib_seed.pose_candidates` (lifted through the current camera) is
    refined alone (pose only) and the one with the smallest median error is kept.
    """
    norms, valid = core.residual_norms(prob.st, prob.obs)
    m = prob.active & valid
    views = np.unique(prob.obs.pose[m])
    if views.size < 3:
        return False
    med = {int(b): float(np.median(norms[m & (prob.obs.pose == b)])) for b in views}
    overall = float(np.median(list(med.values())))
    lens, params = prob.st.lenses[0], prob.st.intr[0]
    changed = False
    for b, e in med.items():
        if not (e > ratio * overall and e > floor_px):
            continue
        sel = prob.active & (prob.obs.pose == b) & (prob.obs.cam == 0)
        if sel.sum() < 4:
            continue
        o = _sub(prob.obs, sel)
        o.pose = np.zeros(o.n, dtype=np.int64)
        best = (e, None)
        for R, t in [(prob.st.R_pose[b], prob.st.t_pose[b])] + seed.pose_candidates(
                o.q, o.X, lens, params, target.center()):
            st1 = core.State([lens], [params.copy()], [np.zeros(params.size, dtype=bool)], R[None].copy(),
                             t[None].copy(), np.ones(1, dtype=bool))
            st1, _ = core.levenberg_marquardt(st1, o, None, 10, 1e-8)
            n1, v1 = core.residual_norms(st1, o)
            score = float(np.median(np.where(v1, n1, np.inf)))
            if score < best[0]:
                best = (score, (st1.R_pose[0], st1.t_pose[0]))
        if best[1] is not None:
            prob.st.R_pose[b], prob.st.t_pose[b] = best[1]
            changed = True
    return changed


def _from_camera(lens: LensModel, cam: CameraModel) -> np.ndarray:
    """Parameters of ``lens`` taken over from a camera of a related model (by name, zero otherwise)."""
    p = np.zeros(lens.n_params)
    for j, n in enumerate(lens.param_names):
        if n in cam.param_names:
            p[j] = cam.param(n)
    if p[0] == 0:
        p[0] = cam.params[0]
    return p


def _kb_from_camera(cam: CameraModel) -> np.ndarray:
    fx, _ = cam.focal_pixels()
    mu = cam.param("mu")
    return np.array([fx / mu, 0, 0, 0, 0, mu, cam.param("mv"), cam.param("u0"), cam.param("v0")])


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
    m = prob.active & (prob.obs.cam == c)
    out = {}
    for v, b in zip(prob.obs.view[m], prob.obs.pose[m]):
        out.setdefault(int(v), int(b))
    return out


def _observed_theta_max(prob: _Problem, c: int) -> float:
    m = prob.active & (prob.obs.cam == c)
    if not m.any():
        return float("nan")
    p = (prob.st.R_pose[prob.obs.pose[m]] @ prob.obs.X[m][:, :, None])[:, :, 0] + prob.st.t_pose[prob.obs.pose[m]]
    if c == 1:
        p = p @ prob.st.R_rig.T + prob.st.t_rig
    return float(np.degrees(np.max(np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2]))))


UNCERTAINTY_METHOD = ("formal covariance enlarged where the views disagree more than it predicts: view-clustered "
                      "sandwich (CR2 leverage correction, poses marginalised), Ledoit-Wolf shrinkage, never below "
                      "the formal one")


def _block(cov_full: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """A camera's (P, P) block of a camera-block covariance; zero rows for fixed parameters."""
    P = cols.size
    cov = np.zeros((P, P))
    f = np.flatnonzero(cols >= 0)
    cov[np.ix_(f, f)] = cov_full[np.ix_(cols[f], cols[f])]
    return 0.5 * (cov + cov.T)


def _joint_columns(layout: core.Layout) -> np.ndarray:
    """Columns of a two-camera rig problem's camera block in the order of
    ``StereoRig.calibration_names``: every left parameter (-1 where fixed), every right one, the
    rig rotation increment and translation.  The layout's rotation increment is the LM's
    ``R_rig <- exp([dw]x) R_rig`` (:func:`calib_core.apply_step`), the left-multiplied ``w`` that
    triangulation's ``rig.w_*`` means, so no conversion is needed."""
    return np.concatenate([layout.intr_cols[0], layout.intr_cols[1], layout.rig_col + np.arange(6)])


def _inflation(formal: np.ndarray, stated: np.ndarray, names: Sequence[str], unc: core.Uncertainty) -> dict:
    """How much the stated covariance exceeds the formal one (JSON-friendly).

    ``max_variance_ratio``: the largest generalised eigenvalue of (stated, formal) over the free
    parameters (1 when they agree); ``std_ratio``: per free parameter, stated / formal standard
    deviation.
    """
    free = np.flatnonzero((np.diag(formal) > 0) & np.isfinite(np.diag(formal)))
    out: dict = {"method": UNCERTAINTY_METHOD, "n_views": unc.n_clusters, "shrinkage": float(unc.shrinkage)}
    ratio = 1.0
    if free.size and unc.clustered is not None:
        d = 1.0 / np.sqrt(np.diag(formal)[free])
        try:
            L = np.linalg.cholesky(formal[np.ix_(free, free)] * d[:, None] * d[None, :])
            Li = np.linalg.inv(L)
            ratio = float(np.linalg.eigvalsh(Li @ (stated[np.ix_(free, free)] * d[:, None] * d[None, :]) @ Li.T)[-1])
        except np.linalg.LinAlgError:  # pragma: no cover - the formal covariance is positive definite
            ratio = float("nan")
    out["max_variance_ratio"] = max(ratio, 1.0) if np.isfinite(ratio) else ratio
    out["std_ratio"] = {names[j]: float(np.sqrt(stated[j, j] / formal[j, j])) for j in free}
    if unc.note:
        out["note"] = unc.note
    return out


def _deflection_info(st: core.State, unc: core.Uncertainty) -> dict:
    """The fitted board deflection (JSON-friendly): ``model`` (:data:`calib_core.WARP_MODEL`),
    ``c_mm`` = (c_x, c_y) in mm, ``frame_m`` (the [-1, 1] box, :func:`calib_core.warp_basis`) and,
    when the covariance is finite, ``std_mm`` (stated) and ``std_formal_mm`` (formal)."""
    out = {"model": core.WARP_MODEL, "c_mm": (1000 * st.warp).tolist(),
           "frame_m": np.asarray(st.warp_frame, float).tolist()}
    k = unc.layout.warp_col
    if k >= 0 and np.all(np.isfinite(unc.stated)):
        out["std_mm"] = (1000 * np.sqrt(np.diag(unc.stated)[k:k + 2])).tolist()
        out["std_formal_mm"] = (1000 * np.sqrt(np.diag(unc.formal)[k:k + 2])).tolist()
    return out


def _camera_result(prob: _Problem, c: int, unc: core.Uncertainty, views: _Views,
                   target: PlanarTarget, image_size, extra_info: dict) -> CameraCalibration:
    lens = prob.st.lenses[c]
    params = prob.st.intr[c].copy()
    cols = unc.layout.intr_cols[c]
    cov = _block(unc.stated, cols)
    cov_formal = _block(unc.formal, cols)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    norms, valid = core.residual_norms(prob.st, prob.obs)
    e_all, _, _ = core.evaluate(prob.st, prob.obs, jac=False)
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
    sigma = core.robust_sigma(norms[m]) if m.any() else float("nan")
    rejected = [r for r in prob.all_rejected if r.get("side") == prob.sides[c]]
    info = {"theta_max_observed_deg": _observed_theta_max(prob, c), "s2": unc.s2,
            "uncertainty": _inflation(cov_formal, cov, lens.param_names, unc), **extra_info}
    if prob.st.warp is not None:
        info["board_deflection"] = _deflection_info(prob.st, unc)
    # the camera itself, with provenance
    cam = CameraModel(get_model(lens.name, n_params=lens.n_params), params, image_size, covariance=cov)
    cal = CameraCalibration(cam, rms, per_view, cov, std, rejected, poses, list(views.names), sigma,
                            list(views.dets), resid, info, cov_formal)
    cam.meta = provenance(calibration={**cal.summary(), "target": target.to_dict(), "model": lens.name})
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
    decentering: bool | str = False,
    redetect: bool = True,
    detector: Callable | None = None,
    progress: Callable | None = None,
    skip_bad_input: bool = False,
    board_warp: bool = False,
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
        A registry name: ``kannala_brandt`` (default, eq 9), ``kannala_brandt_decentered``, one of
        the five classic projections, or ``pinhole_brown`` (the classic model, for comparison).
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
        Use ``kannala_brandt_decentered`` (True), or let cross-validation over the views decide
        ("auto": kept only when it lowers the held-out error by more than 2 %).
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
    lens = _lens_for(model, n_terms)
    fix = _check_fix(lens, fix)
    vw = _prepare(views, target, image_size, names, detector=detector, progress=progress, skip_bad=skip_bad_input)
    _check_warp_views(opts, vw)
    mono = _calibrate_mono(vw, target, lens, fix, initial, fov_guess, opts)
    cal = _finish_mono(mono, target, opts)
    if decentering == "auto" and model == "kannala_brandt":
        cal = _choose_decentering(cal, mono, vw, target, n_terms, fix, opts)
    if redetect and any(s is not None for s in vw.sources):
        cal = _redetect_loop(cal, vw, target, cal.camera.lens, fix, opts, detector, None)
    cal.info.pop("_mono", None)  # the solver's internals
    return cal


def _finish_mono(mono: _Mono, target: PlanarTarget, opts: _Opts, side: str | None = None,
                 extra: dict | None = None) -> CameraCalibration:
    prob = mono.prob
    _check_observable(prob, 0, side)
    # a side of a rig: the joint fit states the covariances, this one's formal part is enough
    unc = core.uncertainty(prob.st, prob.obs, prob.active.astype(float), clustered=side is None)
    info = {"seed_fov_deg": mono.seed_fov, **(extra or {})}
    cal = _camera_result(prob, 0, unc, mono.views, target, mono.image_size, info)
    cal.info["_mono"] = mono
    _check_quality(cal, opts, side)
    return cal


def _redetect_loop(cal: CameraCalibration, vw: _Views, target, lens, fix, opts, detector, side,
                   rounds: int = 2) -> CameraCalibration:
    """Detect again with the current camera (bias-corrected centres) while that lowers the error."""
    n_done = 0
    for _ in range(rounds):
        dets = []
        for i, src in enumerate(vw.sources):
            if src is None:
                dets.append(vw.dets[i])
                continue
            dets.append(_detect(src, target, cal.camera, detector))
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


# -- model choice by cross-validation ------------------------------------------------------------


def _holdout_rms(mono: _Mono, lens: LensModel, params: np.ndarray, fix, opts: _Opts, k: int = 5) -> float:
    """K-fold cross-validation over views: fit on the others, fit only the poses of the held-out views."""
    prob = mono.prob
    views = sorted(_view_poses(prob, 0))
    if len(views) < 4:
        return float("nan")
    k = min(k, len(views))
    folds = [views[i::k] for i in range(k)]
    sq, n = 0.0, 0
    stages = _stages(lens, fix)
    for fold in folds:
        test = np.isin(prob.obs.view, fold) & prob.active
        train = ~np.isin(prob.obs.view, fold) & prob.active
        st = core.State([lens], [params.copy()], [stages[-1].copy()], prob.st.R_pose.copy(),
                        prob.st.t_pose.copy(), prob.st.free_pose.copy())
        if prob.st.warp is not None:  # the held-out views see the same (fitted) board
            st.warp, st.warp_frame, st.free_warp = prob.st.warp.copy(), prob.st.warp_frame, True
        st_tr, _ = core.levenberg_marquardt(st, _sub(prob.obs, train), None, opts.max_iter)
        st_te = st_tr.copy()
        st_te.free_intr = [np.zeros(lens.n_params, dtype=bool)]
        st_te.free_warp = False
        o_te = _sub(prob.obs, test)
        st_te, _ = core.levenberg_marquardt(st_te, o_te, None, opts.max_iter)
        norms, valid = core.residual_norms(st_te, o_te)
        sq += float(np.sum(norms[valid] ** 2))
        n += int(valid.sum())
    return float(np.sqrt(sq / max(n, 1)))


def _choose_decentering(cal: CameraCalibration, mono: _Mono, vw: _Views, target, n_terms, fix, opts,
                        side: str | None = None):
    lens_p = mono.lens
    lens_d = _lens_for(DECENTERED, n_terms)
    params_d = _from_camera(lens_d, cal.camera)
    h_plain = _holdout_rms(mono, lens_p, cal.camera.params, fix, opts)
    h_dec = _holdout_rms(mono, lens_d, params_d, fix, opts)
    choice = {"criterion": "5-fold cross-validation over views (held-out rms, px)",
              "kannala_brandt": h_plain, DECENTERED: h_dec}
    if np.isfinite(h_dec) and h_dec < 0.98 * h_plain:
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


# -- stereo rig ----------------------------------------------------------------------------------


def _relative_poses(left: CameraCalibration, right: CameraCalibration):
    pairs = [i for i in range(len(left.poses)) if left.poses[i] is not None and right.poses[i] is not None]
    rel = {}
    for i in pairs:
        Rl, tl = left.poses[i]
        Rr, tr = right.poses[i]
        R = Rr @ Rl.T
        rel[i] = (R, tr - R @ tl)
    return rel


def _robust_rig(rel: dict, rot_floor_deg: float = 0.25, t_floor: float = 0.002, k: float = 6.0):
    """Robust mean of per-pair relative poses and the pairs that disagree with it."""
    keys = list(rel)
    Rs = np.array([rel[i][0] for i in keys])
    ts = np.array([rel[i][1] for i in keys])

    def ang(Ra, Rb):
        c = (np.trace(Ra @ Rb.T, axis1=-2, axis2=-1) - 1) / 2
        return np.degrees(np.arccos(np.clip(c, -1, 1)))

    # medoid, then mean of the inliers
    D = np.array([ang(Rs, R) for R in Rs])
    Dt = np.linalg.norm(ts[:, None] - ts[None], axis=-1)
    med = int(np.argmin(np.median(D, axis=1) / max(rot_floor_deg, 1e-9) + np.median(Dt, axis=1) / t_floor))
    da, dt = D[med], Dt[med]
    sa = 1.4826 * np.median(da) if len(keys) > 2 else 0.0
    st_ = 1.4826 * np.median(dt) if len(keys) > 2 else 0.0
    inl = (da <= max(k * sa, rot_floor_deg)) & (dt <= max(k * st_, t_floor))
    if inl.sum() == 0:  # pragma: no cover - the medoid is always an inlier
        inl[med] = True
    u, _, vt = np.linalg.svd(Rs[inl].sum(axis=0))
    R = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    t = ts[inl].mean(axis=0)
    bad = {keys[j]: (float(ang(Rs[j], R)), float(np.linalg.norm(ts[j] - t))) for j in range(len(keys)) if not inl[j]}
    return R, t, bad


CHI2_6_MEDIAN = 5.348  # median of chi-square with 6 degrees of freedom
CHI2_6_PAIR = 27.86  # its 1 - 1e-4 quantile: the pair test's threshold


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _poses_alone(lens: LensModel, params: np.ndarray, subsets: list, inits: list, sigma: float) -> list:
    """Board poses each fitted alone to one image's points (intrinsics fixed), with 6x6 covariances.

    The poses are independent, so they are fitted together in one sparse adjustment (each pose
    block is only coupled to its own points).  ``subsets``: one :class:`core.Observations` per
    pose; ``inits``: their ``(R0, t0)``.  Returns ``(R, t, cov)`` per pose; ``cov`` is of (left
    rotation increment (rad), translation (m)), ``sigma^2 (J^T J)^-1`` conditional on the
    intrinsics, or None when the points do not fix the pose.
    """
    if not subsets:
        return []
    parts = [core.Observations(np.zeros(o.n, dtype=np.int64), np.full(o.n, k, dtype=np.int64), o.X, o.q, o.view,
                               o.ids) for k, o in enumerate(subsets)]
    obs = core.Observations.concat(parts)
    st = core.State([lens], [params.copy()], [np.zeros(params.size, dtype=bool)],
                    np.stack([np.asarray(r, float) for r, _ in inits]).copy(),
                    np.stack([np.asarray(t, float) for _, t in inits]).copy(), np.ones(len(subsets), dtype=bool))
    st, _ = core.levenberg_marquardt(st, obs, None, 30, 1e-12)
    _, valid, B = core.evaluate(st, obs, True)
    out = []
    for k in range(len(subsets)):
        J = B.J_pose[valid & (obs.pose == k)].reshape(-1, 6)
        try:
            cov = np.linalg.inv(J.T @ J) * max(sigma, 1e-4) ** 2
        except np.linalg.LinAlgError:
            cov = None
        out.append((st.R_pose[k], st.t_pose[k], cov))
    return out


def _relative_with_cov(pl, pr):
    """Relative pose ``X_right = R X_left + t`` of one pair and its covariance.

    ``pl``, ``pr``: ``(R, t, cov)`` of the board in each camera.  The rotation error is a left
    increment of ``R``; first order: ``dphi = c - R a``, ``dt = d - R b + [R t_l]x dphi`` for
    increments ``(a, b)`` of the left pose and ``(c, d)`` of the right one.
    """
    Rl, tl, Cl = pl
    Rr, tr, Cr = pr
    R = Rr @ Rl.T
    t = tr - R @ tl
    Px = _skew(R @ tl)
    Jl = np.zeros((6, 6))
    Jr = np.zeros((6, 6))
    Jl[:3, :3] = -R
    Jl[3:, :3] = -Px @ R
    Jl[3:, 3:] = -R
    Jr[:3, :3] = np.eye(3)
    Jr[3:, :3] = Px
    Jr[3:, 3:] = np.eye(3)
    return R, t, Jl @ Cl @ Jl.T + Jr @ Cr @ Jr.T


def _pair_distances(rel: dict, R, t) -> dict[int, float]:
    """Squared Mahalanobis distance of each pair's relative pose from the rig ``(R, t)``."""
    out = {}
    for i, (Ri, ti, C) in rel.items():
        r = np.r_[rotation_vector(Ri @ R.T), ti - t]
        try:
            out[i] = float(r @ np.linalg.solve(C, r))
        except np.linalg.LinAlgError:
            out[i] = float("inf")
    return out


def _pair_test(rel: dict, R, t, refit: bool = True, rounds: int = 5, scale: float | None = None):
    """Pairs whose relative pose disagrees with the rig by more than their covariance allows.

    ``rel``: pair -> ``(R, t, cov)`` (:func:`_relative_with_cov`).  The covariances are scaled by
    ``max(1, median(d^2) / median(chi2_6))`` (formal covariances of real data are optimistic;
    the scale is estimated from the pairs themselves), and a pair with a scaled ``d^2`` above the
    1e-4 tail of chi-square(6) disagrees (``scale`` given: used as it is, e.g. to test again
    with the scale of a first test).  With ``refit`` the rig is re-estimated from the
    agreeing pairs (information-weighted) and the test repeated.  Returns ``(R, t, bad, scale)``;
    ``bad``: pair -> ``(degrees, metres, sigmas)`` (sigmas: ``sqrt(d^2 / scale)``).
    """
    from .rig import rodrigues

    keys = list(rel)
    bad: dict = {}
    fixed = scale
    for _ in range(rounds if refit else 1):
        d2 = _pair_distances(rel, R, t)
        fin = [v for v in d2.values() if np.isfinite(v)]
        scale = fixed if fixed is not None else (
            max(1.0, float(np.median(fin)) / CHI2_6_MEDIAN) if len(fin) >= 3 else 1.0)
        inl = [i for i in keys if d2[i] / scale <= CHI2_6_PAIR]
        bad = {i: d2[i] for i in keys if i not in inl}
        if not refit or not inl:
            break
        A = np.zeros((6, 6))
        g = np.zeros(6)
        for i in inl:
            Ri, ti, C = rel[i]
            Ci = np.linalg.pinv(C)
            A += Ci
            g += Ci @ np.r_[rotation_vector(Ri @ R.T), ti - t]
        dx = np.linalg.lstsq(A, g, rcond=None)[0]
        R = rodrigues(dx[:3]) @ R
        t = t + dx[3:]
        if np.linalg.norm(dx[:3]) < 1e-9 and np.linalg.norm(dx[3:]) < 1e-9:
            break
    out = {}
    for i, v in bad.items():
        Ri, ti, _ = rel[i]
        out[i] = (float(np.degrees(np.linalg.norm(rotation_vector(Ri @ R.T)))), float(np.linalg.norm(ti - t)),
                  float(np.sqrt(v / scale)))
    return R, t, out, scale


def _pair_reason(da: float, dt: float, dist: float, after: str = "") -> str:
    how = (f"Mahalanobis distance {dist:.3g} in its scaled covariance, threshold {np.sqrt(CHI2_6_PAIR):.3g}{after}"
           if np.isfinite(dist) else "too few pairs to weigh it by its covariance")
    return (f"pair disagrees with the rig (board moved between exposures?): its relative pose differs from the rig "
            f"by {da:.3g} deg / {dt * 1000:.3g} mm ({how}); pair constraint dropped, its views still calibrate each "
            "camera")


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
    loss: str = "huber",
    outlier_k: float = 5.0,
    min_points: int = 6,
    max_rms: float | None = 2.0,
    decentering: bool | str = False,
    redetect: bool = True,
    detector: Callable | None = None,
    progress: Callable | None = None,
    skip_bad_input: bool = False,
    board_warp: bool = False,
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
        As :func:`calibrate_camera`; with "auto" each camera's cross-validation is run and the
        decentred model is used for both cameras when either needs it.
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
    lens = _lens_for(model, n_terms)
    fix = _check_fix(lens, fix)
    notes_l: dict = {}
    notes_r: dict = {}
    items_l, names_l, src_l = _load(left_views, names, "left ", skip_bad_input, notes_l)
    items_r, names_r, src_r = _load(right_views, names, "right ", skip_bad_input, notes_r)
    dl, dr = _detect_pairs(items_l, items_r, src_l, src_r, target, detector, None, progress)
    vl = _validate(dl, names_l, src_l, target, sizes[0], "left ", skip_bad_input, notes_l)
    vr = _validate(dr, names_r, src_r, target, sizes[1], "right ", skip_bad_input, notes_r)
    _check_warp_views(opts, vl, "left ")
    _check_warp_views(opts, vr, "right ")
    rc = _rig_pipeline(vl, vr, target, lens, fix, fov_guess, opts, None, auto, n_terms)
    lens = get_model(rc.rig.left.model, n_params=rc.rig.left.params.size)  # the model chosen
    rounds = 0
    if redetect and any(s is not None for s in src_l + src_r):
        for _ in range(2):
            dl, dr = _detect_pairs(items_l, items_r, src_l, src_r, target, detector, rc.rig)
            try:
                vl2 = _validate(dl, names_l, src_l, target, sizes[0], "left ", skip_bad_input, notes_l)
                vr2 = _validate(dr, names_r, src_r, target, sizes[1], "right ", skip_bad_input, notes_r)
                new = _rig_pipeline(vl2, vr2, target, lens, fix, None, opts, (rc.rig.left, rc.rig.right))
            except CalibrationError:
                break
            if not new.rms < rc.rms:
                break
            rc, rounds = new, rounds + 1
    rc.info["redetect_rounds"] = rounds
    rc.rig.meta["calibration"]["redetect_rounds"] = rounds
    return rc


def _rig_pipeline(vl: _Views, vr: _Views, target, lens, fix, fov_guess, opts: _Opts, initial,
                  auto_decentering: bool = False, n_terms: int = 5) -> RigCalibration:
    """Each camera alone (optionally choosing the decentring terms), then the joint adjustment."""
    il, ir = initial if initial is not None else (None, None)
    cal_l = _finish_mono(_calibrate_mono(vl, target, lens, fix, il, fov_guess, opts, "left"), target, opts, "left")
    cal_r = _finish_mono(_calibrate_mono(vr, target, lens, fix, ir, fov_guess, opts, "right"), target, opts, "right")
    choice = None
    if auto_decentering:
        ch_l = _choose_decentering(cal_l, cal_l.info["_mono"], vl, target, n_terms, fix, opts, side="left")
        ch_r = _choose_decentering(cal_r, cal_r.info["_mono"], vr, target, n_terms, fix, opts, side="right")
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
    st = prob.st
    pairs = []
    for i, b in pose_l.items():
        if pose_r.get(i) != b:
            continue
        ms = [prob.base & (prob.obs.view == i) & (prob.obs.cam == c) for c in (0, 1)]
        if all(m.sum() >= 4 for m in ms):
            pairs.append((i, b, ms))
    fitted = []
    for c in (0, 1):  # every view of one camera in one adjustment
        fitted.append(_poses_alone(st.lenses[c], st.intr[c], [_sub(prob.obs, ms[c]) for _, _, ms in pairs],
                                   [prob._pose_in_cam(b, c) for _, b, _ in pairs], sigmas[c]))
    rel = {}
    for k, (i, _, _) in enumerate(pairs):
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
    cl, cr = _mono_pose_covs(cal_l), _mono_pose_covs(cal_r)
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
        rejected.append({"view": names[i], "index": i, "side": "pair", "ids": None, "reason": _pair_reason(*bad[i])})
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

    obs = core.Observations.concat([side_obs(pl, 0, pose_l), side_obs(pr, 1, pose_r)])
    free = [_stages(lens, fix)[-1], _stages(lens, fix)[-1]]
    st = core.State([lens, lens], [pl.st.intr[0].copy(), pr.st.intr[0].copy()], free,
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
            prob.rejected.append({"view": names[i], "index": i, "side": "pair", "ids": None,
                                  "reason": _pair_reason(da, dt, ns, " after refitting the rig")})

    # refit the rig on the agreeing pairs and test the pairs again until none is left over
    for _ in range(3):
        prob.fit(free, robust=True, ftol=1e-7)
        found = _joint_retest(prob, pose_l, pose_r, sig, scale)
        if not found:
            break
        split(found)
    prob.refine([free], last_rounds=1)
    found = _joint_retest(prob, pose_l, pose_r, sig, scale)
    if found:
        split(found)
        prob.refine([free], last_rounds=1)
    for c, side in ((0, "left"), (1, "right")):
        _require_views(len(prob.usable_views(c)), names, prob.rejected, side)
        _check_observable(prob, c, side)
    unc = core.uncertainty(prob.st, prob.obs, prob.active * w_cam[prob.obs.cam])
    s2 = unc.s2
    left = _camera_result(prob, 0, unc, vl, target, vl.image_size, {"seed_fov_deg": cal_l.info.get("seed_fov_deg")})
    right = _camera_result(prob, 1, unc, vr, target, vr.image_size, {"seed_fov_deg": cal_r.info.get("seed_fov_deg")})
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
    norms, valid = core.residual_norms(prob.st, prob.obs)
    m = prob.active & valid
    rms = float(np.sqrt(np.mean(norms[m] ** 2)))
    per_view, poses = [], [None] * n
    for i in range(n):
        row = {"view": names[i], "index": i}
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
               "gauge": f"{GAUGE} held fixed in both cameras", "uncertainty": unc_rig}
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


def _symmetry_perms(target: PlanarTarget) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Non-identity rotational symmetries of the grid: ``(perm, M (3x3), m (3,))`` with
    ``X[perm[j]] = M @ X[j] + m`` (a turn of the board about its normal)."""
    from .detect import grid_symmetries

    X = target.points()
    out = []
    for perm in grid_symmetries(target)[1:]:
        A, B = X[:, :2] - X[:, :2].mean(0), X[perm, :2] - X[perm, :2].mean(0)
        u, _, vt = np.linalg.svd(B.T @ A)
        M2 = u @ vt
        M = np.eye(3)
        M[:2, :2] = M2
        m = X[perm].mean(0) - M @ X.mean(0)
        out.append((np.asarray(perm), M, m))
    return out


def _resolve_symmetry(bad: dict, cal_r: CameraCalibration, target: PlanarTarget, R_rig, t_rig, rel,
                      rot_tol_deg: float = 0.5, t_tol: float = 0.005) -> dict[int, np.ndarray]:
    """Pairs whose right labels are a symmetry of the left ones: relabel instead of splitting them.

    A symmetric grid can be labelled two (square: four) ways; users' own detectors need not agree
    between the two images.  The right pose under each relabelling is checked against the rig.
    """
    out: dict[int, np.ndarray] = {}
    if not bad:
        return out
    syms = _symmetry_perms(target)
    for i in list(bad):
        Rr, tr = cal_r.poses[i]
        Rl_t = rel[i]
        # left pose from the relative pose: R_rel = Rr Rl^T  ->  Rl = R_rel^T Rr
        Rl = Rl_t[0].T @ Rr
        tl = Rl_t[0].T @ (tr - Rl_t[1])
        for perm, M, m in syms:
            # relabelled: R' X[perm[j]] + t' = Rr X[j] + tr  with  X[perm[j]] = M X[j] + m
            R2 = Rr @ M.T
            t2 = tr - R2 @ m
            R_rel = R2 @ Rl.T
            t_rel = t2 - R_rel @ tl
            da = np.degrees(np.linalg.norm(rotation_vector(R_rel @ R_rig.T)))
            if da <= rot_tol_deg and np.linalg.norm(t_rel - t_rig) <= t_tol:
                out[i] = perm
                cal_r.poses[i] = (R2, t2)
                del bad[i]
                break
    return out


def _inconsistent_pairs(prob: _Problem, cal_l, cal_r, pose_l, pose_r, ratio_max: float = 2.5) -> dict[int, float]:
    """Pairs sharing one board pose whose joint rms is far above their per-camera rms."""
    stats = prob.image_stats()
    mono = {}
    for c, cal in ((0, cal_l), (1, cal_r)):
        for v in cal.per_view:
            mono[(v["index"], c)] = v["rms"]
    out = {}
    for i, b in pose_l.items():
        if pose_r.get(i) != b:
            continue
        worst = 0.0
        for c in (0, 1):
            k = 2 * i + c
            if k in stats and (i, c) in mono:
                sig = (cal_l, cal_r)[c].sigma
                joint, alone = stats[k][1], mono[(i, c)]
                if joint > ratio_max * alone and joint > 3 * sig:
                    worst = max(worst, joint / alone)
        if worst:
            out[i] = worst
    return out


# -- projection difference (until sf.compare_cameras exists, see compare.py) ------------------


def _projection_difference(a: CameraModel, b: CameraModel, theta_max_deg: float | None = 85.0,
                           step_px: float = 8.0) -> dict:
    """Pixel distance between ``b.project(a.unproject(q))`` and ``q`` over a grid of ``a``'s image.

    Rays up to ``theta_max_deg`` (and within both cameras' valid ranges) over the whole image; no
    rotation is fitted between the two cameras.  Returns ``rms``, ``max``, ``p95`` (px), ``n``
    (rays compared) and ``n_invalid`` (rays ``b`` cannot project).  Private stand-in for
    ``sf.compare_cameras`` (another module) — used by the split-halves check and the tests.
    """
    w, h = a.image_size
    uu, vv = np.meshgrid(np.arange(0, w, step_px), np.arange(0, h, step_px))
    q = np.stack([uu.ravel(), vv.ravel()], -1).astype(float)
    ray, ok = a.unproject_valid(q)
    th = np.degrees(np.arccos(np.clip(ray[:, 2], -1, 1)))
    if theta_max_deg is not None:
        ok &= th <= theta_max_deg
    q2, ok2 = b.project_valid(np.where(ok[:, None], ray, [0.0, 0.0, 1.0]), nan_ok=True)
    both = ok & ok2
    d = np.hypot(*(q2[both] - q[both]).T)
    return {"rms": float(np.sqrt(np.mean(d**2))) if d.size else float("nan"),
            "max": float(d.max()) if d.size else float("nan"),
            "p95": float(np.percentile(d, 95)) if d.size else float("nan"),
            "n": int(both.sum()), "n_invalid": int((ok & ~ok2).sum()),
            "theta_max_deg": theta_max_deg}


def _with_covariance(cam: CameraModel, cov: np.ndarray | None) -> CameraModel:
    """The same camera carrying another covariance (e.g. the formal one)."""
    return cam.with_params(cam.params, covariance=cov)


def split_halves(views: Sequence, target: PlanarTarget, **kw: Any) -> dict:
    """Cross-validation: calibrate the even and the odd views apart and compare the two cameras.

    Returns ``{"a": CameraCalibration, "b": CameraCalibration, "difference": {...}}``: the
    projection difference (px: ``rms``, ``max``, ``p95``, ``n``) over rays up to the smaller of the
    two calibrations' largest observed incidence angles (beyond it both extrapolate), by
    :func:`stereo_fisheye.compare_cameras` with the rotation between the two camera frames fitted
    (as mrcal does: the frame is only defined up to what the board poses absorb), plus the
    difference the two stated covariances predict (``expected_median_px``, ``mean_chi2``: 2 when
    the covariances are right, ``frac_within_95``: 0.95, ``within_uncertainty``) and the same
    with the formal covariances (``..._formal``), and how much each half's stated covariance
    exceeds its formal one (``inflation``: largest variance ratio per half).  Keyword arguments
    go to :func:`calibrate_camera`.
    """
    views = list(views)
    if len(views) < 6:
        raise InputError(f"split halves needs at least 6 views (3 per half), got {len(views)}")
    names = kw.pop("names", None)
    names = list(names) if names is not None else [_view_name(v, i, None) for i, v in enumerate(views)]
    a = calibrate_camera(views[0::2], target, names=names[0::2], **kw)
    b = calibrate_camera(views[1::2], target, names=names[1::2], **kw)
    tmax = min(a.info["theta_max_observed_deg"], b.info["theta_max_observed_deg"])
    try:
        from .compare import compare_cameras
    except ImportError:  # pragma: no cover - the private stand-in
        diff = _projection_difference(a.camera, b.camera, tmax)
    else:
        c = compare_cameras(a.camera, b.camera, fit_rotation=True, theta_max_deg=tmax)
        cf = compare_cameras(_with_covariance(a.camera, a.covariance_formal),
                             _with_covariance(b.camera, b.covariance_formal), fit_rotation=True, theta_max_deg=tmax)
        diff = {"rms": c.rms, "max": c.max, "p95": c.p95, "n": c.n, "theta_max_deg": c.theta_max_deg,
                "rotation_deg": c.rotation_deg,
                "expected_median_px": c.consistency.get("median_sigma_px"),
                "mean_chi2": c.consistency.get("mean_chi2"),
                "frac_within_95": c.consistency.get("frac_within_95"),
                "within_uncertainty": c.within_uncertainty(),
                "expected_median_px_formal": cf.consistency.get("median_sigma_px"),
                "mean_chi2_formal": cf.consistency.get("mean_chi2"),
                "frac_within_95_formal": cf.consistency.get("frac_within_95"),
                "inflation": {"a": a.info["uncertainty"]["max_variance_ratio"],
                              "b": b.info["uncertainty"]["max_variance_ratio"]}}
    return {"a": a, "b": b, "difference": diff}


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


__all__ = ["calibrate_camera", "calibrate_rig", "CameraCalibration", "RigCalibration", "split_halves",
           "fit_projections"]
