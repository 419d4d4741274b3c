# Hamner's treadmill run (subject02, 60 Hz markers) from its captured markers through the shipped
# IK setup (its marker weights), one stride with its two flight phases:
#   torchmsk convert model=hamner2010 motion=hamner_run optim.lm_steps=200
# The setup's <model_file>, the subject's subject01_registered.osim, is not shipped, nor a static
# trial to scale one: the generic Hamner2010 model carries the same markers but not the subject's
# sizes (IK marker error RMS 81 mm on this window; 85 mm on 1.75-2.5 s, where the shipped IK
# coordinates give 91 mm) nor mass (75.2 kg; the plates weigh the runner at 65 kg: the mean
# vertical force over the stride / g).
# Scale it first for real use (motion.scale_setup=..., or model.scaleset=...).
# Contact comes from the trial's force plates (external_loads; a foot is down where its plate
# pushes more than contact.force_threshold, 20 N, its lowest points down): on this model the feet
# are up to 82 mm above the fitted ground at a strike and 1-3 m/s off the belt (4 m/s) in a
# stance's first frames, where the height-and-speed rule (external_loads: null) found no foot
# down in 29 of 46 frames; the plates say 14 (12 of the 44 from 1.78 s).
# Measured (threads=1, +experiment=hamner_run: 200 LM iterations allowed) with the locked toes
# held (ad6dfa1): not feasible, a local minimum after 57 iterations at tau_ext RMS 0.054, balance
# RMS 0.81 N m, ZMP inside 81 % (the toe-only frames: two points, a line). The numbers measured
# before that fix (feasible after 138 iterations, ZMP inside 100 %) had the locked mtp and subtalar
# turning through whole turns.
file: null
bvh: null
map: null
markers: opensim-models/Pipelines/Hamner/subject02_running.trc
ik_setup: opensim-models/Pipelines/Hamner/Setup_IK.xml
scale_setup: null
start: 1.78               # s: from a right foot strike (1.783 s in the force plates) to the next (2.483 s);
end: 2.5                  # from 1.75 (two flight frames first) 60 LM iterations end at tau_ext 1.05, balance 1.31 N m
fps: null
lowpass: 12.0             # Hz: a run is faster than a walk
external_loads: opensim-models/Pipelines/Hamner/External_Loads.xml   # the force plates: contact from them
kind: null                # no literature bands for running in torchmsk.metrics.naturalness
