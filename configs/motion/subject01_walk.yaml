# the subject01 treadmill walk, IK coordinates (60 Hz)
file: opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot
bvh: null                 # or a BVH file brought onto the model through `map` (see kick_10)
map: null
markers: null            # or captured markers (.trc/.c3d) brought onto the model by IK (see rajagopal_walk)
ik_setup: null           # an OpenSim IK setup (.xml): marker weights, coordinate tasks, time range
scale_setup: null        # an OpenSim ScaleTool setup run on model.file first (the scaled model is the run's)
start: 0.5                # s
end: 2.5                  # s
fps: null                 # resample to this rate (null: keep the file's)
lowpass: 6.0              # Hz: OpenSim's zero-lag low-pass of the captured coordinates (null: none)
external_loads: null      # or the trial's force plates (an OpenSim ExternalLoads .xml): contact from them (see hamner_run)
kind: walk                # walk | kick | null: the naturalness measures and literature bands in report.json
