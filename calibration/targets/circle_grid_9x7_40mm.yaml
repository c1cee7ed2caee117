# The paper's kind of target: 7 rows x 9 columns of dark circles, 40 mm pitch, 12 mm radius.
# Metres. Ids are row * cols + col; circle centres at (col * pitch, row * pitch, 0).
type: circle_grid
rows: 7
cols: 9
pitch: 0.040
radius: 0.012
