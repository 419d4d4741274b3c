# the generic (unscaled) gait2392 model
file: opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim
skip: []
scaleset: null
markerset: null
muscle:
  family: degroote2016
  tendon: elastic
  passive: true
actuators:                # ideal actuators sharing the feasibility QP with the muscles (none here:
  own: true               #   gait2392 has muscles on every coordinate and no actuators of its own)
  files: []
  unmuscled: 1000.0
  max_torque: 1000.0
