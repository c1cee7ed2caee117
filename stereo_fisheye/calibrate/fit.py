"""The multi-camera fit: observations of every camera and view, robust reweighting (IRLS), outlier
rejection and the LM runs, as one problem object."""

from __future__ import annotations

import numpy as np

from ..errors import CalibrationError, InputError
from ..models.base import LensModel
from ..models.registry import get_model
from ..targets import PlanarTarget
from .options import _merge_rejected, _Opts, _sub
from .outliers import irls_weights, residual_lengths, residual_norms, robust_sigma
from .problem import Layout, Observations, State, evaluate
from .seed import SEED_FOVS, pose_candidates, seed_kannala_brandt, seed_poses, seed_poses_many
from .solver import LMInfo, levenberg_marquardt
from .views import _Views


# LM steps of a warm-up stage (e.g. the core parameters before the distortion): the last stage, run to
# convergence, takes it from there (on the bench_calibrate cases 4 steps instead of 8 end at the same
# solution to 3e-8 relative, and the last stage needs no more steps for it)
WARMUP_ITER = 4


class _Problem:
    """Observations + state + which observations are in, with the rejection bookkeeping."""

    def __init__(self, st: State, obs: Observations, names: list[list[str]], opts: _Opts,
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

    def weights(self, robust: bool, res: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """The fit's weights at the current state; ``res``: its :func:`residual_norms` when at hand."""
        norms, valid = residual_norms(self.st, self.obs) if res is None else res
        w = self.active & valid
        base = self.cam_weight[self.obs.cam] * w
        if not robust or self.opts.loss == "linear":
            return base
        z = np.full(self.obs.n, np.nan)
        for c in range(self.st.n_cams):
            m = w & (self.obs.cam == c)
            if m.any():
                s = robust_sigma(norms[m])
                z[m] = norms[m] / max(s, 1e-6)
        return base * irls_weights(z, 3.0, self.opts.loss)

    def weights_and_start(self, robust: bool) -> tuple[np.ndarray, tuple]:
        """The weights at the current state and its :func:`evaluate` (with the Jacobian): one
        evaluation for both, the LM's ``start``."""
        start = evaluate(self.st, self.obs, True, Layout(self.st))
        return self.weights(robust, residual_lengths(start[0], start[1])), start

    def fit(self, free_intr: list[np.ndarray] | None = None, robust: bool = True, rounds: int = 1,
            max_iter: int | None = None, ftol: float = 1e-10) -> LMInfo:
        if free_intr is not None:
            self.st.free_intr = [f.copy() for f in free_intr]
        self._freeze_empty_poses()
        info = None
        for _ in range(rounds if robust and self.opts.loss != "linear" else 1):
            w, start = self.weights_and_start(robust)
            self.st, info = levenberg_marquardt(self.st, self.obs, w, max_iter or self.opts.max_iter, ftol,
                                                start=start)
        self.last_fit = info
        return info  # type: ignore[return-value]

    def require_convergence(self, what: str) -> dict:
        """The last (least-squares) fit must have reached its minimum: given more iterations once, then
        :class:`CalibrationError`; the stated covariance assumes an optimum.  Returns the record."""
        info = getattr(self, "last_fit", None)
        if info is None:
            return {}
        if not info.converged and info.reason != "boundary":
            info = self.fit(None, robust=False, max_iter=4 * self.opts.max_iter)
        self.convergence = info.to_dict()
        if not info.converged and info.reason == "boundary":
            # a legitimate end (the model's valid range stops it, e.g. a pinhole model on a fisheye lens),
            # said plainly: the rms check decides whether the result is usable
            self.convergence["note"] = ("stopped at the edge of the model's valid range: the model cannot "
                                        "represent the data there; the covariance is not that of an optimum")
            return self.convergence
        if not info.converged:
            raise CalibrationError(
                f"{what}: the least-squares fit did not converge ({info.reason} after {info.iterations} iterations; "
                f"a Gauss-Newton step would still lower the cost by {100 * info.predicted_decrease:.3g} %); the "
                "uncertainty would assume an optimum that was not reached")
        return self.convergence

    def _freeze_empty_poses(self) -> None:
        seen = np.zeros(self.st.R_pose.shape[0], dtype=bool)
        seen[self.obs.pose[self.active]] = True
        self.st.free_pose = self.st.free_pose & seen

    def image_stats(self, res: tuple[np.ndarray, np.ndarray] | None = None) -> dict[int, tuple[int, float, float]]:
        """Per image of the active points: (n, rms, max); ``res``: :func:`residual_norms` when at hand."""
        norms, valid = residual_norms(self.st, self.obs) if res is None else res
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
        norms, valid = residual_norms(self.st, self.obs)
        cand = self.base
        thr = np.zeros(self.st.n_cams)
        for c in range(self.st.n_cams):
            m = cand & valid & (self.obs.cam == c)
            s = robust_sigma(norms[m]) if m.any() else 0.0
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
        stats = self.image_stats((norms, valid))  # the same state: its residuals again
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
        """Staged robust fits, k-sigma rejection rounds, then least squares on the inliers (no
        stages: the robust fit is done, straight to the rejection rounds)."""
        for j, free in enumerate(stages):
            last = j == len(stages) - 1
            # the early stages only warm up the last one: a few steps are enough
            self.fit(free, robust=True, rounds=last_rounds if last else 1, ftol=1e-7,
                     max_iter=None if last else WARMUP_ITER)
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


def _reseed_outlier_views(prob: "_Problem", target: PlanarTarget, ratio: float = 10.0, floor_px: float = 5.0) -> bool:
    """Views that fit far worse than the others after the pose-only stage get other pose seeds.

    A wrong seed shows as a median error tens of times the others' (a merely harder view under
    the still rough seed model: a few times).

    Each candidate of :func:`calib_seed.pose_candidates` (lifted through the current camera) is
    refined alone (pose only) and the one with the smallest median error is kept.
    """
    norms, valid = residual_norms(prob.st, prob.obs)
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
        for R, t in [(prob.st.R_pose[b], prob.st.t_pose[b])] + pose_candidates(
                o.q, o.X, lens, params, target.center()):
            st1 = State([lens], [params.copy()], [np.zeros(params.size, dtype=bool)], R[None].copy(),
                             t[None].copy(), np.ones(1, dtype=bool))
            st1, _ = levenberg_marquardt(st1, o, None, 10, 1e-8)
            n1, v1 = residual_norms(st1, o)
            score = float(np.median(np.where(v1, n1, np.inf)))
            if score < best[0]:
                best = (score, (st1.R_pose[0], st1.t_pose[0]))
        if best[1] is not None:
            prob.st.R_pose[b], prob.st.t_pose[b] = best[1]
            changed = True
    return changed


def _view_points(obs: Observations, n_poses: int) -> tuple[list[int], list[np.ndarray], list[np.ndarray]]:
    """The boards with at least 4 points, and each one's pixels and board points (in order)."""
    order = np.argsort(obs.pose, kind="stable")
    counts = np.bincount(obs.pose, minlength=n_poses)
    ends = np.cumsum(counts)
    views = [b for b in range(n_poses) if counts[b] >= 4]
    idx = [order[ends[b] - counts[b]:ends[b]] for b in views]
    return views, [obs.q[i] for i in idx], [obs.X[i] for i in idx]


def _seed_state(lens: LensModel, params: np.ndarray, obs: Observations, n_poses: int,
                pose_seed_lens: LensModel | None, pose_seed_params: np.ndarray | None, points=None, seeds=None):
    """``points``: :func:`_view_points` of ``obs``, ``seeds``: their :func:`seed_poses` through the
    pose-seed camera, when already at hand."""
    R = np.tile(np.eye(3), (n_poses, 1, 1))
    t = np.tile([0.0, 0.0, 1.0], (n_poses, 1))
    ok = np.zeros(n_poses, dtype=bool)
    views, qs, Xs = points if points is not None else _view_points(obs, n_poses)
    if seeds is None:
        seeds = seed_poses(qs, Xs, pose_seed_lens, pose_seed_params)
    for b, p in zip(views, seeds):
        if p is not None:
            R[b], t[b] = p
            ok[b] = True
    st = State([lens], [params.copy()], [np.zeros(lens.n_params, dtype=bool)], R, t, ok.copy())
    return st, ok


SEED_ITERATIONS = 3  # pose-only LM steps that score a field-of-view guess
SEED_SCREEN_KEEP = 2  # ... all of them taken only by the guesses best after the first step
SEED_FTOL = 1e-4


def _seed_fov(views: _Views, obs: Observations, nb: int, fov_guesses, opts: _Opts):
    """The field-of-view guess whose seed fits best: ``(score, fov, kb params, state, ok)`` or None.

    Each guess's board poses are fitted alone (robust, intrinsics held) and scored by the median
    error after :data:`SEED_ITERATIONS` LM steps.  The guesses are screened after the first step:
    only the :data:`SEED_SCREEN_KEEP` best go on, each continuing its own run (same weights, its
    damping: the steps one run would have taken).  On every lens of bench_calibrate (three noise
    seeds, both board sets) and the GMSL sets the guess best after three steps was among the best
    two after one.
    """
    def score(prob):
        norms, valid = residual_norms(prob.st, prob.obs)
        return float(np.median(np.where(valid, norms, 1e6)))

    runs = []  # [score, order, fov, kb, problem, ok, weights, LMInfo]
    points = _view_points(obs, nb)
    fovs = _fov_candidates(fov_guesses)
    kbs = [seed_kannala_brandt(views.image_size, fov, 5) for fov in fovs]
    # the seed polynomial is r = f theta: lift through the closed-form equidistant entry
    eq = get_model("equidistant")
    seeds = seed_poses_many(points[1], points[2], [(eq, np.r_[kb[0], kb[5:9]]) for _, kb in kbs])
    for fov, (kb_lens, kb), seed in zip(fovs, kbs, seeds):
        st, ok = _seed_state(kb_lens, kb, obs, nb, None, None, points, seed)
        if ok.sum() < 3:
            continue
        prob = _Problem(st, _sub(obs, ok[obs.pose]), [views.names], opts)
        prob._freeze_empty_poses()
        w, start = prob.weights_and_start(True)
        prob.st, info = levenberg_marquardt(prob.st, prob.obs, w, 1, SEED_FTOL, start=start)
        runs.append([score(prob), len(runs), fov, kb, prob, ok, w, info])
    if not runs:
        return None
    going = [r for r in runs if r[7].reason == "max_iter"]  # a run that stopped has its final score
    going = sorted(going, key=lambda r: (r[0], r[1]))[:SEED_SCREEN_KEEP]
    for r in going:
        r[4].st, _ = levenberg_marquardt(r[4].st, r[4].obs, r[6], SEED_ITERATIONS - 1, SEED_FTOL, r[7].lam)
        r[0] = score(r[4])
    final = going + [r for r in runs if r[7].reason != "max_iter"]
    best = min(final, key=lambda r: (r[0], r[1]))  # the first of equal scores, as the guesses are ordered
    return best[0], best[2], best[3], best[4].st, best[5]


def _fov_candidates(fov_guesses) -> tuple[float, ...]:
    if fov_guesses is None:
        return SEED_FOVS
    try:
        fovs = tuple(float(f) for f in np.atleast_1d(fov_guesses))
    except (TypeError, ValueError):
        raise InputError(f"fov_guess must be a number or numbers of degrees, got {fov_guesses!r}") from None
    if not fovs or any(not (10 < f < 360) for f in fovs):
        raise InputError(f"fov_guess must be in (10, 360) degrees, got {fov_guesses!r}")
    return fovs
