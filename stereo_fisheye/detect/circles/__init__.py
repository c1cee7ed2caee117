"""The circle-grid detector: blobs and their edges (``blobs``), the lattice that labels them
(``grid``), the perspective bias of an ellipse centre removed by fitting circles in space
(``bias``, Zhao 2019 §4.1) and the detector itself (``detector``).

May import: errors, geometry, imaging, models, camera, rig, targets, and ``detect.detection`` /
``detect.labels``.
"""
