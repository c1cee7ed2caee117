"""The accuracy figures of Yang, Chen and Yin (2012), §4: EA and EM, the mean and maximum relative
error of the corrected radius after the best scale, against a known distortion."""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

from ..errors import InputError
from .estimators import _tls_residuals
from .model import LineCorrection


class LineTruth(Protocol):
    """What :func:`line_correction_metrics` needs to know about the true undistortion."""

    center: np.ndarray
    image_size: tuple[int, int]
    lines: list

    def correction_factor(self, r_d) -> np.ndarray: ...  # pragma: no cover - protocol


class LineMetrics(NamedTuple):
    """Accuracy of a line correction against the truth (see :func:`line_correction_metrics`)."""

    D: float
    EA: float
    EM: float


def line_correction_metrics(
    correction: LineCorrection, truth: LineTruth, *, stride: int = 1, scale: str = "center"
) -> LineMetrics:
    """Straightness ``D`` and correction errors ``EA``, ``EM`` of a line correction.

    Definitions (ours; the paper names the metrics without formulas):

    ``D`` (pixels of the corrected image)
        Each true distorted line of ``truth.lines`` (dense points) is corrected with
        ``correction.undistort_points`` (zoom included) and fitted with a total-least-squares
        straight line; ``D`` is the mean over lines of the RMS perpendicular distance of the
        corrected points to their line.  0 for a perfect correction.
    ``EA``, ``EM`` (dimensionless)
        The relative correction error of every pixel ``p`` of the distorted image (pixel
        centres, every ``stride``-th row and column, pixels within 1 px of the centre excluded),
        ``e(p) = |s tC(r) - C_true(r)| / C_true(r)``, where ``tC = C / k0`` is the estimated
        correction with the zoom removed and ``C_true = r_u / r_d`` the true one: the relative
        error of the corrected radius ``r_u``.  ``EA`` is the mean and ``EM`` the maximum of ``e``
        over the pixels where the truth is defined.  With ``scale="center"`` (default) ``s = 1``:
        both models are normalised to 1 at the centre (``tC(0) = C_true(0) = 1``), the gauge every
        estimator here fixes (``k0 = 1``); this reproduces the ratio EM / EA of the paper's
        2nd-order rows.  With ``scale="best"``, ``s`` minimises the mean error (a line-based
        estimate is only defined up to scale), so the numbers measure the shape of the correction
        alone.  When the correction's centre differs from the truth's, ``e`` is the distance
        between the two corrected positions over the true corrected radius.

    Parameters
    ----------
    correction : LineCorrection
    truth : object with ``center``, ``image_size``, ``lines`` and ``correction_factor(r_d)``
        For example :class:`stereo_fisheye.synthetic.lines.LineGridTruth`.
    stride : int
        Pixel subsampling for EA/EM (1 = every pixel).
    scale : {"center", "best"}
        The scale gauge of EA/EM (above).

    Returns
    -------
    LineMetrics
        ``(D, EA, EM)``.

    Raises
    ------
    InputError
        If the truth has no lines, no valid pixel, another image size, or the arguments are bad.
    """
    if not isinstance(correction, LineCorrection):
        raise InputError(f"correction must be a LineCorrection, got {type(correction).__name__}")
    size = tuple(int(x) for x in truth.image_size)
    if size != correction.image_size:
        raise InputError(f"truth is for a {size} image, the correction for {correction.image_size}")
    if int(stride) != stride or stride < 1:
        raise InputError(f"stride must be a positive integer, got {stride!r}")
    if scale not in ("best", "center"):
        raise InputError(f"scale must be 'best' or 'center', got {scale!r}")
    lines = list(truth.lines)
    if not lines:
        raise InputError("truth has no lines to measure straightness on")
    rms = []
    for p in lines:
        u = correction.undistort_points(np.asarray(p, dtype=np.float64))
        u = u[np.all(np.isfinite(u), axis=1)]
        if len(u) < 3:
            continue
        rms.append(float(np.sqrt(np.mean(_tls_residuals(u) ** 2))))
    if not rms:
        raise InputError("no truth line survives the correction (all points beyond its valid radius)")
    w, h = size
    uu, vv = np.meshgrid(np.arange(0, w, stride, dtype=np.float64), np.arange(0, h, stride, dtype=np.float64))
    pix = np.stack([uu.ravel(), vv.ravel()], -1)
    ct = np.asarray(truth.center, dtype=np.float64)
    xt = pix - ct
    rt = np.hypot(xt[:, 0], xt[:, 1])
    keep = rt >= 1.0
    pix, xt, rt = pix[keep], xt[keep], rt[keep]
    c_true = np.asarray(truth.correction_factor(rt), dtype=np.float64)
    xe = pix - correction.center
    re = np.hypot(xe[:, 0], xe[:, 1])
    c_est = correction.factor(re) / correction.k[0]
    ok = np.isfinite(c_true) & (c_true > 0) & np.isfinite(c_est)
    if not ok.any():
        raise InputError("the truth is defined at no pixel of the image")
    ue = correction.center + c_est[ok, None] * xe[ok]
    ut = c_true[ok, None] * xt[ok]  # true corrected position relative to the true centre
    if scale == "best":
        # the scale s minimising sum |s ue' - ut| / |ut| is a weighted median (for a common centre)
        q = np.hypot(*(ue - ct).T) / np.hypot(*ut.T)
        o = np.argsort(1.0 / q, kind="stable")
        cw = np.cumsum(q[o])
        s_best = float((1.0 / q)[o][min(int(np.searchsorted(cw, 0.5 * cw[-1])), len(o) - 1)])
    else:
        s_best = 1.0
    e = np.hypot(*(s_best * (ue - ct) - ut).T) / np.hypot(*ut.T)
    return LineMetrics(float(np.mean(rms)), float(np.mean(e)), float(np.max(e)))
