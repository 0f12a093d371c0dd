# Calibration with the athlete already standing on the grid (occludes markers): calibration must cope.
name: person-in-view-calibration
seed: 23
sensors:
  model: kinect_v2
  count: 4
  layout: {kind: ring, radius_m: 2.7, height_m: 1.8, look_at_height_m: 0.9,
           jitter: {angle_deg: 5, radius_m: 0.1, height_m: 0.1, look_at_m: 0.1, roll_deg: 1}}
subject:
  betas: [-0.5, 0.6, 0.0, 0.2]
  clothing: {shirt: 0.01}
captures:
  calibration: {duration_s: 1.5, person_in_view: true}
  init: {duration_s: 2.0}
  takes:
    - name: jacks
      duration_s: 4.0
      motions: [{name: jumping_jacks}]
