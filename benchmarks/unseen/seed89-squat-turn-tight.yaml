# Tracking-robustness check (H11): a body, seed and motion the tests have not seen. benchmarks/README.md.
# Schema: docs/simulation.md. Every random choice derives from `seed`.
name: seed89-squat-turn-tight
description: "held out in the fifth session: seed 89, another body, tight 8 mm shirt and shorts; squat x2 + turn on the spot (4 s)"
seed: 89
sensors:
  model: kinect_v2
  count: 4
  layout:
    kind: ring
    radius_m: 2.7          # around the grid centre (1.5, 1.5)
    height_m: 1.8
    start_angle_deg: 45    # cameras on the diagonals: each sees the grid corner-on
    look_at_height_m: 0.9  # tilted down ~18 deg: floor markers and the whole body in view
    jitter: {angle_deg: 6, radius_m: 0.15, height_m: 0.1, look_at_m: 0.1, roll_deg: 1.5}
  clock:
    offset_s: [-4.0, 4.0]
    drift_ppm: [-40, 40]
    jitter_ms: 0.4
    drop_rate: 0.002
    fps: 30
subject:
  betas: [1.2, -0.8, 0.5, -0.3, 0.2, 0.0]
  clothing: {shirt: 0.008, shorts: 0.012}
captures:
  calibration: {duration_s: 1.0, person_in_view: false}
  init: {duration_s: 2.0, pose: a_pose}
  takes:
    - name: take-001
      duration_s: 4.0
      motions:
        - {name: squat, duration_s: 2.4, params: {repetitions: 2, depth: 0.8}}
        - {name: turn_on_spot}
marker_grid: {spacing_m: 0.5, rows: 7, cols: 7, marker_diameter_m: 0.04, axis_x_count: 3, axis_y_count: 2}
network: {interval_s: 0.5, base_delay_ms: 0.15, jitter_ms: 0.5, asymmetry_ms: 0.0}
