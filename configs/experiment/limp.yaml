# @package _global_
# The paper's limp (§8.2): the subject01 walk with the right leg's muscles at 1/5 of their peak
# force.  torchmsk convert +experiment=limp
# The right foot's stance timing is chosen by the conversion: the effect is converted on the
# captured schedule and on three with the right stances 0.03, 0.06, 0.09 s shorter (1, 2, 3 frames
# at each end at 60 Hz, the left foot covering), each to convergence, and the feasible one with the
# lowest objective is kept (report.json stance_search).
defaults:
  - override /effect: injury

effect:
  strength: 0.2
  side: right
optim:
  effect_contact:
    stance_shortening: [0.0, 0.03, 0.06, 0.09]
    stance_side: right
  effect:                 # an effect moves the motion further than retargeting does; L-BFGS
    lm_steps: 120         # continues where Levenberg–Marquardt stops at a kink
    lbfgs_steps: 100
