"""The checkerboard detector: saddle-point lattice (``lattice``), sub-pixel corner refinement in the
image, camera or lattice frame (``refine``), labelling against the target (``label``) and the
detector (``detector``).

May import: errors, geometry, imaging, models, camera, targets, and ``detect.detection`` /
``detect.labels``.
"""
