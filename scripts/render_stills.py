"""README stills (and small GIFs) of run directories, into ``renders/``.

For each RUN_DIR it writes ``OUT/<name>.png``: one labelled side-by-side frame (original |
converted, muscles coloured by activation, contacts / support polygon / ZMP / GRFs drawn), at
``--time`` seconds of the video clock, or with ``--time peak`` at the frame where the converted
motion's mean muscle activation is highest (the middle frame without activations). With ``--gif``
also ``OUT/<name>.gif``, the whole comparison at 320x240, 10 frames/s. Fatigue runs (with
``repetitions/``) get ``OUT/<name>_repetitions.png`` (repetitions 1 / 20 / 50, coloured by fatigue).

Run (the demo run directory comes from scripts/make_demo_run.py):

    TORCHMSK_DATA=/work/shared/data .venv/bin/python scripts/make_demo_run.py outputs/demo_subject01
    TORCHMSK_DATA=/work/shared/data .venv/bin/python scripts/render_stills.py outputs/demo_subject01 \\
        --name subject01_walk --time peak --gif
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from torchmsk.io.rundir import read_run_dir
from torchmsk.render.video import VideoSettings, render_still, render_video


def peak_time(run) -> float | None:
    """Video-clock time of the converted motion's highest mean activation, or None."""
    act = run.activations
    if act is None or run.converted is None:
        return None
    t = act.time[int(np.nanargmax(np.nanmean(act.data, axis=1)))]
    return float(t - run.converted.time[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="RUN_DIR")
    ap.add_argument("--out", default="renders", help="output folder (default renders/)")
    ap.add_argument("--name", default=None, help="file stem (one run only; default: the folder name)")
    ap.add_argument("--time", default="middle", help="seconds, 'peak' or 'middle'")
    ap.add_argument("--gif", action="store_true", help="also a 320x240 GIF of the whole comparison")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    out = Path(args.out)
    settings = VideoSettings(width=args.width, height=args.height)
    for path in args.runs:
        run = read_run_dir(path)
        stem = args.name if (args.name and len(args.runs) == 1) else run.path.name
        time = {"middle": None, "peak": peak_time(run)}.get(args.time)
        if args.time not in ("middle", "peak"):
            time = float(args.time)
        if run.converted is not None:
            print("wrote", render_still(run, out / f"{stem}.png", settings, time=time))
            if args.gif:
                small = replace(settings, width=320, height=240, fps=10.0, samples=4)
                print("wrote", render_video(run, out / f"{stem}.gif", small))
        if run.repetitions:
            reps = tuple(n for n in (1, 20, 50) if n in run.repetitions) or tuple(sorted(run.repetitions)[:3])
            s = replace(settings, layout="repetitions", repetitions=reps, color_by="fatigue")
            print("wrote", render_still(run, out / f"{stem}_repetitions.png", s, time=time))


if __name__ == "__main__":
    main()
