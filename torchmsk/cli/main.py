"""The ``torchmsk`` command: OpenSim-like analysis tools and the experiment runner."""
from __future__ import annotations

import argparse
import os
import sys

from ..errors import TorchmskError
from . import convert, ik, inspect_model, inverse_dynamics, muscles, render, scale, score, static_optimization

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
        log = _write_traceback(args.tool)
        print(f"torchmsk {args.tool}: internal error: {type(e).__name__}: {e} (full traceback in {log})",
              file=sys.stderr)
        return 1


def _write_traceback(tool: str) -> str:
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


if __name__ == "__main__":
    sys.exit(main())
