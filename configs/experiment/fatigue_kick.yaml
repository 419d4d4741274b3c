# @package _global_
# The CMU 10_01 soccer kick repeated 50 times with Giat's fatigue model (§8.1, Appendix 3); kick
# height and trunk sway at repetitions 1, 20 and 50.  torchmsk convert +experiment=fatigue_kick
# Smooth polynomial muscle paths inside the optimisation: on the exact ones Levenberg–Marquardt
# stalls where gait2392's iliacus/psoas conditional path points make lengths jump.
defaults:
  - override /motion: kick_10
  - override /effect: fatigue

effect:
  repetitions: 50
  save: [1, 20, 50]
optim:
  paths: polynomial
