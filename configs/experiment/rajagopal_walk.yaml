# @package _global_
# The shared Rajagopal2016 walk from its captured markers (IK inside the run) converted feasible:
#   torchmsk convert +experiment=rajagopal_walk
# (= model=rajagopal2016_walk motion=rajagopal_walk optim.paths=polynomial). The whole 0-2.37 s
# trial (two strides, 238 frames at 100 Hz) by default; motion.start=0.27 motion.end=1.41 is one
# right stride, heel strike to heel strike (grf_walk.mot's right vertical force rises at 0.268 and
# 1.412 s). Polynomial paths inside the optimisation: Rajagopal's 40 wrap cylinders make each exact
# evaluation's moment arms a double backward through the cylinders' tangency loops, and a
# Levenberg–Marquardt Jacobian one backward of that per τ_ext/balance column (29 of them); the
# PolynomialPaths fitted around the captured motion (held-out worst RMS 2.5 mm length, 3.3 mm moment
# arm) are ~40x cheaper per Jacobian. The start and the result are evaluated on the exact paths:
# every reported number is the exact model's.
defaults:
  - override /model: rajagopal2016_walk
  - override /motion: rajagopal_walk

optim:
  paths: polynomial
