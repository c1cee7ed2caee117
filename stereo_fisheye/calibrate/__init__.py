"""Calibration of one camera and of a stereo rig from views of a planar target (Zhao 2019 §4.2-4.4).

Owns: the seed (``seed``: Kannala-Brandt from a field-of-view guess, board poses from homographies),
the residual problem (``problem``: observations, parameter blocks, analytic Jacobians, board
deflection), the sparse Levenberg-Marquardt solver (``solver``), the covariance (``uncertainty``:
formal and view-clustered), outlier handling (``outliers``, ``pairs``: robust scales, IRLS weights,
the pair consistency tests), the option checks (``options``), loading and validating views
(``views``), the multi-camera fit (``fit``), the pipelines (``camera``, ``rig``) and their result
types (``results``).

May import: errors, geometry, imaging, io, models, camera, rig, targets, detect.
"""
