"""Pair consistency for a rig: relative poses of the two cameras per pair, the robust rig transform,
and the chi-square tests that flag pairs not exposed together (or mislabelled by a grid symmetry)."""

from __future__ import annotations

import numpy as np

from ..geometry.rigid import rigid_fit
from ..geometry.so3 import nearest_rotation, rotation_vector, skew
from ..models.base import LensModel
from ..targets import PlanarTarget
from .fit import _Problem
from .problem import Layout, Observations, State, evaluate
from .results import CameraCalibration
from .solver import levenberg_marquardt, normal_equations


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
    R = nearest_rotation(Rs[inl].sum(axis=0))  # the chordal mean of the inliers
    t = ts[inl].mean(axis=0)
    bad = {keys[j]: (float(ang(Rs[j], R)), float(np.linalg.norm(ts[j] - t))) for j in range(len(keys)) if not inl[j]}
    return R, t, bad


CHI2_6_MEDIAN = 5.348  # median of chi-square with 6 degrees of freedom


CHI2_6_PAIR = 27.86  # its 1 - 1e-4 quantile: the pair test's threshold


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
    obs = Observations.concat([Observations(o.cam, np.full(o.n, k, dtype=np.int64), o.X, o.q, o.view, o.ids)
                               for k, o in enumerate(subsets)])
    return _poses_alone_cams([(lens, params, obs, inits, sigma)])[0]


def _poses_alone_cams(jobs: list) -> list:
    """:func:`_poses_alone` for several cameras in one adjustment: ``jobs`` of ``(lens, params, obs,
    inits, sigma)``, ``obs.pose`` numbering the job's boards 0 .. len(inits) - 1; one list of ``(R, t,
    cov)`` per job.  Each camera sees its boards in its own frame (the problem's rig transform is
    the identity and held); the covariances come from the pose blocks of the normal matrix at the
    solution (``J^T J`` of each board's valid points)."""
    parts, lenses, intr, Rs, ts, spans = [], [], [], [], [], []
    for c, (lens, params, o, inits, _) in enumerate(jobs):
        k0 = len(Rs)
        parts.append(Observations(np.full(o.n, c, dtype=np.int64), o.pose + k0, o.X, o.q, o.view, o.ids))
        lenses.append(lens)
        intr.append(np.asarray(params, float).copy())
        Rs += [np.asarray(r, float) for r, _ in inits]
        ts += [np.asarray(t, float) for _, t in inits]
        spans.append(range(k0, len(Rs)))
    if not Rs:
        return [[] for _ in jobs]
    obs = Observations.concat(parts)
    st = State(lenses, intr, [np.zeros(p.size, dtype=bool) for p in intr], np.stack(Rs), np.stack(ts),
               np.ones(len(Rs), dtype=bool))
    st, _ = levenberg_marquardt(st, obs, None, 30, 1e-10)
    layout = Layout(st)
    e, valid, B = evaluate(st, obs, True, layout)
    V = normal_equations(e, B, valid.astype(float), layout).V
    try:
        Vinv = list(np.linalg.inv(V))
    except np.linalg.LinAlgError:  # one board's points do not fix its pose: the others still do
        Vinv = []
        for Vk in V:
            try:
                Vinv.append(np.linalg.inv(Vk))
            except np.linalg.LinAlgError:
                Vinv.append(None)
    out = []
    for (_, _, _, _, sigma), span in zip(jobs, spans):
        s2 = max(sigma, 1e-4) ** 2
        out.append([(st.R_pose[k], st.t_pose[k], None if Vinv[k] is None else Vinv[k] * s2) for k in span])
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
    Px = skew(R @ tl)
    Jl = np.zeros((6, 6))
    Jr = np.zeros((6, 6))
    Jl[:3, :3] = -R
    Jl[3:, :3] = -Px @ R
    Jl[3:, 3:] = -R
    Jr[:3, :3] = np.eye(3)
    Jr[3:, :3] = Px
    Jr[3:, 3:] = np.eye(3)
    return R, t, Jl @ Cl @ Jl.T + Jr @ Cr @ Jr.T


def _stacked(rel: dict):
    """The pairs of ``rel`` as arrays: keys, R (n, 3, 3), t (n, 3), covariances (n, 6, 6)."""
    keys = list(rel)
    return (keys, np.array([rel[i][0] for i in keys]), np.array([rel[i][1] for i in keys]),
            np.array([rel[i][2] for i in keys]))


def _residuals(Rs, ts, R, t) -> np.ndarray:
    """(n, 6): each pair's rotation (left increment) and translation away from the rig ``(R, t)``."""
    return np.concatenate([rotation_vector(Rs @ R.T), ts - t], axis=1)


def _mahalanobis2(r: np.ndarray, Cs: np.ndarray) -> np.ndarray:
    """``r_k^T C_k^-1 r_k`` per pair; inf where a covariance is singular."""
    out = np.full(len(r), np.inf)
    for k in range(len(r)):  # a singular covariance costs only its own pair
        try:
            out[k] = float(r[k] @ np.linalg.solve(Cs[k], r[k]))
        except np.linalg.LinAlgError:
            pass
    return out


def _pair_distances(rel: dict, R, t) -> dict[int, float]:
    """Squared Mahalanobis distance of each pair's relative pose from the rig ``(R, t)``."""
    keys, Rs, ts, Cs = _stacked(rel)
    if not keys:
        return {}
    d2 = _mahalanobis2(_residuals(Rs, ts, R, t), Cs)
    return {i: float(v) for i, v in zip(keys, d2)}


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
    from ..geometry.so3 import rodrigues

    keys, Rs, ts, Cs = _stacked(rel)
    if not keys:
        return R, t, {}, 1.0 if scale is None else scale
    info = np.linalg.pinv(Cs) if refit else None  # each pair's information, for the refit
    bad_k = np.zeros(len(keys), dtype=bool)
    d2 = np.zeros(len(keys))
    fixed = scale
    for _ in range(rounds if refit else 1):
        r = _residuals(Rs, ts, R, t)
        d2 = _mahalanobis2(r, Cs)
        fin = d2[np.isfinite(d2)]
        scale = fixed if fixed is not None else (
            max(1.0, float(np.median(fin)) / CHI2_6_MEDIAN) if fin.size >= 3 else 1.0)
        inl = d2 / scale <= CHI2_6_PAIR
        bad_k = ~inl
        if not refit or not inl.any():
            break
        A = info[inl].sum(axis=0)
        g = np.einsum("kij,kj->i", info[inl], r[inl])
        dx = np.linalg.lstsq(A, g, rcond=None)[0]
        R = rodrigues(dx[:3]) @ R
        t = t + dx[3:]
        if np.linalg.norm(dx[:3]) < 1e-9 and np.linalg.norm(dx[3:]) < 1e-9:
            break
    out = {}
    if bad_k.any():
        r = _residuals(Rs[bad_k], ts[bad_k], R, t)
        for k, rk, v in zip(np.flatnonzero(bad_k), r, d2[bad_k]):
            out[keys[k]] = (float(np.degrees(np.linalg.norm(rk[:3]))), float(np.linalg.norm(rk[3:])),
                            float(np.sqrt(v / scale)))
    return R, t, out, scale


def _pair_reason(da: float, dt: float, dist: float, after: str = "") -> str:
    how = (f"Mahalanobis distance {dist:.3g} in its scaled covariance, threshold {np.sqrt(CHI2_6_PAIR):.3g}{after}"
           if np.isfinite(dist) else "too few pairs to weigh it by its covariance")
    return (f"pair disagrees with the rig (board moved between exposures?): its relative pose differs from the rig "
            f"by {da:.3g} deg / {dt * 1000:.3g} mm ({how}); pair constraint dropped, its views still calibrate each "
            "camera")


def _symmetry_perms(target: PlanarTarget) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Non-identity rotational symmetries of the grid: ``(perm, M (3x3), m (3,))`` with
    ``X[perm[j]] = M @ X[j] + m`` (a turn of the board about its normal)."""
    from ..detect.labels import grid_symmetries

    X = target.points()
    out = []
    for perm in grid_symmetries(target)[1:]:
        M2, _ = rigid_fit(X[:, :2], X[perm, :2])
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


def pair_pose_test(rig, X_board: np.ndarray, q_left: np.ndarray, q_right: np.ndarray, board_in_left) -> dict | None:
    """One new pair held against a calibrated rig: the calibration's pair test, applied later.

    The board pose is fitted alone in each camera (the rig's intrinsics fixed); their relative pose
    is compared with the rig's ``(R, t)`` through its covariance -- the pair's own, scaled by the
    factor the calibration's pairs showed (``rig.meta["calibration"]["pair_test"]``), plus the
    rig transform's covariance (a new pair is independent of the rig estimate) -- as a squared
    Mahalanobis distance against the 1e-4 tail of chi-square(6).  A board that moved between the
    two exposures (along the baseline it leaves the epipolar residuals small but shifts the depth),
    two images not taken together, or another rig's pair fails it.

    Parameters
    ----------
    rig : StereoRig
    X_board : (N, 3)
        Board coordinates (m) of the points seen in both images.
    q_left, q_right : (N, 2)
        Their pixels.
    board_in_left : (R (3, 3), t (3,))
        A start for the left pose (e.g. the rigid fit of the triangulated points).

    Returns
    -------
    dict or None
        ``{"sigmas", "threshold_sigmas", "fits", "rotation_deg", "translation_mm", "covariance_scale"}``;
        None when the rig file does not record its calibration's pair test (a rig from elsewhere or
        from an older version) or the poses are not fixed by the points.
    """
    cal = (rig.meta or {}).get("calibration") if isinstance(rig.meta, dict) else None
    pt = cal.get("pair_test") if isinstance(cal, dict) else None
    if not isinstance(pt, dict):
        return None
    try:
        scale = float(pt["covariance_scale"])
        sig = [float(s) for s in pt["pixel_sigma_px"]]
    except (KeyError, TypeError, ValueError):
        return None
    if not (np.isfinite(scale) and scale > 0 and len(sig) == 2 and all(np.isfinite(sig))) or len(X_board) < 4:
        return None
    Rb, tb = (np.asarray(board_in_left[0], float), np.asarray(board_in_left[1], float))
    n = len(X_board)
    z = np.zeros(n, dtype=np.int64)
    ids = np.arange(n, dtype=np.int64)
    fitted = []
    for cam, q, init, s in ((rig.left, q_left, (Rb, tb), sig[0]),
                            (rig.right, q_right, (rig.R @ Rb, rig.R @ tb + rig.t), sig[1])):
        obs = Observations(z, z, np.asarray(X_board, float), np.asarray(q, float), z, ids)
        fitted.append(_poses_alone(cam.lens, cam.params, [obs], [init], s)[0])
    if fitted[0][2] is None or fitted[1][2] is None:
        return None
    R, t, C = _relative_with_cov(*fitted)
    C = scale * C + (rig.covariance if rig.covariance is not None else 0.0)
    d2 = _pair_distances({0: (R, t, C)}, rig.R, rig.t)[0]
    sigmas = float(np.sqrt(d2)) if np.isfinite(d2) else float("inf")
    return {"sigmas": sigmas, "threshold_sigmas": float(np.sqrt(CHI2_6_PAIR)), "fits": bool(d2 <= CHI2_6_PAIR),
            "rotation_deg": float(np.degrees(np.linalg.norm(rotation_vector(R @ rig.R.T)))),
            "translation_mm": float(1000 * np.linalg.norm(t - rig.t)), "covariance_scale": scale}
