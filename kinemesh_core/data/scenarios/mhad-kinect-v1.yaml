# A Berkeley-MHAD-like rig: 2 Kinect v1 facing each other (MHAD had 2 Kinects, front and back), 480 Hz markers.
name: mhad-kinect-v1
seed: 5
sensors:
  model: kinect_v1
  count: 2
  layout: {kind: ring, radius_m: 3.0, height_m: 1.4, start_angle_deg: 0, look_at_height_m: 0.9,
           jitter: {angle_deg: 3, radius_m: 0.05, height_m: 0.05}}
  clock: {offset_s: [-2, 2], drift_ppm: [-30, 30], jitter_ms: 0.5, drop_rate: 0.005}
subject:
  betas: [0.2, 0.1]
  clothing: {shirt: 0.005}
captures:
  calibration: {duration_s: 1.0}
  init: {duration_s: 2.0}
  takes:
    - name: throw
      duration_s: 5.0
      motions: [{name: throw}]
truth: {rate_hz: 120, marker_rate_hz: 480}
