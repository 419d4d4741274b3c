"""``torchmsk convert [OVERRIDES]``: the paper's motion conversion as a Hydra experiment.

With no arguments it converts the subject01 walk on gait2392 (the embedded default). Everything is
a Hydra override: ``torchmsk convert effect=injury effect.strength=0.2``, ``motion=kick_10
effect=fatigue``; a paper experiment in one: ``torchmsk convert +experiment=slope30`` (``limp``,
``spring_kick``, ``fatigue_kick``: ``configs/experiment/``). Sweeps with ``-m``/``--multirun``:
``torchmsk convert -m effect=injury effect.strength=0.2,0.4,0.6`` (parallel processes through
Hydra's joblib launcher; ``hydra/launcher=slurm`` for a SLURM cluster, see
``configs/hydra/launcher/slurm.yaml``); the sweep directory then holds ``multirun.csv`` and
``summary.md`` (one row per job, failed jobs with their error) and, when one override varies
numerically, a plot of the results against it (:mod:`torchmsk.sweep`). ``torchmsk convert --help``
lists the config groups, ``--cfg job`` prints the composed config and runs nothing. Results go to
Hydra's run directory (``hydra.run.dir=...``); running again into a directory that holds a
``checkpoint.pt`` resumes it. The exit status is non-zero when the run, or any job of a sweep,
failed.
"""
from __future__ import annotations

import argparse
import os
import sys

from ..data import config_dir
from ..errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser("convert", help="convert a motion (Hydra experiment; OVERRIDES as key=value)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                       add_help=False)
    p.add_argument("overrides", nargs=argparse.REMAINDER, help="Hydra overrides and flags")
    p.set_defaults(run=run)


def run(args) -> int:
    import hydra

    status = {"code": 0}

    @hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="convert")
    def _main(cfg) -> None:
        status["code"] = _job(cfg)

    argv = sys.argv
    sys.argv = ["torchmsk convert", *hydra_argv(args.overrides)]
    try:
        _main()   # Hydra's own errors and a sweep with failed jobs exit (SystemExit) from here
    except ValueError as e:  # Hydra's check of its flags (e.g. -m with --cfg) runs outside its reporting
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        raise ConfigError(f"{' '.join(args.overrides)}: {e}") from None
    finally:
        sys.argv = argv
    return status["code"]


def hydra_argv(tokens: list[str]) -> list[str]:
    """The command line with Hydra's flags (and their values) before the overrides: Hydra's parser
    (argparse) takes its overrides as one run of positionals, so ``effect=injury -m x=1,2`` would
    leave ``x=1,2`` unrecognised. A token starting with ``-`` that is no Hydra flag stays a flag,
    for Hydra to reject by name."""
    from hydra._internal.utils import get_args_parser

    options = get_args_parser()._option_string_actions
    flags, overrides = [], []
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        i += 1
        if not tok.startswith("-"):
            overrides.append(tok)
            continue
        flags.append(tok)
        action = options.get(tok)          # "--cfg=job" carries its value; unknown flags none
        if action is None or action.nargs == 0 or i >= len(tokens):
            continue
        if action.nargs is None or (action.nargs == "?" and action.choices and tokens[i] in action.choices):
            flags.append(tokens[i])
            i += 1
    return flags + overrides


def _job(cfg) -> int:
    """One conversion into Hydra's output directory: 0, or 1 when it failed. In a sweep every
    failure is written to the job's ``error.txt`` (the sweep summary lists it) and the sweep goes
    on; a single run lets an unexpected exception propagate."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from .. import pipeline
    from ..errors import TorchmskError
    from ..sweep import write_job_error
    from .common import report_internal_error

    hc = HydraConfig.get()
    out = hc.runtime.output_dir
    try:
        report = pipeline.run(cfg, out)
    except Exception as e:
        if hc.mode == RunMode.MULTIRUN:
            write_job_error(out, e)
        elif not isinstance(e, TorchmskError):   # a bug of ours: one line, the traceback in a log
            report_internal_error("convert", e)
            return 1
        print(f"torchmsk convert: error: {e}", file=sys.stderr)
        return 1
    keys = ("J_initial", "J_final", "tau_ext_rms", "balance_rms", "zmp_inside_fraction", "wall_s")
    print("converted: " + ", ".join(f"{k}={report[k]:.4g}" for k in keys) + f"  ->  {out}")
    return 0
