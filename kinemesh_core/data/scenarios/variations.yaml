# Variations: a subject and rig unlike the fitting model's own. The subject holds a straight-arm A-pose
# (shoulder abduction 30-60 deg, elbows 0-20 deg, drawn per side from the seed) in the init capture and as the
# neutral arms of every motion, and is rendered with a Loop-subdivided mesh (another density than the model's:
# no fitted vertex coincides with a true one). The cameras stand 2.67, 3.2, 2.4 and 2.93 m from the centre
# (both ends of a real studio's range) at 1.9-2.5 m.
# Short takes: a lunge, a tennis serve, jumping jacks and a squat.
name: variations
seed: 23
sensors:
  model: kinect_v2
  count: 4
  layout: {kind: ring, radii_m: [2.67, 3.2, 2.4, 2.93], height_m: 2.2, start_angle_deg: 20, look_at_height_m: 0.9,
           jitter: {angle_deg: 10, radius_m: 0.0, height_m: 0.3, look_at_m: 0.1, roll_deg: 2}}
  clock: {offset_s: [-3, 3], drift_ppm: [-50, 50], jitter_ms: 0.4, drop_rate: 0.003}
subject:
  phenotype: {gender: 0.35, age: 0.4, muscle: 0.65, weight: 0.45, height: 0.6, proportions: 0.5}
  clothing: {shirt: 0.008, shorts: 0.01}
  posture: {shoulder_abduction_deg: [30, 60], elbow_flexion_deg: [0, 20]}
  mesh: subdivided
captures:
  calibration: {duration_s: 1.0}
  init: {duration_s: 2.0, pose: a_pose}
  takes:
    - name: lunge
      duration_s: 3.0
      motions: [{name: lunge}]
    - name: serve
      duration_s: 3.0
      motions: [{name: tennis_serve}]
    - name: jumping-jacks
      duration_s: 3.0
      motions: [{name: jumping_jacks}]
    - name: squat
      duration_s: 3.0
      motions: [{name: squat, params: {repetitions: 1}}]
marker_grid: {spacing_m: 0.5, rows: 7, cols: 7}
