# BVH -> OpenSim virtual-marker map: CMU soccer kicks in the Poser/DAZ skeleton (root `hip`),
# e.g. cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh, onto gait2392 (any gait2392 variant).
#
# Each entry puts a virtual marker at a BVH joint centre (`joint`; `NAME/End` = its End Site;
# optional `offset` in the joint's frame, BVH units) and ties it to a model point (`body` +
# `location` in metres in that body's frame) with an IK `weight`. Leg joint centres are the model's
# joint frames (femur/tibia/talus/toes origins); spine, neck and head points are approximate
# positions on gait2392's single HAT (`torso`) body, hence low weights.
# The pelvis and torso points are placed from the BVH's own rest geometry: the BVH root and lumbar
# centre relative to its hip joint centres put onto the model's hip joint centres (so that the
# pelvis tilt is fixed by three points well apart), and the spine / neck / head / shoulder joints
# relative to the BVH lumbar centre put onto the torso.
#
# units: metres per BVH unit, or `auto` = pick from m, cm, mm, in, ft, CMU's 1/0.45 in by
#   comparing the `segments` (BVH joint pairs) with the model's lengths between the mapped points
#   (these Poser files come out in cm: thigh 0.37 m, shank 0.45 m).
# up: the BVH's vertical axis (y for BVH).
skeleton: cmu-poser
root: hip
model: gait2392
units: auto
up: y
# scale (motion.scale: true): the model bodies scaled to this skeleton before IK, each uniformly
#   by the BVH distance between two mapped joints over the model's distance between their points
#   (torchmsk.optim.ik.bvh_scale_factors); the foot bodies follow the ankle-to-toe length.
scale:
  pelvis:  [rThigh, lThigh]
  femur_r: [rThigh, rShin]
  femur_l: [lThigh, lShin]
  tibia_r: [rShin, rFoot]
  tibia_l: [lShin, lFoot]
  talus_r: [rFoot, rFoot/End]
  calcn_r: [rFoot, rFoot/End]
  toes_r:  [rFoot, rFoot/End]
  talus_l: [lFoot, lFoot/End]
  calcn_l: [lFoot, lFoot/End]
  toes_l:  [lFoot, lFoot/End]
  torso:   [abdomen, neck]
segments:
  - [rThigh, rShin]
  - [rShin, rFoot]
  - [lThigh, lShin]
  - [lShin, lFoot]
markers:
  hip:        {body: pelvis,  location: [-0.061, -0.092, 0.0],   weight: 5}
  rThigh:     {body: femur_r, location: [0, 0, 0],               weight: 10}
  lThigh:     {body: femur_l, location: [0, 0, 0],               weight: 10}
  rShin:      {body: tibia_r, location: [0, 0, 0],               weight: 10}
  lShin:      {body: tibia_l, location: [0, 0, 0],               weight: 10}
  rFoot:      {body: talus_r, location: [0, 0, 0],               weight: 10}
  lFoot:      {body: talus_l, location: [0, 0, 0],               weight: 10}
  rFoot/End:  {body: toes_r,  location: [0, 0, 0],               weight: 5}
  lFoot/End:  {body: toes_l,  location: [0, 0, 0],               weight: 5}
  abdomen:    {body: pelvis,  location: [-0.068, 0.114, 0.0],    weight: 5}
  chest:      {body: torso,   location: [0.028, 0.150, 0.0],     weight: 1}
  neck:       {body: torso,   location: [0.006, 0.372, 0.0],     weight: 1}
  head:       {body: torso,   location: [0.018, 0.443, 0.0],     weight: 0.5}
  rShldr:     {body: torso,   location: [-0.006, 0.323, 0.115],  weight: 1}
  lShldr:     {body: torso,   location: [-0.006, 0.323, -0.115], weight: 1}
