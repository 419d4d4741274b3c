# Rajagopal et al. 2016 scaled to the subject of the shared walk and run (opensim-models'
# Pipelines/Rajagopal): the pipeline's applied ScaleSet and its placed marker set on the generic
# model, as OpenSim's ScaleTool left them (its Scale/scale_setup_walk.xml cannot run as shipped:
# it names an input model and a static trial that are not there). For motion=rajagopal_walk.
file: opensim-models/Models/Rajagopal/Rajagopal2016.osim
skip: []
scaleset: opensim-models/Pipelines/Rajagopal/Scale/scaleSet_applied_walk.xml
markerset: opensim-models/Pipelines/Rajagopal/Scale/subject_scaled_walk_markerset.xml
muscle:
  family: degroote2016
  tendon: elastic
  passive: true
actuators:
  own: true               # lumbar_ext/bend/rot, shoulder_*, elbow_flex, pro_sup (wrists are locked)
  files: []
  unmuscled: 1000.0
  max_torque: 1000.0
