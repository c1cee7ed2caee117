"""Bundle adjustment core of the calibration: observations, parameter blocks, sparse LM.

Internal module of :mod:`stereo_fisheye.calibrate` (no public names).  One problem holds one or
two cameras, an optional rig transform (camera 1 relative to camera 0) and one pose per board
placement, always in camera 0's frame (the rig's left frame)::

    p_0   = R_b @ X + t_b                 board point in camera 0      (board pose b)
    p_1   = R_rig @ p_0 + t_rig           the same point in camera 1   (X_right = R X_left + t)
    q     = camera_c.project(p_c)         through the registry's project_jacobians

Parameter blocks (Ceres style): the intrinsics of each camera (any subset may be held fixed; the
scale gauge ``mu`` always is), the rig transform and each board pose.  Rotations are updated on
the manifold: ``R <- exp(omega) @ R``, so the Jacobian of a rotated point ``a = R X`` with respect
to ``omega`` at ``omega = 0`` is ``-[a]_x`` and that of a pixel row ``g`` is ``a x g``.

The solver is Levenberg-Marquardt with Marquardt's diagonal scaling on the normal equations built
from the sparse block Jacobian (scipy.sparse): the Jacobian has at most ``n_intrinsics + 12``
non-zeros per row, the normal matrix is small (6 per board + intrinsics) and is solved densely.
Residual weights give IRLS robust losses; the caller does the k-sigma rejection.

Uncertainty at the solution: :func:`covariance` is the formal ``s2 S^-1`` (independent
residuals); :func:`uncertainty` adds the view-clustered sandwich estimate (errors correlated
within a view) and the stated covariance built from both, in one pass without refitting.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .models import LensModel
from .rig import rodrigues

RAYLEIGH_MEDIAN = float(np.sqrt(2 * np.log(2)))  # median of |e| / sigma for isotropic 2-D noise


@dataclass
class Observations:
    """Every labelled point of every view: one row per point."""

    cam: np.ndarray  # (N,) camera index 0 / 1
    pose: np.ndarray  # (N,) board-pose index
    X: np.ndarray  # (N, 3) board coordinates (m)
    q: np.ndarray  # (N, 2) measured pixels
    view: np.ndarray  # (N,) input view (pair) index
    ids: np.ndarray  # (N,) feature ids

    @property
    def n(self) -> int:
        return int(self.cam.size)

    @staticmethod
    def concat(parts: list["Observations"]) -> "Observations":
        if not parts:
            z = np.zeros(0, dtype=np.int64)
            return Observations(z, z, np.zeros((0, 3)), np.zeros((0, 2)), z, z)
        return Observations(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                              ("cam", "pose", "X", "q", "view", "ids")))


class _LimitCache:
    """Memo of a lens's ``theta_limit`` per parameter vector (it is asked for at every projection)."""

    def __init__(self, fn):
        self.fn = fn
        self.memo: dict[bytes, float] = {}

    def __call__(self, params):
        key = np.asarray(params, float).tobytes()
        v = self.memo.get(key)
        if v is None:
            if len(self.memo) > 256:
                self.memo.clear()
            v = self.memo[key] = self.fn(params)
        return v


def fast_lens(lens: LensModel) -> LensModel:
    """A shallow copy of a registry entry whose ``theta_limit`` is memoised (same maths)."""
    if isinstance(getattr(lens, "theta_limit", None), _LimitCache):
        return lens
    fast = copy.copy(lens)
    fast.theta_limit = _LimitCache(lens.theta_limit)  # type: ignore[method-assign]
    return fast


@dataclass
class State:
    """Current values of every parameter block and which are free."""

    lenses: list[LensModel]
    intr: list[np.ndarray]
    free_intr: list[np.ndarray]  # bool per intrinsic parameter
    R_pose: np.ndarray  # (B, 3, 3)
    t_pose: np.ndarray  # (B, 3)
    free_pose: np.ndarray  # (B,) bool
    R_rig: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_rig: np.ndarray = field(default_factory=lambda: np.zeros(3))
    free_rig: bool = False
    warp: np.ndarray | None = None  # (2,) board deflection (c_x, c_y), metres; None: a flat board
    warp_frame: np.ndarray | None = None  # (4,) x_mid, y_mid, half width, half height (m), see warp_basis
    free_warp: bool = False  # fit the deflection (two columns shared by every view)

    def __post_init__(self):
        self.lenses = [fast_lens(m) for m in self.lenses]

    def copy(self) -> "State":
        return State(list(self.lenses), [p.copy() for p in self.intr], [f.copy() for f in self.free_intr],
                     self.R_pose.copy(), self.t_pose.copy(), self.free_pose.copy(), self.R_rig.copy(),
                     self.t_rig.copy(), self.free_rig,
                     None if self.warp is None else self.warp.copy(), self.warp_frame, self.free_warp)

    @property
    def n_cams(self) -> int:
        return len(self.lenses)


class Layout:
    """Where the free parameters of a :class:`State` sit.

    The *camera block* holds the free intrinsics of each camera, then the rig transform (6); the
    *pose blocks* hold 6 parameters (rotation increment, translation) per free board pose.  The
    full parameter vector (and the columns of :func:`jacobian_sparse`) is the camera block
    followed by the pose blocks in board order.
    """

    def __init__(self, st: State):
        off = 0
        self.intr_cols: list[np.ndarray] = []  # per camera: column of each intrinsic (-1 fixed)
        for f in st.free_intr:
            cols = np.full(f.size, -1, dtype=np.int64)
            cols[f] = off + np.arange(int(f.sum()))
            off += int(f.sum())
            self.intr_cols.append(cols)
        self.rig_col = -1
        if st.free_rig and st.n_cams > 1:
            self.rig_col = off
            off += 6
        self.warp_col = -1
        if st.free_warp and st.warp is not None:
            self.warp_col = off
            off += 2
        self.n_cam = off
        self.pose_index = np.full(st.free_pose.size, -1, dtype=np.int64)  # local index of a free pose
        nf = int(st.free_pose.sum())
        self.pose_index[st.free_pose] = np.arange(nf)
        self.n_pose = nf
        self.pose_col = np.where(self.pose_index >= 0, off + 6 * self.pose_index, -1)
        self.n = off + 6 * nf


@dataclass
class Blocks:
    """Per-observation Jacobian blocks: camera-block part and pose part."""

    cam_groups: list  # per camera: (obs indices (n,), global camera columns (k,), J (n, 2, k))
    J_pose: np.ndarray  # (N, 2, 6) w.r.t. the pose of each observation
    pose_idx: np.ndarray  # (N,) local free-pose index, -1 when the pose is fixed


def _cross_rows(a: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Rows ``a x J[k]`` for J (N, 2, 3): the Jacobian of pixels w.r.t. a left rotation increment."""
    ax, ay, az = a[:, None, 0], a[:, None, 1], a[:, None, 2]
    gx, gy, gz = J[..., 0], J[..., 1], J[..., 2]
    return np.stack([ay * gz - az * gy, az * gx - ax * gz, ax * gy - ay * gx], axis=-1)


WARP_MODEL = ("z = c_x (1 - u^2) + c_y (1 - v^2) in the board frame, u, v the board coordinates "
              "normalised to [-1, 1] over the target's points; z points into the board (away from a camera "
              "facing its printed side), so c > 0: the middle lies behind its edges")


def warp_basis(frame: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The board deflection's basis ``(1 - u^2, 1 - v^2)`` at board points X.

    The deflected board (:data:`WARP_MODEL`) has ``z = warp_basis(frame, X) @ (c_x, c_y)``: a
    parabolic bow along x with depth ``c_x`` at ``u = 0`` and zero at the target's left and right
    edges, and the same along y with ``c_y``; the middle is displaced by ``c_x + c_y``.

    Parameters
    ----------
    frame : (4,) array_like
        ``(x_mid, y_mid, half_width, half_height)`` of the target's points, metres, in the board
        frame: ``u = (x - x_mid) / half_width``, ``v = (y - y_mid) / half_height``.  The half
        sizes must be positive.
    X : (N, 3) ndarray
        Board points (metres, board frame); their z is ignored.

    Returns
    -------
    (N, 2) ndarray
        ``(1 - u^2, 1 - v^2)``, dimensionless: 1 on the centre lines, 0 on the edges, negative
        beyond them.
    """
    u = (X[:, 0] - frame[0]) / frame[2]
    v = (X[:, 1] - frame[1]) / frame[3]
    return np.stack([1.0 - u * u, 1.0 - v * v], axis=1)


def board_points(st: State, X: np.ndarray) -> np.ndarray:
    """Board points as the model sees them: X (N, 3, metres, board frame) with z moved by the
    deflection ``st.warp`` (:func:`warp_basis`); X itself (not a copy) when ``st.warp`` is None."""
    if st.warp is None:
        return X
    Xw = X.copy()
    Xw[:, 2] += warp_basis(st.warp_frame, X) @ st.warp
    return Xw


def evaluate(st: State, obs: Observations, jac: bool = True, layout: Layout | None = None):
    """Residuals ``e = project - q`` (N, 2), validity (N,) and the Jacobian :class:`Blocks`.

    Invalid projections (outside a model's valid range) give NaN residual rows and zero Jacobian
    rows; the caller decides what to do with them.  With ``st.warp`` the board points are
    deflected along the board normal (:func:`board_points`); the two deflection parameters are
    camera-block columns shared by every view.
    """
    N = obs.n
    e = np.full((N, 2), np.nan)
    valid = np.zeros(N, dtype=bool)
    X = board_points(st, obs.X)
    pb = (st.R_pose[obs.pose] @ X[:, :, None])[:, :, 0]  # rotated board points
    p0 = pb + st.t_pose[obs.pose]
    if jac:
        layout = layout or Layout(st)
        groups = []
        J_pose = np.zeros((N, 2, 6))
        if layout.warp_col >= 0:
            # d p0 / d c_k = (board normal in camera 0) * basis_k
            normal = st.R_pose[obs.pose][:, :, 2]
            basis = warp_basis(st.warp_frame, obs.X)
    for c in range(st.n_cams):
        sel = np.flatnonzero(obs.cam == c)
        if sel.size == 0:
            continue
        pc = p0[sel] if c == 0 else p0[sel] @ st.R_rig.T + st.t_rig
        lens, params = st.lenses[c], st.intr[c]
        if jac:
            q, Jp, Jk, ok = lens.project_jacobians(pc, params)
        else:
            q, ok = lens.project(pc, params)
        e[sel] = q - obs.q[sel]
        ok = ok & np.all(np.isfinite(e[sel]), axis=1)
        valid[sel] = ok
        if not jac:
            continue
        Jp = np.where(ok[:, None, None], Jp, 0.0)
        Jk = np.where(ok[:, None, None], Jk, 0.0)
        icols = layout.intr_cols[c]
        free = icols >= 0
        cols = [icols[free]]
        parts = [Jk[:, :, free]]
        Jp_pose = Jp if c == 0 else Jp @ st.R_rig
        J_pose[sel] = np.concatenate([_cross_rows(pb[sel], Jp_pose), Jp_pose], axis=2)
        if c > 0 and layout.rig_col >= 0:
            parts.append(np.concatenate([_cross_rows(pc - st.t_rig, Jp), Jp], axis=2))
            cols.append(layout.rig_col + np.arange(6))
        if layout.warp_col >= 0:
            gn = np.einsum("nij,nj->ni", Jp_pose, normal[sel])  # (n, 2): pixels per metre along the normal
            parts.append(gn[:, :, None] * basis[sel][:, None, :])
            cols.append(layout.warp_col + np.arange(2))
        groups.append((sel, np.concatenate(cols), np.concatenate(parts, axis=2)))
    if not jac:
        return e, valid, None
    return e, valid, Blocks(groups, J_pose, layout.pose_index[obs.pose])


def jacobian_sparse(st: State, obs: Observations) -> sp.csr_matrix:
    """The full Jacobian (2N, n_free) as a sparse matrix, columns as :class:`Layout` (for checks)."""
    layout = Layout(st)
    _, _, B = evaluate(st, obs, True, layout)
    rows, cols, vals = [], [], []
    for sel, gcols, J in B.cam_groups:
        for comp in (0, 1):
            rows.append(np.repeat(2 * sel + comp, gcols.size))
            cols.append(np.tile(gcols, sel.size))
            vals.append(J[:, comp, :].reshape(-1))
    m = B.pose_idx >= 0
    idx = np.flatnonzero(m)
    pc = layout.n_cam + 6 * B.pose_idx[m]
    for comp in (0, 1):
        rows.append(np.repeat(2 * idx + comp, 6))
        cols.append((pc[:, None] + np.arange(6)).reshape(-1))
        vals.append(B.J_pose[m, comp, :].reshape(-1))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(2 * obs.n, layout.n))


@dataclass
class Normal:
    """Normal equations ``A = J^T W J``, ``g = J^T W e`` in block form."""

    U: np.ndarray  # (n_cam, n_cam)
    W: np.ndarray  # (P, n_cam, 6)
    V: np.ndarray  # (P, 6, 6)
    gc: np.ndarray  # (n_cam,)
    gp: np.ndarray  # (P, 6)
    cost: float


class _Plan:
    """What stays fixed during one LM run: the rows that count, grouped by camera and board pose."""

    def __init__(self, B: Blocks, w: np.ndarray, layout: Layout):
        self.use = w > 0
        self.groups = []
        for sel, _, _ in B.cam_groups:
            pidx = B.pose_idx[sel]
            rows = np.flatnonzero((pidx >= 0) & self.use[sel])
            order = rows[np.argsort(pidx[rows], kind="stable")]
            k = pidx[order]
            if k.size:
                starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
                ends = np.r_[starts[1:], k.size]
                segs = list(zip(k[starts].tolist(), starts.tolist(), ends.tolist()))
            else:
                segs = []
            self.groups.append((order, segs))


def normal_equations(e: np.ndarray, B: Blocks, w: np.ndarray, layout: Layout, plan: _Plan | None = None) -> Normal:
    """``J^T W J`` and ``J^T W e`` in blocks: camera block U, pose blocks V, cross terms W.

    One small matrix product per (camera, board) segment of rows: the sparse structure is used
    without ever forming the full Jacobian.
    """
    plan = plan or _Plan(B, w, layout)
    use = plan.use
    e0 = np.where(use[:, None], e, 0.0)
    ew = e0 * w[:, None]  # W e
    cost = float(np.sum(e0 * ew))
    nc, P = layout.n_cam, layout.n_pose
    U = np.zeros((nc, nc))
    gc = np.zeros(nc)
    W = np.zeros((P, nc, 6))
    V = np.zeros((P, 6, 6))
    gp = np.zeros((P, 6))
    for (sel, cols, J), (order, segs) in zip(B.cam_groups, plan.groups):
        k = cols.size
        ws = np.where(use[sel], w[sel], 0.0)
        if k:
            J2 = J.reshape(-1, k)
            U[np.ix_(cols, cols)] += (J * ws[:, None, None]).reshape(-1, k).T @ J2
            gc[cols] += J2.T @ ew[sel].reshape(-1)
        if not segs:
            continue
        Jp = B.J_pose[sel][order]
        Jpw = (Jp * ws[order][:, None, None]).reshape(-1, 6)
        Jp = Jp.reshape(-1, 6)
        es = ew[sel][order].reshape(-1)
        Jc = J[order].reshape(-1, k) if k else None
        for p, a, b in segs:
            a2, b2 = 2 * a, 2 * b
            V[p] += Jpw[a2:b2].T @ Jp[a2:b2]
            gp[p] += Jp[a2:b2].T @ es[a2:b2]
            if k:
                W[p, cols, :] += Jc[a2:b2].T @ Jpw[a2:b2]
    return Normal(U, W, V, gc, gp, cost)


def solve_damped(N: Normal, lam: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Solve ``(A + lam diag(A)) dx = -g`` by the Schur complement on the pose blocks.

    Returns ``(dx_cam, dx_pose (P, 6))`` or None when the system is singular.
    """
    dU = np.diag(N.U).copy()
    dV = np.diagonal(N.V, axis1=1, axis2=2).copy()
    scale = max(dU.max() if dU.size else 0.0, dV.max() if dV.size else 0.0, 1e-300)
    dU = np.maximum(dU, 1e-12 * scale)
    dV = np.maximum(dV, 1e-12 * scale)
    V = N.V + lam * dV[:, :, None] * np.eye(6)
    U = N.U + lam * np.diag(dU)
    try:
        Vinv = np.linalg.inv(V) if V.shape[0] else V
        if N.U.shape[0]:
            nc = U.shape[0]
            WV = np.swapaxes(N.W @ Vinv, 0, 1).reshape(nc, -1)  # (nc, P * 6)
            S = U - WV @ np.swapaxes(N.W, 0, 1).reshape(nc, -1).T
            rhs = -(N.gc - WV @ N.gp.reshape(-1))
            dc = np.linalg.solve(S, rhs)
        else:
            dc = np.zeros(0)
        dp = -(Vinv @ (N.gp + np.swapaxes(N.W, 1, 2) @ dc)[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        return None
    if not (np.all(np.isfinite(dc)) and np.all(np.isfinite(dp))):
        return None
    return dc, dp


def apply_step(st: State, dc: np.ndarray, dp: np.ndarray, layout: Layout) -> State:
    """A new state moved by the camera-block step ``dc`` and the pose steps ``dp`` (P, 6)."""
    new = st.copy()
    for c in range(st.n_cams):
        cols = layout.intr_cols[c]
        f = cols >= 0
        new.intr[c][f] = st.intr[c][f] + dc[cols[f]]
    if layout.rig_col >= 0:
        d = dc[layout.rig_col : layout.rig_col + 6]
        new.R_rig = rodrigues(d[:3]) @ st.R_rig
        new.t_rig = st.t_rig + d[3:]
    if layout.warp_col >= 0:
        new.warp = st.warp + dc[layout.warp_col : layout.warp_col + 2]
    idx = np.flatnonzero(layout.pose_index >= 0)
    if idx.size:
        d = dp[layout.pose_index[idx]]
        new.R_pose[idx] = rodrigues(d[:, :3]) @ st.R_pose[idx]
        new.t_pose[idx] = st.t_pose[idx] + d[:, 3:]
    return new


@dataclass
class LMInfo:
    cost: float
    iterations: int
    converged: bool
    n_invalid: int


def _params_ok(st: State) -> bool:
    for lens, p in zip(st.lenses, st.intr):
        try:
            lens.check_params(p)
        except Exception:
            return False
    return True


def levenberg_marquardt(st: State, obs: Observations, weights: np.ndarray | None = None,
                        max_iter: int = 50, ftol: float = 1e-10) -> tuple[State, LMInfo]:
    """Minimise ``sum_n w_n |e_n|^2`` over the free parameters of ``st``.

    Observations that do not project at the start are left out (weight 0); a step that makes any
    of the others invalid, or a camera's parameters physically invalid, is refused like a step
    that raises the cost.  Stops when a step lowers the cost by less than ``ftol`` (relative).
    """
    w = np.ones(obs.n) if weights is None else np.asarray(weights, float)
    layout = Layout(st)
    e, valid, B = evaluate(st, obs, True, layout)
    w = np.where(valid, w, 0.0)
    use = w > 0
    if layout.n == 0 or not use.any():
        cost = float(np.sum(w[use] * np.sum(e[use] ** 2, axis=1)))
        return st, LMInfo(cost, 0, True, int((~valid).sum()))
    plan = _Plan(B, w, layout)
    Ne = normal_equations(e, B, w, layout, plan)
    lam = 1e-4
    it = 0
    converged = False
    while it < max_iter:
        it += 1
        improved = False
        for _ in range(10):
            sol = solve_damped(Ne, lam)
            if sol is None:
                lam *= 10
                continue
            cand = apply_step(st, *sol, layout)
            if not _params_ok(cand):
                lam *= 10
                continue
            # the Jacobian at the trial point too: most steps are taken, and then it is ready
            e2, valid2, B2 = evaluate(cand, obs, True, layout)
            if not np.all(valid2[use]):
                lam *= 10
                continue
            cost2 = float(np.sum(e2[use] ** 2 * w[use][:, None]))
            if cost2 < Ne.cost:
                improved = True
                break
            lam *= 10
        if not improved:
            converged = True  # no step lowers the cost: at a minimum to working precision
            break
        rel = (Ne.cost - cost2) / max(Ne.cost, 1e-300)
        st, e, valid, B = cand, e2, valid2, B2
        Ne = normal_equations(e, B, w, layout, plan)
        lam = max(lam / 10, 1e-9)
        if rel < ftol:
            converged = True
            break
    return st, LMInfo(Ne.cost, it, converged, int((~valid).sum()))


def covariance(st: State, obs: Observations, weights: np.ndarray | None = None) -> tuple[np.ndarray, Layout, float]:
    """``(cov, layout, s2)``: the formal covariance of the camera block (intrinsics, rig), ``s2 * S^-1``.

    ``S`` is the Schur complement of the pose blocks in ``J^T W J``: its inverse is exactly the
    camera block of the inverse normal matrix, i.e. the covariance with the poses marginalised.
    ``s2`` is the weighted residual variance ``sum w |e|^2 / (2 N - n_free)`` (1 when the
    weights are inverse variances and the model fits).  ``inf`` when ``S`` is singular.  What
    users are given is :func:`uncertainty`'s ``stated`` covariance.
    """
    u = uncertainty(st, obs, weights, clustered=False)
    return u.formal, u.layout, u.s2


def _residual_variance(Ne: Normal, w: np.ndarray, layout: Layout) -> float:
    """``sum w |e|^2 / (2 N - n_free)`` over the observations that count."""
    return Ne.cost / max(2 * int((w > 0).sum()) - layout.n, 1)


def _schur(Ne: Normal) -> np.ndarray:
    """``S = U - sum_p W_p V_p^-1 W_p^T``: the normal matrix of the camera block, poses eliminated
    (raises LinAlgError when a pose block is singular)."""
    nc = Ne.U.shape[0]
    Vinv = np.linalg.inv(Ne.V) if Ne.V.shape[0] else Ne.V
    WV = np.swapaxes(Ne.W @ Vinv, 0, 1).reshape(nc, -1)
    S = Ne.U - WV @ np.swapaxes(Ne.W, 0, 1).reshape(nc, -1).T
    return 0.5 * (S + S.T)


def view_clusters(obs: Observations, weights: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """``(cluster (N,), n_clusters)``: the independent units of a calibration's errors.

    A cluster is one input view (for a rig: one pair, both images), merged with every other view
    it shares a board pose with, so that each free board pose lies inside one cluster (which the
    marginalisation in :func:`uncertainty` needs).  Observations with zero weight get -1.
    """
    from scipy.sparse.csgraph import connected_components

    use = np.ones(obs.n, dtype=bool) if weights is None else np.asarray(weights, float) > 0
    if not use.any():
        return np.full(obs.n, -1, dtype=np.int64), 0
    views, vi = np.unique(obs.view[use], return_inverse=True)
    poses, pi = np.unique(obs.pose[use], return_inverse=True)
    nv = views.size
    g = sp.coo_matrix((np.ones(vi.size), (vi, nv + pi)), shape=(nv + poses.size, nv + poses.size))
    n, lab = connected_components(g, directed=False)
    out = np.full(obs.n, -1, dtype=np.int64)
    # number the clusters by their first view
    first = np.full(n, np.iinfo(np.int64).max)
    np.minimum.at(first, lab[:nv], np.arange(nv))
    order = np.argsort(np.argsort(first))
    out[use] = order[lab[vi]]
    return out, int(n)


@dataclass
class Uncertainty:
    """Covariances of the camera block (free intrinsics, then the rig transform), poses marginalised.

    Units are those of the parameters (pixels for ``mv, u0, v0``, radians and metres for the rig
    transform); rows and columns in :class:`Layout` order (``layout.intr_cols``, ``layout.rig_col``).

    Attributes
    ----------
    formal : (n_cam, n_cam)
        ``s2 S^-1``: right when every residual is independent with variance ``s2 / w``.
    clustered : (n_cam, n_cam) or None
        The view-clustered sandwich ``S^-1 (sum_v g~_v g~_v^T) S^-1`` with leverage-corrected
        scores (:func:`uncertainty`), before shrinkage; None with too few clusters.
    stated : (n_cam, n_cam)
        What a user is given: the formal covariance, enlarged along the directions where the
        (shrunk) clustered estimate is larger.  Never smaller than ``formal`` (``stated - formal``
        is positive semi-definite); ``formal`` itself with too few clusters.
    ratios : (n_cam,)
        Eigenvalues of the shrunk clustered covariance relative to the formal one, descending
        (variance ratios along the principal directions; ``stated`` uses ``max(ratio, 1)``);
        empty without a clustered estimate.
    n_clusters : int
        Independent units (views, or pairs for a rig; see :func:`view_clusters`).
    s2 : float
        Weighted residual variance ``sum w |e|^2 / (2 N - n_free)``.
    layout : Layout
    note : str or None
        Why no clustered estimate was made.
    shrinkage : float
        Ledoit-Wolf weight of the scaled identity (0: the clustered estimate as it is, 1: a single
        scale factor on the formal covariance).
    scores : (n_clusters, n_cam) or None
        Leverage-corrected cluster scores whitened by the formal covariance (``sum x x^T`` is the
        unshrunk ratio matrix; ``I`` on average when the formal covariance is right).
    """

    formal: np.ndarray
    clustered: np.ndarray | None
    stated: np.ndarray
    ratios: np.ndarray
    n_clusters: int
    s2: float
    layout: Layout
    note: str | None = None
    shrinkage: float = 0.0
    scores: np.ndarray | None = None


def _cluster_sums(B: Blocks, e: np.ndarray, w: np.ndarray, Ne: Normal, layout: Layout, cl: np.ndarray, n_cl: int):
    """Per cluster: the camera-block score with the poses marginalised, ``g_v`` (C, nc), and the
    cluster's share of the Schur complement, ``S_v`` (C, nc, nc).

    ``g_v = sum_v J_c^T W e - sum_{p in v} W_p V_p^-1 g_p`` and ``S_v = U_v - sum_{p in v}
    W_p V_p^-1 W_p^T`` (``U_v``: the cluster's rows of ``J_c^T W J_c``); ``sum_v S_v = S``.
    """
    nc = layout.n_cam
    G = np.zeros((n_cl, nc))
    Sv = np.zeros((n_cl, nc, nc))
    ew = np.where((w > 0)[:, None], e, 0.0) * w[:, None]
    for sel, cols, J in B.cam_groups:
        c = cl[sel]
        m = c >= 0
        if not m.any() or cols.size == 0:
            continue
        Js, cs = J[m], c[m]
        ws = w[sel][m]
        order = np.argsort(cs, kind="stable")
        Js, cs, ws = Js[order], cs[order], ws[order]
        k = cols.size
        J2 = Js.reshape(-1, k)  # rows (2 n, k), each cluster's rows contiguous
        Jw2 = (Js * ws[:, None, None]).reshape(-1, k)
        e2 = ew[sel][m][order].reshape(-1)
        starts = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
        ends = np.r_[starts[1:], cs.size]
        for v, a, b in zip(cs[starts].tolist(), (2 * starts).tolist(), (2 * ends).tolist()):
            G[v, cols] += J2[a:b].T @ e2[a:b]
            Sv[v, cols[:, None], cols[None, :]] += Jw2[a:b].T @ J2[a:b]
    P = layout.n_pose
    if P:
        pose_cl = np.full(P, -1, dtype=np.int64)
        m = (B.pose_idx >= 0) & (cl >= 0)
        pose_cl[B.pose_idx[m]] = cl[m]
        ok = pose_cl >= 0
        Vinv = np.linalg.inv(Ne.V[ok])
        WV = Ne.W[ok] @ Vinv  # (p, nc, 6)
        np.add.at(G, pose_cl[ok], -(WV @ Ne.gp[ok][:, :, None])[:, :, 0])
        np.add.at(Sv, pose_cl[ok], -(WV @ np.swapaxes(Ne.W[ok], 1, 2)))
    return G, 0.5 * (Sv + np.swapaxes(Sv, 1, 2))


def uncertainty(st: State, obs: Observations, weights: np.ndarray | None = None, *,
                min_clusters: int | None = None, leverage_max: float = 0.99, shrink: bool = True,
                clustered: bool = True) -> Uncertainty:
    """Formal, view-clustered and stated covariance of the camera block at a least-squares optimum.

    One evaluation of the Jacobian at the solution and small dense algebra: no refit.

    * Formal: ``s2 S^-1`` (``S``: Schur complement of the pose blocks in ``J^T W J``), right when
      every residual is independent.  Real residuals are correlated within a view (a board that
      is not flat, blur, lens-model misfit where the view lies), so the views scatter more than
      independent pixel noise predicts and the formal covariance is too small.
    * Clustered ("sandwich"): the per-cluster score of the camera block with the poses
      marginalised, ``g_v = J_cv^T W e_v - sum_{p in v} W_p V_p^-1 g_p`` (the second term
      vanishes at the optimum, where every pose gradient does), gives ``S^-1 (sum_v g_v g_v^T)
      S^-1``.  The fitted residuals understate the errors (the scores sum to zero, and each
      cluster pulls the fit towards itself), so each score is corrected with its cluster's
      leverage ``T_v = S^-1/2 S_v S^-1/2`` (``S_v``: the cluster's share of ``S``) as
      ``g~_v = S^1/2 (I - T_v)^-1/2 S^-1/2 g_v`` (Bell and McCaffrey's CR2, here in the
      marginalised parameter space; eigenvalues of ``T_v`` capped at ``leverage_max``).  For
      independent noise this makes the estimate unbiased for the formal covariance.
    * Shrinkage: the clustered estimate has at most ``n_clusters`` degrees of freedom, and with
      as few views as calibrations use its eigenvalues relative to the formal one spread far
      from the truth (with 12 views and 8 parameters, from ~0.02 to ~3.4 for independent noise).
      Whitened by the formal covariance (``x_v``; ``M = sum x_v x_v^T``), ``M`` is shrunk towards
      ``mean(eig(M)) I`` with the Ledoit-Wolf weight (:func:`_shrink`): noise is shrunk away, a
      real excess along some directions survives.
    * Stated: with the shrunk ``M = Q L Q^T``, ``C = C_f^1/2 Q max(L, 1) Q^T C_f^1/2``: the
      formal covariance, enlarged along each direction where the views disagree more than it
      predicts, never smaller.

    Parameters
    ----------
    st, obs : State, Observations
        At the least-squares solution of ``sum w |e|^2``.
    weights : (N,) array, optional
        The fit's weights (zero: left out); default 1.
    min_clusters : int, optional
        Fewest clusters for the clustered estimate (default 6); with fewer, ``stated`` is the
        formal covariance and ``note`` says why.
    leverage_max : float
        Cap on the leverage eigenvalues (a cluster that alone fixes a direction).
    shrink : bool
        Apply the shrinkage (False: ``max(L, 1)`` of the raw clustered estimate).
    clustered : bool
        False: the formal covariance only (``stated`` is it; for fits whose covariance nobody
        is given, e.g. the single-camera fits inside a rig calibration).

    Returns
    -------
    Uncertainty
        All covariances ``inf`` when the normal matrix is singular.
    """
    layout = Layout(st)
    e, valid, B = evaluate(st, obs, True, layout)
    w = np.ones(obs.n) if weights is None else np.asarray(weights, float)
    w = np.where(valid, w, 0.0)
    Ne = normal_equations(e, B, w, layout)
    s2 = _residual_variance(Ne, w, layout)
    nc = layout.n_cam
    empty = np.zeros(0)
    if nc == 0:
        z = np.zeros((0, 0))
        return Uncertainty(z, None, z, empty, 0, s2, layout, "no free camera parameter")
    try:
        S = _schur(Ne)
        d = 1.0 / np.sqrt(np.maximum(np.diag(S), 1e-300))  # scaled: parameters of very different units
        L = np.linalg.cholesky(S * d[:, None] * d[None, :])
    except np.linalg.LinAlgError:
        inf = np.full((nc, nc), np.inf)
        return Uncertainty(inf, None, inf, empty, 0, s2, layout, "singular normal matrix")
    Linv = np.linalg.inv(L)
    R = d[:, None] * Linv.T  # R R^T = S^-1
    formal = s2 * (R @ R.T)
    if not clustered:
        return Uncertainty(formal, None, formal.copy(), empty, 0, s2, layout, "formal covariance only (not asked for)")
    cl, n_cl = view_clusters(obs, w)
    need = 6 if min_clusters is None else int(min_clusters)
    if n_cl < need:
        return Uncertainty(formal, None, formal.copy(), empty, n_cl, s2, layout,
                           f"{n_cl} views: too few for the view-clustered estimate (at least {need})")
    G, Sv = _cluster_sums(B, e, w, Ne, layout, cl, n_cl)
    H = (G * d) @ Linv.T  # h_v = R^T g_v  (rows)
    T = Linv @ (Sv * d[:, None] * d[None, :]) @ Linv.T  # T_v = R^T S_v R
    lam, U = np.linalg.eigh(0.5 * (T + np.swapaxes(T, 1, 2)))
    f = 1.0 / np.sqrt(1.0 - np.clip(lam, 0.0, leverage_max))
    Ht = (U @ (f * (np.swapaxes(U, 1, 2) @ H[:, :, None])[:, :, 0])[:, :, None])[:, :, 0]  # (I - T_v)^-1/2 h_v
    Bt = Ht.T @ Ht
    clustered = R @ Bt @ R.T
    X = Ht / np.sqrt(max(s2, 1e-300))  # whitened by the formal covariance: sum x x^T = I if it is right
    M = X.T @ X
    alpha = 0.0
    if shrink:
        M, alpha = _shrink(X, M)
    ratios, Q = np.linalg.eigh(M)
    Rq = R @ Q
    stated = s2 * (Rq * np.maximum(ratios, 1.0)) @ Rq.T
    return Uncertainty(formal, 0.5 * (clustered + clustered.T), 0.5 * (stated + stated.T), ratios[::-1].copy(),
                       n_cl, s2, layout, shrinkage=alpha, scores=X)


def _shrink(X: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, float]:
    """Ledoit-Wolf shrinkage of ``M = sum_v x_v x_v^T`` towards ``mean(eig(M)) * I``.

    ``(M_shrunk, alpha)``.  The weight ``alpha = min(1, b^2 / d^2)`` compares the sampling variance
    of ``M`` (``b^2 = sum_v |x_v x_v^T - M / V|^2``) with its spread about the scaled identity
    (``d^2 = |M - m I|^2``): noise alone (independent residuals, few views) spreads the eigenvalues
    of a sample covariance far from their true values, and is shrunk away; a real excess along a
    few directions survives.
    """
    V, p = X.shape
    m = float(np.trace(M)) / p
    D = M - m * np.eye(p)
    d2 = float(np.sum(D * D))
    outer = X[:, :, None] * X[:, None, :] - M / V
    b2 = float(np.sum(outer * outer))
    alpha = 1.0 if d2 <= 0 else min(1.0, b2 / d2)
    return alpha * m * np.eye(p) + (1 - alpha) * M, alpha


def residual_norms(st: State, obs: Observations) -> tuple[np.ndarray, np.ndarray]:
    """``(|e| (N,), valid (N,))``: reprojection-error length of every observation (px)."""
    e, valid, _ = evaluate(st, obs, False)
    return np.where(valid, np.hypot(e[:, 0], e[:, 1]), np.nan), valid


def robust_sigma(norms: np.ndarray) -> float:
    """Noise sigma per image axis from error lengths, by the Rayleigh median (robust to outliers)."""
    n = norms[np.isfinite(norms)]
    if n.size == 0:
        return float("nan")
    return float(np.median(n) / RAYLEIGH_MEDIAN)


def irls_weights(norms: np.ndarray, scale: float, loss: str) -> np.ndarray:
    """IRLS weights of a robust loss on error lengths, ``scale`` in pixels."""
    n = np.nan_to_num(norms, nan=np.inf)
    if loss == "linear":
        return np.where(np.isfinite(n), 1.0, 0.0)
    z = n / max(scale, 1e-12)
    if loss == "huber":
        return np.where(z <= 1, 1.0, 1.0 / np.maximum(z, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + z * z)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z * z)
    raise ValueError(loss)  # pragma: no cover - validated by the caller
