# CMU subject 10, soccer kick (BVH, Poser skeleton) brought onto gait2392 by inverse kinematics
file: null
bvh: cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh
map: cmu_poser_to_gait2392
start: null               # s (null: the whole clip); the kick itself is found by scripts/paper_kick.py
end: null
fps: 60
lowpass: 12.0             # Hz: a kick is faster than a walk
