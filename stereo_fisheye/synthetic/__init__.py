"""Ground truth: the renderer of target views through any registered lens (``render``: exact
projections, area-integrated pixels, noise and blur), textured scenes of planes and boxes with
per-pixel depth truth (``scene``) and line grids with known distortion
(``lines``), for tests, benchmarks and the sample data.

May import: errors, geometry, imaging, io, models, camera, rig, targets, lines.
"""

from .lines import (
    CORNER_ANGLE_DEG,
    LineGridTruth,
    corner_magnification,
    lens_params,
    render_line_grid,
    sample_lines,
)
from .render import (
    TRUTH_FORMAT,
    Dataset,
    Decentering,
    Swirl,
    RenderOptions,
    classic_camera,
    load_truth,
    make_dataset,
    make_rig,
    parse_size,
    random_board_poses,
    render_view,
    true_projections,
)
from .scene import Scene, TexturedPlane, plane_facing, room_scene, textured_box

__all__ = ["classic_camera", "make_rig", "random_board_poses", "RenderOptions", "Decentering", "Swirl", "render_view",
           "true_projections", "make_dataset", "load_truth", "Dataset", "parse_size", "TRUTH_FORMAT",
           "CORNER_ANGLE_DEG", "LineGridTruth", "corner_magnification", "lens_params", "render_line_grid", "sample_lines",
           "Scene", "TexturedPlane", "plane_facing", "room_scene", "textured_box"]
