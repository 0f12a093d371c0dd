# Benchmark: the default rig with one 10 s take (turning, jumping jacks, squats): `kinemesh simulate` wall time.
name: long-take-benchmark
seed: 7
sensors:
  model: kinect_v2
  count: 4
  layout: {kind: ring, radius_m: 2.7, height_m: 1.8, start_angle_deg: 45, look_at_height_m: 0.9,
           jitter: {angle_deg: 6, radius_m: 0.15, height_m: 0.1, look_at_m: 0.1, roll_deg: 1.5}}
subject:
  betas: [0.4, -0.3, 0.2]
  clothing: {shirt: 0.012, shorts: 0.015}
captures:
  calibration: {duration_s: 1.0}
  init: {duration_s: 2.0}
  takes:
    - name: long
      duration_s: 10.0
      motions:
        - {name: turn_on_spot, duration_s: 3.0}
        - {name: jumping_jacks, duration_s: 3.5}
        - {name: squat}
