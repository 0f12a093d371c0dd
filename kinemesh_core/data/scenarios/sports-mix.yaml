# Sports mix: kick, throw/serve and running in place in one 8 s take, a taller subject from a phenotype.
name: sports-mix
seed: 11
sensors:
  model: kinect_v2
  count: 4
  layout: {kind: ring, radius_m: 2.8, height_m: 1.9, start_angle_deg: 30, look_at_height_m: 0.95,
           jitter: {angle_deg: 8, radius_m: 0.15, height_m: 0.1, look_at_m: 0.1, roll_deg: 2}}
  clock: {offset_s: [-3, 3], drift_ppm: [-50, 50], jitter_ms: 0.4, drop_rate: 0.003}
subject:
  phenotype: {gender: 0.8, age: 0.45, muscle: 0.7, weight: 0.5, height: 0.7, proportions: 0.5}
  clothing: {shirt: 0.015, trousers: 0.01}
captures:
  calibration: {duration_s: 1.0}
  init: {duration_s: 2.0, pose: a_pose}
  takes:
    - name: sports
      duration_s: 8.0
      motions:
        - {name: kick, duration_s: 2.5}
        - {name: throw, duration_s: 2.5}
        - {name: running_in_place}
marker_grid: {spacing_m: 0.5, rows: 7, cols: 7}
