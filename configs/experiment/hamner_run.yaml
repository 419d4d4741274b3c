# @package _global_
# Hamner's treadmill run (subject02) from its markers on the generic Hamner2010 model, one stride
# from the right foot strike with its flight phases, contact from the force plates
# (configs/motion/hamner_run.yaml):  torchmsk convert +experiment=hamner_run
# The default 60 Levenberg–Marquardt iterations end with the ZMP inside on 93.8 % of the frames;
# 200 end feasible (138 iterations: tau_ext RMS 0.074, balance RMS 0.18 N m, ZMP inside 100 %).
defaults:
  - override /model: hamner2010
  - override /motion: hamner_run

optim:
  lm_steps: 200
