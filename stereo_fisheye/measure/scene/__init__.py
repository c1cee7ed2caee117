"""Measuring the scene, not only the target: points (``points``: :func:`measure_points`,
:class:`PointMeasurement`) and dense depth (``depth``: :func:`dense_depth`, :class:`DepthMap`) from a
calibrated fisheye pair, on its lat-lon rectified view, with uncertainty; the row matching both use
(``match``) and the rectified grey pair they work on (``rectified``).

May import: errors, geometry, imaging, io, models, camera, rig, targets, rectify, measure.triangulate.
"""
