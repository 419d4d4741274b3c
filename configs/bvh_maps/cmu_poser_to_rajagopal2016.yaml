# BVH -> OpenSim virtual-marker map: CMU soccer kicks in the Poser/DAZ skeleton (root `hip`),
# e.g. cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh, onto Rajagopal2016 (arms included).
#
# Each entry puts a virtual marker at a BVH joint centre (`joint`; `NAME/End` = its End Site;
# optional `offset` in the joint's frame, BVH units) and ties it to a model point (`body` +
# `location` in metres in that body's frame) with an IK `weight`. Leg joint centres are the model's
# joint frames (femur/tibia/talus/toes origins); spine, neck and head points are approximate
# positions on Rajagopal's torso, hence low weights.
#
# units: metres per BVH unit, or `auto` = pick from m, cm, mm, in, ft, CMU's 1/0.45 in by
#   comparing the `segments` (BVH joint pairs) with the model's lengths between the mapped points
#   (these Poser files come out in cm: thigh 0.37 m, shank 0.45 m).
# up: the BVH's vertical axis (y for BVH).
skeleton: cmu-poser
root: hip
model: Rajagopal2016
units: auto
up: y
segments:
  - [rThigh, rShin]
  - [rShin, rFoot]
  - [lThigh, lShin]
  - [lShin, lFoot]
markers:
  hip:        {body: pelvis,  location: [-0.047, -0.105, 0.0],   weight: 5}
  rThigh:     {body: femur_r, location: [0, 0, 0],               weight: 10}
  lThigh:     {body: femur_l, location: [0, 0, 0],               weight: 10}
  rShin:      {body: tibia_r, location: [0, 0, 0],               weight: 10}
  lShin:      {body: tibia_l, location: [0, 0, 0],               weight: 10}
  rFoot:      {body: talus_r, location: [0, 0, 0],               weight: 10}
  lFoot:      {body: talus_l, location: [0, 0, 0],               weight: 10}
  rFoot/End:  {body: toes_r,  location: [0, 0, 0],               weight: 5}
  lFoot/End:  {body: toes_l,  location: [0, 0, 0],               weight: 5}
  abdomen:    {body: pelvis,  location: [-0.053, 0.102, 0.0],    weight: 5}
  chest:      {body: torso,   location: [0.042, 0.137, 0.0],     weight: 1}
  neck:       {body: torso,   location: [0.020, 0.359, 0.0],     weight: 1}
  head:       {body: torso,   location: [0.032, 0.430, 0.0],     weight: 0.5}
  rShldr:     {body: humerus_r, location: [0, 0, 0],             weight: 2}
  lShldr:     {body: humerus_l, location: [0, 0, 0],             weight: 2}
  rForeArm:   {body: ulna_r,    location: [0, 0, 0],             weight: 2}
  lForeArm:   {body: ulna_l,    location: [0, 0, 0],             weight: 2}
  rHand:      {body: hand_r,    location: [0, 0, 0],             weight: 1}
  lHand:      {body: hand_l,    location: [0, 0, 0],             weight: 1}
