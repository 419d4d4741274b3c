# torchmsk convert: the paper's pipeline (Komura et al. 2001, §3): (1) retarget the captured
# motion to one the model can perform, (2) apply an effect, (3) convert again from (1).
# Every group can be swapped on the command line: torchmsk convert effect=injury effect.strength=0.2
defaults:
  - model: gait2392_subject01
  - motion: subject01_walk
  - effect: none
  - optim: default
  - render: none
  - override hydra/launcher: joblib   # multirun sweeps (-m) run in parallel processes
  - _self_

# contact and ground model (paper §6.1-6.2)
contact:
  split: zmp              # double support: zmp (follows the weight transfer) | com (the paper's rule)
  margin: 0.02            # m: the ZMP is kept this far inside the support polygon
  height_threshold: 0.04  # m above the ground (fitted to the motion's lowest contact points)
  speed_threshold: 0.6    # m/s relative to the ground (a treadmill's belt speed is estimated)
  force_threshold: 20.0   # N: with motion.external_loads (force plates) a foot is down where its plate pushes more
  ground_height: auto     # auto | a number (m along the ground normal)
  points: null            # null: the model's Delp-style feet (calcn/toes); or [{body, location: [x, y, z], foot: right|left}]

resume: true              # continue from RUN_DIR/checkpoint.pt if it exists (same config)
threads: null             # torch threads (null: torch's default)
dtype: float64

hydra:
  run:
    dir: outputs/convert/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/convert/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
  launcher:
    n_jobs: 2             # parallel conversions of a sweep (each uses `threads` torch threads)
  callbacks:
    sweep_summary:        # multirun.csv, summary.md and a plot in the sweep directory (torchmsk.sweep)
      _target_: torchmsk.sweep.SweepSummary
