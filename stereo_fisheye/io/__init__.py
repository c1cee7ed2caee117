"""Files: text, JSON and YAML read with size limits and written atomically (``files``), the one
output guard (``guard.OutputGuard``: outputs checked before any work, taken back on failure), left/right file pairing (``pairs``) and point clouds (``ply``,
open3d).

May import: :mod:`stereo_fisheye.errors` only.
"""
