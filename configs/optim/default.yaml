# spacetime optimisation (paper §7): Adam, then L-BFGS, over B-spline coefficients and end time
knot_spacing: 0.05        # s between B-spline knots
adam_steps: 150
adam_lr: 0.002
lbfgs_steps: 0
lbfgs_history: 20
footprint_weight: 1.0e5   # (N m)^2 per m^2 of stance-foot drift, per contact point
tracking_weight: 10.0     # (N m)^2 per rad^2 away from the reference motion
acceleration_weight: 1.0e-3  # (N m)^2 per (rad/s^2)^2 of acceleration away from the reference
limit_weight: 1.0e5       # (N m)^2 per rad^2 beyond a coordinate's range
time_weight: 1.0e4        # (N m)^2 per relative change^2 of the duration
free_end_time: true
translation_scale: 0.1
target_tau_ext_rms: 0.5   # stop early once these are met (N m)
target_balance_rms: 0.5
target_inside: 0.995
inside_tolerance: 0.001   # m
progress: true
effect_steps: null        # Adam steps for conversions after an effect (null: adam_steps)
repetition_steps: 40      # Adam steps per fatigue repetition (each starts from the previous one)
