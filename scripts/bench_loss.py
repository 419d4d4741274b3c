"""Forward + backward time of torchmsk.PhysiologicalLoss, batched vs a naive per-frame loop.

Fixed workload: gait2392 (subject01, 23 coordinates, 92 muscles), ``--batch`` (default 64) windows
of ``--frames`` (default 60) frames cut from the subject01 walk (resampled to 60 Hz, low-passed at
6 Hz), ground level and belt speed estimated per window ("auto"), default loss options (rigid
tendons, the paper's exact QP). The peer, in the same run: the same per-frame computation (the
loss's :class:`~torchmsk.optim.feasibility.Feasibility` on one frame, with the same q̇, q̈ and
contact labels, then its backward) in a Python loop over ``--loop-frames`` frames; the ratio is
per frame. The two agree on the τ_ext part to round-off (printed). With ``--paths polynomial``
(default: both, in the same run) the loss uses :class:`torchmsk.PolynomialPaths` fitted around the
walk instead of the exact path geometry; its fit time and the loss values' difference are printed.
With ``--compile`` (default on) the polynomial-path loss is timed once more with ``compile=True``
(its hot functions through ``torch.compile``, :mod:`torchmsk.compiling`); the first call's time
(compiling; much shorter once inductor's on-disk cache holds the kernels) is printed.

Run:  TORCHMSK_DATA=../shared/data .venv/bin/python scripts/bench_loss.py [--dtype float32]
      [--device cuda] [--threads 2] [--paths exact|polynomial|both] [--no-compile] [--profile]
"""
from __future__ import annotations

import argparse
import time

import torch

import torchmsk
from torchmsk.loss import finite_differences

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_loss(loss, x, device, repeats: int, profile: bool):
    """Best forward+backward and forward-only times over ``repeats`` (after a warm-up), and the
    per-sample loss values."""
    def step():
        x.grad = None
        value = loss(x, fps=60.0)
        value.sum().backward()
        sync(device)
        return value.detach()

    def forward():
        with torch.no_grad():
            loss(x, fps=60.0)
        sync(device)

    values = step()
    best_fb, best_f = float("inf"), float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        step()
        best_fb = min(best_fb, time.perf_counter() - t0)
        t0 = time.perf_counter()
        forward()
        best_f = min(best_f, time.perf_counter() - t0)
    if profile:
        import cProfile
        import pstats
        pr = cProfile.Profile()
        pr.enable()
        step()
        pr.disable()
        pstats.Stats(pr).sort_stats("cumulative").print_stats(25)
        print_regions(loss, step, repeats)
    return best_fb, best_f, values


def print_regions(loss, step, repeats: int) -> None:
    """Forward time of each stage of the loss (grad enabled) and the backward pass as a whole,
    best of ``repeats`` forward+backward runs (the stages' functions wrapped with timers)."""
    import sys
    feas = loss.feasibility
    times: dict[str, float] = {}

    def timed(name, fn):
        def run(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            times[name] = times.get(name, 0.0) + time.perf_counter() - t0
            return out
        return run

    module = sys.modules[type(feas).__module__]
    patched = [(feas, "_kinematics"), (feas, "_body_wrenches"), (feas, "_generalized_forces"),
               (feas.model if feas.paths is None else feas.paths, "muscle_kinematics"),
               (feas.muscles, "bounds_and_fibers"), (module, "solve_box_lsq")]
    if feas.contact is not None:
        patched.append((feas.contact, "balance"))
    # (object, name, original, whether the object itself holds it (else a method of its class))
    saved = [(obj, name, getattr(obj, name), name in vars(obj)) for obj, name in patched]
    saved.append((loss, "forward", loss.forward, False))
    for obj, name, fn, _ in saved:
        setattr(obj, name, timed("forward (all)" if obj is loss else name.strip("_"), fn))
    best = None
    try:
        for _ in range(max(1, repeats)):
            times.clear()
            t0 = time.perf_counter()
            step()
            total = time.perf_counter() - t0
            if best is None or total < best[0]:
                best = (total, dict(times))
    finally:
        for obj, name, fn, own in saved:
            setattr(obj, name, fn) if own else delattr(obj, name)
    total, parts = best
    forward = parts.pop("forward (all)")
    print(f"stages (forward, grad enabled; best of {max(1, repeats)}): "
          + ", ".join(f"{k} {v:.3f} s" for k, v in sorted(parts.items(), key=lambda kv: -kv[1]))
          + f"; forward {forward:.3f} s, backward {total - forward:.3f} s, forward+backward {total:.3f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--loop-frames", type=int, default=60)
    ap.add_argument("--tendon", default="rigid", choices=["rigid", "elastic"])
    ap.add_argument("--paths", default="both", choices=["exact", "polynomial", "both"])
    ap.add_argument("--no-compile", dest="compile", action="store_false",
                    help="skip the timing with compile=True")
    ap.add_argument("--profile", action="store_true", help="print the forward+backward's top functions")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device, dtype = torch.device(args.device), getattr(torch, args.dtype)

    model = torchmsk.load_model(PIPE + "OutputReference/subject01_simbody.osim").to(device, dtype)
    motion = torchmsk.read_motion(PIPE + "subject01_walk1_ik.mot")
    q = torchmsk.motion_coordinates(torchmsk.lowpass_motion(torchmsk.resample_motion(motion, 60.0), 6.0), model)
    starts = [(7 * i) % (q.shape[0] - args.frames) for i in range(args.batch)]
    batch = torch.stack([q[s:s + args.frames] for s in starts])
    loss = torchmsk.PhysiologicalLoss(model, tendon=args.tendon, ground_height="auto",
                                      ground_velocity="auto")
    kinds = ["exact", "polynomial"] if args.paths == "both" else [args.paths]
    if args.compile and "polynomial" in kinds:
        kinds.append("polynomial+compile")
    print(f"workload: gait2392 subject01, {model.n_q} coordinates, {len(model.muscle_names)} muscles; "
          f"B={args.batch} windows x T={args.frames} frames = {args.batch * args.frames} frames; "
          f"{args.dtype} on {device} (torch {torch.__version__}, {torch.get_num_threads()} threads), "
          f"{args.tendon} tendons")

    x = batch.clone().requires_grad_()
    best_fb = None
    values = {}
    for kind in kinds:
        if kind == "polynomial":
            t0 = time.perf_counter()
            paths = torchmsk.PolynomialPaths.fit(model, around=q)
            print(f"polynomial paths fitted around the walk in {time.perf_counter() - t0:.1f} s; held-out "
                  f"worst RMS length {1e3 * paths.worst['length_rms']:.2f} mm, moment arm "
                  f"{1e3 * paths.worst['moment_arm_rms']:.2f} mm")
            fn = torchmsk.PhysiologicalLoss(model, tendon=args.tendon, ground_height="auto",
                                            ground_velocity="auto", paths=paths)
        elif kind == "polynomial+compile":
            fn = torchmsk.PhysiologicalLoss(model, tendon=args.tendon, ground_height="auto",
                                            ground_velocity="auto", paths=paths, compile=True)
            t0 = time.perf_counter()
            with torch.no_grad():
                fn(x, fps=60.0)
            sync(device)
            print(f"compile=True: first call (compiling) {time.perf_counter() - t0:.1f} s")
        else:
            fn = loss
        fb, f, values[kind] = time_loss(fn, x, device, args.repeats, args.profile)
        n = args.batch * args.frames
        label = "polynomial paths, compile=True" if kind == "polynomial+compile" else f"{kind} paths"
        print(f"torchmsk batched, {label}: forward+backward {fb:.3f} s ({args.batch / fb:.1f} windows/s, "
              f"{1e3 * fb / n:.3f} ms/frame); forward alone (no grad) {f:.3f} s")
        if kind == "exact":
            best_fb = fb
        if (args.batch, args.frames, device.type) == (64, 60, "cpu"):
            print(f"goal: B=64, T=60 forward+backward <= 0.5 s on 2 CPU cores: "
                  f"{'met' if fb <= 0.5 else 'not met'} ({fb:.2f} s, {label})")
    def differ(a, b):
        return 100 * float(((values[a] - values[b]).abs() / values[b].abs()).max())
    if {"polynomial", "exact"} <= set(values):
        print(f"polynomial vs exact paths: loss values differ by at most {differ('polynomial', 'exact'):.2f} %")
    if {"polynomial", "polynomial+compile"} <= set(values):
        print(f"compile=True vs eager: loss values differ by at most {differ('polynomial+compile', 'polynomial'):.2g} %")
    if best_fb is None:
        return

    # the peer: the same per-frame computation in a loop
    with torch.no_grad():
        _, parts = loss(batch, fps=60.0, return_parts=True)
    qe = model.enforce_couplers(batch)
    qd, qdd = finite_differences(qe, 1.0 / 60.0)
    frames = [(b, t) for b in range(args.batch) for t in range(args.frames)][:args.loop_frames]
    feas = loss.feasibility
    t0 = time.perf_counter()
    loop_tau = []
    for b, t in frames:
        qi = qe[b, t:t + 1].clone().requires_grad_()
        terms = feas(qi, qd[b, t:t + 1], qdd[b, t:t + 1], parts.contact[b, t:t + 1], warm_start=False)
        value = terms.integrand().sum()
        value.backward()
        loop_tau.append(float((terms.tau_ext.detach() ** 2).sum()) / float(model.total_mass) ** 2)
    sync(device)
    per_frame_loop = (time.perf_counter() - t0) / len(frames)
    got = torch.tensor([float(parts.tau_ext[b, t]) for b, t in frames])
    diff = float((got - torch.tensor(loop_tau)).abs().max())
    print(f"naive per-frame loop ({len(frames)} frames, forward+backward each): "
          f"{1e3 * per_frame_loop:.2f} ms/frame  (tau_ext part max |diff| vs batched {diff:.2e})")
    print(f"ratio: batched (exact paths) is {per_frame_loop / (best_fb / n):.0f}x faster per frame")


if __name__ == "__main__":
    main()
