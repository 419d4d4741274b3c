"""Pieces shared by the command-line tools: default data, model/motion loading, option parsing."""
from __future__ import annotations

import argparse
import math
import os
import sys

from ..errors import ConfigError

# The embedded default: OpenSim's gait2392 scaled to subject01, and that subject's walk.
DEFAULT_MODEL = "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
DEFAULT_MOTION = "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot"
DEFAULT_EXTERNAL_LOADS = "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_grf.xml"


def add_model_args(p: argparse.ArgumentParser, motion: bool = True) -> None:
    p.add_argument("--model", default=DEFAULT_MODEL,
                   help="OpenSim .osim model: a path or a data key under $TORCHMSK_DATA "
                        f"(default: {DEFAULT_MODEL})")
    p.add_argument("--skip", action="append", default=[], metavar="TAG",
                   help="leave out model elements with this tag instead of failing (repeatable)")
    if motion:
        p.add_argument("--motion", default=DEFAULT_MOTION,
                       help=f"OpenSim .mot/.sto coordinates (default: {DEFAULT_MOTION})")
        p.add_argument("--ignore-unknown-columns", action="store_true",
                       help="ignore motion columns that are not model coordinates")
        p.add_argument("--missing-default", action="store_true",
                       help="hold coordinates the motion lacks at their default values")


def load(args, motion: bool = True):
    from ..io.motion import read_motion
    from ..model.model import load_model
    model = load_model(args.model, skip=args.skip)
    if not motion:
        return model, None
    return model, read_motion(args.motion)


def motion_to_q(args, model, mot):
    from ..model.coordinates import motion_coordinates
    return motion_coordinates(mot, model, missing="default" if args.missing_default else "error",
                              unknown="ignore" if args.ignore_unknown_columns else "error")


def time_range(text: str | None, motion, name: str = "--time-range") -> tuple[float, float] | None:
    """``START,END`` seconds from the option ``name``: two finite numbers, start <= end, inside
    what ``motion`` covers (ConfigError naming the option otherwise; ``None`` for no option)."""
    if not text:
        return None
    start, end = float_list(text, name, 2)
    if start > end:
        raise ConfigError(f"{name} {text}: expected START,END with START <= END")
    lo, hi = float(motion.time[0]), float(motion.time[-1])
    if start < lo - 1e-6 or end > hi + 1e-6:
        raise ConfigError(f"{name} {text}: the motion {motion.where} covers {lo:g}..{hi:g} s; "
                          f"give a range inside it")
    return start, end


def float_list(text: str, name: str, n: int | None = None) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip() != ""]
    except ValueError:
        raise ConfigError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{name}: expected finite numbers, got {text!r}")
    if n is not None and len(values) != n:
        raise ConfigError(f"{name}: expected {n} comma-separated numbers, got {text!r}")
    return values


def write_traceback(tool: str) -> str:
    """Write the exception being handled to ``$TORCHMSK_LOG_DIR`` (default: the temp folder)."""
    import tempfile
    import time
    import traceback
    folder = os.environ.get("TORCHMSK_LOG_DIR") or tempfile.gettempdir()
    path = os.path.join(folder, f"torchmsk-{tool}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log")
    try:
        os.makedirs(folder, exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            f.write(f"torchmsk {' '.join(sys.argv[1:])}\n")
            traceback.print_exc(file=f)
    except OSError as e:
        return f"nowhere: cannot write {path}: {e}"
    return path


def report_internal_error(tool: str, error: BaseException) -> None:
    """A bug of ours, for the user: one line naming the error and the log holding its traceback
    (call while the exception is being handled)."""
    log = write_traceback(tool)
    print(f"torchmsk {tool}: internal error: {type(error).__name__}: {error} (full traceback in {log})",
          file=sys.stderr)
