# The shared Rajagopal walk from its captured markers (100 Hz), through OpenSim's IK setup (its
# marker weights; the time range below replaces the setup's 0-2.37 s), inside torchmsk convert:
#   torchmsk convert model=rajagopal2016_walk motion=rajagopal_walk
# (+experiment=rajagopal_walk adds polynomial paths inside the optimisation: feasible in 7 LM iterations;
# motion.start=0.27 motion.end=1.41 is one right stride, heel strike to heel strike)
# (the setup's <model_file>, Scale/subject_scaled_walk.osim, is not shipped: model=rajagopal2016_walk
# is that subject, the generic model with the pipeline's ScaleSet and placed marker set)
file: null
bvh: null
map: null
markers: opensim-models/Pipelines/Rajagopal/ExpData/motion_capture_walk.trc
ik_setup: opensim-models/Pipelines/Rajagopal/IK/ik_setup_walk.xml
scale_setup: null
start: null               # s (null: the IK setup's <time_range>, the whole 0-2.37 s trial)
end: null
fps: null
lowpass: 6.0              # Hz: the IK coordinates low-pass filtered (OpenSim's zero-lag filter)
external_loads: null
kind: walk
