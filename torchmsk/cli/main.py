"""The ``torchmsk`` command: OpenSim-like analysis tools and the experiment runner."""
from __future__ import annotations

import argparse
import sys

from ..errors import TorchmskError
from . import convert, ik, inspect_model, inverse_dynamics, muscles, render, scale, score, static_optimization
from .common import report_internal_error

TOOLS = [convert, inspect_model, muscles, scale, ik, inverse_dynamics, static_optimization, render, score]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchmsk", description=__doc__)
    sub = p.add_subparsers(dest="tool", metavar="TOOL")
    for tool in TOOLS:
        tool.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = parser()
    if argv[:1] == ["convert"]:  # Hydra reads its own flags (-m, --help, --cfg job, ...), not argparse
        args = argparse.Namespace(tool="convert", run=convert.run, overrides=argv[1:])
    else:
        args = p.parse_args(argv)
    if not getattr(args, "run", None):
        p.print_help()
        return 2
    try:
        return int(args.run(args) or 0)
    except TorchmskError as e:
        print(f"torchmsk {args.tool}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except Exception as e:      # a bug of ours: one line for the user, the traceback in a log file
        report_internal_error(args.tool, e)
        return 1


if __name__ == "__main__":
    sys.exit(main())
