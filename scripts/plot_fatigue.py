"""Plot Giat's fatigue model (paper Appendix 3, Figure 9) and a repeated-kick fatigue history.

Writes ``renders/fatigue_giat.png`` with three panels:
  (a) normalised CE force f^N_pH (eq. 19) in the fatigue phase, a = 1 from the fresh state;
  (b) f^N_pH in the recovery phase: rest after (a), and eq. 17 from its own start t = 0;
  (c) 50 repetitions of a 1.5 s kick (a = 0.8 for 0.3 s, rest otherwise, sampled at 100 Hz):
      pH and force scale across repetitions, with the 3CC-r capacity 1 - M_F for comparison.

Run: ``.venv/bin/python scripts/plot_fatigue.py [--out renders/fatigue_giat.png]``
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchmsk.muscle.fatigue import GiatFatigue, ThreeCompartmentFatigue  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def kick_activation(n_kicks: int = 50, period: float = 1.5, on: float = 0.3, level: float = 0.8,
                    rate_hz: float = 100.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample times (T,) and activation (T, 1) of a repeated kick."""
    steps_per_kick = round(period * rate_hz)
    times = torch.arange(n_kicks * steps_per_kick + 1, dtype=torch.float64) / rate_hz
    phase = torch.remainder(torch.arange(times.shape[0]), steps_per_kick)
    activation = torch.where(phase < round(on * rate_hz), level, 0.0).to(torch.float64)
    return times, activation[:, None]


def per_repetition(model: GiatFatigue, n_kicks: int, period: float, on: float, level: float, rate_hz: float):
    """pH after each kick when each repetition is integrated on its own and the state carried over."""
    times, activation = kick_activation(1, period, on, level, rate_hz)
    ph = model.initial_state(dtype=torch.float64)
    ends = []
    for _ in range(n_kicks):
        ph = model.integrate(ph, times, activation)[-1]
        ends.append(ph)
    return torch.stack(ends)


def main(out: Path) -> None:
    giat = GiatFatigue(1)
    fresh = giat.initial_state(dtype=torch.float64)

    t_fatigue = torch.linspace(0.0, 200.0, 401, dtype=torch.float64)
    ph_fatigue = giat.integrate(fresh, t_fatigue, torch.ones(401, 1, dtype=torch.float64))[:, 0]
    t_recovery = torch.linspace(0.0, 2500.0, 501, dtype=torch.float64)
    ph_recovery = giat.rest(ph_fatigue[-1:].expand(501).clone(), t_recovery)
    ph_eq17 = giat.recovery_curve(t_recovery)

    n_kicks, period, on, level, rate_hz = 50, 1.5, 0.3, 0.8, 100.0
    times, activation = kick_activation(n_kicks, period, on, level, rate_hz)
    start = time.process_time()
    ph_kicks = giat.integrate(fresh, times, activation)[:, 0]
    giat_cpu = time.process_time() - start
    three = ThreeCompartmentFatigue(1)
    start = time.process_time()
    capacity = three.force_scale(three.integrate(three.initial_state(dtype=torch.float64), times, activation))[:, 0]
    three_cpu = time.process_time() - start
    kick_ends = per_repetition(giat, n_kicks, period, on, level, rate_hz)[:, 0]
    one_run_ends = ph_kicks[round(period * rate_hz)::round(period * rate_hz)]
    print(f"kicks: {times.shape[0]} samples; Giat {giat_cpu:.2f} s CPU, 3CC-r {three_cpu:.2f} s CPU; "
          f"per-repetition vs one run, max |ΔpH| = {(kick_ends - one_run_ends).abs().max():.2e}")
    print(f"after {n_kicks} kicks: pH {ph_kicks[-1]:.4f}, force scale {giat.force_scale(ph_kicks[-1]):.4f}, "
          f"3CC-r capacity {capacity[-1]:.4f}")

    fig = plt.figure(figsize=(12, 8), constrained_layout=True)
    grid = fig.add_gridspec(3, 2, height_ratios=[1.0, 0.7, 0.7])
    ax = fig.add_subplot(grid[0, 0])
    ax.plot(t_fatigue, giat.force_scale(ph_fatigue), color="C3")
    ax.set(title="(a) fatigue phase, a = 1 from the fresh state", xlabel="time (s)",
           ylabel="normalised force $f^N_{pH}$", ylim=(0, 1.05))
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(grid[0, 1])
    ax.plot(t_recovery, giat.force_scale(ph_recovery), color="C0", label="rest after (a)")
    ax.plot(t_recovery, giat.force_scale(ph_eq17), color="C0", ls="--", alpha=0.6, label="eq. 17 from t = 0")
    ax.axhline(float(giat.force_scale(torch.tensor(giat.constants["d1"] + giat.constants["d2"]))),
               color="0.5", lw=0.8, ls=":", label="recovery asymptote $d_1 + d_2$")
    ax.set(title="(b) recovery phase (a = 0)", xlabel="time (s)", ylabel="normalised force $f^N_{pH}$",
           ylim=(0, 1.05))
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(grid[1, :])
    ax.plot(times, ph_kicks, color="C2", lw=1.0)
    ax.plot(times[round(period * rate_hz)::round(period * rate_hz)], kick_ends, "k.", ms=3,
            label="state carried repetition by repetition")
    ax.set(title=f"(c) {n_kicks} kicks: a = {level} for {on} s every {period} s (100 Hz samples)",
           ylabel="pH")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    twin = fig.add_subplot(grid[2, :], sharex=ax)
    twin.plot(times, giat.force_scale(ph_kicks), color="C3", lw=1.0, label="Giat force scale $f^N_{pH}$")
    twin.plot(times, capacity, color="C4", lw=1.0, ls="--", label="3CC-r capacity $1 - M_F$ (defaults)")
    twin.set(xlabel="time (s)", ylabel="force scale", ylim=(0.8, 1.005))
    twin.legend(loc="upper right")
    twin.grid(alpha=0.3)
    act_axis = twin.twinx()
    act_axis.fill_between(times, 0, activation[:, 0], step="post", color="0.5", alpha=0.35, lw=0)
    act_axis.set(ylim=(0, 4), yticks=[0, level], ylabel="activation")
    fig.suptitle("Giat's pH fatigue model (Komura et al. 2001, Appendix 3, Table 1)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "renders" / "fatigue_giat.png")
    main(parser.parse_args().out)
