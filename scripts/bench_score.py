"""Throughput of ``torchmsk score`` and the cost of ``PhysiologicalLoss.from_joints``.

Fixed workload, gait2392 scaled to subject01 (23 coordinates, 92 muscles), default loss options:

1. **Scoring**: ``--motions`` (default 64) SMPL-22 joint motions of HumanML3D length (196 frames at
   20 fps), windows of the CMU 131 start-walk-stop / hop clips long enough (cgspeed BVH, 120 → 20 fps)
   at shifted starts, scored as ``torchmsk score`` scores them (:func:`torchmsk.cli.score.score`:
   JointsToModel IK, every joint metric, the loss's model metrics) in batches of ``--batch``;
   motions per second (the HumanML3D test split is 4,384 motions), and the IK's share (the same
   chunks through ``JointsToModel.fit``); at ``--score-dtype`` (default float32, ``torchmsk
   score``'s default ``--dtype``).
2. **from_joints vs coordinates**: forward + backward of ``PhysiologicalLoss.from_joints`` on
   B = 64 windows × T = 60 frames of the same joints (20 fps; IK to 1e-7, exact and Gauss–Newton
   Hessians in the backward) against the coordinate-input loss on the IK's coordinates of the
   same windows (the peer, in the same run): the ratio.

Run:  TORCHMSK_DATA=../shared/data .venv/bin/python scripts/bench_score.py [--threads 2]
      [--device cuda] [--score-dtype float64] [--dtype float32] [--motions 64] [--batch 64] [--repeats 3]
(``--dtype``: the from_joints comparison's, default float64.)
On CUDA (``--device cuda``, or ``auto`` when a GPU is present) the device is printed with the numbers.
"""
from __future__ import annotations

import argparse
import time

import torch

import torchmsk
from torchmsk.adapters.joints import JointsToModel, bvh_joints
from torchmsk.cli.score import score
from torchmsk.io.bvh import read_bvh

MODEL = "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
CLIPS = [f"cmu-mocap/cmu_131_0{k}_start_{w}_stop.bvh" for k, w in ((1, "walk"), (2, "walk"), (3, "hop"))]


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def motions(n: int, frames: int) -> list[torch.Tensor]:
    """``n`` (frames, 22, 3) joint windows of the CMU clips at 20 fps."""
    clips = []
    for c in CLIPS:
        b = read_bvh(torchmsk.resolve(c))
        step = int(round(1.0 / (20.0 * b.frame_time)))
        j = torch.as_tensor(bvh_joints(b, "cmu-cgspeed", 0.0254 / 0.45)[::step])
        if len(j) >= frames:                        # 131_01 has 166 frames at 20 fps
            clips.append(j)
    if not clips:
        raise SystemExit(f"no clip has {frames} frames at 20 fps")
    out = []
    for i in range(n):
        j = clips[i % len(clips)]
        room = len(j) - frames
        start = (i // len(clips)) * 7 % (room + 1)
        out.append(j[start:start + frames])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--dtype", default="float64", choices=["float32", "float64"],
                    help="precision of the from_joints comparison")
    ap.add_argument("--score-dtype", default="float32", choices=["float32", "float64"],
                    help="precision of the scoring (torchmsk score --dtype; default its default)")
    ap.add_argument("--motions", type=int, default=64)
    ap.add_argument("--frames", type=int, default=196)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--windows", type=int, default=64, help="B of the from_joints comparison")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dev = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                       "cpu" if args.device == "auto" else args.device)
    dtype = getattr(torch, args.dtype)
    model = torchmsk.load_model(MODEL).to(dev, dtype)
    where = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU, {args.threads} threads"
    print(f"device: {where}; scoring in {args.score_dtype}, from_joints in {args.dtype}")

    # 1. scoring throughput
    ms = motions(args.motions, args.frames)
    score_model = torchmsk.load_model(MODEL).to(dev, getattr(torch, args.score_dtype))
    items = [(f"m{i}", "joints", j.to(score_model.dtype), None) for i, j in enumerate(ms)]

    def best_of(fn, repeats=args.repeats):
        fn()                                                                  # warm-up
        sync(dev)
        t = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            sync(dev)
            t = min(t, time.perf_counter() - t0)
        return t

    best = best_of(lambda: score(items, score_model, 20.0, args.batch))
    # the same chunks' IK alone (what score runs first on each chunk of --batch motions)
    ik = JointsToModel(score_model, fps=20.0, iterations=30, tol=1e-4)
    joints = [j for _, _, j, _ in items]
    t_ik = best_of(lambda: [ik.fit(joints[k:k + args.batch]) for k in range(0, len(joints), args.batch)], 1)
    rate = len(items) / best
    print(f"score ({args.score_dtype}): {len(items)} motions x {args.frames} frames in {best:.2f} s "
          f"= {rate:.1f} motions/s "
          f"(IK {t_ik:.2f} s of it, the loss and metrics the rest); "
          f"HumanML3D test split (4,384 motions): {4384 / rate / 60:.1f} min")

    # 2. from_joints forward+backward vs the coordinate-input loss, B = --windows (64), T = 60
    win = torch.stack([ms[i % len(ms)][(i // len(ms)) * 3:(i // len(ms)) * 3 + 60]
                       for i in range(args.windows)]).to(dev, dtype)
    jl = torchmsk.PhysiologicalLoss.from_joints(model, fps=20.0, iterations=30, tol=1e-7)
    with torch.no_grad():
        q = jl.ik(win)
        contact = jl(win, return_parts=True)[1].contact
    coord = jl.loss

    def fb_joints():
        x = win.clone().requires_grad_()
        jl(x, contact=contact).sum().backward()
        sync(dev)

    def fb_coords():
        y = q.clone().requires_grad_()
        coord(y, 20.0, contact=contact).sum().backward()
        sync(dev)

    def ik_forward():
        with torch.no_grad():
            jl.ik(win)

    t_c = best_of(fb_coords)
    t_f = best_of(ik_forward)
    for hessian in ("exact", "gauss-newton"):
        jl.ik.hessian = hessian
        t_j = best_of(fb_joints)
        print(f"forward+backward, B = {args.windows}, T = 60: from_joints ({hessian} Hessian) {t_j:.2f} s "
              f"(its IK forward {t_f:.2f} s), coordinate loss {t_c:.2f} s: ratio {t_j / t_c:.2f}")


if __name__ == "__main__":
    main()
