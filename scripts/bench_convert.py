"""Benchmark: ``torchmsk convert`` with no arguments — the subject01 walk (0.5-2.5 s, 121 frames)
on gait2392 — end to end (loading, conversion, static optimisation of the result, outputs), and
whether it ends feasible: tau_ext RMS <= 1 N m, balance RMS <= 1 N m, ZMP inside the support
polygon on >= 99% of frames, J_final <= 1% of J_initial, within 2 minutes.

    TORCHMSK_DATA=../shared/data python scripts/bench_convert.py [--threads N] [OVERRIDES...]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    out = Path(tempfile.mkdtemp()) / "run"
    cmd = [sys.executable, "-m", "torchmsk", "convert", f"hydra.run.dir={out}", "optim.progress=false",
           *([f"threads={args.threads}"] if args.threads else []), *args.overrides]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t0
    r = json.loads((out / "report.json").read_text())
    ok = (r["tau_ext_rms"] <= 1 and r["balance_rms"] <= 1 and r["zmp_inside_fraction"] >= 0.99
          and r["J_final"] <= 0.01 * r["J_initial"] and wall <= 120)
    print(f"torchmsk convert (subject01 walk, {r['frames']} frames): {wall:.1f} s wall "
          f"(conversion {r['retarget']['wall_s']:.1f} s, {r['iterations']} iterations)")
    print(f"  J {r['J_initial']:.4g} -> {r['J_final']:.4g} ({100 * r['J_final'] / r['J_initial']:.3f}%), "
          f"tau_ext RMS {r['tau_ext_rms']:.3f} N m (max {r['tau_ext_max']:.2f}), balance RMS "
          f"{r['balance_rms']:.3f} N m, ZMP inside {100 * r['zmp_inside_fraction']:.1f}% of frames")
    print("  feasible within 2 minutes:", "yes" if ok else "NO")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
