"""Every throughput benchmark of issue #19 on one device in one short run, plus the loss's memory.

Rows (all on ``--device``; the full sizes, ``--quick`` in brackets — CI runs that on a CPU):

- ``loss``: :class:`torchmsk.PhysiologicalLoss` forward+backward on gait2392 (subject01 scaled
  model), float32, B windows of T = 60 [20] frames of the subject01 walk (60 Hz, 6 Hz low-pass;
  the windows of scripts/bench_loss.py), ground level and belt speed "auto", B = 64, 256, 1024,
  4096 [2, 4]; two settings: ``defaults`` (exact paths, eager) and ``fastest`` (polynomial paths
  fitted around the walk, ``compile=True``: the fastest setting BENCHMARKS.md documents; its
  first call at each B, which compiles, is reported apart). Windows per second, and the peak
  memory of one more call (CUDA max allocated on a GPU, resident memory on a CPU); a larger B whose
  memory, extrapolated from the smaller B's per frame, would pass 80 % of what is available is
  not run (an error row says so).
- ``inverse_dynamics``: Newton–Euler of the walk's states with its measured ground reactions
  (6 Hz, 0.5–2.5 s, float64: the tool's defaults), tiled to T = 10 000 [300] frames; frames/s.
- ``inverse_kinematics``: :func:`torchmsk.optim.ik.run_ik` of the walk's markers (0.5–2.5 s)
  with ``subject01_Setup_IK.xml``'s weights, tiled to T frames; frames/s and the marker RMS.
- ``static_optimization``: OpenSim's formulation (92 muscles, the weak pelvis residuals, the
  model's reserves) of the walk's states and inverse-dynamics torques, tiled to T frames; frames/s.
- ``convert``: :func:`torchmsk.pipeline.run` of the default config (subject01 walk, 0.5–2.5 s
  [0.5–1.0 s], Levenberg–Marquardt) bounded to 5 [1] iterations, end to end; seconds. The pipeline
  has no device setting: it runs under ``with torch.device(DEVICE)`` (the default device of
  its factory calls).
- ``memory``: the ``defaults`` loss's forward+backward at B = 64 and 1024 [2 and 8], each in a
  fresh child process: the peak resident memory above the process's resident memory just before
  the call (Linux ``/proc/self/status`` VmHWM, reset by ``/proc/self/clear_refs``) and, on CUDA,
  ``torch.cuda.max_memory_allocated`` above the memory allocated before it; bytes per frame
  (B·T) at both B and their ratio (1 when the cost grows linearly in B·T).

Every timing is best and median of ``--repeats`` after a warm-up, each ended by
``torch.cuda.synchronize``. A row that fails (out of memory, an operation the device lacks) is
recorded with its error and the run goes on; the exit status is then 1. With ``--audit`` the
loss, ID, IK, SO and the conversion are run once more at the quick sizes under
:func:`benchlib.device_audit`, which lists the source lines that would mix devices, make tensors
off the model's device, or read values back to the host, were the model on a GPU (see :func:`audit`).

    TORCHMSK_DATA=/path/to/shared/data python scripts/bench_gpu.py --device cuda --out gpu.json
    TORCHMSK_DATA=/path/to/shared/data python scripts/bench_gpu.py --device cpu --quick --out cpu.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback

sys.path.insert(0, os.path.dirname(__file__))
import benchlib  # noqa: E402

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"
MODEL = PIPE + "OutputReference/subject01_simbody.osim"
SIZES = {
    "full": dict(loss_batches=[64, 256, 1024, 4096], loss_frames=60, frames=10_000,
                 memory_batches=[64, 1024], convert_iterations=5, convert_end=2.5),
    "quick": dict(loss_batches=[2, 4], loss_frames=20, frames=300, memory_batches=[2, 8],
                  convert_iterations=1, convert_end=1.0),
}
# row fields that may be 0: a converged conversion's costs; a loss call's peak above the memory the
# process already held (its allocator may reuse what the repeats before it freed)
NONNEGATIVE = ("J_initial", "J_final", "tau_ext_rms", "peak_bytes", "peak_bytes_per_frame")
TARGETS = {"loss": ("windows/s", 10_000), "inverse_dynamics": ("frames/s", 1e6)}   # on one H100-class GPU


def resolve_device(name: str):
    """``torch.device`` of ``--device``; a CUDA request without a usable GPU exits with a message."""
    import torch
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise SystemExit(f"bench_gpu: --device {name!r} is not a device torch knows ({e})")
    if device.type not in ("cpu", "cuda"):
        raise SystemExit(f"bench_gpu: --device must be cpu or cuda[:N], got {name!r}")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            built = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
            raise SystemExit(f"bench_gpu: --device {name} asked for, but no CUDA device is available "
                             f"(torch {torch.__version__}, {built}; torch.cuda.is_available() is False)")
        index = device.index or 0
        if index >= torch.cuda.device_count():
            raise SystemExit(f"bench_gpu: --device {name}: no such CUDA device "
                             f"({torch.cuda.device_count()} visible)")
        device = torch.device("cuda", index)
    return device


def device_info(device) -> dict:
    """What the run ran on: the device's name, torch, CUDA runtime and driver versions, threads."""
    import torch
    info = {"device": str(device), "torch": torch.__version__, "python": platform.python_version(),
            "threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count()}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        info.update(name=torch.cuda.get_device_name(device), cuda_runtime=torch.version.cuda,
                    memory_bytes=p.total_memory, capability=f"{p.major}.{p.minor}",
                    driver=_nvidia_driver())
    else:
        info["name"] = _cpu_name()
    return info


def _nvidia_driver() -> str:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=30)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip().splitlines()[0]
        return f"unknown (nvidia-smi exit {out.returncode})"
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"unknown (nvidia-smi: {e})"


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# ---- workloads ----

def walk_q(model):
    """The subject01 walk's coordinates ``(T, n_q)`` at 60 Hz, low-passed at 6 Hz, on the model's
    device and dtype."""
    import torchmsk
    motion = torchmsk.read_motion(PIPE + "subject01_walk1_ik.mot")
    return torchmsk.motion_coordinates(torchmsk.lowpass_motion(torchmsk.resample_motion(motion, 60.0), 6.0),
                                       model)


def build_loss(model, setting: str, q):
    """The loss of a setting: ``defaults`` or ``fastest`` (polynomial paths around ``q``, compiled)."""
    import torchmsk
    kw = dict(ground_height="auto", ground_velocity="auto")
    if setting == "defaults":
        return torchmsk.PhysiologicalLoss(model, **kw), {}
    t0 = time.perf_counter()
    paths = torchmsk.PolynomialPaths.fit(model, around=q)
    fit = time.perf_counter() - t0
    return torchmsk.PhysiologicalLoss(model, paths=paths, compile=True, **kw), {"paths_fit_s": fit}


def loss_step(loss, x):
    """One forward+backward of ``loss`` on the windows ``x`` (a leaf that requires grad)."""
    x.grad = None
    loss(x, fps=60.0).sum().backward()


def bench_loss(device, sizes, args) -> list[dict]:
    import torch
    import torchmsk
    model = torchmsk.load_model(MODEL).to(device, torch.float32)
    q = walk_q(model)
    T = sizes["loss_frames"]
    rows = []
    for setting in ("defaults", "fastest"):
        def build():
            return build_loss(model, setting, q)
        loss, extra = _attempt(rows, f"loss {setting}", build)
        if loss is None:
            continue
        per_frame = None     # peak bytes per frame of the last B: a larger B that would not fit is not tried
        for B in sizes["loss_batches"]:
            def one():
                if per_frame is not None:
                    need, free = per_frame * B * T, available_bytes(device)
                    if need > 0.8 * free:
                        raise MemoryError(f"not run: B={B} would need about {need / 2**20:.1f} MiB (the "
                                          f"{per_frame / 1024:.1f} KiB per frame of the smaller B), "
                                          f"{free / 2**20:.1f} MiB available on {device}")
                x = benchlib.walk_windows(q, B, T).requires_grad_()
                t0 = time.perf_counter()
                loss_step(loss, x)                     # the first call at this B (compiles with compile=True)
                benchlib.sync(device)
                first = time.perf_counter() - t0
                s = benchlib.time_summary(benchlib.timings(lambda: loss_step(loss, x), args.repeats,
                                                           device=device, budget_s=args.budget))
                m = peaks(lambda: loss_step(loss, x), device)
                peak = m["cuda_peak_bytes" if device.type == "cuda" else "rss_peak_bytes"]
                return {"B": B, "T": T, **s, "first_call_s": first, **extra,
                        "windows_per_s": B / s["best_s"], "windows_per_s_median": B / s["median_s"],
                        "frames_per_s": B * T / s["best_s"], "peak_bytes": peak,
                        "peak_bytes_per_frame": peak / (B * T)}
            _row(rows, f"loss {setting} B={B}", "windows/s", one)
            if "peak_bytes_per_frame" in rows[-1]:
                per_frame = rows[-1]["peak_bytes_per_frame"]
    return rows


def peaks(fn, device) -> dict:
    """Peak memory ``fn()`` takes above what was held just before it: ``rss_peak_bytes`` (resident
    memory: Linux VmHWM, reset through ``/proc/self/clear_refs``) and on a GPU ``cuda_peak_bytes``
    (``torch.cuda.max_memory_allocated``)."""
    import torch
    benchlib.sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        cuda0 = torch.cuda.memory_allocated(device)
    with open("/proc/self/clear_refs", "w") as f:                      # VmHWM := VmRSS now
        f.write("5")
    rss0 = _status_bytes("VmRSS")
    fn()
    benchlib.sync(device)
    out = {"rss_peak_bytes": _status_bytes("VmHWM") - rss0}
    if device.type == "cuda":
        out["cuda_peak_bytes"] = torch.cuda.max_memory_allocated(device) - cuda0
    return out


def available_bytes(device) -> int:
    """Memory a new allocation can still take: the GPU's free memory plus what torch's cache holds
    unused, or the system's MemAvailable."""
    import torch
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
    for line in open("/proc/meminfo"):
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("/proc/meminfo has no MemAvailable line (not Linux?)")


def walk_inputs(device):
    """The walk's prepared states (0.5–2.5 s, 6 Hz: the ID tool's), its measured body loads, and
    the model (float64, on ``device``)."""
    import torchmsk
    from torchmsk.dynamics.loads import measured_body_loads
    from torchmsk.dynamics.tool import prepare_motion
    from torchmsk.io.external_loads import read_external_loads
    model = torchmsk.load_model(MODEL, device=device)
    motion = torchmsk.read_motion(PIPE + "subject01_walk1_ik.mot")
    loads = read_external_loads(torchmsk.resolve(PIPE + "subject01_walk1_grf.xml"))
    prepared = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.5, 2.5))
    body_loads = measured_body_loads(model, loads, prepared.time, model.kinematics(prepared.q))
    return model, prepared, loads, body_loads


def tiled_loads(body_loads, n: int):
    from torchmsk.dynamics.rnea import BodyLoads
    return BodyLoads(body_loads.body, *(benchlib.tile_frames(getattr(body_loads, k), n)
                                        for k in ("force", "point", "torque")))


def bench_id(device, sizes, args) -> list[dict]:
    import torch
    from torchmsk.dynamics.rnea import inverse_dynamics
    rows: list[dict] = []
    n = sizes["frames"]

    def one():
        model, prepared, _, body_loads = walk_inputs(device)
        q, qd, qdd = (benchlib.tile_frames(x, n) for x in (prepared.q, prepared.qd, prepared.qdd))
        bl = tiled_loads(body_loads, n)
        with torch.no_grad():
            s = benchlib.time_summary(benchlib.timings(lambda: inverse_dynamics(model, q, qd, qdd, loads=bl),
                                                       args.repeats, device=device, budget_s=args.budget))
        return {"T": n, **s, "frames_per_s": n / s["best_s"], "frames_per_s_median": n / s["median_s"],
                "dtype": str(model.dtype).removeprefix("torch.")}
    _row(rows, "inverse_dynamics", "frames/s", one)
    return rows


def ik_workload(n: int):
    """The walk's markers (0.5–2.5 s) tiled to ``n`` frames, and the IK setup."""
    import numpy as np
    import torchmsk
    from torchmsk.io.ik_setup import read_ik_setup
    from torchmsk.io.trc import MarkerData, read_trc
    data = read_trc(torchmsk.resolve(PIPE + "subject01_walk1.trc")).window(0.5, 2.5)
    xyz = benchlib.tile_frames(data.xyz, n)
    tiled = MarkerData(data.time[0] + np.arange(n) / data.rate, list(data.names), xyz, data.rate, "m", "y",
                       "bench_gpu")
    return tiled, read_ik_setup(torchmsk.resolve(PIPE + "subject01_Setup_IK.xml"))


def bench_ik(device, sizes, args) -> list[dict]:
    import torchmsk
    from torchmsk.optim.ik import run_ik
    rows: list[dict] = []
    n = sizes["frames"]

    def one():
        model = torchmsk.load_model(MODEL, device=device)
        data, setup = ik_workload(n)
        out = {}

        def solve():
            out["res"] = run_ik(model, data, setup.marker_weights, setup.coordinate_tasks)
        s = benchlib.time_summary(benchlib.timings(solve, args.repeats, device=device, budget_s=args.budget))
        return {"T": n, **s, "frames_per_s": n / s["best_s"], "frames_per_s_median": n / s["median_s"],
                "marker_rms_mm": 1000 * float(out["res"].rms.nanmean())}
    _row(rows, "inverse_kinematics", "frames/s", one)
    return rows


def bench_so(device, sizes, args) -> list[dict]:
    import numpy as np
    import torch
    import torchmsk
    from torchmsk.dynamics.actuators import read_actuators
    from torchmsk.dynamics.tool import PreparedMotion, run_inverse_dynamics
    from torchmsk.optim.static_opt import static_optimization
    rows: list[dict] = []
    n = sizes["frames"]

    def one():
        model, prepared, loads, _ = walk_inputs(device)
        actuators = read_actuators(torchmsk.resolve(PIPE + "gait2392_SO_weak_Residual_Actuators.xml"))
        with torch.no_grad():
            tau = run_inverse_dynamics(model, prepared, external_loads=loads).tau
            dt = float(np.diff(prepared.time).mean())
            tiled = PreparedMotion(prepared.time[0] + dt * np.arange(n),
                                   *(benchlib.tile_frames(x, n) for x in (prepared.q, prepared.qd, prepared.qdd)))
            tau_n = benchlib.tile_frames(tau, n)
            out = {}

            def solve():
                out["so"] = static_optimization(model, tiled, tau_n, actuators=actuators)
            s = benchlib.time_summary(benchlib.timings(solve, args.repeats, device=device, budget_s=args.budget))
        return {"T": n, **s, "frames_per_s": n / s["best_s"], "frames_per_s_median": n / s["median_s"],
                "converged_fraction": float(out["so"].converged.double().mean())}
    _row(rows, "static_optimization", "frames/s", one)
    return rows


def bench_convert(device, sizes, args) -> list[dict]:
    import torch
    from torchmsk import pipeline
    rows: list[dict] = []
    iters = sizes["convert_iterations"]
    cfg = {"motion": {"end": sizes["convert_end"]}, "resume": False,
           "optim": {"lm_steps": iters, "progress": False}}

    def one():
        with tempfile.TemporaryDirectory() as tmp, torch.device(device):
            t0 = time.perf_counter()
            report = pipeline.run(cfg, tmp)
            wall = time.perf_counter() - t0
        r = report["retarget"]
        return {"best_s": wall, "median_s": wall, "repeats": 1, "frames": report["frames"],
                "iterations": report["iterations"], "conversion_s": r["wall_s"],
                "J_initial": report["J_initial"], "J_final": report["J_final"],
                "tau_ext_rms": report["tau_ext_rms"]}
    _row(rows, "convert", "s", one)
    return rows


# ---- memory: one fresh child process per B ----

def _status_bytes(key: str) -> int:
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"/proc/self/status has no {key} line (not Linux?)")


def memory_child(device, B: int, T: int) -> dict:
    """Peak memory (:func:`peaks`) of one forward+backward of the defaults loss at ``B`` windows of
    ``T`` frames, in a process that ran nothing else (one small call first: one-time set-up)."""
    import torch
    import torchmsk
    model = torchmsk.load_model(MODEL).to(device, torch.float32)
    q = walk_q(model)
    loss = torchmsk.PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto")
    x = benchlib.walk_windows(q, B, T).requires_grad_()
    loss_step(loss, benchlib.walk_windows(q, 2, T).requires_grad_())   # one-time set-up off the books
    return {"B": B, "T": T, **peaks(lambda: loss_step(loss, x), device)}


def bench_memory(device, sizes, args) -> list[dict]:
    rows: list[dict] = []
    T = sizes["loss_frames"]
    got = {}
    for B in sizes["memory_batches"]:
        def one():
            cmd = [sys.executable, __file__, "--device", str(device), "--threads", str(args.threads),
                   "--memory-child", str(B), "--memory-frames", str(T)]
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode != 0:
                raise RuntimeError(f"memory child B={B} failed (exit {out.returncode}): {out.stderr[-2000:]}")
            r = json.loads(out.stdout.strip().splitlines()[-1])
            for k in ("rss", "cuda"):
                if f"{k}_peak_bytes" in r:
                    r[f"{k}_bytes_per_frame"] = r[f"{k}_peak_bytes"] / (B * T)
            got[B] = r
            return r
        _row(rows, f"memory B={B}", "bytes/frame", one)
    if len(got) == 2:
        (b1, r1), (b2, r2) = sorted(got.items())

        def linear():
            out = {"B": [b1, b2], "T": T}
            for k in ("rss", "cuda"):
                if f"{k}_bytes_per_frame" in r1:
                    out[f"{k}_bytes_per_frame_ratio"] = r2[f"{k}_bytes_per_frame"] / r1[f"{k}_bytes_per_frame"]
                    out[f"{k}_marginal_bytes_per_frame"] = ((r2[f"{k}_peak_bytes"] - r1[f"{k}_peak_bytes"])
                                                           / ((b2 - b1) * T))
            return out
        _row(rows, "memory linearity", "ratio", linear)
    return rows


# ---- audit ----

def audit(device) -> dict[str, list[dict]]:
    """The loss (defaults; polynomial paths, eager: ``torch.compile`` traces the same functions),
    ID, the ID tool, IK, SO and the conversion at the quick sizes, each under its own
    :func:`benchlib.device_audit`. The models and inputs are made before (they are "on the
    device"); the losses' and tools' own set-up (muscle models, contact, polynomial fit) is
    inside. The conversion loads everything itself under ``with torch.device(...)`` (as the
    ``convert`` row runs it): its audit takes factories to make device tensors."""
    import torch
    import torchmsk
    from torchmsk.dynamics.actuators import read_actuators
    from torchmsk.dynamics.rnea import inverse_dynamics
    from torchmsk.dynamics.tool import run_inverse_dynamics
    from torchmsk.optim.ik import run_ik
    from torchmsk.optim.static_opt import static_optimization
    sizes = SIZES["quick"]
    model32 = torchmsk.load_model(MODEL).to(device, torch.float32)
    q = walk_q(model32)
    x = benchlib.walk_windows(q, 2, sizes["loss_frames"]).requires_grad_()
    model, prepared, loads, body_loads = walk_inputs(device)
    with torch.no_grad():
        tau = run_inverse_dynamics(model, prepared, external_loads=loads).tau
    data, setup = ik_workload(60)
    actuators = read_actuators(torchmsk.resolve(PIPE + "gait2392_SO_weak_Residual_Actuators.xml"))

    def loss(paths):
        def run():
            kw = {} if paths == "exact" else {"paths": torchmsk.PolynomialPaths.fit(model32, around=q)}
            loss_step(torchmsk.PhysiologicalLoss(model32, ground_height="auto", ground_velocity="auto", **kw), x)
        return run
    work = {"loss defaults": loss("exact"), "loss polynomial paths (eager)": loss("polynomial"),
            "inverse_dynamics": lambda: inverse_dynamics(model, prepared.q, prepared.qd, prepared.qdd,
                                                         loads=body_loads),
            "inverse dynamics tool": lambda: run_inverse_dynamics(model, prepared, external_loads=loads),
            "inverse_kinematics": lambda: run_ik(model, data, setup.marker_weights, setup.coordinate_tasks),
            "static_optimization": lambda: static_optimization(model, prepared, tau, actuators=actuators),
            "convert": lambda: bench_convert(device, sizes, argparse.Namespace())}
    out = {}
    for name, fn in work.items():
        a = benchlib.device_audit(os.path.dirname(torchmsk.__file__), default_device=name == "convert")
        try:
            with a:
                fn()
            out[name] = a.table()
        except Exception as e:   # the audit of one workload must not hide the others'
            out[name] = a.table() + [{"kind": "error", "where": "", "function": "", "count": 1,
                                      "error": f"{type(e).__name__}: {e}"}]
    return out


# ---- rows ----

def _attempt(rows: list, name: str, fn):
    """``fn()``, or ``(None, None)`` with an error row when it raises."""
    try:
        return fn()
    except Exception as e:   # a row that fails must not cost the GPU run its other rows
        rows.append({"row": name, "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=8)})
        print(f"{name}: FAILED {type(e).__name__}: {e}", flush=True)
        return None, None


def _row(rows: list, name: str, unit: str, fn) -> None:
    try:
        r = {"row": name, "unit": unit, **fn()}
    except Exception as e:   # recorded, reported, and the exit status says so
        rows.append({"row": name, "unit": unit, "error": f"{type(e).__name__}: {e}",
                     "traceback": traceback.format_exc(limit=8)})
        print(f"{name}: FAILED {type(e).__name__}: {e}", flush=True)
        _release_cuda_cache()
        return
    rows.append(r)
    print(_line(r), flush=True)


def _release_cuda_cache() -> None:
    """After a failed row (out of memory, typically) the next one starts with the cache emptied."""
    import torch
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


def _line(r: dict) -> str:
    name = r["row"]
    if "windows_per_s" in r:
        s = (f"{r['windows_per_s']:10.1f} windows/s (median {r['windows_per_s_median']:.1f}), "
             f"best {r['best_s']:.4f} s of {r['repeats']}, first call {r['first_call_s']:.2f} s")
    elif "frames_per_s" in r:
        s = (f"{r['frames_per_s']:10.0f} frames/s (median {r['frames_per_s_median']:.0f}), "
             f"best {r['best_s']:.4f} s of {r['repeats']}")
    elif name == "convert":
        s = (f"{r['best_s']:.1f} s end to end ({r['frames']} frames, {r['iterations']} iterations, "
             f"conversion {r['conversion_s']:.1f} s), J {r['J_initial']:.4g} -> {r['J_final']:.4g}")
    elif "rss_peak_bytes" in r:
        s = f"RSS peak +{r['rss_peak_bytes'] / 2**20:.1f} MiB ({r['rss_bytes_per_frame'] / 1024:.1f} KiB/frame)"
        if "cuda_peak_bytes" in r:
            s += (f", CUDA max allocated +{r['cuda_peak_bytes'] / 2**20:.1f} MiB "
                  f"({r['cuda_bytes_per_frame'] / 1024:.1f} KiB/frame)")
    else:
        s = ", ".join(f"{k} {v:.3g}" for k, v in r.items() if isinstance(v, float))
    return f"{name:28s} {s}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda", help="cpu, cuda or cuda:N (default cuda)")
    ap.add_argument("--quick", action="store_true", help="small sizes (about a minute on a CPU: CI)")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--budget", type=float, default=20.0,
                    help="seconds of timed repeats per row at most (at least one repeat)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--only", nargs="*", default=None,
                    choices=["loss", "id", "ik", "so", "convert", "memory"],
                    help="run only these (none given: nothing but --audit)")
    ap.add_argument("--audit", action="store_true",
                    help="list the source lines that would mix devices, make tensors off the model's "
                         "device, or read values back to the host on a GPU")
    ap.add_argument("--memory-child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--memory-frames", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    import torch
    if args.threads:
        torch.set_num_threads(args.threads)
    args.threads = torch.get_num_threads()
    device = resolve_device(args.device)
    if args.memory_child is not None:
        print(json.dumps(memory_child(device, args.memory_child, args.memory_frames)))
        return 0
    if device.type == "cuda":
        torch.cuda.set_device(device)
    sizes = SIZES["quick" if args.quick else "full"]
    info = device_info(device)
    print(f"device: {info['name']} ({info['device']}); torch {info['torch']}"
          + (f", CUDA {info['cuda_runtime']}, driver {info['driver']}" if device.type == "cuda" else "")
          + f"; {info['threads']} CPU threads; {'quick' if args.quick else 'full'} sizes", flush=True)
    benches = {"loss": bench_loss, "id": bench_id, "ik": bench_ik, "so": bench_so,
               "convert": bench_convert, "memory": bench_memory}
    rows: list[dict] = []
    t0 = time.perf_counter()
    for key, fn in benches.items():
        if args.only is None or key in args.only:
            rows += fn(device, sizes, args)
    result = {"device": info, "sizes": "quick" if args.quick else "full", "repeats": args.repeats,
              "targets": {k: {"unit": u, "value": v} for k, (u, v) in TARGETS.items()},
              "rows": rows, "wall_s": time.perf_counter() - t0}
    result["against_targets"] = against_targets(rows)
    for k, t in result["against_targets"].items():
        print(f"target ({k}, one H100-class GPU): >= {t['target']:g} {t['unit']}; this run's best "
              f"{t['best']:.4g} ({t['row']})", flush=True)
    if args.audit:
        result["audit"] = audit(device)
        for name, table in result["audit"].items():
            print(f"device audit, {name} (kind, where, function, count):")
            for r in table:
                print(f"  {r['kind']:8s} {r['where']:42s} {r['function']:28s} {r['count']}"
                      + (f"  {r['error']}" if "error" in r else ""))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2, default=float)
            f.write("\n")
    failed = [r["row"] for r in rows if "error" in r]
    bad = [r["row"] for r in rows if "error" not in r and not _finite_positive(r)]
    if failed or bad:
        print(f"bench_gpu: failed rows: {failed}; rows with non-finite or non-positive numbers: {bad}",
              file=sys.stderr)
        return 1
    return 0


def against_targets(rows: list[dict]) -> dict:
    """Issue #19's GPU targets beside this run's best row of each (whatever the device)."""
    out = {}
    for key, (unit, target) in TARGETS.items():
        field = "windows_per_s" if unit == "windows/s" else "frames_per_s"
        mine = [r for r in rows if r["row"].startswith(key) and field in r]
        if mine:
            best = max(mine, key=lambda r: r[field])
            out[key] = {"unit": unit, "target": target, "best": best[field], "row": best["row"],
                        "met": best[field] >= target}
    return out


def _finite_positive(r: dict) -> bool:
    nums = [(k, v) for k, v in r.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return all(math.isfinite(v) and (v >= 0 if k in NONNEGATIVE else v > 0) for k, v in nums)


if __name__ == "__main__":
    sys.exit(main())
