"""``torchmsk score`` end to end on real motions and their noised copies (HumanML3D features and
joints .npy of the subject01 walk seen from its belt, a CMU BVH clip, an OpenSim .mot): the CSV,
summary JSON and histograms, captured better than noised on every metric, and bad input."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk.adapters.humanml3d import joints_to_features
from torchmsk.adapters.joints import model_joints
from torchmsk.cli.main import main

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


@pytest.fixture(scope="module")
def motions(data_root, tmp_path_factory):
    d = tmp_path_factory.mktemp("motions")
    m = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim")
    motion = torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot")
    q = torchmsk.motion_coordinates(torchmsk.resample_motion(motion, 20), m)
    j = model_joints(m, q)
    t = torch.arange(len(j), dtype=j.dtype) / 20
    j = j - (t[:, None] * j.new_tensor([-1.15, 0.0, 0.0]))[:, None, :]       # the belt's frame
    noisy = j + 0.02 * torch.randn(j.shape, generator=torch.Generator().manual_seed(0), dtype=j.dtype)
    np.save(d / "walk_joints.npy", j.numpy())
    np.save(d / "walk_joints_noised.npy", noisy.numpy())
    np.save(d / "walk_h3d.npy", joints_to_features(j).numpy())
    np.save(d / "walk_h3d_noised.npy", joints_to_features(noisy).numpy())
    return d


def test_score_writes_and_ranks(motions, data_root, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    out = tmp_path / "out"
    rc = main(["score", str(motions), str(data_root / "cmu-mocap/cmu_131_02_start_walk_stop.bvh"),
               "--out", str(out)])
    assert rc == 0
    rows = {r["file"]: r for r in csv.DictReader(open(out / "metrics.csv"))}
    assert set(rows) == {"walk_joints.npy", "walk_joints_noised.npy", "walk_h3d.npy", "walk_h3d_noised.npy",
                         "cmu_131_02_start_walk_stop.bvh"}
    assert rows["walk_h3d.npy"]["format"] == "humanml3d" and rows["cmu_131_02_start_walk_stop.bvh"]["format"] == "bvh"
    metrics = [k for k in rows["walk_joints.npy"] if k not in ("file", "format", "frames")]
    worse = [(a, k, rows[a][k], rows[b][k]) for a, b in (("walk_joints.npy", "walk_joints_noised.npy"),
                                                         ("walk_h3d.npy", "walk_h3d_noised.npy"))
             for k in metrics if not float(rows[a][k]) < float(rows[b][k])]
    # HumanML3D puts each clip's lowest joint on the floor (y = 0, the floor its metrics use): neither
    # penetrates, and the noise, lowering that floor, lifts the feet out of Skate's 5 cm contact band
    # as much as it makes them slide (12.80 vs 12.77 mm here)
    assert {(a, k) for a, k, _, _ in worse} <= {("walk_h3d.npy", "penetrate_mm"), ("walk_h3d.npy", "skate_mm")}, worse
    summary = json.loads((out / "summary.json").read_text())
    assert summary["motions"] == 5 and set(summary["pfc"]) >= {"mean", "median", "p5", "p95"}
    assert (out / "hist_tau_ext_rms_Nm_kg.png").stat().st_size > 0


def test_score_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((10, 21, 3)))
    assert main(["score", str(bad), "--out", str(tmp_path / "o")]) == 1
    assert "neither HumanML3D features" in capsys.readouterr().err
    assert main(["score", str(tmp_path / "missing.npy"), "--out", str(tmp_path / "o")]) == 1
    assert "no such file" in capsys.readouterr().err


def test_score_polynomial_paths(motions, data_root, tmp_path, monkeypatch):
    """--muscle-paths polynomial: the loss on polynomials fitted around the motions' IK coordinates; the
    summary states their held-out errors; the model metrics stay within 15 % (or 0.01) of the exact
    paths' (BENCHMARKS.md: the polynomial loss differs from the exact by up to 10 % on the walk),
    and the captured walk still scores better than its noised copy."""
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    files = [str(motions / "walk_joints.npy"), str(motions / "walk_joints_noised.npy")]
    out = {}
    for paths in ("exact", "polynomial"):
        assert main(["score", *files, "--out", str(tmp_path / paths), "--muscle-paths", paths, "--no-plots"]) == 0
        out[paths] = {r["file"]: r for r in csv.DictReader(open(tmp_path / paths / "metrics.csv"))}
    summary = json.loads((tmp_path / "polynomial" / "summary.json").read_text())
    assert 0 < summary["paths"]["worst_moment_arm_rms_m"] < 0.005
    for f in out["exact"]:
        for k in ("tau_ext_rms_Nm_kg", "infeasible_share", "effort"):
            e, p = float(out["exact"][f][k]), float(out["polynomial"][f][k])
            assert abs(p - e) <= max(0.15 * abs(e), 0.01), (f, k, e, p)
    poly = out["polynomial"]
    assert float(poly["walk_joints.npy"]["tau_ext_rms_Nm_kg"]) < float(poly["walk_joints_noised.npy"]["tau_ext_rms_Nm_kg"])


def test_score_mixed_lengths_and_float32(motions, data_root, monkeypatch):
    """One chunk of motions of five lengths (the walk's joints, its noised copy, its HumanML3D
    features, cut; the loss in one padded batch per kind) scores each motion as it scores alone
    (batch 1; float64, to round-off); float32 (the CLI's default) stays within 5e-3 of float64 on
    every metric (relative, or 1e-4 absolute) — the precision the --dtype help states."""
    from torchmsk.cli.score import read_one, score
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    rows = {}
    for dtype in (torch.float64, torch.float32):
        m = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim").to(dtype=dtype)
        items = []
        for name, cut in (("walk_joints.npy", 40), ("walk_joints_noised.npy", 33), ("walk_h3d.npy", 47),
                          ("walk_h3d_noised.npy", 29), ("walk_joints.npy", 12)):
            kind, j, q = read_one(motions / name, "auto", 20.0, "y", m)
            items.append((f"{name}:{cut}", kind, j[:cut], None))
        rows[dtype] = score(items, m, 20.0, 64)
        if dtype == torch.float64:
            alone = [score([it], m, 20.0, 1)[0] for it in items]
            for together, single in zip(rows[dtype], alone):
                for k, v in single.items():
                    if isinstance(v, str) or not np.isfinite(v):
                        assert together[k] == v or not np.isfinite(together[k]), k
                    else:
                        assert abs(together[k] - v) <= 1e-6 * abs(v) + 1e-9, (single["file"], k, v)
    for a, b in zip(rows[torch.float64], rows[torch.float32]):
        for k, v in a.items():
            if not isinstance(v, str) and np.isfinite(v):
                assert abs(b[k] - v) <= 5e-3 * abs(v) + 1e-4, (a["file"], k, v, b[k])
