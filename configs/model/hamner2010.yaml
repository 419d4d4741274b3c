# Hamner et al. 2010 full-body running model: 92 leg/trunk muscles; arms without muscles or
# actuators of their own, driven by bounded ideal torque actuators (model.actuators.unmuscled)
file: opensim-models/Models/Hamner/FullBodyModel_Hamner2010_v2_0.osim
skip: []
scaleset: null
markerset: null
muscle:
  family: degroote2016
  tendon: elastic
  passive: true
actuators:
  own: true
  files: []
  unmuscled: 1000.0       # N·m: arm_flex/add/rot, elbow_flex, pro_sup on both sides
  max_torque: 1000.0
