# @package _global_
# The CMU 10_01 soccer kick (BVH → gait2392 by IK; configs/motion/kick_10.yaml's window is the kick
# itself) with a spring pulling the kicking ankle toward the ground (§8.1).
#   torchmsk convert +experiment=spring_kick
# A 100 N/m band, in four continuation stages, on smooth polynomial muscle paths (with the exact
# ones, or in two stages, Levenberg–Marquardt stalls at τ_ext RMS 1.7 N·m; 300 N/m: 5 N·m).
defaults:
  - override /motion: kick_10
  - override /effect: spring

effect:
  stiffness: 100
optim:
  # eight continuation stages: with four, Levenberg–Marquardt and L-BFGS end at a local minimum
  # (τ_ext RMS 1.33 N·m)
  effect_stages: 8
  paths: polynomial
  effect:                 # as the limp: longer Levenberg–Marquardt, then L-BFGS
    lm_steps: 120
    lbfgs_steps: 100
