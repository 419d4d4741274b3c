"""Shared plumbing for the benchmarks: timing, and running the OpenSim peer in the same run.

OpenSim 4.6 (``pip install opensim==4.6``) often lives in its own environment. A benchmark calls
:func:`run_peer` with a function name of its own module: the function runs in this interpreter if
it imports ``opensim``, else in ``--opensim-python`` as a child process (same script, JSON back).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def best_of(fn, repeats: int) -> float:
    """The fastest of ``repeats`` wall-clock runs of ``fn()`` (after one warm-up), seconds."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def add_peer_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--opensim-python", default=None, help="a python with opensim==4.6 installed")
    ap.add_argument("--peer", default=None, help=argparse.SUPPRESS)   # child mode: function name


def child_main(module, args) -> bool:
    """In child mode, run the named peer function with JSON kwargs from the env and print JSON."""
    if not args.peer:
        return False
    kwargs = json.loads(os.environ["BENCH_PEER_KWARGS"])
    print(json.dumps(getattr(module, args.peer)(**kwargs)))
    return True


def run_peer(script: str, args, name: str, **kwargs) -> dict | None:
    """Run peer function ``name`` of ``script`` with OpenSim; None if OpenSim is unavailable."""
    try:
        import opensim  # noqa: F401
        import importlib.util
        spec = importlib.util.spec_from_file_location("bench_peer", script)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return getattr(mod, name)(**kwargs)
    except ImportError:
        if not args.opensim_python:
            return None
    env = dict(os.environ, BENCH_PEER_KWARGS=json.dumps(kwargs))
    out = subprocess.run([args.opensim_python, script, "--peer", name], env=env,
                         capture_output=True, text=True)
    if out.returncode != 0:
        sys.stderr.write(out.stderr)
        raise RuntimeError(f"OpenSim peer {name} failed")
    return json.loads(out.stdout.strip().splitlines()[-1])


def configure_analyze_tool(tool, *, name: str, model: str, force_sets: list[str], external_loads: str,
                           coordinates: str, lowpass: float, t0: float, t1: float, out: str):
    """Set an ``opensim.AnalyzeTool`` (run in the OpenSim interpreter) to analyse ``coordinates``
    on ``model`` with extra force sets (residuals, reserves) appended and ``external_loads``,
    over [t0, t1], results into ``out``."""
    import opensim as osim
    tool.setName(name)
    tool.setModelFilename(model)
    files = osim.ArrayStr()
    for f in force_sets:
        files.append(f)
    tool.setForceSetFiles(files)
    tool.setReplaceForceSet(False)
    tool.setExternalLoadsFileName(external_loads)
    tool.setCoordinatesFileName(coordinates)
    tool.setLowpassCutoffFrequency(lowpass)
    tool.setInitialTime(t0)
    tool.setFinalTime(t1)
    tool.setResultsDir(out)
    return tool
