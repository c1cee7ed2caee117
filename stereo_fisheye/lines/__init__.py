"""Target-free correction from straight lines (Yang, Chen and Yin 2012).

Owns: the correction model (``model``: ``LineCorrection``, the even polynomial of the paper's eq 3,
a division model and the fisheye family), line extraction (``extraction``: the paper's grey minima,
sub-pixel ridges and edges), the estimators (``estimators``: the paper's slope method of §3.2 and
the gradient baseline; ``algebraic``: the algebraic baseline; ``refine``: the default, straightness
in image pixels with the model chosen by held-out lines) and the metrics of §4 (``metrics``: EA, EM).

May import: errors, imaging, io, models, camera.
"""

from .estimators import estimate_line_correction
from .extraction import extract_lines
from .metrics import LineMetrics, LineTruth, line_correction_metrics
from .model import METHODS, LineCorrection

__all__ = ["LineCorrection", "LineMetrics", "LineTruth", "estimate_line_correction", "extract_lines",
           "line_correction_metrics", "METHODS"]
