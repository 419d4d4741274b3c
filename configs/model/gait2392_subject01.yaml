# OpenSim's gait2392 (Delp's lower limb + torso, 92 muscles) scaled to subject01
file: opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim
skip: []                  # element tags to leave out of the model (torchmsk inspect lists them)
scaleset: null            # an OpenSim ScaleSet XML (ScaleTool's applied factors) scaling `file`
markerset: null           # an OpenSim MarkerSet XML replacing / adding the model's markers
                          #   (a lab's marker set; for a marker motion's IK)
muscle:
  family: degroote2016    # degroote2016 (smooth, for optimisation) | thelen2003 | millard2012
  tendon: elastic         # elastic | rigid
  passive: true           # passive fibre force in the muscle force bounds (OpenSim's SO leaves it out)
actuators:                # ideal actuators that share the feasibility QP with the muscles
  own: true               # the model's own Coordinate/Point/Torque actuators (gait2392 has none)
  files: []               # OpenSim actuator files (<ForceSet> XML, the reserve-file format)
  unmuscled: 1000.0       # N·m: a torque actuator on each actuated coordinate no muscle crosses and
                          #   no actuator drives (null: none; gait2392 has muscles everywhere)
  max_torque: 1000.0      # N·m (N): the bound of an infinite control (OpenSim's reserve-file bound)
