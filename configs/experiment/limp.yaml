# @package _global_
# The paper's limp (§8.2): the subject01 walk with the right leg's muscles at 1/5 of their peak
# force.  torchmsk convert +experiment=limp
defaults:
  - override /effect: injury

effect:
  strength: 0.2
  side: right
optim:
  effect:                 # an effect moves the motion further than retargeting does; L-BFGS
    lm_steps: 120         # continues where Levenberg–Marquardt stops at a kink
    lbfgs_steps: 100
