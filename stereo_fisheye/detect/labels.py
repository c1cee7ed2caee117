"""The one grid / pair label matcher: the symmetries of a target grid, relabelling a detection by one,
and making left and right labels name the same physical feature (through the rig's epipolar geometry
when it is known)."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..rig import StereoRig
from ..targets import CheckerboardTarget, CircleGridTarget
from .circles.detector import _check_target, detect_circle_grid
from .circles.grid import ROTATIONS, grid_direction
from .detection import Detection


def grid_symmetries(target: CircleGridTarget) -> list[np.ndarray]:
    """Id permutations of the target's rotational symmetries (identity first).

    ``perm[i]`` is the id that circle ``i`` gets when the board is turned: two (0 and 180
    degrees) for rows != cols, four for a square grid.
    """
    ids = np.arange(target.n_points)
    cr = np.stack([ids % target.cols, ids // target.cols], -1)
    out = []
    for M in ROTATIONS:
        c2 = cr @ M.T
        c2 = c2 - c2.min(0)
        if c2[:, 0].max() + 1 == target.cols and c2[:, 1].max() + 1 == target.rows:
            out.append(c2[:, 1] * target.cols + c2[:, 0])
    return out


def _relabel(det: Detection, perm: np.ndarray) -> Detection:
    new = perm[det.ids]
    order = np.argsort(new)
    d = det.subset(order)
    return Detection(d.points, new[order], d.image_size, quality=d.quality, ellipses=d.ellipses, info=dict(det.info),
                     edges=d.edges)


def _colrow(det: Detection, target: CircleGridTarget) -> np.ndarray:
    return np.stack([det.ids % target.cols, det.ids // target.cols], -1)


def detect_circle_grid_pair(left, right, target: CircleGridTarget, rig: StereoRig | None = None):
    """Detect the circle grid in both images of a stereo pair with labels that agree.

    Each image is detected with :func:`detect_circle_grid` (with ``rig.left`` / ``rig.right`` as
    cameras when a rig is given, so the centres are bias-corrected).  A symmetric grid can be
    labelled in two (square: four) ways; the left image's labelling is kept and the right image's is
    turned to match it:

    * with a rig: the board pose fitted in the left image is carried to the right camera and
      projected; the right labelling whose centres land nearest wins (it must be clearly nearest);
    * without a rig: the labelling whose row and column directions agree with the left image's
      (the two cameras of a rig are mounted with the same roll, to within 45 degrees).

    Returns
    -------
    (Detection or None, Detection or None)
        ``(left, right)``; the right detection is ``None`` when the two labellings cannot be
        matched with certainty (``left.info["pair"]`` says why).  ``info["pair"]`` records how the
        labels were matched.

    Raises
    ------
    InputError
        As :func:`detect_circle_grid`, and when ``rig`` is not a StereoRig.
    """
    if rig is not None and not isinstance(rig, StereoRig):
        raise InputError(f"rig must be a StereoRig or None, got {type(rig).__name__}")
    target = _check_target(target)
    dl = detect_circle_grid(left, target, rig.left if rig is not None else None)
    dr = detect_circle_grid(right, target, rig.right if rig is not None else None)
    return match_circle_labels(dl, dr, target, rig)


def match_circle_labels(dl: Detection | None, dr: Detection | None, target: CircleGridTarget,
                        rig: StereoRig | None = None) -> tuple[Detection | None, Detection | None]:
    """The right detection's labels turned to agree with the left's (:func:`detect_circle_grid_pair`'s
    rule, on detections already made); ``(left, None)`` when they cannot be matched with certainty."""
    if dl is None or dr is None:
        return dl, dr
    syms = grid_symmetries(target)
    choice, how = None, ""
    if rig is not None and "board_in_cam" in dl.info:
        R = np.asarray(dl.info["board_in_cam"]["R"])
        t = np.asarray(dl.info["board_in_cam"]["t"])
        pts = target.points() @ (rig.R @ R).T + (rig.R @ t + rig.t)
        pred = rig.right.project(pts, nan_ok=True)
        errs = []
        for perm in syms:
            e = np.linalg.norm(pred[perm[dr.ids]] - dr.points, axis=1)
            errs.append(np.nanmedian(e) if np.isfinite(e).any() else np.inf)
        errs = np.array(errs)
        order = np.argsort(errs)
        spacing = np.median(dr.ellipses[:, 2]) * target.pitch / target.radius
        if errs[order[0]] < 0.35 * spacing and (len(errs) == 1 or errs[order[1]] > 2.0 * errs[order[0]]):
            choice, how = int(order[0]), "rig"
    if choice is None:
        cl, rl = grid_direction(dl.points, _colrow(dl, target))
        scores = []
        for perm in syms:
            cr_r = np.stack([perm[dr.ids] % target.cols, perm[dr.ids] // target.cols], -1)
            cc, rr = grid_direction(dr.points, cr_r)
            scores.append(float(cl @ cc + rl @ rr))
        scores = np.array(scores)
        order = np.argsort(-scores)
        if scores[order[0]] > 1.0 and (len(scores) == 1 or scores[order[0]] - scores[order[1]] > 0.8):
            choice, how = int(order[0]), "directions"
    if choice is None:
        dl.info["pair"] = "the right image's labels could not be matched to the left's with certainty"
        return dl, None
    dr = _relabel(dr, syms[choice])
    dl.info["pair"] = dr.info["pair"] = {"matched_by": how, "right_turned": choice != 0}
    return dl, dr


def align_pair_labels(left: Detection, right: Detection, target: CheckerboardTarget) -> tuple[Detection, bool]:
    """Make a stereo pair's two detections label the board alike.

    For a board symmetric under a half turn the per-image rule (board +x to the right in the
    image) can choose different labellings in the two images when the board's rows are nearly
    vertical.  The cameras of a rig look roughly the same way, so the board's row direction
    (id 0 -> id cols-1) points roughly the same way in both images; where it points the opposite
    way the right detection is relabelled by the half turn.

    Returns
    -------
    (right_detection, flipped)

    Raises
    ------
    InputError
        If the detections have too few corners to tell the direction.
    """
    dl = _row_direction(left, target)
    dr = _row_direction(right, target)
    if dl is None or dr is None:
        raise InputError("align_pair_labels: a detection has no two corners on one board row")
    if float(dl @ dr) >= 0:
        return right, False
    r, c = np.divmod(right.ids, target.cols)
    new_ids = (target.rows - 1 - r) * target.cols + (target.cols - 1 - c)
    order = np.argsort(new_ids)
    info = dict(right.info)
    info["orientation"] = str(info.get("orientation", "")) + "+pair"
    flipped = Detection(right.points[order], new_ids[order], right.image_size,
                        quality=None if right.quality is None else right.quality[order], info=info)
    return flipped, True


def _row_direction(det: Detection, target: CheckerboardTarget) -> np.ndarray | None:
    r, c = np.divmod(det.ids, target.cols)
    vecs = []
    for row in np.unique(r):
        m = r == row
        if m.sum() >= 2:
            cs = c[m]
            p = det.points[m]
            i0, i1 = np.argmin(cs), np.argmax(cs)
            vecs.append((p[i1] - p[i0]) / (cs[i1] - cs[i0]))
    if not vecs:
        return None
    v = np.mean(vecs, 0)
    return v / max(np.linalg.norm(v), 1e-12)
