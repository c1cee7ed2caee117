type: circle_grid
rows: 7
cols: 9
pitch: 0.04
radius: 0.012
