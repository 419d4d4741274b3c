# Hamner's treadmill run (subject02, 60 Hz markers) from its captured markers through the shipped
# IK setup (its marker weights), one stride with its flight phases:
#   torchmsk convert model=hamner2010 motion=hamner_run
# The setup's <model_file>, the subject's subject01_registered.osim, is not shipped, nor a static
# trial to scale one: the generic Hamner2010 model carries the same markers but not the subject's
# sizes (IK marker error RMS 85 mm on this window; the shipped IK coordinates on it: 91 mm).
# Scale it first for real use (motion.scale_setup=..., or model.scaleset=...).
file: null
bvh: null
map: null
markers: opensim-models/Pipelines/Hamner/subject02_running.trc
ik_setup: opensim-models/Pipelines/Hamner/Setup_IK.xml
scale_setup: null
start: 1.75               # s: from before one foot strike (1.78 s in the force plates) to the next (2.48 s)
end: 2.5
fps: null
lowpass: 12.0             # Hz: a run is faster than a walk
external_loads: opensim-models/Pipelines/Hamner/External_Loads.xml   # contact from the force plates
kind: null                # no literature bands for running in torchmsk.metrics.naturalness
