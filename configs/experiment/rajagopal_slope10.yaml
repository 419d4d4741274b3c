# @package _global_
# The Rajagopal2016 walk (configs/experiment/rajagopal_walk.yaml), one right stride (0.27-1.41 s),
# up a 10° slope (gravity rotated about the walking direction's horizontal normal).
#   torchmsk convert +experiment=rajagopal_slope10
# In two continuation stages (5°, 10°), with the lean a turned gravity asks for (the COM's ground
# point along gravity pulled to where the level walk had it along its own, and a kinematic leaning
# start before each stage): without them LM stops at a local minimum (balance RMS 0.66 N·m, ZMP
# inside 92 %). Exact muscle paths: the uphill push-off takes the left ankle where the polynomial
# paths fitted around the level walk are not accurate (they report τ_ext RMS 0.08 N·m where the
# exact paths give 2.2, 55 N·m at the left ankle).
defaults:
  - rajagopal_walk
  - override /effect: slope
  - _self_

motion:
  start: 0.27
  end: 1.41
effect:
  angle_deg: 10
optim:
  paths: exact
  effect_stages: 2
  effect:
    lean_weight: 1000
    lean_start_steps: 100
