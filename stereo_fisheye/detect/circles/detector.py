"""Circle-grid detection on fisheye images: found, labelled, sub-pixel, bias-corrected centres.

Pipeline (Zhao 2019 §4.1, with no operator):

1. **Candidates** (:mod:`stereo_fisheye.detect_blobs`).  The image is turned grey and its robust
   dark/bright levels found; dark blobs below a local mean are kept if they fill their moment
   ellipse and do not touch the image border (cut circles are never used).  A second pass with a
   small window runs when the first does not label every circle (it separates tiny, strongly
   foreshortened circles).
2. **Labels** (:mod:`stereo_fisheye.detect_grid`).  Each blob's ellipse gives the local
   foreshortening of the board, so in the frame where a blob is a unit circle its grid neighbours
   lie at ``pitch / radius`` in four directions at right angles.  Labels grow from a seed one step
   at a time, so rows may curve as strongly as a fisheye bends them; any conflict removes the
   blobs involved; every labelled circle must belong to a closed 2 x 2 cell.  The lattice is then
   mapped onto the target's rows and columns, with the board's visible edge as evidence for
   partial boards (see :func:`detect_circle_grid` for the rules, and when it returns ``None``).
3. **Sub-pixel centres.**  Edge points where the grey profile on 64 rays across each circle's
   rim crosses the mid level between the circle's dark and the board's bright level (bicubic
   samples), each then placed where a sharp step would leave the same dark area across the
   blurred edge (+- 1 px: it averages the pixel noise), fitted by a conic, outlier rays dropped;
   circles whose edges do not fit an ellipse (partly hidden) are dropped.
4. **Bias correction** (with ``camera=``): the circle of the target's radius in the board plane
   that best explains the edge rays (``camera.unproject``) is found in space and its centre
   projected with ``camera.project`` -- the image of the circle's true centre
   (:mod:`stereo_fisheye.detect_bias`).

Stereo pairs: :func:`detect_circle_grid_pair` labels both images so that one id is one physical
circle.  Overlays for checking by eye: :func:`draw_detection`.
"""

from __future__ import annotations

import time

import numpy as np

from ...camera import CameraModel
from ...errors import DetectionError, InputError
from ...targets import CircleGridTarget
from ..detection import Detection
from .bias import board_pose, edge_rays, fit_circles_in_space
from .blobs import (
    UnitImage,
    _median_rows,
    ellipse_params,
    find_blobs,
    merge_blobs,
    refine_ellipses,
    sqrtm_2x2,
    unit_image,
)
from .grid import ROTATIONS, cell_support, check_smoothness, grid_direction, label_lattice

METHOD = "stereo_fisheye.detect/1"


MIN_POINTS = 6  # fewer labelled circles are not worth returning


MAX_EDGE_RMS = 0.15  # pixels: edge points farther from their ellipse mean a partly hidden circle


def _check_target(target) -> CircleGridTarget:
    if not isinstance(target, CircleGridTarget):
        raise InputError(f"detect_circle_grid needs a CircleGridTarget, got {type(target).__name__}")
    return target


def _check_camera(camera, shape: tuple[int, int], what: str = "camera") -> CameraModel | None:
    if camera is None:
        return None
    if not isinstance(camera, CameraModel):
        raise InputError(f"{what} must be a CameraModel or None, got {type(camera).__name__}")
    h, w = shape
    if tuple(camera.image_size) != (w, h):
        raise InputError(f"{what} is for {camera.image_size[0]} x {camera.image_size[1]} images, "
                         f"the image is {w} x {h}")
    return camera


def _min_pitch_px(target: CircleGridTarget) -> float:
    """Smallest image pitch (pixels) at which circles are still big enough to be found."""
    from .blobs import MIN_AREA

    diameter = 2.0 * np.sqrt(MIN_AREA / np.pi)  # the smallest blob that is kept
    return diameter * target.pitch / (2.0 * target.radius)


def _check_fits(target: CircleGridTarget, w: int, h: int) -> None:
    p = _min_pitch_px(target)
    big, small = max(target.rows, target.cols), min(target.rows, target.cols)
    if (big - 1) * p > max(w, h) or (small - 1) * p > min(w, h):
        raise DetectionError(
            f"a {target.rows} x {target.cols} circle grid cannot fit a {w} x {h} image with circles large "
            f"enough to measure (needs at least {p:.1f} pixels per pitch); use a smaller target or a larger image"
        )


def _side_closed(g, centres, levels, cr, axis: int, sign: int, r_over_p: float) -> bool:
    """Whether the board visibly ends beyond the outermost line of the lattice on one side.

    Looks outwards from every circle of the outermost line (along ``axis``, on side ``sign``) that
    has an inner neighbour, along the grid step, in units of the local pitch ``s`` (0 = the
    circle, 1 = where the next circle would be).  The board ends there when, for every such
    circle: the gap just beyond it (s = 0.45 .. 0.55) is board-bright; the profile then either
    stays board-bright up to s = 2.2 (a wide margin, no circle) or drops to a level that stays
    below board-bright for longer than a circle is wide (the board's edge, not a circle); and the
    edge lies at the same s for all (a straight edge, not the round rim of an occluder).  Rays that
    leave the picture or meet the picture's black level (outside the image circle) give no
    evidence.  At least three circles must give evidence.
    """
    h, w = g.shape
    key = {tuple(x): i for i, x in enumerate(cr.tolist())}
    ext = cr[:, axis].max() if sign > 0 else cr[:, axis].min()
    step = np.zeros(2, int)
    step[axis] = sign
    rows, steps = [], []
    for i in np.flatnonzero(cr[:, axis] == ext):
        j = key.get(tuple(cr[i] - step))
        if j is None:
            continue
        v = centres[i] - centres[j]
        j2 = key.get(tuple(cr[i] - 2 * step))
        if j2 is not None:  # the next step grows or shrinks as the last two did (follows the lens)
            v = v + (v - (centres[j] - centres[j2]))
        rows.append(i)
        steps.append(v)
    if len(rows) < 3:
        return False
    ii = np.array(rows)
    v = np.array(steps)  # one pitch outwards (pixels)
    perp = np.stack([-v[:, 1], v[:, 0]], -1) * (0.3 * r_over_p)
    s = np.arange(0.45, 2.2 + 1e-9, 0.05)
    base = centres[ii][:, None, :] + s[None, :, None] * v[:, None, :]  # (m, S, 2)
    pts = np.stack([base - perp[:, None, :], base, base + perp[:, None, :]], 0)
    inside = np.all((pts[..., 0] >= 2) & (pts[..., 0] <= w - 3) & (pts[..., 1] >= 2) & (pts[..., 1] <= h - 3), axis=(0, 2))
    raw = g.sample(pts).mean(0)  # (m, S), the mean of three parallel rays
    dark, bright = levels[ii, 0], levels[ii, 1]
    val = (raw - dark[:, None]) / np.maximum(bright - dark, 1e-6)[:, None]
    gap = (s >= 0.449) & (s <= 0.551)
    width = 2 * r_over_p + 0.15  # longer than a circle is wide, in pitch units
    edges = []
    for k in range(len(ii)):
        if not inside[k]:
            continue
        if np.any(val[k, gap] < 0.75):
            return False  # not board-bright next to the outermost circle: occluded or odd
        low = np.flatnonzero(val[k] < 0.6)
        if low.size == 0:
            edges.append(np.inf)  # bright all the way: a wide margin and no circle
            continue
        k0 = low[0]
        after = (s >= s[k0]) & (s <= s[k0] + width)
        if s[k0] + width > s[-1] + 1e-9 or np.any(val[k, after] >= 0.6):
            return False  # a dip that ends again: a circle (or something small) is there
        if np.any(raw[k, after] < 0.03):
            continue  # the picture's black level: the rim of the image circle, no evidence
        edges.append(float(s[k0]))
    if len(edges) < 3:
        return False
    e = np.array(edges)
    if np.isinf(e).any():
        return bool(np.isinf(e).all())
    return bool(e.max() - e.min() <= 0.25)


def _assign_ids(g, ab, centres, A, levels, target: CircleGridTarget):
    """(col, row) of every lattice point, or None when the labelling is ambiguous.

    Returns ``(colrow (m, 2), rule)``.
    """
    dims = (target.cols, target.rows)
    feasible = []
    for k, M in enumerate(ROTATIONS):
        cr = ab @ M.T
        lo, hi = cr.min(0), cr.max(0)
        ext = hi - lo + 1
        if ext[0] > dims[0] or ext[1] > dims[1]:
            continue
        off = np.zeros(2, int)
        fail = False
        for axis in (0, 1):
            if ext[axis] == dims[axis]:
                off[axis] = -lo[axis]
                continue
            low = _side_closed(g, centres, levels, cr, axis, -1, target.radius / target.pitch)
            high = _side_closed(g, centres, levels, cr, axis, +1, target.radius / target.pitch)
            if low and not high:
                off[axis] = -lo[axis]
            elif high and not low:
                off[axis] = dims[axis] - 1 - hi[axis]
            else:
                fail = True
                break
        if not fail:
            feasible.append((k, cr + off))
    if not feasible:
        return None
    ks = {k for k, _ in feasible}
    if target.rows != target.cols and not (ks <= {0, 2} or ks <= {1, 3}):
        return None  # rows and columns cannot be told apart
    # the stated rule: of the labellings the target's symmetry allows, take the one whose columns
    # run most nearly to the right (+u) in the image
    best = max(feasible, key=lambda kc: grid_direction(centres, kc[1])[0][0])
    return best[1], len(feasible)


def _other_boards(blobs, used: np.ndarray, ratio: float, target: CircleGridTarget) -> int:
    """How many more grids of at least half the target's circles the blobs outside the labelled
    lattice hold (0 or 1 is what is looked for: a second board in view makes pairing ambiguous)."""
    rest = np.ones(len(blobs), bool)
    rest[used] = False
    if rest.sum() < max(MIN_POINTS, target.n_points // 2):
        return 0
    other = label_lattice(blobs.subset(np.flatnonzero(rest)), ratio, target.n_points, min_points=MIN_POINTS)
    return int(other is not None and other.index.size >= target.n_points // 2)


def _detect(grey: np.ndarray, g: UnitImage, target: CircleGridTarget, camera: CameraModel | None,
            info: dict) -> Detection | None:
    h, w = g.shape
    ratio = target.pitch / target.radius
    # local-mean window larger than the largest circles (solid blobs); if that does not label every
    # circle, a second pass with a small window is added (it separates tiny, foreshortened circles
    # that the large window merges), duplicates dropped
    windows = (int(np.clip(min(w, h) / min(target.rows, target.cols), 15, min(w, h) // 2)),
               int(np.clip(min(w, h) / 40, 11, 41)))
    max_area = 3.0 * w * h / target.n_points
    lo, hi = info["level_low"], info["level_high"]
    blobs = find_blobs(grey, lo, hi, windows[0], max_area)
    lat = label_lattice(blobs, ratio, target.n_points, min_points=MIN_POINTS) if len(blobs) >= MIN_POINTS else None
    if lat is None or lat.index.size < target.n_points:
        more = merge_blobs([blobs, find_blobs(grey, lo, hi, windows[1], max_area)])
        if len(more) > len(blobs):
            lat2 = label_lattice(more, ratio, target.n_points, min_points=MIN_POINTS)
            if lat2 is not None and (lat is None or lat2.index.size > lat.index.size):
                blobs, lat = more, lat2
    info["n_candidates"] = len(blobs)
    if len(blobs) < MIN_POINTS:
        info["reason"] = "too few circle-like blobs"
        return None
    if lat is None:
        info["reason"] = "no consistent grid among the blobs"
        return None
    info["other_boards"] = _other_boards(blobs, lat.index, ratio, target)
    cen0 = blobs.centres[lat.index]
    good = check_smoothness(cen0, lat.ab)
    good &= cell_support(cen0, lat.ab)
    idx, ab = lat.index[good], lat.ab[good]
    if idx.size < MIN_POINTS:
        info["reason"] = "no consistent grid among the blobs"
        return None
    A0 = 2.0 * sqrtm_2x2(blobs.cov[idx])
    c, A, edges, wts, rms, levels, ok = refine_ellipses(g, blobs.centres[idx], A0)
    # the sub-pixel centre must stay close to the blob's: otherwise the edges were not this circle's
    ellipses = ellipse_params(c, A)  # row by row: those of the circles kept are these rows
    ok &= np.linalg.norm(c - blobs.centres[idx], axis=1) < 0.25 * ellipses[:, 3] + 0.5
    # edges that do not fit an ellipse: a circle partly hidden (occluder, glare) -- its centre is off
    ok &= rms < max(MAX_EDGE_RMS, 4.0 * float(_median_rows(rms[ok])) if ok.any() else MAX_EDGE_RMS)
    c, A, edges, wts, rms, levels, ab, ellipses = (x[ok] for x in (c, A, edges, wts, rms, levels, ab, ellipses))
    if len(c) < MIN_POINTS:
        info["reason"] = "too few circles with clean edges"
        return None
    got = _assign_ids(g, ab, c, A, levels, target)
    if got is None:
        info["reason"] = "the visible part of the grid does not fix the labels (partial board)"
        return None
    cr, n_options = got
    ids = cr[:, 1] * target.cols + cr[:, 0]
    info["label_options"] = int(n_options)
    order = np.argsort(ids)
    ids, c, edges, wts, rms, ellipses = (x[order] for x in (ids, c, edges, wts, rms, ellipses))
    quality = 1.0 / (1.0 + rms / 0.05)
    info["edge_rms_px_median"] = float(_median_rows(rms))
    info["bias_corrected"] = False
    raw = Detection(c, ids, (w, h), quality=quality, ellipses=ellipses, info=info, edges=(edges, wts))
    if camera is None:
        return raw
    return _corrected(raw, target, camera, info)


def _corrected(raw: Detection, target: CircleGridTarget, camera: CameraModel, info: dict) -> Detection | None:
    """The bias-corrected detection of ``raw`` (ellipse centres with their edges) through ``camera``
    (module docstring); None, with ``info["reason"]``, when too few circles survive."""
    c, ids, ellipses = raw.points, raw.ids, raw.ellipses
    edges, wts = raw.edges
    points = c.copy()
    keep = np.ones(len(ids), bool)
    info["bias_corrected"] = False
    info.pop("bias_note", None)
    bp = target.points()[ids]
    rays = edge_rays(camera, edges)
    pose = board_pose(camera, bp, c, rays, wts, target.radius)
    if pose is None:
        info["bias_note"] = "board pose fit failed; centres are ellipse centres"
    else:
        R, t, prms = pose
        C, okc = fit_circles_in_space(rays, wts, bp @ R.T + t, R[:, 2], target.radius)
        q = camera.project(np.where(okc[:, None], C, 1.0), nan_ok=True)
        okc &= np.all(np.isfinite(q), axis=1)
        okc &= np.linalg.norm(np.nan_to_num(q, nan=1e9) - c, axis=1) < 0.2 * ellipses[:, 3] + 0.5
        points = np.where(okc[:, None], q, c)
        keep = okc
        info["bias_corrected"] = True
        info["board_in_cam"] = {"R": R.tolist(), "t": t.tolist()}
        info["pose_rms_px"] = prms
    if keep.any():
        info["edge_rms_px_median"] = float(np.median(0.05 * (1.0 / raw.quality[keep] - 1.0)))
    det = Detection(points[keep], ids[keep], raw.image_size, quality=raw.quality[keep], ellipses=ellipses[keep],
                    info=info, edges=(edges[keep], wts[keep]))
    if len(det) < MIN_POINTS:
        info["reason"] = "too few circles after bias correction"
        return None
    return det


def bias_correct(raw: Detection, target: CircleGridTarget, camera: CameraModel) -> Detection | None:
    """Redo the bias correction of a circle-grid detection with another camera, without the image.

    ``raw``: a detection made without a camera (its centres are the ellipse centres and it carries
    the circles' edges, :attr:`Detection.edges`) -- e.g. the first detection of a calibration,
    corrected again with each refined camera.  Same result as detecting the image again with
    ``camera``, at a fraction of the cost (no image processing).  None when too few circles survive.

    Raises
    ------
    InputError
        ``raw`` carries no edges or was already bias-corrected.
    """
    if raw.edges is None or raw.info.get("bias_corrected") or raw.ellipses is None or raw.quality is None:
        raise InputError("bias_correct needs a circle-grid detection made without a camera (with its edges)")
    return _corrected(raw, target, camera, dict(raw.info))


def detect_circle_grid(image, target: CircleGridTarget, camera: CameraModel | None = None) -> Detection | None:
    """Find and label the circles of a circle-grid target in one (fisheye) image.

    Parameters
    ----------
    image : (H, W) or (H, W, 1|3|4) array, uint8, uint16, float32 or float64
        Grey, BGR or BGRA; dark circles on a bright board.  Levels are taken from the image's own
        robust dark and bright levels, so 12-bit data in a 16-bit array or floats in any range work.
    target : CircleGridTarget
        Rows, columns, pitch and radius (metres) of the grid.
    camera : CameraModel, optional
        The camera that took the image (its ``image_size`` must match).  With it every centre is
        **bias-corrected**: the image of the circle's true centre, from a fit of the circle in
        space through ``camera.unproject`` / ``camera.project`` (:mod:`stereo_fisheye.detect_bias`).
        Without it the centres are the centres of the fitted ellipses, which are *not* the images
        of the circle centres.  How large that bias is, measured on the project's renderer (9 x 7
        grid of 12 mm circles, 40 mm pitch, 160-200 degree lenses, 1280 x 960, boards at
        0.3-0.8 m tilted up to 60 degrees; ``benchmarks/bench_detect.py``): RMS 0.11 px, up to
        0.53 px; it grows with the size of the imaged circle -- a board at 0.15-0.2 m near the rim
        of a 200-degree lens at 640 x 480 shows 0.36 px RMS and 0.6 px max (about twice that at
        1280 x 960).  With the true camera the error is 0.021 px RMS, 0.07 px max on the same
        images.  A roughly right camera (a first calibration) removes most of the bias; iterate
        detection and calibration.

    Returns
    -------
    Detection or None
        ``points`` (N, 2) pixel centres (the centre of the top-left pixel is (0, 0)); ``ids``
        (N,) ``row * cols + col``, sorted; ``ellipses`` (N, 5) the fitted ellipses (cx, cy, a, b,
        angle_deg) -- their centres are the uncorrected centres; ``quality`` (N,) in (0, 1],
        ``1 / (1 + edge_rms / 0.05 px)``; ``info``: ``bias_corrected``, ``n_candidates``,
        ``label_options`` (labellings the symmetry allowed), ``board_in_cam`` (R, t of the board,
        with a camera), ``edge_rms_px_median``, ``time_s``.  ``None`` when no grid can be labelled
        with certainty; :func:`detect_circle_grid_explain` also says why.

    Labelling rules
    ---------------
    * Only whole circles are used: blobs touching the image border or merged with the dark
      outside of the image circle are never labelled, nor are circles whose edge points do not fit
      an ellipse (partly hidden by an occluder).  Circles must be at least ~3 px across their
      shortest axis and ~2 px apart to be found.  At most 4000 blobs are examined per image, and
      the work per image is bounded by the pixel count (noise and clutter give ``None``).
    * Every labelled circle belongs to a 2 x 2 cell of neighbours that closes (a parallelogram to
      within 30 % of its side): chance alignments of blobs are not a grid.
    * The board must be seen from its printed side (the normal case), which fixes the
      handedness: columns run along board x, rows along board y.
    * The offsets of the labels need the grid's extent.  If every row and every column of the
      target has a detected circle, they follow.  If some rows or columns are missing (cut by the
      image border or by the image circle, or hidden), the detector looks outwards beyond the
      outermost detected line on both sides: the board ends on a side when next to every outermost
      circle the board is bright and then stops at a straight edge (the same distance for all, at
      least three of them) or stays plain bright, with no circle where the next would be.  The
      labels are accepted only if exactly one side of each short direction ends that way and the
      rows cannot be mistaken for columns.  Otherwise ``None`` -- a wrong label is far worse than a
      missing one.  (What could still fool it: an occluder with a straight edge parallel to the
      outermost line that hides whole rows, or one as plain and bright as the board.)
    * **Symmetry rule**: a symmetric grid looks the same turned by 180 degrees (and by 90 degrees
      when rows == cols).  Of the labellings the symmetry allows, the detector takes the one whose
      columns run most nearly towards +u (rightwards in the image): id 0 is at the left end of a
      row.  For a board whose rows are near vertical the choice can differ between two images;
      :func:`detect_circle_grid_pair` makes the two images of a stereo pair agree.

    Raises
    ------
    InputError
        Image not a 2-D grey or 3-D colour array, empty, unsupported dtype, non-finite values,
        smaller than 16 x 16; target not a CircleGridTarget; camera not a CameraModel or of
        another image size.
    DetectionError
        The target cannot fit the image with circles large enough to measure.

    Examples
    --------
    >>> import stereo_fisheye as sf
    >>> from stereo_fisheye import synthetic as S
    >>> target = sf.CircleGridTarget(7, 9, 0.04, 0.012)
    >>> cam = S.classic_camera("equisolid", 185, (640, 480))
    >>> R, t = S.random_board_poses(target, 1, cam, distance=(0.25, 0.4), seed=1)[0]
    >>> det = sf.detect_circle_grid(S.render_view(cam, target, R, t), target, camera=cam)
    >>> len(det), det.info["bias_corrected"]
    (63, True)
    """
    t0 = time.perf_counter()
    info: dict = {"method": METHOD}
    det = detect_circle_grid_explain(image, target, camera, info)
    if det is not None:
        det.info["time_s"] = time.perf_counter() - t0
    return det


def detect_circle_grid_explain(image, target: CircleGridTarget, camera: CameraModel | None = None,
                               info: dict | None = None) -> Detection | None:
    """As :func:`detect_circle_grid`; ``info`` (a dict you pass) receives the reason for ``None``."""
    info = {} if info is None else info
    info.setdefault("method", METHOD)
    target = _check_target(target)
    grey, g, ninfo = unit_image(image)
    info.update(ninfo)
    h, w = np.asarray(image).shape[:2]
    camera = _check_camera(camera, (h, w))
    _check_fits(target, w, h)
    if g is None:
        info["reason"] = "the image has no contrast (blank, all black or all white)"
        return None
    return _detect(grey, g, target, camera, info)
