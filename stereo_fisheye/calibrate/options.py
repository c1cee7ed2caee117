"""The options of calibration checked at the boundary: lens models and their seeds, fixed parameters,
losses, quality gates and the board-deflection model."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import InputError, ModelError
from ..models.base import LensModel
from ..models.registry import get_model
from ..models.spline import DEFAULT_GRID, SPLINE, SPLINE_KB
from ..targets import PlanarTarget
from .problem import Observations, State
from .views import _Views

GAUGE = "mu"  # the parameter held fixed: only k_i * mu is observable


LOSSES = ("huber", "cauchy", "soft_l1", "linear")


DECENTERED = "kannala_brandt_decentered"


def _lens_for(model: str, n_terms: int, spline_grid: int | None = None) -> LensModel:
    if not isinstance(model, str):
        raise ModelError(f"model must be a registry name (str), got {type(model).__name__}")
    if model == SPLINE:
        grid = DEFAULT_GRID if spline_grid is None else spline_grid
        if isinstance(grid, bool) or grid not in SPLINE_KB:
            raise InputError(f"spline_grid must be one of {sorted(SPLINE_KB)} (control values per axis), got {grid!r}")
        return SPLINE_KB[grid]
    if model == "kannala_brandt":
        return get_model("kannala_brandt", n_terms=n_terms)
    if model == DECENTERED:
        return get_model(DECENTERED, n_params=int(n_terms) + 6)  # k1..kn, p1, p2, mu, mv, u0, v0
    return get_model(model)


def _radial_count(lens: LensModel) -> int:
    return lens.n_terms or 1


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
    fixed = {GAUGE, *fix, *lens.fixed_params}  # e.g. a spline's domain: never fitted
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


def _start_warp(st: State, target: PlanarTarget, warp: np.ndarray | None = None) -> None:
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


def _observations(dets: list, target: PlanarTarget, cam: int, pose_of_view: dict[int, int]) -> Observations:
    pts = target.points()
    parts = []
    for i, d in enumerate(dets):
        if d is None or i not in pose_of_view or len(d) == 0:
            continue
        n = len(d)
        parts.append(Observations(
            np.full(n, cam, dtype=np.int64), np.full(n, pose_of_view[i], dtype=np.int64), pts[d.ids],
            d.points.astype(float), np.full(n, i, dtype=np.int64), d.ids.copy()))
    return Observations.concat(parts)


def _sub(obs: Observations, m: np.ndarray) -> Observations:
    return Observations(obs.cam[m], obs.pose[m], obs.X[m], obs.q[m], obs.view[m], obs.ids[m])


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
