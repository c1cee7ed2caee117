"""Many pairs on Dask, resumable: the records and their fingerprints (``records``), the folder lock
and partial writes (``lock``), clusters and devices (``cluster``), the worker side (``worker``) and
``measure_batch`` (``run``).

May import: what :mod:`stereo_fisheye.measure` may, and ``measure.pair`` / ``measure.report.html``.
"""
