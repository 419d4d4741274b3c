"""A small motion model trained with and without torchmsk.PhysiologicalLoss, measured on held-out data.

Data: windows of the shared captured trials on one body (gait2392 scaled to subject01): the
subject01 treadmill walk (IK .mot) and the Hamner subject02 treadmill run (IK .mot; its arm
columns dropped); with ``--bvh`` also the CMU start-walk-stop clips 131_01 and 131_02 (BVH,
cgspeed skeleton, brought onto the model by torchmsk's BVH IK; cached under ``--out``), left out
by default (see BVH_TRIALS). All resampled to 60 Hz and low-passed at 8 Hz, cut
into 1 s windows (60 frames). Each trial's first 75 % of frames train, the rest (at least one
window) are held out (no window crosses the split).

Model: a temporal convolutional auto-encoder over the free coordinates (normalised per
coordinate; the pelvis's horizontal position and heading relative to the window's first frame): Conv1d encoder with two stride-2 stages down to a 16-channel code at 1/4 of the frame
rate, and the mirror decoder — compression, so reconstructions are not exact and can be
physically worse than their input.

Protocol: pre-train on reconstruction (MSE) for ``--pretrain`` steps; then, from the same
weights and seed, two branches of ``--steps`` steps each: (A) reconstruction only, (B)
reconstruction + ``--weight`` × PhysiologicalLoss of the decoded motion (default options, ground
level and belt estimated per window; with ``--paths polynomial``, the default, its muscle paths are
:class:`torchmsk.PolynomialPaths` fitted around the training windows, for speed). Report, with the
exact-path loss, on the held-out windows, for the captured input and
for both branches' reconstructions: reconstruction RMS (deg over rotational coordinates, cm over
the pelvis translations), τ_ext RMS and balance RMS (N·m per actuated coordinate, with the loss's
rigid tendons and the paper's QP), foot skate (m/s RMS over contact points in contact) and the
loss value. Written to ``OUT/results.json`` and ``OUT/results.md`` (and a training-curve plot).

Run:  TORCHMSK_DATA=../shared/data .venv/bin/python scripts/train_with_loss.py [--out renders/train_with_loss]
      [--pretrain 6000] [--steps 150] [--weight 0.01] [--paths polynomial|exact] [--seed 0] [--threads 2]
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

import torchmsk
from torchmsk.io.storage import atomic_write_text

MODEL = "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
TRIALS = {
    "subject01_walk": ("mot", "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot"),
    "hamner_run": ("mot", "opensim-models/Pipelines/Hamner/outputReference/ResultsIK/subject02_running_ik.mot"),
}
# Left out of the measured run: the CMU start-walk-stop clips 131_01/02 (cgspeed skeleton). Their
# BVH IK onto gait2392 then gave implausible subtalar, mtp and hip-rotation angles (the BVH joints
# do not observe them; the cgspeed map now holds them with weak coordinate tasks), and the clips
# are crouched in the capture itself (median knee flexion 40-50°). "--bvh" adds them.
BVH_TRIALS = {
    "cmu_131_01_walk": ("bvh", "cmu-mocap/cmu_131_01_start_walk_stop.bvh"),
    "cmu_131_02_walk": ("bvh", "cmu-mocap/cmu_131_02_start_walk_stop.bvh"),
}
FPS, WINDOW, CUTOFF = 60.0, 60, 8.0


def load_trial(model, kind: str, key: str, cache: Path) -> torch.Tensor:
    """A trial's coordinates ``(T, n_q)`` at 60 Hz, low-passed."""
    if kind == "bvh":
        dest = cache / (Path(key).stem + ".mot")
        if not dest.exists():
            from torchmsk.io.bvh import read_bvh, read_bvh_map
            from torchmsk.optim.ik import run_bvh_ik
            bvh = read_bvh(key)
            res = run_bvh_ik(model, bvh, read_bvh_map("cmu_cgspeed_to_gait2392"))
            keep = slice(1, None)        # CMU's conversions open with a rest (T) pose
            torchmsk.write_motion(dest, model, res.time[keep], res.q[keep], in_degrees=True)
        motion = torchmsk.read_motion(dest)
    else:
        motion = torchmsk.read_motion(key)
    motion = torchmsk.lowpass_motion(torchmsk.resample_motion(motion, FPS), CUTOFF)
    return torchmsk.motion_coordinates(motion, model, unknown="ignore", missing="default")


class ConvAutoEncoder(nn.Module):
    """``(B, T, n)`` → ``(B, T, n)`` through a ``(B, code, T/4)`` bottleneck (T divisible by 4)."""

    def __init__(self, n: int, width: int = 128, code: int = 16):
        super().__init__()
        act = nn.GELU
        self.encoder = nn.Sequential(
            nn.Conv1d(n, width, 5, padding=2), act(),
            nn.Conv1d(width, width, 5, stride=2, padding=2), act(),
            nn.Conv1d(width, width, 5, stride=2, padding=2), act(),
            nn.Conv1d(width, code, 3, padding=1))
        self.decoder = nn.Sequential(
            nn.Conv1d(code, width, 3, padding=1), act(),
            nn.Upsample(scale_factor=2, mode="linear"), nn.Conv1d(width, width, 5, padding=2), act(),
            nn.Upsample(scale_factor=2, mode="linear"), nn.Conv1d(width, width, 5, padding=2), act(),
            nn.Conv1d(width, n, 5, padding=2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x.transpose(1, 2))).transpose(1, 2)


def split_windows(q: torch.Tensor, stride: int):
    """Training windows from the first 75 % of the frames, held-out ones from the rest — at least
    one window's worth of frames is held out, so short trials give one held-out window."""
    if q.shape[0] < 2 * WINDOW:
        raise SystemExit(f"a trial has {q.shape[0]} frames, fewer than two {WINDOW}-frame windows")
    cut = min(int(0.75 * q.shape[0]), q.shape[0] - WINDOW)
    return torchmsk.windows(q[:cut], WINDOW, stride), torchmsk.windows(q[cut:], WINDOW, WINDOW // 2)


def metrics(loss, model, q: torch.Tensor, ref: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor) -> dict:
    with torch.no_grad():
        value, parts = loss(q, fps=FPS, return_parts=True)
    m, n_act = float(model.total_mass), loss.feasibility.actuated.numel()
    d = q - ref
    contact = parts.contact
    slip = (parts.skate.sum() / contact.sum().clamp(min=1)).sqrt()
    return {"recon_rms_deg": float(d[..., rot].pow(2).mean().sqrt()) * 180 / math.pi,
            "recon_rms_cm": float(d[..., trans].pow(2).mean().sqrt()) * 100,
            "tau_ext_rms_Nm": float(parts.tau_ext.mean().sqrt()) * m / math.sqrt(n_act),
            "balance_rms_Nm": float(parts.balance.mean().sqrt()) * m / math.sqrt(3),
            "skate_rms_m_s": float(slip),
            "loss": float(value.mean())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="renders/train_with_loss")
    ap.add_argument("--pretrain", type=int, default=6000)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--weight", type=float, default=0.01, help="weight of the physiological loss")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--paths", default="polynomial", choices=["polynomial", "exact"],
                    help="muscle paths of the training loss (evaluation always uses the exact ones)")
    ap.add_argument("--bvh", action="store_true", help="also train on the CMU 131 BVH walks (see BVH_TRIALS)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    (out / "cache").mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    model = torchmsk.load_model(MODEL).float()
    free = ~(model.locked | model.dependent)
    rot = torch.tensor([c.motion_type == "rotational" for c in model.spec.coordinates]) & free
    trans = ~rot & free
    train, test, sizes, trial_of = [], [], {}, []
    trial_set = {**TRIALS, **(BVH_TRIALS if args.bvh else {})}
    for name, (kind, key) in trial_set.items():
        q = load_trial(model, kind, key, out / "cache")
        a, b = split_windows(q, stride=10)
        train.append(a)
        test.append(b)
        trial_of += [name] * len(b)
        sizes[name] = {"frames": int(q.shape[0]), "train_windows": len(a), "test_windows": len(b)}
    train, test = torch.cat(train), torch.cat(test)
    print(f"windows: {len(train)} train, {len(test)} held out ({WINDOW} frames at {FPS:g} Hz); {sizes}")

    # the network sees each window's horizontal pelvis position and heading relative to its first
    # frame (where on the floor, and facing where, a window was captured is not the motion's business)
    horizontal = torch.tensor([model.coordinate_index[c] for c in ("pelvis_tx", "pelvis_tz", "pelvis_rotation")])

    def relative(x):
        offset = torch.zeros_like(x[:, :1])
        offset[..., horizontal] = x[:, :1, horizontal]
        return x - offset, offset

    rel = relative(train)[0][..., free].reshape(-1, int(free.sum()))
    mean, std = rel.mean(0), rel.std(0).clamp(min=1e-3)

    def decode(net, x):
        """The network on normalised free coordinates; locked/dependent ones follow the model."""
        xr, offset = relative(x)
        y = xr.clone()
        y[..., free] = net((xr[..., free] - mean) / std) * std + mean
        return model.enforce_couplers(y + offset)

    loss = torchmsk.PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto")
    train_loss = loss
    if args.paths == "polynomial":
        paths = torchmsk.PolynomialPaths.fit(model, around=train)
        print(f"polynomial paths: held-out worst RMS length {1e3 * paths.worst['length_rms']:.2f} mm, "
              f"moment arm {1e3 * paths.worst['moment_arm_rms']:.2f} mm")
        train_loss = torchmsk.PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto", paths=paths)
    torch.manual_seed(args.seed)
    net = ConvAutoEncoder(int(free.sum()))
    gen = torch.Generator().manual_seed(args.seed)

    def batch():
        return train[torch.randint(len(train), (args.batch,), generator=gen)]

    def recon(net, x):
        y = decode(net, x)
        return ((y - x)[..., free] / std).pow(2).mean(), y

    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    for _ in tqdm(range(args.pretrain), desc="pre-train (reconstruction)", unit="step"):
        opt.zero_grad()
        r, _ = recon(net, batch())
        r.backward()
        opt.step()
    start = {k: v.clone() for k, v in net.state_dict().items()}
    start_opt = opt.state_dict()

    results, curves, per_trial = {}, {}, {}
    trials = {name: torch.tensor([t == name for t in trial_of]) for name in trial_set}
    for branch, w in (("reconstruction", 0.0), ("reconstruction+physiological", args.weight)):
        net.load_state_dict(start)
        opt = torch.optim.Adam(net.parameters(), lr=args.lr)
        opt.load_state_dict(start_opt)
        gen.manual_seed(args.seed + 1)
        curve = []
        t0 = time.perf_counter()
        for _ in tqdm(range(args.steps), desc=branch, unit="step"):
            opt.zero_grad()
            x = batch()
            r, y = recon(net, x)
            p = train_loss(y, fps=FPS).mean() if w > 0 else torch.zeros(())
            (r + w * p).backward()
            opt.step()
            curve.append([float(r.detach()), float(p.detach())])
        with torch.no_grad():
            y = decode(net, test)
        results[branch] = {**metrics(loss, model, y, test, rot, trans), "train_s": time.perf_counter() - t0}
        per_trial[branch] = {name: metrics(loss, model, y[sel], test[sel], rot, trans) for name, sel in trials.items()}
        curves[branch] = curve
    results["captured (held-out input)"] = metrics(loss, model, test, test, rot, trans)
    per_trial["captured (held-out input)"] = {name: metrics(loss, model, test[sel], test[sel], rot, trans)
                                              for name, sel in trials.items()}

    info = {"trials": sizes, "train_windows": len(train), "test_windows": len(test), "args": vars(args),
            "torch": torch.__version__, "threads": torch.get_num_threads(),
            "wall_s": time.perf_counter() - t_start, "results": results, "per_trial": per_trial}
    atomic_write_text(out / "results.json", json.dumps(info, indent=2) + "\n")
    cols = ["recon_rms_deg", "recon_rms_cm", "tau_ext_rms_Nm", "balance_rms_Nm", "skate_rms_m_s", "loss"]
    lines = ["| held-out windows | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for k, v in results.items():
        lines.append(f"| {k} | " + " | ".join(f"{v[c]:.3g}" for c in cols) + " |")
    lines += ["", "| τ_ext RMS N·m / balance RMS N·m per held-out trial | " + " | ".join(trial_set) + " |",
              "|---" * (len(trial_set) + 1) + "|"]
    for k, v in per_trial.items():
        lines.append(f"| {k} | " + " | ".join(f"{v[n]['tau_ext_rms_Nm']:.3g} / {v[n]['balance_rms_Nm']:.3g}"
                                           for n in trial_set) + " |")
    table = "\n".join(lines)
    atomic_write_text(out / "results.md", table + "\n")
    print(table)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
        for k, c in curves.items():
            c = np.array(c)
            ax[0].plot(c[:, 0], label=k)
            if c[:, 1].any():
                ax[1].plot(c[:, 1], label=k)
        ax[0].set(title="reconstruction (normalised MSE)", xlabel="step", yscale="log")
        ax[1].set(title="physiological loss of the output", xlabel="step", yscale="log")
        ax[0].legend(fontsize=7)
        fig.tight_layout()
        tmp = out / ".curves.png.tmp"
        fig.savefig(tmp, dpi=120, format="png")
        tmp.replace(out / "curves.png")
    except ImportError:
        print("matplotlib not installed: no plot")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
