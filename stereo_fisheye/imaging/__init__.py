"""Images: reading safely (grey, 16-bit, colour) and writing atomically (``read``), and the one
sampler of the package (``sample``: bilinear and bicubic, pixel centres at integer coordinates).

May import: errors, io.
"""
