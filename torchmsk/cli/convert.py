"""``torchmsk convert [OVERRIDES]``: the paper's motion conversion as a Hydra experiment.

With no arguments it converts the subject01 walk on gait2392 (the embedded default). Everything is
a Hydra override: ``torchmsk convert effect=injury effect.strength=0.2``, ``motion=kick_10
effect=fatigue``, sweeps with ``-m``: ``torchmsk convert -m effect=injury,slope`` (parallel
processes through Hydra's joblib launcher; ``hydra/launcher=slurm`` for a SLURM cluster, see
``configs/hydra/launcher/slurm.yaml``). ``torchmsk convert --help`` lists the config groups, ``--cfg
job`` prints the composed config. Results go to Hydra's run directory (``hydra.run.dir=...``);
running again into a directory that holds a ``checkpoint.pt`` resumes it.
"""
from __future__ import annotations

import argparse
import sys

from ..data import config_dir


def add_parser(sub) -> None:
    p = sub.add_parser("convert", help="convert a motion (Hydra experiment; OVERRIDES as key=value)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                       add_help=False)
    p.add_argument("overrides", nargs=argparse.REMAINDER, help="Hydra overrides and flags")
    p.set_defaults(run=run)


def run(args) -> int:
    import hydra
    from hydra.core.hydra_config import HydraConfig

    from .. import pipeline
    from ..errors import TorchmskError

    status = {"code": 0}

    @hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="convert")
    def _main(cfg) -> None:
        out = HydraConfig.get().runtime.output_dir
        try:
            report = pipeline.run(cfg, out)
        except TorchmskError as e:
            print(f"torchmsk convert: error: {e}", file=sys.stderr)
            status["code"] = 1
            return
        keys = ("J_initial", "J_final", "tau_ext_rms", "balance_rms", "zmp_inside_fraction", "wall_s")
        print("converted: " + ", ".join(f"{k}={report[k]:.4g}" for k in keys) + f"  ->  {out}")

    argv = sys.argv
    sys.argv = ["torchmsk convert", *args.overrides]
    try:
        _main()
    finally:
        sys.argv = argv
    return status["code"]
