# Default floor-marker layout (the simulator's default MarkerGrid): 7 x 7 retro-reflective markers, 0.5 m
# apart, covering 3 x 3 m. The world origin is the corner marker; x runs along the first row, y along the
# first column, z up. Axis markers sit half-way between the first grid markers: 3 along x (at 0.25, 0.75 and
# 1.25 m), 2 along y (at 0.25 and 0.75 m). The different counts tell the axes apart.
spacing_m: 0.5
rows: 7
cols: 7
marker_diameter_m: 0.04
axis_x_count: 3
axis_y_count: 2
