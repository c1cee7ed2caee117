"""Detection: find and label every feature of a planar target in an image.

Owns: :class:`~.detection.Detection` (the one detection type), the circle-grid detector
(``circles/``: blobs, lattice, perspective-bias correction, the detector), the checkerboard detector
(``checkerboard/``: lattice, corner refinement, labelling, the detector), the one grid / pair label
matcher (``labels``: target symmetries, relabelling, left/right label alignment) and the drawing of
a detection (``draw``).

May import: errors, geometry, imaging, io, models, camera, rig, targets.
"""

from __future__ import annotations

from ..errors import InputError
from .detection import Detection


def detect(image, target, camera=None) -> "Detection | None":
    """Detect any supported target in an image: dispatches on the target's kind.

    ``CircleGridTarget`` -> :func:`stereo_fisheye.detect_circle_grid`,
    ``CheckerboardTarget`` -> :func:`stereo_fisheye.detect_checkerboard`.  Returns a
    :class:`Detection` or ``None`` when no target can be labelled reliably.
    """
    from ..targets import CheckerboardTarget, CircleGridTarget

    if isinstance(target, CircleGridTarget):
        from .circles.detector import detect_circle_grid

        return detect_circle_grid(image, target, camera=camera)
    if isinstance(target, CheckerboardTarget):
        from .checkerboard.detector import detect_checkerboard

        return detect_checkerboard(image, target, camera=camera)
    raise InputError(f"no detector for target {target!r}")


def detect_verbose(image, target, camera=None) -> "tuple[Detection | None, dict]":
    """As :func:`detect`, plus the detector's diagnostics (``reason`` when nothing was found)."""
    from ..targets import CheckerboardTarget, CircleGridTarget

    if isinstance(target, CircleGridTarget):
        from .circles.detector import detect_circle_grid_explain

        info: dict = {}
        det = detect_circle_grid_explain(image, target, camera, info)
        return det, info
    if isinstance(target, CheckerboardTarget):
        from .checkerboard.detector import detect_checkerboard_verbose

        return detect_checkerboard_verbose(image, target, camera=camera)
    raise InputError(f"no detector for target {target!r}")


from .checkerboard.detector import detect_checkerboard, detect_checkerboard_verbose  # noqa: E402
from .circles.detector import detect_circle_grid, detect_circle_grid_explain  # noqa: E402
from .draw import draw_detection  # noqa: E402
from .labels import align_pair_labels, detect_circle_grid_pair, grid_symmetries  # noqa: E402

__all__ = ["Detection", "detect", "detect_verbose", "detect_circle_grid", "detect_circle_grid_explain", "detect_circle_grid_pair",
           "grid_symmetries", "draw_detection", "detect_checkerboard", "detect_checkerboard_verbose",
           "align_pair_labels"]
