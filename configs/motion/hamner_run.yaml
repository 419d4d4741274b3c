# Hamner's treadmill run (subject02, 60 Hz markers) from its captured markers through the shipped
# IK setup (its marker weights; its <model_file>, subject01_registered.osim, is not shipped: the
# generic Hamner2010 model carries the same markers), one stride with its flight phases:
#   torchmsk convert model=hamner2010 motion=hamner_run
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
kind: null                # no literature bands for running in torchmsk.metrics.naturalness
