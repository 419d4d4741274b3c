"""Locked coordinates are no variables of the conversion: a model with the right mtp and subtalar
locked converts with those two held at the start's values, bit for bit, while the others move
(before the fix the locked toes turned through whole turns on Hamner2010 and Rajagopal2016: no
term costs a locked coordinate, but the toes carry contact points)."""
from __future__ import annotations

import re

import torch

from torchmsk import pipeline
from torchmsk.pipeline import stages
from torchmsk.pipeline.config import parse_config

from test_convert import _config, _no_checkpoint, _task

LOCK = ("mtp_angle_r", "subtalar_angle_r")


def _locked_model(data_root, tmp_path):
    src = data_root / "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
    text = src.read_text()
    for name in LOCK:
        start = text.index(f'<Coordinate name="{name}"')
        end = text.index("</Coordinate>", start)
        block = re.sub(r"<locked>\s*false\s*</locked>", "<locked>true</locked>", text[start:end])
        assert "<locked>true</locked>" in block
        text = text[:start] + block + text[end:]
    out = tmp_path / "subject01_locked.osim"
    out.write_text(text)
    return out


def test_locked_coordinates_stay_where_they_start(data_root, tmp_path):
    cfg = _config(data_root, optim={"lm_steps": 3, "progress": False})
    cfg["model"]["file"] = str(_locked_model(data_root, tmp_path))
    problem = pipeline.load_problem(cfg)
    model = problem.model
    assert sorted(c.name for c in model.spec.coordinates if c.locked) == sorted(LOCK)
    task = _task(problem)
    conv = stages.convert(task, parse_config(cfg).optim.settings, _no_checkpoint(tmp_path), "retarget")
    q0 = conv.trajectory.B0 @ conv.trajectory.base                             # the start's samples
    for name in LOCK:
        j = model.coordinate_index[name]
        assert torch.equal(conv.q[:, j].detach(), q0[:, j])
    moved = (conv.q.detach() - q0).abs().amax(0)
    hip = model.coordinate_index["hip_flexion_r"]
    assert float(moved[hip]) > 1e-4                                           # the conversion did move the rest
