"""Effects (torchmsk.effects): each a registered class whose ``apply(body, world)`` changes the
body or the world, checked on analytic cases; a toy effect registered the way ARCHITECTURE.md
describes (one Python class, one YAML file) runs end to end through ``pipeline.run``."""
from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import dataclass, field

import pytest
import torch

from torchmsk import pipeline
from torchmsk.effects import EFFECTS, Body, Effect, Outcome, World, blend, register_effect, slope_gravity
from torchmsk.errors import ConfigError
from torchmsk.pipeline.config import parse_effects

WINDOW = {"motion": {"start": 0.9, "end": 1.3}, "threads": 1}


@pytest.fixture(scope="module")
def problem(data_root):
    os.environ["TORCHMSK_DATA"] = str(data_root)
    return pipeline.load_problem(WINDOW)


def _apply(problem, node):
    """The effects of ``node`` applied to a copy of the problem's body and a fresh world."""
    model = problem.model
    body = Body(model, copy.deepcopy(problem.muscles))
    world = World(model.gravity.clone(), [], problem.contact.plane, model.kinematics(problem.q[:1]))
    said = [e.apply(body, world) for e in parse_effects(node)]
    return body, world, said


def test_slope_gravity_keeps_its_magnitude_and_tilts_back_by_the_angle():
    g = torch.tensor([0.0, -9.80665, 0.0], dtype=torch.float64)
    g2 = slope_gravity(g, 30.0, [1.0, 0.0, 0.0])
    assert torch.allclose(g2.norm(), g.norm())
    assert math.isclose(math.degrees(math.acos(float(g2 @ g) / float(g.norm()) ** 2)), 30.0, abs_tol=1e-9)
    assert math.isclose(float(g2[0]), -9.80665 * 0.5, rel_tol=1e-12)          # −|g| sin 30° along +x


def test_injury_and_spring_change_the_body_and_the_world(problem):
    """Injury: the right side's muscles at the strength, the others untouched; spring: anchored
    on the ground under the point's first position, pulling it down by k × its height."""
    body, world, said = _apply(problem, {"name": "injury", "strength": 0.2, "side": "right", "with": [
        {"name": "spring", "body": "talus_r", "stiffness": 100.0}]})
    names = body.muscles.names
    right = torch.tensor([n.endswith("_r") for n in names])
    assert torch.allclose(body.muscles.strength[right], torch.full((int(right.sum()),), 0.2, dtype=torch.float64))
    assert torch.equal(body.muscles.strength[~right], problem.muscles.strength[~right])
    spring = world.loads[0]
    plane = problem.contact.plane
    assert abs(float(plane.height(spring.anchor))) < 1e-12
    kin0 = problem.model.kinematics(problem.q[:1])
    x0 = spring.position(kin0).reshape(3)
    force = spring(kin0).force.reshape(3)
    assert torch.allclose(force, -100.0 * float(plane.height(x0)) * plane.normal, atol=1e-9)
    assert said[0] == f"injury: {int(right.sum())} muscles at 0.2 of their peak force"


def test_blend_steps_from_the_base_to_the_effect(problem):
    """Continuation: fraction 0 is the base world and strengths, 1 the effect's; in between
    gravity keeps its magnitude and turns by that fraction of the slope angle, strengths move
    linearly and an added spring's force scales (analytic)."""
    g = problem.model.gravity
    body, world, _ = _apply(problem, {"name": "injury", "strength": 0.2, "with": [
        {"name": "slope", "angle_deg": 30.0}, {"name": "spring", "body": "talus_r"}]})
    base = World(g.clone(), [], world.ground, world.start)
    kin = problem.model.kinematics(problem.q[:3])
    s0, s1 = problem.muscles.strength, body.muscles.strength
    for lam, angle in ((0.0, 0.0), (1 / 3, 10.0), (1.0, 30.0)):
        w, s = blend(base, world, s0, s1, lam)
        assert torch.allclose(w.gravity.norm(), g.norm())
        cos = float(w.gravity @ g) / float(g.norm()) ** 2
        assert math.isclose(math.degrees(math.acos(min(cos, 1.0))), angle, abs_tol=1e-6)
        assert torch.allclose(s, (1 - lam) * s0 + lam * s1)
        assert len(w.loads) == 1
        assert torch.allclose(w.loads[0](kin).force, lam * world.loads[0](kin).force)


def test_names_are_checked_against_the_model(problem):
    model = problem.model
    cfg = pipeline.parse_config({**WINDOW, "effect": {"name": "spring", "with": [
        {"name": "injury", "muscles": ["soleus_r", "soleus_x"], "side": None}]}})
    with pytest.raises(ConfigError, match=r"^effect\.with\[0\]: no muscle named 'soleus_x'"):
        cfg.check(model)
    slope = parse_effects({"name": "slope", "direction": [0.0, 2.0, 0.0]})[0]
    with pytest.raises(ConfigError, match=r"^effect\.direction=\[0\.0, 2\.0, 0\.0\]: vertical"):
        slope.check(model, "effect")


# ---- a toy effect, registered as a new one would be -------------------------------------------------
TOY_YAML = """# a toy effect: gravity scaled by a factor
name: toy_gravity
factor: 0.5
with: []
"""


@pytest.fixture
def toy(tmp_path):
    (tmp_path / "toy_gravity.yaml").write_text(TOY_YAML)

    @register_effect
    @dataclass(frozen=True)
    class ToyGravity(Effect):
        name = "toy_gravity"
        factor: float = field(metadata={"gt": 0.0, "le": 2.0})

        @classmethod
        def config_file(cls):
            return tmp_path / "toy_gravity.yaml"

        def apply(self, body: Body, world: World) -> str:
            world.gravity = self.factor * world.gravity
            return f"toy: gravity x {self.factor:g}"

        def metrics(self, base: Outcome, result: Outcome) -> dict:
            return {"gravity_norm": {"base": float(base.world.gravity.norm()),
                                     "effect": float(result.world.gravity.norm())}}
    yield ToyGravity
    del EFFECTS["toy_gravity"]


def test_a_registered_toy_effect_runs_end_to_end(problem, toy, tmp_path):
    """The toy effect's default (0.5, from its YAML) is taken, its value validated from its field
    metadata, and a run applies it: run.json's gravity is half the model's, its metrics are in
    the report, and the effect conversion ran with half gravity (the converted motion's joint
    torques differ from the retargeted one's)."""
    with pytest.raises(ConfigError, match=r"^effect\.factor=3: must be in \(0, 2\]"):
        parse_effects({"name": "toy_gravity", "factor": 3})
    cfg = {**WINDOW, "effect": {"name": "toy_gravity"},
           "optim": {"lm_steps": 2, "progress": False, "effect": {"lm_steps": 1}}}
    report = pipeline.run(cfg, tmp_path / "run")
    g = float(problem.model.gravity.norm())
    assert report["effects"] == [{"name": "toy_gravity", "factor": 0.5}]
    assert report["effect_applied"] == ["toy: gravity x 0.5"]
    assert report["effect_metrics"]["toy_gravity"]["gravity_norm"] == pytest.approx({"base": g, "effect": g / 2})
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert math.isclose(math.hypot(*run["gravity"]), g / 2, rel_tol=1e-12)
    assert report["effect"]["iterations"] <= 1 and report["retarget"]["iterations"] <= 2
    assert report["effect"]["J_initial"] != report["retarget"]["J_final"]     # a different world
