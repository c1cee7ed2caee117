# A checkerboard with 6 x 9 inner corners and 25 mm squares (metres).
# Ids are row * cols + col over the inner corners; corner at (col * square, row * square, 0).
type: checkerboard
rows: 6
cols: 9
square: 0.025
