"""``torchmsk score``: physical-plausibility metrics of many motions, one CSV row per motion.

Inputs (files or folders of them; ``--format auto`` tells them apart): HumanML3D ``.npy`` — 263-d
features ``(T, 263)`` (de-normalised, 20 fps) or joints ``(T, 22, 3)`` (SMPL-22 order, metres,
``--up``) —, BVH files (the CMU layouts of :data:`torchmsk.adapters.skeletons.BVH_LAYOUTS`,
units found from the leg segments) and OpenSim ``.mot`` coordinates of ``--model``. Joint motions
come onto the model by :class:`~torchmsk.adapters.joints.JointsToModel`; ``.mot`` motions are on it
already. Every motion is resampled to ``--fps`` (20: HumanML3D's rate, which GMD's and EDGE's
per-frame thresholds assume) and gets every metric of :mod:`torchmsk.metrics.plausibility`: on
its joints (HumanML3D inputs against their floor y = 0; the others against their typical lowest
joint, ``ground="auto"``) and on the model (:class:`~torchmsk.PhysiologicalLoss` at its defaults,
ground level and belt speed estimated per motion).

A treadmill motion (the subject01 walk) skates at the belt's speed on the joint metrics, which
assume a still floor; the model metrics estimate the belt.

Writes ``--out``: ``metrics.csv`` (one row per motion, named by its file), ``summary.json`` (mean,
median, 5/25/75/95th percentiles per metric) and ``hist_<metric>.png``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError, MotionError
from .common import DEFAULT_MODEL

FORMATS = ("auto", "humanml3d", "joints", "bvh", "mot")
SUFFIXES = (".npy", ".bvh", ".mot")


def add_parser(sub) -> None:
    p = sub.add_parser("score", help="plausibility metrics of motions (HumanML3D, joints, BVH, .mot)",
                       description=__doc__)
    p.add_argument("paths", nargs="+", metavar="PATH", help="motion files or folders of them")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--format", choices=FORMATS, default="auto")
    p.add_argument("--fps", type=float, default=20.0, help="rate the motions are scored at (Hz; "
                   "also the rate of joints .npy files)")
    p.add_argument("--up", choices=["y", "z"], default="y", help="up axis of joints .npy files")
    p.add_argument("--model", default=DEFAULT_MODEL, help=f".osim model (default: {DEFAULT_MODEL})")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--batch", type=int, default=64, help="motions scored together (their IK in one "
                   "batch, the loss in one padded batch, whatever their lengths)")
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32",
                   help="precision of the IK and the loss (float32, the default: 1.6x faster than "
                        "float64; on the real walk and CMU motions every score within 4e-3 of "
                        "float64's, relative: effort 3e-3, tau_ext RMS 1e-3)")
    p.add_argument("--muscle-paths", choices=["exact", "polynomial"], default="exact",
                   help="muscle paths of the loss: the model's exact geometry, or polynomials fitted "
                        "around the motions' coordinates (faster; held-out errors in summary.json)")
    p.add_argument("--no-plots", action="store_true", help="skip the histogram PNGs")
    p.set_defaults(run=run)


def collect(paths: list[str]) -> list[Path]:
    """Motion files named or inside the folders named (sorted), checked to exist."""
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(f for f in p.iterdir() if f.suffix.lower() in SUFFIXES)
        elif p.is_file():
            files.append(p)
        else:
            raise ConfigError(f"{p}: no such file or folder")
    if not files:
        raise ConfigError(f"no motion files ({', '.join(SUFFIXES)}) in {paths}")
    return files


def _resample(x: np.ndarray, fps_in: float, fps: float) -> np.ndarray:
    """Linear interpolation of ``x (T, ...)`` from ``fps_in`` to ``fps`` (same start)."""
    if abs(fps_in - fps) < 1e-9:
        return x
    T = x.shape[0]
    t_out = np.arange(int(np.floor((T - 1) / fps_in * fps + 1e-9)) + 1) / fps
    flat = x.reshape(T, -1)
    t_in = np.arange(T) / fps_in
    return np.stack([np.interp(t_out, t_in, c) for c in flat.T], -1).reshape((len(t_out),) + x.shape[1:])


def read_one(path: Path, fmt: str, fps: float, up: str, model):
    """``(kind, joints (T, 22, 3) Y-up | None, q (T, n_q) | None)`` at ``fps``."""
    from ..adapters.humanml3d import FPS, features_to_joints
    from ..adapters.joints import bvh_joints, model_joints, to_y_up
    suffix = path.suffix.lower()
    if fmt == "auto":
        fmt = {".bvh": "bvh", ".mot": "mot"}.get(suffix, "npy")
    if fmt in ("npy", "humanml3d", "joints"):
        try:
            a = np.load(path)
        except (OSError, ValueError) as e:
            raise MotionError(f"{path}: not a readable .npy array ({e})") from None
        if fmt == "npy":
            fmt = ("humanml3d" if a.ndim == 2 and a.shape[-1] == 263 else
                   "joints" if a.ndim == 3 and a.shape[-2:] == (22, 3) else None)
            if fmt is None:
                raise MotionError(f"{path}: array of shape {a.shape} is neither HumanML3D features "
                                  f"(T, 263) nor SMPL-22 joints (T, 22, 3)")
        if fmt == "humanml3d":
            x = torch.as_tensor(a, dtype=model.dtype)
            if x.dim() != 2:
                raise MotionError(f"{path}: HumanML3D features must be (T, 263), got {tuple(a.shape)}")
            j = features_to_joints(x).numpy()
            return "humanml3d", torch.as_tensor(_resample(j, FPS, fps)), None
        if a.ndim != 3 or a.shape[-2:] != (22, 3):
            raise MotionError(f"{path}: joints must be (T, 22, 3), got {tuple(a.shape)}")
        j = to_y_up(torch.as_tensor(a.astype(np.float64)), up)               # given at --fps
        return "joints", j, None
    if fmt == "bvh":
        from ..io.bvh import bvh_unit_scale, read_bvh
        bvh = read_bvh(path)
        layout = {"Hips": "cmu-cgspeed", "hip": "cmu-poser"}.get(bvh.joints[0].name)
        if layout is None:
            raise MotionError(f"{path}: BVH root {bvh.joints[0].name!r} is not a known layout "
                              f"(CMU cgspeed 'Hips', CMU Poser 'hip')")
        from ..adapters.skeletons import BVH_LAYOUTS
        names = BVH_LAYOUTS[layout]
        segs = [(names["right_hip"], names["right_knee"]), (names["right_knee"], names["right_ankle"]),
                (names["left_hip"], names["left_knee"]), (names["left_knee"], names["left_ankle"])]
        ref = model_joints(model, model.default_pose()[None])[0]
        lengths = [float((ref[a] - ref[b]).norm()) for a, b in ((2, 5), (5, 8), (1, 4), (4, 7))]
        _, units = bvh_unit_scale(bvh, segs, lengths)
        j = bvh_joints(bvh, layout, units)
        return "bvh", torch.as_tensor(_resample(j, 1.0 / bvh.frame_time, fps)), None
    if fmt == "mot":
        from ..dynamics.filtering import resample_motion
        from ..io.motion import read_motion
        from ..model.coordinates import motion_coordinates
        q = motion_coordinates(resample_motion(read_motion(path), fps), model)
        return "mot", None, q
    raise ConfigError(f"unknown format {fmt!r}; one of {FORMATS}")


def score(items, model, fps: float, batch: int, progress=None, paths: str = "exact",
          info: dict | None = None) -> list[dict]:
    """Metrics of ``items`` [(name, kind, joints | None, q | None)] → one dict per motion, in order.

    Motions go in chunks of ``batch``, shortest first: a chunk's joint motions, whatever their
    lengths, are fitted by one :meth:`~torchmsk.adapters.joints.JointsToModel.fit` (all frames in
    one IK batch); the loss takes the chunk's motions of one kind (``.mot``, HumanML3D, other
    joints) in one batch padded to the longest (``lengths=``: the padding counts nowhere), the
    joint metrics those of one length together.
    ``paths="polynomial"``: every motion's IK first, then the loss on
    :class:`~torchmsk.model.polynomial_paths.PolynomialPaths` fitted around all their frames
    (faster; their held-out errors go into ``info["paths"]``)."""
    from ..adapters.joints import JointsToModel, model_joints
    from ..loss import PhysiologicalLoss
    from ..metrics.plausibility import joint_metrics, model_metrics
    # metrics need no more than 1e-4 rad (0.006°; the loss's gradients want JointsToModel's default)
    ik = JointsToModel(model, fps=fps, iterations=30, tol=1e-4)
    if paths not in ("exact", "polynomial"):
        raise ConfigError(f"paths must be 'exact' or 'polynomial', got {paths!r}")
    length = []
    for name, kind, j, q in items:
        T = len(j) if j is not None else len(q)
        if T < 3:
            raise MotionError(f"{name}: {T} frames at {fps:g} fps; at least 3 are needed")
        length.append(T)
    rows = [None] * len(items)
    order = sorted(range(len(items)), key=lambda i: length[i])
    chunks = [order[k:k + batch] for k in range(0, len(order), batch)]
    dev = model.device
    qs: dict[int, torch.Tensor] = {}

    def fit(chunk):
        fitted = [i for i in chunk if items[i][1] != "mot" and i not in qs]
        qs.update(zip(fitted, ik.fit([items[i][2] for i in fitted])))
    fitted_paths = "exact"
    if paths == "polynomial":
        from ..model.polynomial_paths import PolynomialPaths
        for chunk in chunks:
            fit(chunk)
        frames = torch.cat([qs[i] if i in qs else items[i][3].to(dev, model.dtype) for i in order])
        fitted_paths = PolynomialPaths.fit(model, around=frames[::max(1, len(frames) // 20000)])
        errs = [e for e in fitted_paths.errors.values() if isinstance(e, dict)]
        if info is not None:
            info["paths"] = {"kind": "polynomial", **{f"worst_{k}_m": max(e[k] for e in errs) for k in
                             ("length_rms", "length_max", "moment_arm_rms", "moment_arm_max")}}
    loss = PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto", paths=fitted_paths)
    for chunk in chunks:
        fit(chunk)
        groups: dict[tuple, list[int]] = {}
        for i in chunk:
            groups.setdefault((items[i][1] == "mot", items[i][1] == "humanml3d"), []).append(i)
        for (is_mot, is_h3d), part in groups.items():
            with torch.no_grad():
                q = [(items[i][3] if is_mot else qs[i]).to(dev, model.dtype) for i in part]
                lengths = torch.tensor([length[i] for i in part], device=dev)
                _, parts = loss(torch.nn.utils.rnn.pad_sequence(q, batch_first=True), fps,
                                return_parts=True, lengths=lengths)
                metrics = {key: v.tolist() for key, v in model_metrics(parts, loss.mass, lengths=lengths).items()}
                for T in sorted(set(lengths.tolist())):            # joint metrics: one length at a time
                    same = [b for b in range(len(part)) if length[part[b]] == T]
                    qT = torch.stack([q[b] for b in same])
                    if is_mot:
                        j = model_joints(model, qT)
                        err = torch.full((len(same),), float("nan"))
                    else:
                        j = torch.stack([items[part[b]][2] for b in same]).to(dev, model.dtype)
                        d = (model_joints(model, qT) - j)[..., list(_FITTED), :]
                        err = d.norm(dim=-1).pow(2).mean((-2, -1)).sqrt()
                    jm = joint_metrics(j, fps, ground=0.0 if is_h3d else "auto")
                    for k, b in enumerate(same):
                        i = part[b]
                        row = {"file": items[i][0], "format": items[i][1], "frames": T,
                               "ik_fit_mm": 1000 * float(err[k])}
                        row.update({key: float(v[k]) for key, v in jm.items()})
                        row.update({key: v[b] for key, v in metrics.items()})
                        rows[i] = row
            for i in part:
                qs.pop(i, None)
        if progress is not None:
            progress.update(len(chunk))
    return rows


_FITTED = (1, 2, 4, 5, 7, 8, 10, 11)       # hips, knees, ankles, toes: the joints with a body of their own


def summary(rows: list[dict]) -> dict:
    keys = [k for k in rows[0] if k not in ("file", "format")]
    out = {"motions": len(rows)}
    for k in keys:
        v = np.array([r[k] for r in rows], float)
        v = v[np.isfinite(v)]
        if len(v) == 0:
            continue
        p = np.percentile(v, [5, 25, 50, 75, 95])
        out[k] = {"mean": float(v.mean()), "median": float(p[2]), "p5": float(p[0]), "p25": float(p[1]),
                  "p75": float(p[3]), "p95": float(p[4]), "n": int(len(v))}
    return out


def write_outputs(rows: list[dict], out: Path, plots: bool, info: dict | None = None) -> None:
    from ..io.storage import atomic_write_text
    out.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0])
    lines = [",".join(keys)] + [",".join(str(r[k]) if isinstance(r[k], str) else f"{r[k]:.6g}" for k in keys)
                                for r in rows]
    atomic_write_text(out / "metrics.csv", "\n".join(lines) + "\n")
    atomic_write_text(out / "summary.json", json.dumps({**summary(rows), **(info or {})}, indent=2) + "\n")
    if not plots:
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    for k in keys[3:]:
        v = np.array([r[k] for r in rows], float)
        v = v[np.isfinite(v)]
        if len(v) == 0:
            continue
        fig, ax = plt.subplots(figsize=(4, 3))
        ax.hist(v, bins=min(30, max(5, len(v))))
        ax.set_xlabel(k)
        ax.set_ylabel("motions")
        fig.tight_layout()
        fig.savefig(out / f"hist_{k}.png", dpi=80)
        plt.close(fig)


def run(args) -> int:
    from ..model.model import load_model
    if not args.fps > 0:
        raise ConfigError(f"--fps must be positive, got {args.fps}")
    if args.batch < 1:
        raise ConfigError(f"--batch must be at least 1, got {args.batch}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is available")
    files = collect(args.paths)
    model = load_model(args.model).to(args.device, getattr(torch, args.dtype))
    items = []
    for f in files:
        kind, j, q = read_one(f, args.format, args.fps, args.up, model)
        items.append((f.name, kind, j, q))
    try:
        from tqdm import tqdm
        bar = tqdm(total=len(items), unit="motion", desc="score")
    except ImportError:
        bar = None
    info: dict = {}
    rows = score(items, model, args.fps, args.batch, bar, paths=args.muscle_paths, info=info)
    if bar is not None:
        bar.close()
    if "paths" in info:
        p = info["paths"]
        print(f"polynomial paths: worst held-out RMS error {1000 * p['worst_length_rms_m']:.2f} mm in length, "
              f"{1000 * p['worst_moment_arm_rms_m']:.2f} mm in moment arm (summary.json)")
    write_outputs(rows, Path(args.out), not args.no_plots, info)
    print(f"scored {len(rows)} motions -> {os.path.join(args.out, 'metrics.csv')}")
    return 0
