"""Shared plumbing for the benchmarks: timing, and running the OpenSim peer in the same run.

OpenSim 4.6 (``pip install opensim==4.6``) often lives in its own environment. A benchmark calls
:func:`run_peer` with a function name of its own module: the function runs in this interpreter if
it imports ``opensim``, else in ``--opensim-python`` as a child process (same script, JSON back).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def best_of(fn, repeats: int) -> float:
    """The fastest of ``repeats`` wall-clock runs of ``fn()`` (after one warm-up), seconds."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def add_peer_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--opensim-python", default=None, help="a python with opensim==4.6 installed")
    ap.add_argument("--peer", default=None, help=argparse.SUPPRESS)   # child mode: function name


def child_main(module, args) -> bool:
    """In child mode, run the named peer function with JSON kwargs from the env and print JSON."""
    if not args.peer:
        return False
    kwargs = json.loads(os.environ["BENCH_PEER_KWARGS"])
    print(json.dumps(getattr(module, args.peer)(**kwargs)))
    return True


def run_peer(script: str, args, name: str, **kwargs) -> dict | None:
    """Run peer function ``name`` of ``script`` with OpenSim; None if OpenSim is unavailable."""
    try:
        import opensim  # noqa: F401
        import importlib.util
        spec = importlib.util.spec_from_file_location("bench_peer", script)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return getattr(mod, name)(**kwargs)
    except ImportError:
        if not args.opensim_python:
            return None
    env = dict(os.environ, BENCH_PEER_KWARGS=json.dumps(kwargs))
    out = subprocess.run([args.opensim_python, script, "--peer", name], env=env,
                         capture_output=True, text=True)
    if out.returncode != 0:
        sys.stderr.write(out.stderr)
        raise RuntimeError(f"OpenSim peer {name} failed")
    return json.loads(out.stdout.strip().splitlines()[-1])


def configure_analyze_tool(tool, *, name: str, model: str, force_sets: list[str], external_loads: str,
                           coordinates: str, lowpass: float, t0: float, t1: float, out: str):
    """Set an ``opensim.AnalyzeTool`` (run in the OpenSim interpreter) to analyse ``coordinates``
    on ``model`` with extra force sets (residuals, reserves) appended and ``external_loads``,
    over [t0, t1], results into ``out``."""
    import opensim as osim
    tool.setName(name)
    tool.setModelFilename(model)
    files = osim.ArrayStr()
    for f in force_sets:
        files.append(f)
    tool.setForceSetFiles(files)
    tool.setReplaceForceSet(False)
    tool.setExternalLoadsFileName(external_loads)
    tool.setCoordinatesFileName(coordinates)
    tool.setLowpassCutoffFrequency(lowpass)
    tool.setInitialTime(t0)
    tool.setFinalTime(t1)
    tool.setResultsDir(out)
    return tool


# ---- timing on any device, workloads shared by the benchmarks (scripts/bench_gpu.py) ----

def sync(device) -> None:
    """Wait for ``device``'s queued kernels (CUDA runs asynchronously; a CPU needs nothing)."""
    import torch
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def timings(fn, repeats: int, *, device="cpu", budget_s: float | None = None) -> list[float]:
    """Wall-clock seconds of ``repeats`` runs of ``fn()`` after one untimed warm-up, each ended by
    :func:`sync` of ``device``; with ``budget_s`` the repeats stop once their total passes it
    (at least one is timed), so that a slow setting does not hold up the run."""
    fn()
    sync(device)
    out: list[float] = []
    while len(out) < max(1, repeats):
        t0 = time.perf_counter()
        fn()
        sync(device)
        out.append(time.perf_counter() - t0)
        if budget_s is not None and sum(out) > budget_s:
            break
    return out


def time_summary(seconds: list[float]) -> dict:
    """``{"best_s", "median_s", "repeats"}`` of a list of timings."""
    import statistics
    return {"best_s": min(seconds), "median_s": statistics.median(seconds), "repeats": len(seconds)}


def walk_windows(q, batch: int, frames: int):
    """``batch`` windows ``(batch, frames, n_q)`` of the motion ``q (T, n_q)``, window ``i`` starting
    at frame ``7 i mod (T - frames)`` (the windows scripts/bench_loss.py cuts)."""
    import torch
    span = q.shape[0] - frames
    if span <= 0:
        raise ValueError(f"a motion of {q.shape[0]} frames has no window of {frames} frames")
    return torch.stack([q[(7 * i) % span:(7 * i) % span + frames] for i in range(batch)])


def tile_frames(x, n: int):
    """The frames ``(T, ...)`` of a tensor or array repeated back to back and cut to ``n`` frames."""
    reps = -(-n // x.shape[0])
    import numpy as np
    if isinstance(x, np.ndarray):
        return np.concatenate([x] * reps)[:n]
    return x.repeat(reps, *([1] * (x.dim() - 1)))[:n]


_FACTORIES = {"zeros", "ones", "empty", "full", "arange", "linspace", "logspace", "eye", "tensor",
              "as_tensor", "rand", "randn", "randint", "empty_strided", "tril_indices", "triu_indices"}
_SYNCS = {"item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__", "__index__", "__array__",
          "nonzero", "unique", "masked_select"}


def device_audit(package_dir: str, *, default_device: bool = False):
    """A :class:`DeviceAudit` of the sources under ``package_dir`` (torch imported only here: the
    OpenSim peers import this module in an interpreter that may lack torch). ``default_device``:
    simulate a run under ``with torch.device(GPU)``, where a factory without ``device=`` makes its
    tensor on the GPU (only ``.cpu()``, ``"cpu"`` and what derives from them are off it)."""
    from torch.overrides import TorchFunctionMode

    class DeviceAudit(_DeviceAuditMixin, TorchFunctionMode):
        pass
    return DeviceAudit(package_dir, default_device=default_device)


_OFF = "_bench_off_device"      # attribute a DeviceAudit puts on tensors made off the model's device


def _tensors(x):
    import torch
    if isinstance(x, torch.Tensor):
        yield x
    elif isinstance(x, (list, tuple)):
        for y in x:
            yield from _tensors(y)
    elif isinstance(x, dict):
        for y in x.values():
            yield from _tensors(y)


def _placement(name: str, args, kwargs, off_devices: dict) -> bool | None:
    """Where a ``.to(...)``, ``.cuda()``, ``.cpu()`` or ``device=`` puts its result: ``True`` off the
    device (``.cpu()``, ``"cpu"`` spelled out, the ``.device`` of an off-device tensor, an
    off-device tensor), ``False`` on it (any other device or tensor: the model's), None if it
    says nothing."""
    import torch
    if name == "cpu":
        return True
    if name == "cuda":
        return False
    target = kwargs.get("device")
    if target is None and name == "to":
        target = next((a for a in args[1:] if isinstance(a, (torch.device, str, torch.Tensor))), None)
    if target is None:
        return None
    if isinstance(target, torch.Tensor):
        return bool(getattr(target, _OFF, False))
    if isinstance(target, torch.device):
        return id(target) in off_devices
    return isinstance(target, str) and target.startswith("cpu")


class _DeviceAuditMixin:
    """DeviceAudit, a ``TorchFunctionMode`` (made by :func:`device_audit`): simulates, on a CPU, a
    run with the model on a GPU, and records by the first source line under the package on the
    stack what would fail or stall there. Every tensor that exists when the audit starts (the
    model's buffers, the inputs) counts as on the device; so does whatever an operation makes
    from one of them, or a ``.to(device)``. Tensors made otherwise are off the device (on the
    CPU when the model is on a GPU):

    - ``factory``: a tensor of at least one dimension made without ``device=`` (``torch.zeros``,
      ``arange``, ``tensor``, ``as_tensor`` of a non-tensor, ...);
    - ``mixed``: an operation on both a device tensor and an off-device tensor of at least one
      dimension (only CPU scalars mix with CUDA tensors): it raises on a GPU. Off-device tensors
      made at set-up (module buffers kept on the CPU by a ``.to(dtype)``) show up here, at the
      line that first uses them;
    - under ``default_device`` (a ``torch.device`` context): factories make device tensors, and a
      factory drawing from a ``generator=`` (a CPU one unless made on the device) counts as mixed;
    - ``sync``: a host read-back (``.item()``, ``.tolist()``, ``.numpy()``, ``.cpu()``, ``bool()``,
      ``float()``, ``int()``, ``nonzero``/``unique``/``masked_select``/boolean-mask indexing, whose
      output size depends on the data): each waits for the GPU's queue to drain.

    ``hits`` maps ``(kind, "pkg/file.py:line", function)`` to a count. Not seen: the backward
    pass (autograd's engine runs no Python), and ``torch.from_numpy`` (it bypasses torch-function
    modes: its tensors count as on the device).
    """
    def __init__(self, package_dir: str, default_device: bool = False):
        super().__init__()
        self.package_dir = os.path.abspath(package_dir) + os.sep
        self.default_device = default_device
        self.hits: dict[tuple[str, str, str], int] = {}
        self.off_devices: dict[int, object] = {}    # id -> the ``.device`` objects of off-device tensors (kept alive)

    def _where(self) -> tuple[str, str] | None:
        f = sys._getframe(2)
        while f is not None:
            path = os.path.abspath(f.f_code.co_filename)
            if path.startswith(self.package_dir):
                rel = os.path.relpath(path, os.path.dirname(self.package_dir.rstrip(os.sep)))
                return f"{rel}:{f.f_lineno}", f.f_code.co_name
            f = f.f_back
        return None

    def _record(self, kind: str) -> None:
        where = self._where()
        if where is not None:
            key = (kind, *where)
            self.hits[key] = self.hits.get(key, 0) + 1

    def __torch_function__(self, func, types, args=(), kwargs=None):
        import torch
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        ins = list(_tensors((args, kwargs)))
        off = [t for t in ins if getattr(t, _OFF, False)]
        on = [t for t in ins if not getattr(t, _OFF, False)]
        out = func(*args, **kwargs)
        if name == "__get__" and getattr(getattr(func, "__self__", None), "__name__", "") == "device":
            if off:
                self.off_devices[id(out)] = out
            return out
        place = _placement(name, args, kwargs, self.off_devices)
        if self.default_device and name in _FACTORIES and "generator" in kwargs and "device" not in kwargs:
            self._record("mixed")      # a CPU generator drawing on the default (GPU) device raises
        if (name in _FACTORIES and "device" not in kwargs and not (name == "as_tensor" and ins)
                and not self.default_device):
            outs = list(_tensors(out))
            if any(t.dim() > 0 for t in outs):
                self._record("factory")
            self._mark(outs, True)
        elif place is not None:
            if name == "cpu":
                self._record("sync")
            same = isinstance(out, torch.Tensor) and any(out is t for t in ins)
            if same and bool(getattr(out, _OFF, False)) != place:
                out = out.clone()       # on a GPU a copy on the other device; the tensor itself stays
            self._mark(_tensors(out), place)
        else:
            if on and name != "copy_" and any(t.dim() > 0 for t in off):   # copy_ crosses devices
                self._record("mixed")
            if name in _SYNCS or (name == "__getitem__" and len(args) > 1 and isinstance(args[1], torch.Tensor)
                                  and args[1].dtype == torch.bool):
                self._record("sync")
            if off and not on:
                self._mark(_tensors(out), True)
        return out

    @staticmethod
    def _mark(tensors, off: bool) -> None:
        for t in tensors:
            try:
                setattr(t, _OFF, off)
            except (AttributeError, RuntimeError):   # a tensor that takes no attributes
                pass

    def table(self, top: int | None = None) -> list[dict]:
        """The hits, most frequent first: ``[{"kind", "where", "function", "count"}]``."""
        rows = [{"kind": k, "where": w, "function": fn, "count": c} for (k, w, fn), c in self.hits.items()]
        rows.sort(key=lambda r: (r["kind"], -r["count"], r["where"]))
        return rows[:top] if top else rows
