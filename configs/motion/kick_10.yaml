# CMU subject 10, soccer kick (BVH, Poser skeleton) brought onto gait2392 by inverse kinematics
file: null
bvh: cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh
map: cmu_poser_to_gait2392
markers: null
ik_setup: null
scale_setup: null
# the kick itself, from the plant of the support (left) foot to the landing of the kicking
# (right) foot, read off the feet's heights in the IK motion (scripts/cmu_kicks_to_mot.py);
# null/null: the whole 6.7 s clip (standing, run-up, kick, walking away)
start: 4.80               # s
end: 5.6
fps: 60
lowpass: 12.0             # Hz: a kick is faster than a walk
external_loads: null
kind: kick                # walk | kick | null: the naturalness measures and literature bands in report.json
