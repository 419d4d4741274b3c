# @package _global_
# The paper's limp (right leg's muscles at 1/5 of their peak force, configs/experiment/limp.yaml)
# on the Rajagopal2016 walk (configs/experiment/rajagopal_walk.yaml), one right stride (heel strike
# to heel strike, 0.27-1.41 s: the effect's conversion runs hundreds of iterations, and a stride
# holds every phase of the gait once).  torchmsk convert +experiment=rajagopal_limp
defaults:
  - rajagopal_walk
  - limp
  - _self_

motion:
  start: 0.27
  end: 1.41
optim:
  effect_contact:           # the captured schedule only: limp's search over four stance timings
    stance_shortening: [0.0]  # is four conversions of hundreds of iterations on this model
