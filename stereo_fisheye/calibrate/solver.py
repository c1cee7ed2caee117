"""Sparse Levenberg-Marquardt for the calibration problem (Zhao 2019 §4.3): normal equations by blocks,
the board poses eliminated by a Schur complement, damped steps and convergence."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..geometry.so3 import rodrigues
from .problem import Blocks, Layout, Observations, State, evaluate


SPARSE_COLS = 64  # camera blocks wider than this are multiplied as sparse matrices


@dataclass
class Normal:
    """Normal equations ``A = J^T W J``, ``g = J^T W e`` in block form."""

    U: np.ndarray  # (n_cam, n_cam)
    W: np.ndarray  # (P, n_cam, 6)
    V: np.ndarray  # (P, 6, 6)
    gc: np.ndarray  # (n_cam,)
    gp: np.ndarray  # (P, 6)
    cost: float  # data cost plus the lenses' priors
    prior: float = 0.0  # the priors' share of the cost


class _Plan:
    """What stays fixed during one LM run: the rows that count, grouped by camera and board pose.

    Per camera group: the boards its rows see (``p_of``), ``pad`` (S, M), each board's row indices
    into the group (its observations, in order), padded with the index one past the end, where the
    products read a zero row: every board's block in one batched product (``(None, (S, M))`` where
    the rows are already S boards of M in order: a reshape, no gather); and ``fixed``, the rows
    whose board pose is held (they add to the camera block only).
    """

    def __init__(self, B: Blocks, w: np.ndarray, layout: Layout):
        self.use = w > 0
        self.groups = []
        for sel, _, _ in B.cam_groups:
            pidx = B.pose_idx[sel]
            use = self.use[sel]
            rows = np.flatnonzero((pidx >= 0) & use)
            fixed = np.flatnonzero((pidx < 0) & use)
            order = rows[np.argsort(pidx[rows], kind="stable")]
            k = pidx[order]
            if not k.size:
                self.groups.append((None, None, fixed))
                continue
            starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
            counts = np.diff(np.r_[starts, k.size])
            if order.size == sel.size and np.all(counts == counts[0]) and np.all(order == np.arange(sel.size)):
                pad = None, (starts.size, int(counts[0]))  # every row, boards in order, all the same size
            else:
                pad = np.full((starts.size, counts.max()), sel.size, dtype=np.int64)
                seg = np.repeat(np.arange(starts.size), counts)
                pad[seg, np.arange(k.size) - starts[seg]] = order
            self.groups.append((k[starts], pad, fixed))


def normal_equations(e: np.ndarray, B: Blocks, w: np.ndarray, layout: Layout, plan: _Plan | None = None) -> Normal:
    """``J^T W J`` and ``J^T W e`` in blocks: camera block U, pose blocks V, cross terms W.

    ``e`` and ``B`` from one :func:`evaluate`.  Per camera and board, the rows ``sqrt(w) [J_cam,
    J_pose, e]`` (:attr:`Blocks.fused`) gathered as :class:`_Plan` says give every block of that
    board at once in one batched Gram product (``J_cam^T J_cam`` summed over the boards is U,
    ``J_pose^T J_pose`` V, ``J_cam^T J_pose`` W, the last column the gradient): the sparse
    structure is used without ever forming the full Jacobian.  A camera block wider than
    :data:`SPARSE_COLS` (a spline's control values) is multiplied as a sparse matrix instead
    (:func:`_wide_group`).
    """
    plan = plan or _Plan(B, w, layout)
    use = plan.use
    e0 = np.where(use[:, None], e, 0.0)
    cost = float(np.sum(e0 * (e0 * w[:, None])))
    nc, P = layout.n_cam, layout.n_pose
    U = np.zeros((nc, nc))
    gc = np.zeros(nc)
    W = np.zeros((P, nc, 6))
    V = np.zeros((P, 6, 6))
    gp = np.zeros((P, 6))
    for i, ((sel, cols, J), (p_of, pad, fixed)) in enumerate(zip(B.cam_groups, plan.groups)):
        k = cols.size
        ws = np.where(use[sel], w[sel], 0.0)
        if k > SPARSE_COLS:
            _wide_group(U, gc, W, V, gp, cols, J, B.pose_rows(i), e0[sel], ws, p_of, pad)
            continue
        F = B.fused[i]
        n = sel.size
        A = np.empty(F.shape)  # sqrt(w) times the fused rows; the last row stays zero
        np.multiply(F[:n], np.sqrt(ws)[:, None, None], out=A[:n])
        A[n] = 0.0
        Uk = np.zeros((k, k))
        gk = np.zeros(k)
        if p_of is not None:
            if isinstance(pad, tuple):
                S, M = pad[1]
                Ap = A[:n].reshape(S, 2 * M, k + 7)
            else:
                S, M = pad.shape
                Ap = A[pad].reshape(S, 2 * M, k + 7)
            G = np.swapaxes(Ap, 1, 2) @ Ap  # (S, k + 7, k + 7)
            V[p_of] += G[:, k:k + 6, k:k + 6]
            gp[p_of] += G[:, k:k + 6, k + 6]
            if k:
                W[np.ix_(p_of, cols)] += G[:, :k, k:k + 6]
                Uk += G[:, :k, :k].sum(axis=0)
                gk += G[:, :k, k + 6].sum(axis=0)
        if k and fixed.size:  # rows of held poses: the camera block only
            Af = A[fixed].reshape(-1, k + 7)
            Uk += Af[:, :k].T @ Af[:, :k]
            gk += Af[:, :k].T @ Af[:, k + 6]
        if k:
            U[np.ix_(cols, cols)] += Uk
            gc[cols] += gk
    return Normal(U, W, V, gc, gp, cost)


def _padded(a: np.ndarray, pad: np.ndarray) -> np.ndarray:
    """``a`` (n, ...) gathered as ``pad`` says, index n reading zeros: (S, M, ...)."""
    return np.concatenate([a, np.zeros((1,) + a.shape[1:])])[pad]


def _wide_group(U, gc, W, V, gp, cols, J, J_pose, e0, ws, p_of, pad) -> None:
    """:func:`normal_equations`' share of one camera group with many columns, few non-zero per row
    (a spline's control values): the camera block as a sparse product, the pose blocks batched."""
    if isinstance(pad, tuple):  # boards in order: the index form of the same gather
        pad = np.arange(pad[1][0] * pad[1][1]).reshape(pad[1])
    k = cols.size
    J2 = J.reshape(-1, k)
    Js = sp.csr_matrix(J2)
    U[np.ix_(cols, cols)] += (Js.T @ Js.multiply(np.repeat(ws, 2)[:, None]).tocsr()).toarray()
    ew = e0 * ws[:, None]
    gc[cols] += J2.T @ ew.reshape(-1)
    if p_of is None:
        return
    S, M = pad.shape
    Jp = _padded(J_pose, pad).reshape(S, 2 * M, 6)
    Jpw = Jp * np.repeat(_padded(ws, pad), 2, axis=1)[:, :, None]
    V[p_of] += np.swapaxes(Jpw, 1, 2) @ Jp
    gp[p_of] += (np.swapaxes(Jp, 1, 2) @ _padded(ew, pad).reshape(S, 2 * M, 1))[:, :, 0]
    Jc = _padded(J, pad).reshape(S, 2 * M, k)
    W[np.ix_(p_of, cols)] += np.swapaxes(Jc, 1, 2) @ Jpw


def prior_cost(st: State) -> float:
    """The lenses' priors (:meth:`LensModel.prior`) at ``st``: the cost added to the data's."""
    out = 0.0
    for lens, p in zip(st.lenses, st.intr):
        pr = lens.prior(p)
        if pr is not None:
            out += float(pr[2])
    return out


def add_prior(N: Normal, st: State, layout: Layout) -> Normal:
    """Add each lens's quadratic prior to the camera block: ``H`` to ``U``, ``H x`` to the gradient and
    ``x^T H x`` to the cost (only the free parameters' rows and columns; the fixed ones are constants)."""
    for c, (lens, p) in enumerate(zip(st.lenses, st.intr)):
        pr = lens.prior(p)
        if pr is None:
            continue
        H, g, cost = pr
        cols = layout.intr_cols[c]
        f = cols >= 0
        N.U[np.ix_(cols[f], cols[f])] += H[np.ix_(f, f)]
        N.gc[cols[f]] += g[f]
        N.cost += float(cost)
        N.prior += float(cost)
    return N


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


# a fit has converged when the Gauss-Newton step would lower the cost by less than this share of it
CONVERGED_DECREASE = 1e-8
LAM0 = 1e-4  # Levenberg-Marquardt's starting damping (relative to the diagonal)


@dataclass
class LMInfo:
    """How a Levenberg-Marquardt run ended.

    ``reason``: ``"ftol"`` (a step lowered the cost by less than ``ftol``, relative), ``"no_descent"``
    (no damped step lowers the cost), ``"boundary"`` (every step tried would take a parameter or an
    observation out of the model's valid range: the model cannot follow the data there),
    ``"max_iter"`` or ``"nothing_to_fit"``.  ``predicted_decrease``:
    what a Gauss-Newton step would still gain, relative to the cost (0 at a minimum); ``grad_norm``:
    the norm of ``J^T W e``.  ``converged``: at a minimum to working precision (the predicted decrease
    below :data:`CONVERGED_DECREASE`), whatever the reason the loop stopped.
    """

    cost: float
    iterations: int
    converged: bool
    n_invalid: int
    reason: str = ""
    grad_norm: float = 0.0
    predicted_decrease: float = 0.0
    lam: float = LAM0  # the damping at the end: where a run continued from this point starts

    def to_dict(self) -> dict:
        return {"converged": bool(self.converged), "reason": self.reason, "iterations": int(self.iterations),
                "cost": float(self.cost), "grad_norm": float(self.grad_norm),
                "predicted_decrease": float(self.predicted_decrease)}


def _params_ok(st: State) -> bool:
    from ..errors import InputError, ModelError

    for lens, p in zip(st.lenses, st.intr):
        try:
            lens.check_params(p)
        except (ModelError, InputError):  # the model's own verdict; anything else is a bug and raises
            return False
    return True


def _at_minimum(Ne: Normal) -> tuple[float, float]:
    """(gradient norm, Gauss-Newton predicted decrease relative to the cost) at the current point."""
    g = float(np.sqrt(np.sum(Ne.gc**2) + np.sum(Ne.gp**2)))
    sol = solve_damped(Ne, 1e-12)
    if sol is None:
        return g, float("inf")
    return g, _decrease(Ne, sol)


def _decrease(Ne: Normal, sol: tuple[np.ndarray, np.ndarray]) -> float:
    """The decrease ``-g^T dx`` a step predicts, relative to the cost (``g^T (A + lam D)^-1 g``: it
    shrinks as the damping grows, so a damped step's is at most the Gauss-Newton step's)."""
    dc, dp = sol
    dec = -(float(Ne.gc @ dc) + float(np.sum(Ne.gp * dp)))
    return max(dec, 0.0) / max(Ne.cost, 1e-300)


def levenberg_marquardt(st: State, obs: Observations, weights: np.ndarray | None = None,
                        max_iter: int = 50, ftol: float = 1e-10, lam: float = LAM0,
                        start: tuple | None = None) -> tuple[State, LMInfo]:
    """Minimise ``sum_n w_n |e_n|^2`` (plus the lenses' quadratic priors) over the free parameters of ``st``.

    Observations that do not project at the start are left out (weight 0); a step that makes any
    of the others invalid, or a camera's parameters physically invalid, is refused like a step
    that raises the cost.  Stops when a step lowers the cost by less than ``ftol`` (relative), or
    when the next Gauss-Newton step would (its predicted decrease; at the start too: an optimum
    takes no step).  ``lam``: the starting damping;
    a run started from another's end with its ``info.lam`` (and the same weights) takes the steps
    the one run would have taken.  ``start``: :func:`evaluate` of ``st`` (with the Jacobian) when at
    hand.
    """
    w = np.ones(obs.n) if weights is None else np.asarray(weights, float)
    layout = Layout(st)
    e, valid, B = evaluate(st, obs, True, layout) if start is None else start
    w = np.where(valid, w, 0.0)
    use = w > 0
    if layout.n == 0 or not use.any():
        cost = float(np.sum(w[use] * np.sum(e[use] ** 2, axis=1)))
        return st, LMInfo(cost, 0, True, int((~valid).sum()), "nothing_to_fit")
    plan = _Plan(B, w, layout)
    Ne = add_prior(normal_equations(e, B, w, layout, plan), st, layout)
    it = 0
    reason = "max_iter"
    at_min = None
    # at the start and after each step taken: would the next Gauss-Newton step gain less than ftol?
    # (a start that is already there, e.g. poses refitted alone at a fit's optimum, takes no step)
    check = True
    while it < max_iter:
        sol = solve_damped(Ne, lam)
        if check:
            # stop without taking it (one solve, not one more evaluation of the model); the damped
            # step's predicted decrease is at most the Gauss-Newton step's, so only when it is below
            # ftol is the Gauss-Newton one needed
            check = False
            if sol is None or _decrease(Ne, sol) < ftol:
                at_min = _at_minimum(Ne)
                if at_min[1] < ftol:
                    reason = "ftol"
                    break
        it += 1
        improved = False
        blocked = True  # every refused step left the model's valid range (none merely raised the cost)
        for attempt in range(10):
            if attempt:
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
            cost2 = float(np.sum(e2[use] ** 2 * w[use][:, None])) + prior_cost(cand)
            blocked = False
            if cost2 < Ne.cost:
                improved = True
                break
            lam *= 10
        if not improved:
            # no damped step lowers the cost; "boundary": the steps that would all leave the valid range
            reason = "boundary" if blocked else "no_descent"
            break
        rel = (Ne.cost - cost2) / max(Ne.cost, 1e-300)
        st, e, valid, B = cand, e2, valid2, B2
        Ne = add_prior(normal_equations(e, B, w, layout, plan), st, layout)
        at_min = None
        lam = max(lam / 10, 1e-9)
        if rel < ftol:
            reason = "ftol"
            break
        check = True
    if check:  # the last step taken: its Gauss-Newton check, as after every other
        at_min = _at_minimum(Ne)
        if at_min[1] < ftol:
            reason = "ftol"
    g, dec = at_min if at_min is not None else _at_minimum(Ne)
    converged = dec < CONVERGED_DECREASE or (reason == "ftol" and dec < 1e3 * max(ftol, CONVERGED_DECREASE))
    return st, LMInfo(Ne.cost, it, bool(converged), int((~valid).sum()), reason, g, dec, lam)
