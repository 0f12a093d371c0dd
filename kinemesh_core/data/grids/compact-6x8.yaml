# A compact layout for a smaller room: 6 columns (x) by 8 rows (y), 0.4 m apart (2.0 x 2.8 m), with 2 axis
# markers along x and 4 along y.
spacing_m: 0.4
rows: 8
cols: 6
marker_diameter_m: 0.04
axis_x_count: 2
axis_y_count: 4
