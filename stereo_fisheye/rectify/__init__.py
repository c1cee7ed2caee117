"""Rectification and image correction (Zhao 2019 §4.5).

Owns: remapping maps built from the lens models with a bounded error (``maps``), the output
cameras of perspective and lat-lon views (``cameras``), direct and indirect correction of one image
(``correct``), stereo rectification (``rig``: ``rectify_rig`` / ``RectifiedRig``), the batched
torch/kornia backend (``torch_backend``) and the collinearity check of a corrected grid
(``collinearity``, Zhao §4.6).

May import: errors, geometry, imaging, io, models, camera, rig, targets, detect.
"""

from .cameras import KINDS
from .collinearity import Collinearity, collinearity
from .correct import METHODS, CorrectionMap, correct_image, correction_map, remap_image
from .rig import RectifiedRig, rectify_rig, rectifying_rotation

__all__ = ["correct_image", "correction_map", "CorrectionMap", "rectify_rig", "RectifiedRig", "collinearity",
           "Collinearity", "remap_image", "rectifying_rotation", "KINDS", "METHODS"]
