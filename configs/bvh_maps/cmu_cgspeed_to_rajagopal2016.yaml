# BVH -> OpenSim virtual-marker map: CMU motions in the cgspeed layout (root `Hips`, e.g.
# cmu-mocap/cmu_131_01_start_walk_stop.bvh), onto Rajagopal2016 (arms included). Format: see cmu_poser_to_gait2392.yaml.
# The cgspeed files keep CMU's ASF length unit (1/0.45 inch = 0.0564 m: thigh 7.3 units = 0.41 m);
# `units: auto` finds it from the segments.
skeleton: cmu-cgspeed
root: Hips
model: Rajagopal2016
units: auto
up: y
# coordinates: weak IK tasks toward a value (deg / m) for what the joint centres leave unobserved —
#   this skeleton's ankle, toe and toe end lie nearly on one line, so the foot's roll (subtalar)
#   and the toes (mtp) are free, and so is the thigh's spin (hip rotation) while the knee is
#   straight. Weight per rad², against marker weights normalised to sum 1: 1e-3 costs a 20°
#   deviation as much as ~1 cm of marker error. Without them the CMU 131 walks come out with
#   subtalar/mtp/hip-rotation angles spanning the whole range and jumping 100°+ between frames.
coordinates:
  subtalar_angle_r: {value: 0, weight: 1.0e-3}
  subtalar_angle_l: {value: 0, weight: 1.0e-3}
  mtp_angle_r:      {value: 0, weight: 1.0e-3}
  mtp_angle_l:      {value: 0, weight: 1.0e-3}
  hip_rotation_r:   {value: 0, weight: 1.0e-3}
  hip_rotation_l:   {value: 0, weight: 1.0e-3}
segments:
  - [RightHip, RightKnee]
  - [RightKnee, RightAnkle]
  - [LeftHip, LeftKnee]
  - [LeftKnee, LeftAnkle]
markers:
  Hips:       {body: pelvis,  location: [-0.097, 0.014, 0.0],  weight: 5}
  RightHip:      {body: femur_r, location: [0, 0, 0],             weight: 10}
  LeftHip:       {body: femur_l, location: [0, 0, 0],             weight: 10}
  RightKnee:     {body: tibia_r, location: [0, 0, 0],             weight: 10}
  LeftKnee:      {body: tibia_l, location: [0, 0, 0],             weight: 10}
  RightAnkle:    {body: talus_r, location: [0, 0, 0],             weight: 10}
  LeftAnkle:     {body: talus_l, location: [0, 0, 0],             weight: 10}
  RightToe:      {body: toes_r,  location: [0, 0, 0],             weight: 5}
  LeftToe:       {body: toes_l,  location: [0, 0, 0],             weight: 5}
  RightToe/End:  {body: toes_r,  location: [0.06, 0.0, 0.0],      weight: 2}
  LeftToe/End:   {body: toes_l,  location: [0.06, 0.0, 0.0],      weight: 2}
  Chest:      {body: torso,   location: [0.004, 0.045, 0.0],   weight: 1}
  Chest2:     {body: torso,   location: [0.004, 0.157, 0.0],   weight: 1}
  Neck:       {body: torso,   location: [0.010, 0.248, 0.0],   weight: 1}
  Head:       {body: torso,   location: [0.011, 0.338, 0.0],   weight: 0.5}
  RightShoulder: {body: humerus_r, location: [0, 0, 0],           weight: 2}
  LeftShoulder:  {body: humerus_l, location: [0, 0, 0],           weight: 2}
  RightElbow:    {body: ulna_r,    location: [0, 0, 0],           weight: 2}
  LeftElbow:     {body: ulna_l,    location: [0, 0, 0],           weight: 2}
  RightWrist:    {body: hand_r,    location: [0, 0, 0],           weight: 1}
  LeftWrist:     {body: hand_l,    location: [0, 0, 0],           weight: 1}
