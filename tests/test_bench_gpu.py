"""scripts/bench_gpu.py in its CI size on a CPU (every row present, finite, positive, the
device named, the IK workload giving the walk's known marker error), a CUDA request without CUDA
refused with a clear message, and the benchlib helpers it is built of (tiling against numpy's
``resize``, the device audit against a module whose bad lines are known)."""
from __future__ import annotations

import importlib
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

SCRIPTS = Path(__file__).parent.parent / "scripts"
SCRIPT = SCRIPTS / "bench_gpu.py"
sys.path.insert(0, str(SCRIPTS))
import bench_gpu  # noqa: E402
import benchlib  # noqa: E402

QUICK_ROWS = {"loss defaults B=2", "loss defaults B=4", "loss fastest B=2", "loss fastest B=4",
              "inverse_dynamics", "inverse_kinematics", "static_optimization", "convert",
              "memory B=2", "memory B=8", "memory linearity"}


def _run(*args, data_root=None, timeout=900):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if data_root is not None:
        env["TORCHMSK_DATA"] = str(data_root)
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          env=env, timeout=timeout)


def _numbers(row: dict):
    return {k: v for k, v in row.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def test_quick_cpu_run_gives_every_row(tmp_path, data_root):
    out = tmp_path / "tmp.json"
    p = _run("--device", "cpu", "--quick", "--threads", "1", "--repeats", "2", "--audit", "--out", str(out),
             data_root=data_root)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    result = json.loads(out.read_text())
    dev = result["device"]
    assert dev["device"] == "cpu" and dev["name"] and dev["torch"] == torch.__version__
    rows = {r["row"]: r for r in result["rows"]}
    assert set(rows) == QUICK_ROWS
    for name, r in rows.items():
        assert "error" not in r, (name, r.get("error"))
        nums = _numbers(r)
        assert nums, name
        for k, v in nums.items():
            if k in bench_gpu.NONNEGATIVE:
                assert math.isfinite(v) and v >= 0, (name, k, v)
            else:
                assert math.isfinite(v) and v > 0, (name, k, v)
    for name in QUICK_ROWS - {"convert", "memory B=2", "memory B=8", "memory linearity"}:
        r = rows[name]
        assert r["best_s"] <= r["median_s"] and r["repeats"] >= 1
    for B in (2, 4):
        for setting in ("defaults", "fastest"):
            r = rows[f"loss {setting} B={B}"]
            assert (r["B"], r["T"]) == (B, 20)
            assert r["windows_per_s"] == pytest.approx(B / r["best_s"])
    # the IK rows solve the walk's real markers: OpenSim's IK tool leaves 22.1 mm RMS on these
    # frames (BENCHMARKS.md, scripts/bench_ik.py); a wrong or empty workload would not
    assert 20.0 < rows["inverse_kinematics"]["marker_rms_mm"] < 24.5
    assert rows["static_optimization"]["converged_fraction"] == 1.0
    for setting in ("defaults", "fastest"):
        r = rows[f"loss {setting} B=4"]
        assert r["peak_bytes_per_frame"] == pytest.approx(r["peak_bytes"] / (4 * 20))
    assert rows["convert"]["iterations"] >= 1 and rows["convert"]["J_final"] <= rows["convert"]["J_initial"]
    for B in (2, 8):
        m = rows[f"memory B={B}"]
        assert m["rss_bytes_per_frame"] == pytest.approx(m["rss_peak_bytes"] / (B * 20))
    targets = result["against_targets"]
    assert targets["loss"]["target"] == 10_000 and targets["inverse_dynamics"]["target"] == 1e6
    assert targets["loss"]["best"] == max(rows[f"loss {s} B={B}"]["windows_per_s"]
                                          for s in ("defaults", "fastest") for B in (2, 4))
    # the audit ran every workload; where nothing is known to mix devices, nothing does
    audit = result["audit"]
    assert set(audit) == {"loss defaults", "loss polynomial paths (eager)", "inverse_dynamics",
                          "inverse dynamics tool", "inverse_kinematics", "static_optimization", "convert"}
    for name, table in audit.items():
        assert not [r for r in table if r["kind"] == "error"], name
    for name in audit:
        assert not [r for r in audit[name] if r["kind"] == "mixed"], (name, audit[name])
    lin = rows["memory linearity"]
    assert lin["rss_bytes_per_frame_ratio"] == pytest.approx(
        rows["memory B=8"]["rss_bytes_per_frame"] / rows["memory B=2"]["rss_bytes_per_frame"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_request_without_cuda_is_refused(tmp_path):
    out = tmp_path / "never.json"
    p = _run("--device", "cuda", "--quick", "--out", str(out), timeout=120)
    assert p.returncode != 0
    assert "no CUDA device" in p.stderr and "torch.cuda.is_available() is False" in p.stderr
    assert not out.exists()


def test_unknown_device_is_refused():
    p = _run("--device", "tpu", "--quick", timeout=120)
    assert p.returncode != 0 and "--device" in p.stderr


def test_tile_frames_matches_numpy_resize():
    a = np.arange(5 * 3 * 2, dtype=float).reshape(5, 3, 2)
    for n in (1, 5, 7, 12):
        expect = np.resize(a, (n, 3, 2))            # numpy's resize repeats the array cyclically
        np.testing.assert_array_equal(benchlib.tile_frames(a, n), expect)
        np.testing.assert_array_equal(benchlib.tile_frames(torch.from_numpy(a), n).numpy(), expect)


def test_walk_windows_start_every_seventh_frame():
    q = torch.arange(30.0)[:, None].repeat(1, 2)
    w = benchlib.walk_windows(q, 6, 10)
    assert w.shape == (6, 10, 2)
    assert w[:, 0, 0].tolist() == [0.0, 7.0, 14.0, 1.0, 8.0, 15.0]    # 7 i mod (30 - 10)
    with pytest.raises(ValueError, match="no window of 40 frames"):
        benchlib.walk_windows(q, 1, 40)


def test_timings_repeats_and_budget():
    calls = []
    t = benchlib.timings(lambda: calls.append(1), 4)
    assert len(t) == 4 and len(calls) == 5          # one warm-up, untimed
    assert len(benchlib.timings(lambda: None, 10, budget_s=0.0)) == 1
    s = benchlib.time_summary([3.0, 1.0, 2.0])
    assert s == {"best_s": 1.0, "median_s": 2.0, "repeats": 3}


def _audit_fake_module(tmp_path, name: str, source: str, calls: int, **audit_kw) -> dict:
    """Write ``source`` as ``NAME/mod.py`` under ``tmp_path``, import it, call its ``work(x)``
    ``calls`` times inside a device audit of that package; the audit's table as
    ``{(kind, where): count}``."""
    pkg = tmp_path / name
    pkg.mkdir()
    (pkg / "mod.py").write_text(textwrap.dedent(source))
    sys.path.insert(0, str(tmp_path))
    try:
        mod = importlib.import_module(f"{name}.mod")
        x = torch.ones(4)                # on "the device": it exists before the audit starts
        audit = benchlib.device_audit(str(pkg), **audit_kw)
        with audit:
            for _ in range(calls):
                mod.work(x)
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop(f"{name}.mod", None)
        sys.modules.pop(name, None)
    return {(r["kind"], r["where"]): r["count"] for r in audit.table()}


def test_device_audit_finds_the_known_lines(tmp_path):
    src = """\
        import torch

        def work(x):
            a = torch.zeros(3)                          # line 4: factory, no device
            b = torch.arange(4, device=x.device)        # line 5: fine
            c = torch.tensor(2.0)                       # line 6: 0-dim, mixes with any device: fine
            d = torch.as_tensor(x, dtype=x.dtype)       # line 7: a tensor already: fine
            e = torch.as_tensor([1.0, 2.0, 3.0, 4.0])   # line 8: factory, no device
            f = x * c + b + d                           # line 9: fine (a CPU scalar mixes)
            g = x + e                                   # line 10: mixed: raises on a GPU
            h = (a * 2).sum()                           # line 11: fine: off the device only
            v = x.sum().item()                          # line 12: host read-back
            if (x > 0).any():                           # line 13: host read-back (bool)
                x = x[x > 0]                            # line 14: boolean-mask indexing
            k = x + e.to(x.device) + e.to(x)            # line 15: fine: moved to the device
            m = x + x.cpu()                             # line 16: read-back, then mixed: it is on the CPU
            o = torch.ones(4, device=m.cpu().device) + x   # line 17: read-back; mixed: made on the CPU's device
            return a, f, g, h, v, k, m, o
        """
    got = _audit_fake_module(tmp_path, "fakepkg", src, calls=2)
    assert got == {("factory", "fakepkg/mod.py:4"): 2, ("factory", "fakepkg/mod.py:8"): 2,
                   ("mixed", "fakepkg/mod.py:10"): 2, ("sync", "fakepkg/mod.py:12"): 2,
                   ("sync", "fakepkg/mod.py:13"): 2, ("sync", "fakepkg/mod.py:14"): 2,
                   ("sync", "fakepkg/mod.py:16"): 2, ("mixed", "fakepkg/mod.py:16"): 2,
                   ("sync", "fakepkg/mod.py:17"): 2, ("mixed", "fakepkg/mod.py:17"): 2}


def _mixed_device_lines(fn) -> list[str]:
    import torchmsk
    audit = benchlib.device_audit(os.path.dirname(torchmsk.__file__))
    with audit:
        fn()
    return [r["where"] for r in audit.table() if r["kind"] == "mixed"]


@pytest.fixture(scope="module")
def walk32(data_root):
    import torchmsk
    model = torchmsk.load_model(bench_gpu.MODEL).to(torch.float32)
    return model, bench_gpu.walk_q(model)


def test_polynomial_paths_stay_on_the_model_device(walk32):
    """Fitted and evaluated with the model on "the device", no operation mixes in a CPU tensor
    (the fit's samples lived on the CPU beside the model's ranges; the index buffers on the CPU
    beside the groups' coefficients)."""
    import torchmsk
    model, q = walk32
    coords = torch.arange(6, model.n_q)

    def work():
        paths = torchmsk.PolynomialPaths.fit(model, around=q[::4], samples=300)
        paths.muscle_kinematics(q[:5], torch.zeros_like(q[:5]), coords)
        paths(q[:5])
    assert _mixed_device_lines(work) == []


def test_loss_runs_on_the_model_device(walk32):
    import torchmsk
    model, q = walk32
    x = benchlib.walk_windows(q, 2, 20).requires_grad_()

    def work():
        torchmsk.PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto")(x, fps=60.0).sum().backward()
    assert _mixed_device_lines(work) == []


def test_device_audit_under_a_default_device(tmp_path):
    """Simulating ``with torch.device(GPU)``: factories make device tensors, a CPU generator
    drawing there and a read-back mixed in are what would fail."""
    src = """\
        import torch

        def work(x):
            a = torch.zeros(4)                          # line 4: on the default device: fine
            g = torch.Generator().manual_seed(0)
            r = torch.rand(4, generator=g)              # line 6: mixed: a CPU generator
            b = x + a                                   # line 7: fine
            c = x + x.cpu()                             # line 8: read-back, then mixed
            return r, b, c
        """
    got = _audit_fake_module(tmp_path, "fakepkg2", src, calls=1, default_device=True)
    assert got == {("mixed", "fakepkg2/mod.py:6"): 1, ("sync", "fakepkg2/mod.py:8"): 1,
                   ("mixed", "fakepkg2/mod.py:8"): 1}


def test_a_batch_that_would_not_fit_is_not_run(data_root, monkeypatch):
    """The loss rows extrapolate the smaller B's peak per frame: with (pretend) 1000 bytes per
    frame and 1 MiB available, B = 2 (40 kB) runs and B = 64 (1.28 MB > 80 % of 1 MiB) is an error
    row saying why, not an out-of-memory crash."""
    import argparse

    import torchmsk
    monkeypatch.setattr(bench_gpu, "build_loss", lambda model, setting, q: (
        torchmsk.PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto"), {}))
    monkeypatch.setattr(bench_gpu, "available_bytes", lambda device: 2 ** 20)
    monkeypatch.setattr(bench_gpu, "peaks", lambda fn, device: {"rss_peak_bytes": 1000 * 2 * 20})
    sizes = {**bench_gpu.SIZES["quick"], "loss_batches": [2, 64]}
    rows = bench_gpu.bench_loss(torch.device("cpu"), sizes, argparse.Namespace(repeats=1, budget=None))
    by = {r["row"]: r for r in rows}
    assert "error" not in by["loss defaults B=2"] and by["loss defaults B=2"]["peak_bytes_per_frame"] == 1000
    assert by["loss defaults B=64"]["error"] == ("MemoryError: not run: B=64 would need about 1.2 MiB (the "
                                                 "1.0 KiB per frame of the smaller B), 1.0 MiB available on cpu")
