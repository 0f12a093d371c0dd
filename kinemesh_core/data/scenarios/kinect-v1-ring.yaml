# The default studio with 4 Kinect v1 instead of Kinect v2: the same ring, subject and take, a noisier sensor.
# Schema: docs/simulation.md. Every random choice derives from `seed`.
name: kinect-v1-ring
description: the default studio with 4 Kinect v1 (structured light, 640x480, ~15 mm depth noise at the athlete) instead of Kinect v2
seed: 7
sensors:
  model: kinect_v1
  count: 4
  layout:
    kind: ring
    radius_m: 2.8          # around the grid centre (1.5, 1.5)
    height_m: 1.9
    start_angle_deg: 45    # cameras on the diagonals: each sees the grid corner-on
    look_at_height_m: 1.0  # tilted down ~18 deg: >= 30 floor markers, and the whole body even at a jump's apex
    jitter: {angle_deg: 6, radius_m: 0.15, height_m: 0.1, look_at_m: 0.1, roll_deg: 1.5}
  clock:
    offset_s: [-4.0, 4.0]
    drift_ppm: [-40, 40]
    jitter_ms: 0.4
    drop_rate: 0.002
    fps: 30
subject:
  betas: [0.4, -0.3, 0.2, 0.0, 0.1, -0.1]
  clothing: {shirt: 0.012, shorts: 0.015, hair: 0.01}
captures:
  calibration: {duration_s: 1.0, person_in_view: false}
  init: {duration_s: 2.0, pose: a_pose}
  takes:
    - name: take-001
      duration_s: 5.0
      motions:
        - {name: squat, duration_s: 2.4, params: {repetitions: 2, depth: 0.8}}
        - {name: countermovement_jump}
marker_grid: {spacing_m: 0.5, rows: 7, cols: 7, marker_diameter_m: 0.04, axis_x_count: 3, axis_y_count: 2}
network: {interval_s: 0.5, base_delay_ms: 0.15, jitter_ms: 0.5, asymmetry_ms: 0.0}
