# Model (SMPL) joint -> BVH joint, for CMU-style BVH files (the cgspeed/"CMU BVH conversion" naming:
# Hips, LHipJoint, LeftUpLeg, LeftLeg, LeftFoot, LeftToeBase, LowerBack, Spine, Spine1, Neck, Neck1, Head,
# LeftShoulder, LeftArm, LeftForeArm, LeftHand, ...). BVH joints not listed (LHipJoint, Neck1, fingers)
# still contribute their rotations to the mapped joints below them. Model joints not listed (the hands)
# keep their parent's orientation. See docs/simulation_motion.md.
joint_map:
  pelvis: Hips
  left_hip: LeftUpLeg
  right_hip: RightUpLeg
  spine1: LowerBack
  left_knee: LeftLeg
  right_knee: RightLeg
  spine2: Spine
  left_ankle: LeftFoot
  right_ankle: RightFoot
  spine3: Spine1
  left_foot: LeftToeBase
  right_foot: RightToeBase
  neck: Neck
  left_collar: LeftShoulder
  right_collar: RightShoulder
  head: Head
  left_shoulder: LeftArm
  right_shoulder: RightArm
  left_elbow: LeftForeArm
  right_elbow: RightForeArm
  left_wrist: LeftHand
  right_wrist: RightHand
