# A large capture volume: 9 x 9 markers 0.5 m apart (4 x 4 m), 50 mm markers, 3 axis markers along x and 2
# along y. Cameras on a ring of ~4 m radius see most of it within the Kinect v2's 4.5 m range.
spacing_m: 0.5
rows: 9
cols: 9
marker_diameter_m: 0.05
axis_x_count: 3
axis_y_count: 2
