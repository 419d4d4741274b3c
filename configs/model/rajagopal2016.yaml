# Rajagopal et al. 2016 (generic, unscaled): 80 leg muscles, walker knee with coupled patella and
# beta coordinates; arms and lumbar without muscles, driven by the model's own ideal
# CoordinateActuators (±∞ × 10 N·m, bounded at max_torque in the feasibility QP)
file: opensim-models/Models/Rajagopal/Rajagopal2016.osim
skip: []
scaleset: null
markerset: null
muscle:
  family: degroote2016
  tendon: elastic
  passive: true
actuators:
  own: true               # lumbar_ext/bend/rot, shoulder_*, elbow_flex, pro_sup (wrists are locked)
  files: []
  unmuscled: 1000.0       # N·m (adds none: the model's own actuators drive every unmuscled coordinate)
  max_torque: 1000.0      # N·m: the bound of the model's own infinite controls
