"""Handing calibrations to other tools and reading theirs: the native (exact or fitted) form of a
camera (``native``), one module per format (``opencv``, ``kalibr``, ``colmap``, ``ros``) and
``export_camera`` / ``import_camera`` (``exchange``).

May import: errors, geometry, imaging, io, models, camera, rig, targets, rectify.
"""
