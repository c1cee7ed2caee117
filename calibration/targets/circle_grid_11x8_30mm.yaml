# A denser circle grid: 8 rows x 11 columns, 30 mm pitch, 9 mm radius (metres).
type: circle_grid
rows: 8
cols: 11
pitch: 0.030
radius: 0.009
