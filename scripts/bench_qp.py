"""Throughput of the feasibility QP solver (torchmsk.optim.qp.solve_box_lsq) vs scipy.

Fixed workload: ``--frames`` (default 10 000) random moment-arm-like frames with n_q = 23 dofs and
n_m = 92 muscles (each muscle crosses 1–3 dofs, arms ~N(0, 0.03) m, f_max ~ U(100, 3000) N,
f_min ~ U(0, 0.1) f_max, τ ~ N(0, 30) N·m). The peer, ``scipy.optimize.lsq_linear(method='bvls')``
(one frame per call, as a per-frame solver would be used), is timed on ``--scipy-frames`` of the
same frames in the same run; the table gives frames/s and the ratio to scipy, plus the largest
relative difference of the optimal value from scipy's on those frames.

Rows: cold solve (float64, and float32), warm start from the previous solution after a small
change of τ and A (what successive spacetime-optimisation steps see), the backward pass of
the value and residual, and a solve followed by one backward pass per residual column through
the same graph (how the converter's Gauss–Newton system is built; the face operators are
factorised once per graph).

Options: ``--feasible F`` makes a fraction F of the frames feasible (τ = A f, f inside the box;
the gait2392 loss's leg blocks are ~90 % feasible), ``--certify`` adds the cold solves with
``certify_feasible=True``.

Run:  .venv/bin/python scripts/bench_qp.py [--frames 10000] [--device cpu|cuda] [--threads 2]
      [--feasible 0.9] [--certify] [--no-jacobian]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.optimize import lsq_linear

from torchmsk.optim.qp import solve_box_lsq


def instances(n: int, n_q: int, n_m: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    crossed = torch.randint(1, 4, (n, 1, n_m), generator=g)
    rank = torch.rand(n, n_q, n_m, generator=g).argsort(dim=1).argsort(dim=1)
    A = torch.randn(n, n_q, n_m, generator=g, dtype=torch.float64) * 0.03 * (rank < crossed)
    upper = 100 + 2900 * torch.rand(n, n_m, generator=g, dtype=torch.float64)
    lower = 0.1 * torch.rand(n, n_m, generator=g, dtype=torch.float64) * upper
    tau = 30 * torch.randn(n, n_q, generator=g, dtype=torch.float64)
    return A, tau, lower, upper


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_time(fn, repeat: int, device: torch.device):
    out, best = None, float("inf")
    for _ in range(repeat):
        sync(device)
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        best = min(best, time.perf_counter() - t0)
    return best, out


def scipy_solve(A, tau, lower, upper):
    values = []
    for a, t, lo, up in zip(A.numpy(), tau.numpy(), lower.numpy(), upper.numpy()):
        sol = lsq_linear(a, t, bounds=(lo, up), method="bvls", tol=1e-14, lsq_solver="exact")
        values.append(2.0 * sol.cost)
    return np.asarray(values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--n-q", type=int, default=23)
    parser.add_argument("--n-m", type=int, default=92)
    parser.add_argument("--scipy-frames", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: leave)")
    parser.add_argument("--certify", action="store_true",
                        help="also time the cold solves with certify_feasible=True (feasible frames leave early)")
    parser.add_argument("--feasible", type=float, default=0.0,
                        help="fraction of frames made feasible (τ = A f with f inside the bounds; the "
                             "gait2392 loss's windows are ~90 %% feasible per leg)")
    parser.add_argument("--no-jacobian", dest="jacobian", action="store_false",
                        help="skip the row timing a solve plus one backward pass per residual column")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    A, tau, lower, upper = instances(args.frames, args.n_q, args.n_m)
    if args.feasible > 0:   # τ = A f for f uniform in the box on the first part of the frames
        k_f = int(round(args.feasible * args.frames))
        f = lower[:k_f] + torch.rand(lower[:k_f].shape, generator=torch.Generator().manual_seed(2),
                                     dtype=lower.dtype) * (upper[:k_f] - lower[:k_f])
        tau[:k_f] = (A[:k_f] @ f[..., None])[..., 0]
    g = torch.Generator().manual_seed(1)
    tau2 = tau + 0.3 * torch.randn(tau.shape, generator=g, dtype=tau.dtype)
    A2 = A * (1 + 1e-3 * torch.randn(A.shape, generator=g, dtype=A.dtype))

    k = min(args.scipy_frames, args.frames)
    t0 = time.perf_counter()
    ref = scipy_solve(A[:k], tau[:k], lower[:k], upper[:k])
    scipy_fps = k / (time.perf_counter() - t0)
    ref_scale = (tau[:k] ** 2).sum(-1).numpy()

    rows = []

    def report(name, seconds, res, n=args.frames, compare=True):
        fps = n / seconds
        err = "-"
        if compare:
            v = res.value[:k].detach().double().cpu().numpy()
            err = f"{np.max(np.abs(v - ref) / np.maximum(ref, 1e-12 * ref_scale)):.1e}"
        it = res.iterations.double()
        rows.append((name, f"{seconds:.3f}", f"{fps:,.0f}", f"{fps / scipy_fps:.1f}",
                     f"{it.mean():.1f} / {int(it.max())}", f"{res.converged.double().mean():.4f}", err))

    for dtype in (torch.float64, torch.float32):
        inputs = [t.to(device=device, dtype=dtype) for t in (A, tau, lower, upper)]
        seconds, res = best_time(lambda: solve_box_lsq(*inputs, on_fail="ignore"), args.repeat, device)
        report(f"cold {str(dtype)[6:]}", seconds, res)
        if args.certify:
            seconds, certified = best_time(
                lambda: solve_box_lsq(*inputs, on_fail="ignore", certify_feasible=True), args.repeat, device)
            report(f"cold {str(dtype)[6:]}, certify_feasible", seconds, certified)
        if dtype == torch.float64:
            x_prev = res.x
            moved = [t.to(device=device, dtype=dtype) for t in (A2, tau2, lower, upper)]
            seconds, res = best_time(lambda: solve_box_lsq(*moved, on_fail="ignore"), args.repeat, device)
            report("cold float64, moved", seconds, res, compare=False)
            seconds, res = best_time(
                lambda: solve_box_lsq(*moved, x0=x_prev, on_fail="ignore"), args.repeat, device)
            report("warm float64, moved", seconds, res, compare=False)

            grad_inputs = [t.clone().requires_grad_() for t in inputs]
            res = solve_box_lsq(*grad_inputs, on_fail="ignore")
            seconds, _ = best_time(lambda: torch.autograd.grad(
                res.value.sum(), grad_inputs, retain_graph=True), args.repeat, device)
            report("backward (V only)", seconds, res, compare=False)
            # through a fresh graph each time: the residual's backward factorises the face
            # operators once per graph (later passes through the same graph reuse them)
            seconds = float("inf")
            for _ in range(args.repeat):
                fresh = solve_box_lsq(*grad_inputs, on_fail="ignore")
                t, _ = best_time(lambda: torch.autograd.grad(
                    fresh.value.sum() + fresh.residual.sum(), grad_inputs), 1, device)
                seconds = min(seconds, t)
            report("backward (V and r)", seconds, res, compare=False)
            if args.jacobian:
                def jacobian():     # Gauss–Newton: one backward pass per residual column
                    fresh = solve_box_lsq(*grad_inputs, on_fail="ignore")
                    for i in range(args.n_q):
                        torch.autograd.grad(fresh.residual[:, i].sum(), grad_inputs, retain_graph=True)
                seconds, _ = best_time(jacobian, args.repeat, device)
                report(f"solve + {args.n_q} r-column bwd", seconds, res, compare=False)

    header = ("solver", "seconds", "frames/s", "x scipy", "iters mean/max", "converged",
              "max rel ΔV")
    rows.append((f"scipy bvls ({k} frames)", f"{k / scipy_fps:.3f}", f"{scipy_fps:,.0f}", "1.0",
                 "-", "-", "-"))
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    print(f"{args.frames} frames, n_q={args.n_q}, n_m={args.n_m}, device={device}, "
          f"torch threads={torch.get_num_threads()}, torch {torch.__version__}")
    for r in [header] + rows:
        print("  ".join(str(c).rjust(w) for c, w in zip(r, widths)))


if __name__ == "__main__":
    main()
