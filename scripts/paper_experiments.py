"""The paper's experiments (§8) on the shared captured data: each one ``torchmsk convert
+experiment=NAME`` run of a config in ``configs/experiment/`` (the settings live there, not here):

- ``limp``: the subject01 walk with the right leg's muscles at 1/5 of their peak force (``effect=injury``);
- ``slope30``: the subject01 walk up a 30° slope (``effect=slope``: gravity rotated about the walking
  direction's horizontal normal);
- ``spring_kick``: the CMU 10_01 soccer kick (BVH → gait2392 by IK) with a spring pulling the kicking
  ankle toward the ground (``effect=spring``);
- ``fatigue_kick``: the same kick repeated 50 times with Giat's fatigue model (``effect=fatigue``),
  kick height and trunk sway at repetitions 1, 20 and 50.

Each run writes its run directory under ``OUT/<name>`` (resumable: run the script again and
finished stages and repetitions are kept). Then ``OUT/results.json`` and ``OUT/results.md`` (the
README's table) collect from each run's ``report.json``: J and the feasibility numbers (τ_ext RMS,
balance RMS, ZMP inside) of the retargeted and the converted motion, whether the converted one is
feasible by the converter's acceptance thresholds (τ_ext RMS <= 1 N·m, balance RMS <= 1 N·m, ZMP
inside on >= 99 % of frames; fatigue: the worst repetition), the effect's own metrics, and the
naturalness (:mod:`torchmsk.metrics.naturalness`) of the captured, base and converted motions read
back from the run directory's ``.mot`` files, with the issue #16 bands of the experiment
(``check_bands``) in the ``natural`` column. The exit status is 0 when every run is feasible and
meets its bands.

Run:  TORCHMSK_DATA=../shared/data .venv/bin/python scripts/paper_experiments.py
      [--out renders/paper_experiments] [--only limp,slope30] [--jobs 2] [-- extra overrides]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from torchmsk.data import config_dir
from torchmsk.errors import TorchmskError
from torchmsk.io.storage import atomic_write_text
from torchmsk.metrics.bands import is_feasible

PAPER_ORDER = ("limp", "slope30", "spring_kick", "fatigue_kick")   # the table's row order


def experiments() -> list[str]:
    """The experiment configs (``configs/experiment/*.yaml``), the paper's first."""
    names = sorted(p.stem for p in (config_dir() / "experiment").glob("*.yaml"))
    return [n for n in PAPER_ORDER if n in names] + [n for n in names if n not in PAPER_ORDER]


def run_one(name: str, out: Path, extra: list[str], threads: int) -> tuple[str, int, float]:
    cmd = [sys.executable, "-m", "torchmsk.cli.main", "convert", f"+experiment={name}",
           f"hydra.run.dir={out / name}", f"threads={threads}", "optim.progress=false", *extra]
    t0 = time.perf_counter()
    with open(out / f"{name}.log", "a") as log:
        log.write(" ".join(cmd) + "\n")
        log.flush()
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    return name, rc, time.perf_counter() - t0


def effect_summary(report: dict) -> str:
    """One line of the effect's own measured change (base: the retargeted motion), from what the
    report holds."""
    m = report.get("effect_metrics") or {}
    parts = []
    if "injury" in m:
        i = m["injury"]
        k = i.get("peak_right_knee_extension_moment_Nm", {})
        rom = "; ".join(f"{c.replace('_range_deg', '')} range {v['base']:.0f} → {v['effect']:.0f}°"
                        for c, v in i.items() if c.endswith("_range_deg") and c[:-len("_range_deg")].endswith("_r"))
        parts.append(f"{rom}; peak right knee extension moment {k.get('base', float('nan')):.0f} → "
                     f"{k.get('effect', float('nan')):.0f} N·m")
    for key in ("slope", "gravity"):
        if key in m:
            parts.append("; ".join(f"{k.replace('_range_deg', '')} range {v['base']:.0f} → {v['effect']:.0f}°"
                                   for k, v in m[key].items()))
    if "spring" in m:
        h = m["spring"]["min_attachment_height_m"]
        parts.append(f"lowest ankle height {h['base']:.3f} → {h['effect']:.3f} m")
    if report.get("fatigue"):
        rows = {r["repetition"]: r for r in report["fatigue"]}
        parts.append("; ".join(
            f"rep {k}: kick height {rows[k]['kick_height_m']:.3f} m, trunk sway {rows[k].get('trunk_sway_deg', float('nan')):.2f}°, "
            f"mean force scale {rows[k]['mean_force_scale']:.3f}" for k in (1, 20, 50) if k in rows))
    return "; ".join(parts)


def _contact_labels(path: Path) -> tuple:
    """(T, K) contact labels and (K,) feet (0 right, 1 left) of a ``ground.json``."""
    import torch
    doc = json.loads(path.read_text())
    if "contact" not in doc or "contact_points" not in doc:
        raise SystemExit(f"{path}: no contact labels (contact, contact_points)")
    foot = [0 if n.endswith("_r") else 1 if n.endswith("_l") else None for n in doc["contact_points"]]
    if None in foot:
        raise SystemExit(f"{path}: contact point names must end in _r or _l: {doc['contact_points']}")
    return torch.tensor(doc["contact"], dtype=torch.bool), torch.tensor(foot)


def natural(run_dir: Path, name: str) -> dict:
    """Naturalness (torchmsk.metrics.naturalness) of the captured, base (retargeted) and converted
    motions of a run directory, from its files alone, and the issue's bands for the experiment.
    The converted motion's contact schedule is its ground.json's; the captured and base motions
    have the captured one (the converter keeps it), found again from the captured motion as the
    run found it (the run's contact thresholds, ground height and ground velocity)."""
    import torch
    from omegaconf import OmegaConf

    from torchmsk.dynamics.contact import GroundContact
    from torchmsk.io.motion import read_motion
    from torchmsk.io.storage import read_storage
    from torchmsk.metrics.naturalness import EXPERIMENT_KIND, check_bands, naturalness
    from torchmsk.model.coordinates import motion_coordinates
    from torchmsk.model.model import load_model
    from torchmsk.io.rundir import read_run_dir

    run = read_run_dir(run_dir)
    model = load_model(run.model_file)
    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    kind = EXPERIMENT_KIND.get(name)
    common = dict(kind=kind, gravity=run.gravity, ground_height=float(run.info.get("ground_height", 0.0)),
                  ground_velocity=run.info.get("ground_velocity"))

    def motion(path):
        m = read_motion(path)
        return m.time, motion_coordinates(m, model)

    t_cap, q_cap = motion(run_dir / "motion_captured.mot")
    c = GroundContact(model, height_threshold=float(cfg.contact.height_threshold),
                      speed_threshold=float(cfg.contact.speed_threshold), ground_velocity=common["ground_velocity"])
    c.plane.point.copy_(common["ground_height"] * c.plane.normal)
    captured_contact = c.phases_from_motion(c.positions(model.kinematics(q_cap)), t_cap)
    g0 = dict(common, gravity=model.gravity)          # the capture and the base walk on the model's own ground
    captured = naturalness(model, t_cap, q_cap, contact=captured_contact, contact_foot=c.foot, **g0)
    t_base, q_base = motion(run_dir / "motion_original.mot")
    base = naturalness(model, t_base, q_base, contact=captured_contact, contact_foot=c.foot,
                       reference_q=q_cap, **g0)

    def converted(folder: Path) -> dict:
        t, q = motion(folder / "motion_converted.mot")
        contact, foot = _contact_labels(folder / "ground.json")
        act = None
        if (folder / "activations.sto").is_file():
            s = read_storage(folder / "activations.sto")
            cols = [s.labels.index(m) for m in model.muscle_names if m in s.labels]
            act = torch.as_tensor(s.data[:, cols])
        reference = q_cap if name == "slope30" else q_base
        return naturalness(model, t, q, contact=contact, contact_foot=foot, reference_q=reference,
                           activations=act, **common)

    reps = [converted(run.repetitions[k]) for k in sorted(run.repetitions)]
    result = converted(run_dir) if (run_dir / "motion_converted.mot").is_file() else reps[-1]
    bands = check_bands(result, name, base=base, captured=captured, repetitions=reps or None) \
        if name in EXPERIMENT_KIND else []
    return {"captured": captured, "base": base, "converted": result,
            "repetitions": dict(zip(sorted(run.repetitions), reps)),
            "bands": [{"name": n, "value": v, "band": list(b), "ok": ok} for n, v, b, ok in bands]}


def collect(out: Path, names: list[str]) -> dict:
    results = {}
    for name in names:
        path = out / name / "report.json"
        if not path.exists():
            results[name] = {"status": "missing (run failed or not finished: see the log)"}
            continue
        report = json.loads(path.read_text())
        final = report.get("effect") or report["retarget"]
        if report.get("fatigue"):
            reps = report["fatigue"]
            worst = {k: max(r[k] for r in reps) for k in ("tau_ext_rms", "balance_rms")}
            worst["zmp_inside_fraction"] = min(r["zmp_inside_fraction"] for r in reps)
            final = {**final, **{f"worst_{k}": v for k, v in worst.items()}}
            ok = is_feasible(worst)
        else:
            ok = is_feasible(final)
        try:
            nat = natural(out / name, name)
        except (TorchmskError, OSError, SystemExit) as e:   # shown in the table, the run's numbers still
            nat = {"error": f"{type(e).__name__}: {e}", "bands": []}
        results[name] = {"retarget": report["retarget"], "converted": final, "feasible": ok,
                         "natural": (False if "error" in nat else all(b["ok"] for b in nat["bands"]) if nat["bands"]
                                     else None),
                         "effect_metrics": report.get("effect_metrics"), "summary": effect_summary(report),
                         "fatigue": report.get("fatigue"), "naturalness": nat}
    return results


def _number(value) -> str:
    return "absent" if value is None else f"{value:.3g}"


def _band(lo, hi) -> str:
    return f"[{'' if lo is None else f'{lo:g}'}, {'' if hi is None else f'{hi:g}'}]"


def _natural_cell(r: dict) -> str:
    if "error" in r["naturalness"]:
        return f"not measured: {r['naturalness']['error']}"
    bands = r["naturalness"]["bands"]
    if not bands:
        return "(no bands)"
    failed = [b for b in bands if not b["ok"]]
    if not failed:
        return f"yes ({len(bands)} bands)"
    shown = "; ".join(f"{b['name']} {_number(b['value'])} ∉ {_band(*b['band'])}" for b in failed)
    return f"no: {shown}"


def table(results: dict) -> str:
    lines = ["| experiment | retarget J → (τ_ext, balance RMS N·m) | effect J initial → final | "
             "τ_ext RMS N·m | balance RMS N·m | ZMP inside | feasible | natural (issue #16 bands) | measured effect |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        if "converted" not in r:
            lines.append(f"| {name} | {r['status']} | | | | | | | |")
            continue
        a, c = r["retarget"], r["converted"]
        tau = c.get("worst_tau_ext_rms", c["tau_ext_rms"])
        bal = c.get("worst_balance_rms", c["balance_rms"])
        ins = c.get("worst_zmp_inside_fraction", c["zmp_inside_fraction"])
        worst = " (worst rep)" if "worst_tau_ext_rms" in c else ""
        lines.append(
            f"| {name} | {a['J_initial']:.3g} → {a['J_final']:.3g} ({a['tau_ext_rms']:.2f}, {a['balance_rms']:.2f}) | "
            f"{c['J_initial']:.3g} → {c['J_final']:.3g} | {tau:.2f}{worst} | {bal:.2f}{worst} | "
            f"{100 * ins:.1f} %{worst} | {'yes' if r['feasible'] else 'no'} | {_natural_cell(r)} | {r['summary']} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="renders/paper_experiments")
    ap.add_argument("--only", default=",".join(PAPER_ORDER),
                    help=f"comma-separated experiment names (default: the paper's four; all: {','.join(experiments())})")
    ap.add_argument("--jobs", type=int, default=2, help="experiments run in parallel")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per experiment")
    ap.add_argument("--collect-only", action="store_true", help="only gather finished runs' reports")
    args, extra = ap.parse_known_args()
    extra = [e for e in extra if e != "--"]
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = set(names) - set(experiments())
    if unknown:
        ap.error(f"unknown experiments {sorted(unknown)}; choose from {experiments()} (configs/experiment/)")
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
    return 0 if all(r.get("feasible") and r.get("natural") is not False for r in results.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
