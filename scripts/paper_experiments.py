"""The paper's experiments (§8) on the shared captured data, each a ``torchmsk convert`` run.

- limp: the subject01 walk with the right leg's muscles at 1/5 of their peak force (``effect=injury``);
- slope: the subject01 walk up a 30° slope (``effect=slope``: gravity rotated about the walking
  direction's horizontal normal);
- spring: the CMU 10_01 soccer kick (BVH → gait2392 by IK) with a spring pulling the kicking
  ankle toward the ground (``effect=spring``);
- fatigue: the same kick repeated 50 times with Giat's fatigue model (``effect=fatigue``),
  kick height and trunk sway at repetitions 1, 20 and 50.

The kick window (``configs/motion/kick_10.yaml``) is the kick itself: from the plant of the
support (left) foot to the landing of the kicking foot.

Each run writes its run directory under ``OUT/<name>`` (resumable: run the script again and
finished stages and repetitions are kept). Then ``OUT/results.json`` and ``OUT/results.md`` (the
README's table) collect, per experiment: J and the feasibility numbers (τ_ext RMS, balance RMS,
ZMP inside) of the retargeted and the converted motion, whether the converted one is feasible by
the converter's acceptance thresholds (τ_ext RMS <= 1 N·m, balance RMS <= 1 N·m, ZMP inside on
>= 99 % of frames), and the effect's own metrics.

Run:  TORCHMSK_DATA=../shared/data .venv/bin/python scripts/paper_experiments.py
      [--out renders/paper_experiments] [--only limp,slope] [--jobs 2] [-- extra overrides]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from torchmsk.io.storage import atomic_write_text

KICK = ["motion=kick_10"]          # its default window is the kick itself (configs/motion/kick_10.yaml)
LONG = ["optim.effect.lm_steps=120", "+optim.effect.lbfgs_steps=100"]  # an effect moves the motion
# further than retargeting does; L-BFGS continues where Levenberg–Marquardt stops at a kink
EXPERIMENTS = {
    "limp": ["effect=injury", "effect.strength=0.2", "effect.side=right", *LONG],
    # 30° from a level walk in one go ends in a local minimum: continuation in 3° stages, every
    # contact point's lift-off held 0.1 s longer (support further back on the trailing foot), a
    # friction cone μ = 1 (scripts/slope_diagnostics.py shows the failing frames); L-BFGS only
    # diverges here, so LM alone. The body must lean ahead of its feet by about COM height × tan θ:
    # the lean term (the COM's ground point along gravity where the level walk had it) and, before
    # each stage, a kinematic leaning start. Exact muscle paths: the lean takes the trunk and
    # ankles outside the range the polynomial paths are fitted to (there they report the
    # converted walk feasible, the exact paths then give τ_ext RMS 10.8 N·m at 21°)
    "slope": ["effect=slope", "effect.angle_deg=30", "optim.effect_stages=10", "optim.paths=exact",
              "optim.effect_contact.double_support_extension=0.1", "optim.effect_contact.extension_points=all",
              "+optim.effect.friction_coefficient=1.0", "+optim.effect.lean_weight=1000",
              "+optim.effect.lean_start_steps=100"],
    # a 100 N/m band, in four continuation stages, on smooth polynomial muscle paths (with the exact
    # ones, or in two stages, Levenberg–Marquardt stalls at τ_ext RMS 1.7 N·m; 300 N/m: 5 N·m)
    "spring": [*KICK, "effect=spring", "effect.stiffness=100", "optim.effect_stages=4", "optim.paths=polynomial", *LONG],
    # smooth polynomial muscle paths inside the optimisation: on the exact ones Levenberg–Marquardt
    # stalls where gait2392's iliacus/psoas conditional path points make lengths jump
    "fatigue": [*KICK, "effect=fatigue", "effect.repetitions=50", "effect.save=[1,20,50]", "optim.paths=polynomial"],
}
FEASIBLE = {"tau_ext_rms": 1.0, "balance_rms": 1.0, "zmp_inside_fraction": 0.99}


def feasible(r: dict) -> bool:
    return (r["tau_ext_rms"] <= FEASIBLE["tau_ext_rms"] and r["balance_rms"] <= FEASIBLE["balance_rms"]
            and r["zmp_inside_fraction"] >= FEASIBLE["zmp_inside_fraction"])


def run_one(name: str, out: Path, extra: list[str], threads: int) -> tuple[str, int, float]:
    cmd = [sys.executable, "-m", "torchmsk.cli.main", "convert", f"hydra.run.dir={out / name}",
           *EXPERIMENTS[name], f"threads={threads}", "optim.progress=false", *extra]
    t0 = time.perf_counter()
    with open(out / f"{name}.log", "a") as log:
        log.write(" ".join(cmd) + "\n")
        log.flush()
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    return name, rc, time.perf_counter() - t0


def effect_summary(name: str, report: dict) -> str:
    """One line of the effect's own measured change (base: the retargeted motion)."""
    m = report.get("effect_metrics", {})
    if name == "limp":
        i = m["injury"]
        k = i.get("peak_right_knee_extension_moment_Nm", {})
        rom = "; ".join(f"{c.replace('_range_deg', '')} range {v['base']:.0f} → {v['effect']:.0f}°"
                        for c, v in i.items() if c.endswith("_range_deg") and c[:-len("_range_deg")].endswith("_r"))
        return (f"{rom}; peak right knee extension moment {k.get('base', float('nan')):.0f} → "
                f"{k.get('effect', float('nan')):.0f} N·m")
    if name == "slope":
        s = m["slope"]
        return "; ".join(f"{k.replace('_range_deg', '')} range {v['base']:.0f} → {v['effect']:.0f}°" for k, v in s.items())
    if name == "spring":
        h = m["spring"]["min_attachment_height_m"]
        return f"lowest ankle height {h['base']:.3f} → {h['effect']:.3f} m"
    if name == "fatigue":
        rows = {r["repetition"]: r for r in report.get("fatigue", [])}
        parts = [f"rep {k}: kick height {rows[k]['kick_height_m']:.3f} m, trunk sway {rows[k].get('trunk_sway_deg', float('nan')):.2f}°, "
                 f"mean force scale {rows[k]['mean_force_scale']:.3f}" for k in (1, 20, 50) if k in rows]
        return "; ".join(parts)
    return ""


def collect(out: Path, names: list[str]) -> dict:
    results = {}
    for name in names:
        path = out / name / "report.json"
        if not path.exists():
            results[name] = {"status": "missing (run failed or not finished: see the log)"}
            continue
        report = json.loads(path.read_text())
        final = report.get("effect") or report["retarget"]
        if name == "fatigue" and report.get("fatigue"):
            reps = report["fatigue"]
            worst = {k: max(r[k] for r in reps) for k in ("tau_ext_rms", "balance_rms")}
            worst["zmp_inside_fraction"] = min(r["zmp_inside_fraction"] for r in reps)
            final = {**final, **{f"worst_{k}": v for k, v in worst.items()}}
            ok = feasible(worst)
        else:
            ok = feasible(final)
        results[name] = {"retarget": report["retarget"], "converted": final, "feasible": ok,
                         "effect_metrics": report.get("effect_metrics"), "summary": effect_summary(name, report),
                         "fatigue": report.get("fatigue")}
    return results


def table(results: dict) -> str:
    lines = ["| experiment | retarget J → (τ_ext, balance RMS N·m) | effect J initial → final | "
             "τ_ext RMS N·m | balance RMS N·m | ZMP inside | feasible | measured effect |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        if "converted" not in r:
            lines.append(f"| {name} | {r['status']} | | | | | | |")
            continue
        a, c = r["retarget"], r["converted"]
        tau = c.get("worst_tau_ext_rms", c["tau_ext_rms"])
        bal = c.get("worst_balance_rms", c["balance_rms"])
        ins = c.get("worst_zmp_inside_fraction", c["zmp_inside_fraction"])
        worst = " (worst rep)" if "worst_tau_ext_rms" in c else ""
        lines.append(
            f"| {name} | {a['J_initial']:.3g} → {a['J_final']:.3g} ({a['tau_ext_rms']:.2f}, {a['balance_rms']:.2f}) | "
            f"{c['J_initial']:.3g} → {c['J_final']:.3g} | {tau:.2f}{worst} | {bal:.2f}{worst} | "
            f"{100 * ins:.1f} %{worst} | {'yes' if r['feasible'] else 'no'} | {r['summary']} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="renders/paper_experiments")
    ap.add_argument("--only", default=",".join(EXPERIMENTS), help="comma-separated experiment names")
    ap.add_argument("--jobs", type=int, default=2, help="experiments run in parallel")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per experiment")
    ap.add_argument("--collect-only", action="store_true", help="only gather finished runs' reports")
    args, extra = ap.parse_known_args()
    extra = [e for e in extra if e != "--"]
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = set(names) - set(EXPERIMENTS)
    if unknown:
        ap.error(f"unknown experiments {sorted(unknown)}; choose from {list(EXPERIMENTS)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.collect_only:
        with ThreadPoolExecutor(args.jobs) as pool:
            for name, rc, wall in pool.map(lambda n: run_one(n, out, extra, args.threads), names):
                print(f"{name}: {'done' if rc == 0 else f'FAILED (exit {rc}, see {out / name}.log)'} in {wall:.0f} s",
                      flush=True)
    results = collect(out, names)
    atomic_write_text(out / "results.json", json.dumps(results, indent=2) + "\n")
    md = table(results)
    atomic_write_text(out / "results.md", md + "\n")
    print(md)
    return 0 if all(r.get("feasible") for r in results.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
