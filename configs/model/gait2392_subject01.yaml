# OpenSim's gait2392 (Delp's lower limb + torso, 92 muscles) scaled to subject01
file: opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim
skip: []                  # element tags to leave out of the model (torchmsk inspect lists them)
muscle:
  family: degroote2016    # degroote2016 (smooth, for optimisation) | thelen2003 | millard2012
  tendon: elastic         # elastic | rigid
  passive: true           # passive fibre force in the muscle force bounds (OpenSim's SO leaves it out)
