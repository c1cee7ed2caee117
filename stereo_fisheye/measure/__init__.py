"""Measurement with a calibrated rig.

Owns: triangulation with uncertainty (``triangulate``, the vectorised solvers in ``solve``),
one pair against the target's geometry (``pair``: ``measure_pair`` / ``Measurement``, its checks of
distances, straightness, planarity and shape in ``checks``), the accuracy report (``report/``) and
the distributed batch (``batch/``).

May import: errors, geometry, imaging, io, models, camera, rig, targets, detect, calibrate (the pair
test a calibration applied, held against a new pair), rectify.
"""
