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

from ..models.base import LensModel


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


class Blocks:
    """Per-observation Jacobian blocks: camera-block part and pose part.

    ``cam_groups``: per camera, (obs indices (n,), global camera columns (k,), J (n, 2, k));
    ``pose_idx`` (N,): local free-pose index, -1 when the pose is fixed; ``J_pose`` (N, 2, 6): the
    Jacobian w.r.t. the pose of each observation.  Each camera's rows are held in one array,
    ``fused[i]`` (n + 1, 2, k + 7): its camera-block columns, its pose columns and its residual
    (zero where the projection is invalid), the last row zero; J and J_pose are views of it.
    """

    def __init__(self, cam_groups: list, pose_idx: np.ndarray, fused: list, n: int):
        self.cam_groups = cam_groups
        self.pose_idx = pose_idx
        self.fused = fused
        self.n = n
        self._J_pose: np.ndarray | None = None

    def pose_rows(self, i: int) -> np.ndarray:
        """Group ``i``'s rows of ``J_pose`` (n, 2, 6), a view."""
        sel, cols, _ = self.cam_groups[i]
        k = cols.size
        return self.fused[i][:sel.size, :, k:k + 6]

    @property
    def J_pose(self) -> np.ndarray:
        if self._J_pose is None:
            J = np.zeros((self.n, 2, 6))
            for i, (sel, _, _) in enumerate(self.cam_groups):
                J[sel] = self.pose_rows(i)
            self._J_pose = J
        return self._J_pose


def _cross_rows(a: np.ndarray, J: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Rows ``a x J[k]`` for J (N, 2, 3): the Jacobian of pixels w.r.t. a left rotation increment
    (written into ``out`` (N, 2, 3) when given: no temporaries stacked)."""
    ax, ay, az = a[:, None, 0], a[:, None, 1], a[:, None, 2]
    gx, gy, gz = J[..., 0], J[..., 1], J[..., 2]
    if out is None:
        out = np.empty(J.shape)
    np.subtract(ay * gz, az * gy, out=out[..., 0])
    np.subtract(az * gx, ax * gz, out=out[..., 1])
    np.subtract(ax * gy, ay * gx, out=out[..., 2])
    return out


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
    Rb = st.R_pose[obs.pose]
    pb = np.einsum("nij,nj->ni", Rb, X)  # rotated board points
    p0 = pb + st.t_pose[obs.pose]
    if jac:
        layout = layout or Layout(st)
        groups, fused = [], []
        if layout.warp_col >= 0:
            # d p0 / d c_k = (board normal in camera 0) * basis_k
            normal = Rb[:, :, 2]
            basis = warp_basis(st.warp_frame, obs.X)
    for c in range(st.n_cams):
        sel = np.flatnonzero(obs.cam == c)
        if sel.size == 0:
            continue
        # one camera's rows are usually one block (the joint fit stacks the cameras): a view, no copy
        rows = slice(sel[0], sel[-1] + 1) if sel[-1] - sel[0] + 1 == sel.size else sel
        pc = p0[rows] if c == 0 else p0[rows] @ st.R_rig.T + st.t_rig
        lens, params = st.lenses[c], st.intr[c]
        if jac:
            q, Jp, Jk, ok = lens.project_jacobians(pc, params)
        else:
            q, ok = lens.project(pc, params)
        ec = q - obs.q[rows]
        e[rows] = ec
        ok = ok & np.isfinite(ec).all(axis=1)
        valid[rows] = ok
        if not jac:
            continue
        icols = layout.intr_cols[c]
        free = icols >= 0
        nf = int(free.sum())
        cols = [icols[free]]
        rig = c > 0 and layout.rig_col >= 0
        k = nf + 6 * rig + 2 * (layout.warp_col >= 0)
        n = sel.size
        # camera-block columns, pose columns, residual; the last row zero (see Blocks)
        F = np.empty((n + 1, 2, k + 7))
        F[n] = 0.0
        F[:n, :, :nf] = Jk if free.all() else Jk[:, :, free]
        Jp_pose = Jp if c == 0 else (Jp.reshape(-1, 3) @ st.R_rig).reshape(Jp.shape)  # one product, not n
        _cross_rows(pb[rows], Jp_pose, F[:n, :, k:k + 3])
        F[:n, :, k + 3:k + 6] = Jp_pose
        F[:n, :, k + 6] = ec
        o = nf
        if rig:
            _cross_rows(pc - st.t_rig, Jp, F[:n, :, o:o + 3])
            F[:n, :, o + 3:o + 6] = Jp
            cols.append(layout.rig_col + np.arange(6))
            o += 6
        if layout.warp_col >= 0:
            gn = np.einsum("nij,nj->ni", Jp_pose, normal[rows])  # (n, 2): pixels per metre along the normal
            F[:n, :, o:o + 2] = gn[:, :, None] * basis[rows][:, None, :]
            cols.append(layout.warp_col + np.arange(2))
        if not ok.all():  # invalid rows: zero Jacobian (and residual, in the fused rows)
            F[:n][~ok] = 0.0
        groups.append((sel, np.concatenate(cols) if len(cols) > 1 else cols[0], F[:n, :, :k]))
        fused.append(F)
    if not jac:
        return e, valid, None
    return e, valid, Blocks(groups, layout.pose_index[obs.pose], fused, N)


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
