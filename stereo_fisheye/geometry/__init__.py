"""Geometry on plain arrays, one copy each: rotations (``so3``: Rodrigues, rotation vectors, skew),
rigid fits (``rigid``: weighted Kabsch / Umeyama) and homographies
(``homography``: normalised DLT, the pose of a plane from its homography).

May import: :mod:`stereo_fisheye.errors` only.
"""

from .so3 import check_rotation, rodrigues, rotation_vector, skew

__all__ = ["check_rotation", "rodrigues", "rotation_vector", "skew"]
