# @package _global_
# The subject01 walk up a 30° slope (§8.2: gravity rotated about the walking direction's
# horizontal normal).  torchmsk convert +experiment=slope30
# 30° from a level walk in one go ends in a local minimum: continuation in fifteen 2° stages, every
# contact point's lift-off held 0.1 s longer (support further back on the trailing foot), a
# friction cone μ = 1 (scripts/slope_diagnostics.py shows the failing frames); L-BFGS only
# diverges here, so Levenberg–Marquardt alone. The body must lean ahead of its feet by about COM
# height × tan θ: the lean term (the COM's ground point along gravity where the level walk had it)
# and, before each stage, a kinematic leaning start. Exact muscle paths: the lean takes the trunk
# and ankles outside the range the polynomial paths are fitted to (there they report the converted
# walk feasible, the exact paths then give τ_ext RMS 10.8 N·m at 21°). Without the trunk and
# comfort terms the trunk folds (lumbar extension to −90°, the torso 92° from vertical). The lumbar
# comfort band is about the reference walk's mean (captured −18.6°): ± 15°, inside the issue's ± 20°
# naturalness band with a margin for the soft penalty (lumbar flexion–extension has ~50° of range in all;
# the captured walk sways 3.4°); the forward lean then comes from the pelvis and hips, not the spine.
defaults:
  - override /effect: slope

effect:
  angle_deg: 30
optim:
  effect_stages: 15
  paths: exact
  effect_contact:
    double_support_extension: 0.1
    extension_points: all
  comfort_bands_about_mean:    # deg: lumbar extension kept within 15° of the reference walk's mean
    lumbar_extension: 15
  effect:
    friction_coefficient: 1.0
    lean_weight: 1000
    lean_start_steps: 100
    # naturalness (issue #16): the torso's orientation against gravity kept near the captured
    # walk's (a 1° tilt costs about as much as 1 N·m of τ_ext on one joint), and the lumbar band above
    trunk_weight: 3000
    comfort_weight: 10000
