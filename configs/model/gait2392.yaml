# the generic (unscaled) gait2392 model
file: opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim
skip: []
muscle:
  family: degroote2016
  tendon: elastic
  passive: true
