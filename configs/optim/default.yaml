# spacetime optimisation (paper §7) over B-spline coefficients and end time: Adam, then
# Levenberg–Marquardt (Gauss–Newton on the squared residuals), then L-BFGS; each stops once feasible
knot_spacing: 0.05        # s between B-spline knots
adam_steps: 0             # Adam steps first (robust far from a solution; LM alone converges on the shared trials)
adam_lr: 0.002
lm_steps: 60              # Levenberg–Marquardt iterations (each: one Jacobian, a few trial steps)
lm_damping: 1.0e-3        # initial damping, relative to the Gauss–Newton diagonal
lbfgs_steps: 0
lbfgs_history: 20
footprint_weight: 1.0e5   # (N m)^2 per m^2 of stance-foot drift (and swing-foot depth below ground), per contact point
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
friction_coefficient: 0.0 # μ > 0: ground forces outside the friction cone |f_t| <= μ f_n cost like a pulling
                          # force (0: no friction limit, the paper's ground model)
lean_weight: 0.0          # (N m)^2 per m^2 of the centre of mass's ground point along the world's gravity away
                          # from the reference's along the model's own gravity (0: off; > 0 pulls toward the
                          # lean a turned gravity, a slope, needs even where the ZMP is already inside)
lean_start_steps: 0       # with lean_weight > 0: L-BFGS iterations on the kinematic terms alone (footprints,
                          # ranges, reference, accelerations, lean) before each conversion: a leaning start
# naturalness terms (0: off; each a residual block, so every optimiser sees it); J (eq. 11) stays the paper's
effort_weight: 0.0        # (N m)^2 per unit of Σ_m (f_m/F0_m)^2, the feasibility QP's muscle forces over their peak
                          # isometric forces (Crowninshield's criterion), per second; one residual column per frame
trunk_weight: 0.0         # (N m)^2 per unit^2 of the torso body's up axis away from the reference's, each against
                          # its own gravity (|difference| = 2 sin(angle/2), so ~ per rad^2 of trunk tilt), per second
comfort_weight: 0.0       # (N m)^2 per rad^2 (m^2) outside a coordinate's comfort band, per second (inside the hard
                          # range limit_weight holds)
comfort_fraction: 0.8     # the comfort band: this central fraction of each rotational coordinate's range
comfort_bands: {}         # explicit bands replacing it, degrees (m for translations), e.g.
                          # +optim.comfort_bands.lumbar_extension=[-30,10]
comfort_bands_about_mean: {}  # bands about the reference motion's mean over its frames: coordinate -> X, the
                          # band [mean - X, mean + X] (degrees, m for translations; cut to the range), e.g.
                          # +optim.comfort_bands_about_mean.lumbar_extension=15 (a coordinate takes one band)
lbfgs_max_step: 0.1       # L-BFGS: the largest change of any variable in one iteration (rad of a B-spline
                          # coefficient; translations in units of translation_scale m, the duration relative)
progress: true
checkpoint_every: 5       # LM/Adam/L-BFGS iterations between saves of the conversion in progress to RUN_DIR/checkpoint.pt
                          # (also saved on SIGTERM/SIGINT; 0: only finished stages); does not change the result
paths: exact              # muscle paths inside the optimisation: exact, or polynomial (PolynomialPaths fitted around
                          # the captured motion: smooth where conditional path points make lengths jump, and
                          # faster); the reported numbers always come from the exact paths
effect_stages: 1          # apply an effect by continuation in this many steps (e.g. 3 for a 30° slope)
effect_contact:           # the contact schedule of the conversions after an effect (default: the captured one)
  double_support_extension: 0.0   # s: at each lift-off the foot's last contact points (the trailing toes)
                                  # stay on the ground this much longer, riding with the ground from their
                                  # last footprint (a steep ascent is walked with a longer double support)
  extension_points: last          # last: only the foot's last points (trailing toes); all: every point's own
                                  # lift-off is delayed by the extension (heels and metatarsals too)
  heel_stance_fraction: 1.0       # the heel points leave the ground after this fraction of each stance of
                                  # their foot (toe support on a steep ascent; 0: forefoot only; 1: as captured)
  stance_shortening: [0.0]        # s: candidate shortenings of stance_side's stances (half at each end, the other
                                  # foot covering: its stances grow as much, double supports and cadence kept); with
                                  # several, the effect is converted on each schedule and the lowest objective among
                                  # the feasible ones is kept (a limp: less time on the weak leg), all in report.json
  stance_side: right
# overrides for the conversion after an effect and for each fatigue repetition (null: as above;
# any other setting with a +, e.g. +optim.effect.tracking_weight=1)
effect:
  adam_steps: null
  lm_steps: null
repetition:               # each repetition starts from the previous one: a few iterations do
  adam_steps: null
  lm_steps: 15
