"""Per-frame balance diagnostics of a conversion run directory (written for the slope experiment).

Loads RUN_DIR's config (``.hydra/config.yaml``) and a trajectory from its ``checkpoint.pt`` (the
final ``effect``, a continuation stage ``effect_stage_K``, or ``retarget``), re-evaluates the
feasibility terms in the stage's world (for stage K of n: the effect at K/n of its strength, as the
pipeline's continuation does) and prints, per frame: the contact phase (R / L single support, DS
double support with the leading foot, flight), which sole points are in stance per foot (H heel,
M metatarsals, T toes), the ZMP's distance outside the support polygon (cm) and its component
along the walking direction (+: ahead of the polygon, -: behind it; "unloaded" where the normal
ground force is <= 1 N and the ZMP is undefined), |s| (N·m), the pulling-force
residual (N), the normal ground force (N) and the friction ratio |f_t|/f_n the ground must give.
Then a summary by phase and by the time since the phase began, and the lean still missing
(``lean_gap_cm``: the COM's ground point along gravity behind the retargeted walk's, what
``optim.lean_weight`` pulls toward).

Run:  TORCHMSK_DATA=/work/shared/data .venv/bin/python scripts/slope_diagnostics.py RUN_DIR
          [--stage effect|effect_stage_3|retarget] [--plot out.png] [--quiet]
"""
from __future__ import annotations

import argparse
import copy
from pathlib import Path

import numpy as np
import torch


UNLOADED = 1.0   # N: a normal ground force at or below this leaves the ZMP undefined


def load_run(run_dir: Path, stage: str):
    from omegaconf import OmegaConf

    from torchmsk.effects import Body, World, blend
    from torchmsk.optim.trajectory import BSplineTrajectory
    from torchmsk.pipeline import load_problem, parse_config
    from torchmsk.pipeline.stages import effect_contact

    cfg = OmegaConf.to_container(OmegaConf.load(run_dir / ".hydra" / "config.yaml"), resolve=True)
    config = parse_config(cfg)
    problem = load_problem(config)
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)["stages"]
    if stage not in state:
        raise SystemExit(f"{run_dir}/checkpoint.pt has no stage {stage!r}; it has {sorted(state)}")
    like = BSplineTrajectory.fit(problem.times, problem.q, knot_spacing=config.optim.knot_spacing)
    traj = _restore_trajectory(state[stage], like)
    model = problem.model
    base = World(model.gravity.clone(), [], problem.contact.plane, model.kinematics(problem.q[:1]))
    world, muscles = base, problem.muscles
    if stage != "retarget":
        muscles = copy.deepcopy(problem.muscles)
        world = World(model.gravity.clone(), [], base.ground, base.start)
        for e in config.effects:
            e.apply(Body(model, muscles), world)
        n = config.optim.effect_stages
        k = int(stage.rsplit("_", 1)[1]) if stage.startswith("effect_stage_") else n
        world, strength = blend(base, world, problem.muscles.strength, muscles.strength, k / n)
        muscles = copy.deepcopy(muscles)
        muscles.strength.copy_(strength)
        phases, _ = effect_contact(problem, config.optim.effect_contact, problem.footprints)  # its contact schedule
        problem.phases = phases
    return cfg, problem, traj, world, muscles, problem.phases.bool()


def _restore_trajectory(done: dict, like):
    """A finished stage's trajectory from the run's checkpoint.pt (torchmsk.pipeline.checkpoint)."""
    traj = copy.deepcopy(like)
    traj.load_state_dict(done["trajectory"])
    return traj


def evaluate(problem, traj, world, muscles, phases):
    from torchmsk.optim.feasibility import Feasibility
    feas = Feasibility(problem.model, muscles, problem.contact, gravity=world.gravity, loads=world.loads)
    with torch.no_grad():
        q, qd, qdd = traj()
        terms = feas(q, qd, qdd, phases)
    return traj.times().detach().numpy(), terms


def _phase_labels(contact: np.ndarray, foot: np.ndarray) -> list[str]:
    labels = []
    r_on, l_on = contact[:, foot == 0].any(1), contact[:, foot == 1].any(1)
    last_touch = {0: -1, 1: -1}
    for t in range(len(contact)):
        for f, on in ((0, r_on), (1, l_on)):
            if on[t] and (t == 0 or not on[t - 1]):
                last_touch[f] = t
        if r_on[t] and l_on[t]:
            lead = "R" if last_touch[0] > last_touch[1] else "L"
            labels.append(f"DS({lead} leads)")
        elif r_on[t]:
            labels.append("R single")
        elif l_on[t]:
            labels.append("L single")
        else:
            labels.append("flight")
    return labels


def _points_label(names, on_row, foot, f) -> str:
    tags = []
    for tag, key in (("H", "heel"), ("M", "meta"), ("T", ("hallux", "toe5"))):
        keys = key if isinstance(key, tuple) else (key,)
        if any(on_row[i] and foot[i] == f and names[i].startswith(keys) for i in range(len(names))):
            tags.append(tag)
    return "".join(tags) or "-"


def diagnose(run_dir: Path, stage: str = "effect", plot: str | None = None, quiet: bool = False) -> dict:
    cfg, problem, traj, world, muscles, phases = load_run(run_dir, stage)
    times, terms = evaluate(problem, traj, world, muscles, phases)
    c = problem.contact
    b = terms.balance
    plane = c.plane
    eff = cfg.get("effect") or {}
    d = torch.as_tensor(eff.get("direction", [1.0, 0.0, 0.0]), dtype=plane.normal.dtype)
    d = d - (d @ plane.normal) * plane.normal
    d = d / d.norm()
    off = (b.zmp - b.cop).detach()
    dist = off.norm(dim=-1).numpy()
    along = (off @ d).numpy()
    s = b.s.detach().norm(dim=-1).numpy()
    pull = b.force_residual.detach().norm(dim=-1).numpy()
    need = b.loads.force.sum(-2).detach()
    fn = (need @ plane.normal).numpy()
    ft = (need - (need @ plane.normal)[..., None] * plane.normal).norm(dim=-1).numpy()
    tau_ext = terms.tau_ext.detach().norm(dim=-1).numpy()
    contact = phases.numpy()
    foot = c.foot.numpy()
    names = c.names
    labels = _phase_labels(contact, foot)
    inside = (dist <= 1e-3) & contact.any(1)
    # COM relative to the polygon, along gravity, for the lean the slope needs
    com = problem.model.center_of_mass(traj()[0].detach())
    com_g = plane.project_along(com, world.gravity)
    poly_front = []
    poly_back = []
    for t in range(len(times)):
        u = (b.points[t][contact[t]].detach() @ d).numpy()
        poly_front.append(u.max() if len(u) else np.nan)
        poly_back.append(u.min() if len(u) else np.nan)
    zmp_u = (b.zmp.detach() @ d).numpy()
    comg_u = (com_g.detach() @ d).numpy()
    if not quiet:
        print(f"{'t':>6} {'phase':<12} {'R':>3} {'L':>3} {'out cm':>7} {'along cm':>8} {'|s|':>6} "
              f"{'pull N':>7} {'fn N':>6} {'ft/fn':>5} {'tauext':>6} {'back..front cm (zmp, com_g)':>28}")
        for t in range(len(times)):
            out = (f"{100 * dist[t]:7.2f} {100 * along[t]:8.2f}" if fn[t] > UNLOADED else f"{'unloaded':>16}")
            print(f"{times[t]:6.3f} {labels[t]:<12} {_points_label(names, contact[t], foot, 0):>3} "
                  f"{_points_label(names, contact[t], foot, 1):>3} {out} "
                  f"{s[t]:6.2f} {pull[t]:7.1f} {fn[t]:6.0f} {min(ft[t] / max(fn[t], 1e-9), 99.0):5.2f} {tau_ext[t]:6.2f} "
                  f"{100 * poly_back[t]:6.1f}..{100 * poly_front[t]:6.1f} "
                  f"({100 * zmp_u[t] if fn[t] > UNLOADED else float('nan'):6.1f}, {100 * comg_u[t]:6.1f})")
    # summary by phase kind and by position within the phase
    kinds = np.array([lab.split("(")[0].split()[-1] if lab != "flight" else "flight" for lab in labels])
    kinds = np.where(np.char.startswith(kinds, "DS"), "double", kinds)
    start = np.zeros(len(labels), int)
    for t in range(1, len(labels)):
        start[t] = start[t - 1] if labels[t] == labels[t - 1] else t
    end = np.zeros(len(labels), int)
    end[-1] = len(labels) - 1
    for t in range(len(labels) - 2, -1, -1):
        end[t] = end[t + 1] if labels[t] == labels[t + 1] else t
    frac = np.array([(t - start[t]) / max(end[t] - start[t], 1) for t in range(len(labels))])
    summary = {"stage": stage, "frames": len(times), "inside_fraction": float(inside.mean()),
               "balance_rms": float(np.sqrt((s ** 2).mean())),
               "force_residual_rms": float(np.sqrt((pull ** 2).mean())),
               "tau_ext_rms": float(terms.tau_ext.detach().pow(2).mean().sqrt()), "by_phase": {}}
    for kind in ("single", "double", "flight"):
        m = kinds == kind
        if not m.any():
            continue
        fail = m & ~inside
        loaded = fail & (fn > UNLOADED)
        summary["by_phase"][kind] = {
            "frames": int(m.sum()), "outside": int(fail.sum()),
            "unloaded": int((fail & (fn <= UNLOADED)).sum()),   # ZMP undefined: the ground would pull
            "mean_out_cm_loaded": float(100 * dist[loaded].mean()) if loaded.any() else 0.0,
            "max_out_cm_loaded": float(100 * dist[loaded].max()) if loaded.any() else 0.0,
            "ahead": int((fail & (along > 0)).sum()), "behind": int((fail & (along < 0)).sum()),
            "outside_early_third": int((fail & (frac < 1 / 3)).sum()),
            "outside_mid_third": int((fail & (frac >= 1 / 3) & (frac <= 2 / 3)).sum()),
            "outside_late_third": int((fail & (frac > 2 / 3)).sum()),
            "s_sq_share": float((s[m] ** 2).sum() / max((s ** 2).sum(), 1e-30)),
            "pull_frames": int((m & (pull > 1.0)).sum())}
    # the lean still missing: the COM's ground point along gravity behind (-) the retargeted walk's
    # along the model's own gravity (what optim.lean_weight pulls toward)
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)["stages"]
    if stage != "retarget" and "retarget" in state:
        ref_traj = _restore_trajectory(state["retarget"], traj)
        com_ref = problem.model.center_of_mass(ref_traj()[0].detach())
        ref_g = plane.project_along(com_ref, problem.model.gravity)
        gap = ((com_g - ref_g).detach() @ d).numpy()
        summary["lean_gap_cm"] = {"mean": float(100 * gap.mean()), "min": float(100 * gap.min()),
                                  "max": float(100 * gap.max())}
    summary["normal_force_N"] = {"min": float(fn.min()), "max": float(fn.max()), "mean": float(fn.mean())}
    loaded = fn > 0.2 * np.abs(fn).mean()
    summary["friction_ratio_max_loaded"] = float(np.max(ft[loaded] / fn[loaded])) if loaded.any() else 0.0
    if not quiet:
        import json
        print(json.dumps(summary, indent=1))
    if plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
        ax[0].fill_between(times, poly_back, poly_front, alpha=0.3, label="support polygon (along walk)")
        ax[0].plot(times, np.where(fn > UNLOADED, zmp_u, np.nan), label="ZMP")
        ax[0].plot(times, comg_u, "--", label="COM along gravity")
        ax[0].set_ylabel("m along walk")
        ax[0].legend(fontsize=8)
        ax[1].plot(times, np.where(fn > UNLOADED, 100 * dist, np.nan), label="ZMP outside (cm)")
        ax[1].plot(times, s, label="|s| (N m)")
        ax[1].legend(fontsize=8)
        ax[2].plot(times, pull, label="pull residual (N)")
        ax[2].plot(times, contact[:, foot == 0].sum(1), label="# right points")
        ax[2].plot(times, contact[:, foot == 1].sum(1), label="# left points")
        ax[2].legend(fontsize=8)
        ax[2].set_xlabel("t (s)")
        fig.savefig(plot, dpi=90)
    return summary


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--stage", default="effect")
    p.add_argument("--plot", default=None)
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(1)
    diagnose(a.run_dir, a.stage, a.plot, a.quiet)


if __name__ == "__main__":
    main()
