# Debug rig: noise-free sensors, perfect clocks, no drops, no motion blur, tiny network jitter.
name: ideal-debug
seed: 1
sensors:
  model: ideal
  count: 4
  layout: {kind: ring, radius_m: 2.7, height_m: 1.8, look_at_height_m: 0.9}
  clock: {offset_s: 0.0, drift_ppm: 0.0, jitter_ms: 0.0, drop_rate: 0.0}
subject:
  betas: [0.0]
captures:
  calibration: {duration_s: 0.5}
  init: {duration_s: 1.0}
  takes:
    - name: squat
      duration_s: 3.0
      motions: [{name: squat}]
network: {jitter_ms: 0.01}
render: {motion_blur_samples: 1}
