"""``torchmsk muscles``: musculotendon lengths and moment arms over a motion (OpenSim's
MuscleAnalysis), one CSV row per (frame, muscle): ``time, muscle, mt_length`` and one moment-arm
column per model coordinate (metres, OpenSim's sign r = -dl/dq). The coordinates are used as in the
file, unfiltered."""
from __future__ import annotations

import io

import numpy as np
import torch

from ..errors import ConfigError, MotionError
from .common import add_model_args, float_list, load, motion_to_q


def add_parser(sub) -> None:
    p = sub.add_parser("muscles", help="musculotendon lengths and moment arms over a motion",
                       description=__doc__)
    add_model_args(p)
    p.add_argument("--times", default=None,
                   help="comma-separated times: use the frames nearest to them (default: all frames)")
    p.add_argument("--out", required=True, help="output CSV")
    p.add_argument("--chunk", type=int, default=512, help="frames per batch")
    p.set_defaults(run=run)


def run(args) -> int:
    from tqdm import tqdm

    from ..io.storage import atomic_write_text
    model, mot = load(args)
    q = motion_to_q(args, model, mot)
    time = mot.time
    if args.chunk < 1:
        raise ConfigError(f"--chunk {args.chunk}: must be at least 1 frame")
    if args.times:
        try:
            idx = mot.nearest_frames(float_list(args.times, "--times"))
        except MotionError as e:
            raise ConfigError(f"--times {args.times}: {e}") from None
        q, time = q[idx], time[idx]
    lengths, arms = [], []
    with torch.no_grad():
        for start in tqdm(range(0, len(q), args.chunk), desc="muscles", unit="batch",
                          disable=len(q) <= args.chunk):
            l, r = model.moment_arms(q[start:start + args.chunk])
            lengths.append(l)
            arms.append(r)
    l = torch.cat(lengths).cpu().numpy()                  # (T, M)
    r = torch.cat(arms).cpu().numpy()                     # (T, M, n_q)
    T, M = l.shape
    buf = io.StringIO()
    buf.write(",".join(["time", "muscle", "mt_length", *model.coordinate_names]) + "\n")
    names = np.array(model.muscle_names)
    numbers = np.concatenate([l[..., None], r], axis=-1).reshape(T * M, -1)
    times = np.repeat(time, M)
    muscles = np.tile(names, T)
    for t, name, row in zip(times, muscles, numbers):
        buf.write(f"{t:.6g},{name}," + ",".join(f"{v:.10g}" for v in row) + "\n")
    atomic_write_text(args.out, buf.getvalue())
    print(f"wrote {T} frames x {M} muscles to {args.out}")
    return 0
