# @package _global_
# Hamner's treadmill run (subject02) from its markers on the generic Hamner2010 model, one stride
# from the right foot strike with its flight phases, contact from the force plates
# (configs/motion/hamner_run.yaml):  torchmsk convert +experiment=hamner_run
# Not yet feasible (README, "From markers"): 200 Levenberg–Marquardt iterations allowed, it stops
# after 57 at tau_ext RMS 0.054, balance RMS 0.81 N m, ZMP inside 81 % (the toe-only frames).
defaults:
  - override /model: hamner2010
  - override /motion: hamner_run

optim:
  lm_steps: 200
