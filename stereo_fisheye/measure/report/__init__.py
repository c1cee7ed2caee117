"""The accuracy report over many pairs: figures (``figures``), the shared HTML pieces (``html``:
style, tables, number formatting; the batch summary page uses them too) and the report itself
(``build``: ``accuracy_report`` / ``Report``).

May import: what :mod:`stereo_fisheye.measure` may, and ``measure.pair``.
"""
