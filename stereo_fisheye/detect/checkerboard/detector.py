"""The checkerboard detector: OpenCV's lattice or our own saddle-point lattice, refined to sub-pixel
corners and labelled (see ``lattice`` for the method)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ...errors import InputError
from ...targets import CheckerboardTarget
from ..detection import Detection
from .label import _label
from .junctions import _board_junctions, _junction_lattice
from .lattice import (
    _board_edges,
    _corner_colours,
    _grow_lattice,
    _Lattice,
    _opencv_lattice,
    _percentiles_last_axis,
    _prepare,
    _ring_test,
    _saddle_candidates,
    _trim_to_target,
)
from .refine import _complete_lattice, _refine, _refine_corners


def detect_checkerboard(
    image: np.ndarray,
    target: CheckerboardTarget,
    camera=None,
    *,
    partial: bool = True,
    min_corners: int | None = None,
) -> Detection | None:
    """Find, label and refine the inner corners of a checkerboard in one (fisheye) image.

    Parameters
    ----------
    image : (H, W) or (H, W, 3|4) array
        Grey or BGR(A) image, 8 or 16 bit or float.
    target : CheckerboardTarget
        ``rows x cols`` inner corners; ids are ``row * cols + col`` (see the module docstring for
        the labelling rule, including the half-turn ambiguity of symmetric boards).
    camera : CameraModel, optional
        A (rough) model of the lens.  When given, every corner is refined on a locally undistorted
        patch about its ray, which removes the bias that curved edges cause under strong
        distortion.  Its ``image_size`` must match the image.
    partial : bool
        Also accept a board that is only partly seen (cut by the image border or the image circle,
        occluded) where its labels are unambiguous.
    min_corners : int, optional
        Fewest corners a partial detection may have (default: ``max(6, n_points // 3)``).

    Returns
    -------
    Detection or None
        ``points`` (N, 2) pixels, ``ids`` (N,), ``quality`` (N,) = saddle strength of the fit;
        ``info`` holds ``method`` (which detector found the lattice), ``refinement``,
        ``orientation`` (which rule fixed the labels), ``orientation_margin``, ``partial``,
        ``n_expected``.  None when no board can be labelled reliably; use
        :func:`detect_checkerboard_verbose` to learn why.

    Raises
    ------
    InputError
        For an image that is not an image array, a camera whose image size differs, or a target
        that is not a :class:`CheckerboardTarget`.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> from stereo_fisheye.synthetic import classic_camera, render_view
    >>> import numpy as np
    >>> cam = classic_camera("equidistant", 180, (320, 240))
    >>> board = sf.CheckerboardTarget(4, 5, 0.03)
    >>> img = render_view(cam, board, np.eye(3), np.array([-0.06, -0.045, 0.25]))
    >>> det = sf.detect_checkerboard(img, board)
    >>> len(det), det.ids[:3].tolist()
    (20, [0, 1, 2])
    """
    det, _ = detect_checkerboard_verbose(image, target, camera, partial=partial, min_corners=min_corners)
    return det


def detect_checkerboard_verbose(
    image: np.ndarray,
    target: CheckerboardTarget,
    camera=None,
    *,
    partial: bool = True,
    min_corners: int | None = None,
) -> tuple[Detection | None, dict[str, Any]]:
    """As :func:`detect_checkerboard`, plus a diagnostics dictionary (``reason`` when it fails)."""
    import cv2

    if not isinstance(target, CheckerboardTarget):
        raise InputError(f"detect_checkerboard needs a CheckerboardTarget, got {type(target).__name__}")
    grey, g8 = _prepare(image)
    h, w = grey.shape
    if camera is not None:
        from ...camera import CameraModel

        if not isinstance(camera, CameraModel):
            raise InputError(f"camera must be a CameraModel, got {type(camera).__name__}")
        if tuple(camera.image_size) != (w, h):
            raise InputError(f"camera image size {camera.image_size} differs from the image's ({w}, {h})")
    if min_corners is None:
        min_corners = max(6, target.n_points // 3)
    diag: dict[str, Any] = {"n_expected": target.n_points}
    if float(grey.max() - grey.min()) <= 0:
        diag["reason"] = "blank image"
        return None, diag
    smooth = cv2.GaussianBlur(grey, (0, 0), 1.0)
    found = _board_junctions(grey, target.n_points)
    lat = None if found is None else _junction_lattice(found, target)
    if lat is None:
        lat = _opencv_lattice(g8, target, slow=False, box=None if found is None else found.box())
    if lat is None:
        lat = _own_lattice(smooth, target, camera)
        if lat is None or len(lat.pts) < target.n_points:
            sb = _opencv_lattice(g8, target, slow=True)
            if sb is not None:
                lat = sb
    if lat is None:
        diag["reason"] = "no checkerboard lattice found"
        return None, diag
    diag["method"] = lat.method
    pts, ok, strength, how = _refine_corners(smooth, lat, camera)
    diag["refinement"] = how
    lat = _Lattice(lat.ij[ok], pts[ok], lat.method)
    strength = strength[ok]
    n_before = len(lat.pts)
    ext = lat.ij.max(0) - lat.ij.min(0) + 1
    full = n_before == target.n_points and sorted(ext) == sorted((target.rows, target.cols))
    if not full:
        lat = _complete_lattice(smooth, lat, max(target.rows, target.cols) + 1)
    if len(lat.pts) > n_before:
        # refine the recovered corners like the others (they have neighbours now)
        pts2, ok2, strength2, diag["refinement"] = _refine_corners(smooth, lat, camera)
        lat = _Lattice(lat.ij[ok2], pts2[ok2], lat.method)
        strength = strength2[ok2]
        diag["recovered_corners"] = int(len(lat.pts) - n_before)
    lat.edges = _board_edges(smooth, lat, _image_circle_mask(smooth, CIRCLE_MASK_STEP), mask_step=CIRCLE_MASK_STEP)
    diag["beyond_borders"] = dict(lat.edges)
    if len(lat.pts) < min_corners or len(lat.pts) < 4:
        diag["reason"] = f"only {len(lat.pts)} corners survived refinement (need {min_corners})"
        return None, diag
    colours = _corner_colours(smooth, lat)
    lab = _label(lat, target, colours)
    if lab.reason:
        diag["reason"] = lab.reason
        return None, diag
    if len(lab.ids) < target.n_points and not partial:
        diag["reason"] = f"partial board ({len(lab.ids)} of {target.n_points} corners) and partial=False"
        return None, diag
    diag.update(
        orientation=lab.rule, orientation_margin=round(float(lab.margin), 4),
        partial=bool(len(lab.ids) < target.n_points), colour_sign=lab.colour_sign,
    )
    order = np.argsort(lab.ids)
    det = Detection(lat.pts[order], lab.ids[order], (w, h), quality=strength[order], info=diag)
    return det, diag


def other_checkerboards(image: np.ndarray, detection: Detection, target: CheckerboardTarget) -> int:
    """How many more whole boards of ``target``'s size ``image`` shows beside ``detection``'s (0 or 1).

    A second board in view makes a pair ambiguous: each side may have picked a different one.  The
    board found is masked (the hull of its corners grown by one and a half of its largest corner
    spacing, which covers the outer squares).  Outside the mask, saddle points at least a quarter as
    strong as the board's own corners that show a clean X on a ring (the tests of our own lattice
    grower) are counted; fewer than half the target's corners (a board's outer corners, next to its
    margin, may fail the ring test) cannot be a second board.  Otherwise the mask is painted with
    the grey of the rest of the image and OpenCV's lattice search runs on what is left.  Only a
    second *whole* board is found (the search needs every inner corner).  Run where a pair is
    measured, not in every detection (~35 ms an 800 x 503 image).
    """
    import cv2
    from scipy.spatial import cKDTree

    if not isinstance(detection, Detection) or len(detection) < 2:
        return 0
    grey, g8 = _prepare(image)
    pts = np.asarray(detection.points, np.float64)
    tree = cKDTree(pts)
    gap = float(tree.query(pts, 2)[0][:, 1].max())
    hull = np.full(g8.shape, 255, np.uint8)
    cv2.fillConvexPoly(hull, np.round(cv2.convexHull(pts.astype(np.float32))).astype(np.int32), 0)
    mask = cv2.distanceTransform(hull, cv2.DIST_L2, 3) <= 1.5 * gap
    if mask.all():
        return 0
    smooth = cv2.GaussianBlur(grey, (0, 0), 1.0)
    cand, strength = _saddle_candidates(smooth, 1.2)
    if len(cand) < target.n_points:
        return 0
    on_board = tree.query(cand)[0] <= 2.5
    ref = float(np.median(strength[on_board])) if on_board.any() else float(strength.max())
    outside = ~mask[cand[:, 1].astype(int), cand[:, 0].astype(int)] & (strength >= 0.25 * ref)
    if outside.sum() < target.n_points:
        return 0
    x_ok, _, _ = _ring_test(smooth, cand[outside], 5.0)
    if x_ok.sum() < target.n_points // 2:  # a board's outer corners may fail the ring test
        return 0
    rest = g8.copy()
    rest[mask] = np.uint8(np.median(g8[~mask]))
    return int(_opencv_lattice(rest, target, slow=False) is not None)


def _own_lattice(smooth: np.ndarray, target: CheckerboardTarget, camera=None) -> _Lattice | None:
    """Our lattice grower: saddle candidates at three scales, the X test, growth from seeds."""
    from scipy.spatial import cKDTree

    found = []
    for sigma in (1.2, 2.0, 3.0):
        cand, _ = _saddle_candidates(smooth, sigma, max_n=1500)
        if len(cand) == 0:
            continue
        r = max(2, int(round(1.5 * sigma)))
        cand, okr, _ = _refine(smooth, cand, np.full(len(cand), 12.0), iters=8, radius=np.full(len(cand), r))
        found.append(cand[okr])
    if not found:
        return None
    cand = np.concatenate(found)
    if len(cand) < 4:
        return None
    # de-duplicate candidates that converged to the same saddle
    keep = np.ones(len(cand), bool)
    for i, j in sorted(cKDTree(cand).query_pairs(1.5)):
        if keep[i] and keep[j]:
            keep[j] = False
    cand = cand[keep]
    good = np.zeros(len(cand), bool)
    edges = np.full((len(cand), 4), np.nan)
    contrast = np.zeros(len(cand))
    for R in (8.0, 5.0, 3.0):  # the largest ring that shows a clean X wins
        sel = np.nonzero(~good)[0]
        if sel.size == 0:
            break
        okk, con, ee = _ring_test(smooth, cand[sel], R)
        good[sel[okk]] = True
        edges[sel[okk]] = ee[okk]
        contrast[sel[okk]] = con[okk]
    if good.sum() < 4:
        return None
    c2, e2, con2 = cand[good], _line_directions(edges[good]), contrast[good]
    lat = _grow_lattice(c2, e2, con2, max_points=target.n_points * 4)
    return None if lat is None else _trim_to_target(lat, target)


CIRCLE_MASK_STEP = 4  # the image circle is found on the image subsampled this much


def _image_circle_mask(smooth: np.ndarray, step: int = CIRCLE_MASK_STEP) -> np.ndarray:
    """Pixels that are not the dark surround of a fisheye image circle (nor a dark border), on the
    image subsampled by ``step`` (pixel ``(u, v)`` of the image is ``[v // step, u // step]``)."""
    import cv2

    sub = smooth[::step, ::step]
    (p99,) = _percentiles_last_axis(smooth[::4, ::4].ravel(), (99,))
    dark = sub < 0.08 * float(p99)
    # keep only large dark regions touching the border (the area outside the image circle)
    n, lab = cv2.connectedComponents(dark.view(np.uint8), connectivity=4)
    h, w = sub.shape
    touches = np.zeros(n, bool)
    touches[np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]])] = True
    outside = touches & (np.bincount(lab.ravel(), minlength=n) > 0.002 * h * w)
    outside[0] = False  # label 0: everything that is not dark
    return ~outside[lab]


def _line_directions(edges: np.ndarray) -> np.ndarray:
    """From the four transition angles of a corner's ring, the two line angles (rad) in columns
    0 and 1 (the mean of the two roughly opposite transitions of each line)."""
    out = np.full_like(edges, np.nan)
    for k, e in enumerate(edges):
        e = np.sort(e)
        # transitions 0 and 2 belong to one line, 1 and 3 to the other
        a = _mean_angle(e[0], e[2] - np.pi)
        b = _mean_angle(e[1], e[3] - np.pi)
        out[k, :2] = [a, b]
        out[k, 2:] = [a + np.pi, b + np.pi]
    return out


def _mean_angle(a: float, b: float) -> float:
    return float(np.arctan2(np.sin(a) + np.sin(b), np.cos(a) + np.cos(b)))
