"""The loss's value on a case solvable by hand (issue #15): one arm on a pin joint, held still
against gravity by one muscle whose fibre sits at its optimal length.

Arm: mass m at c along its x axis, pinned about z at the origin of a base welded to ground;
gravity −g y. At angle θ, standing still, the joint must supply τ = m g c cos θ. The muscle runs
from the base point G = (0, h, 0) to the arm point (b, 0, 0), so its length is
l = √(b² + h² − 2 b h sin θ) and its moment arm r = −dl/dθ = b h cos θ / l. With a rigid tendon
of slack length l − l0 the fibre is at its optimal length l0 and still, so the Hill bounds are
[0, F0] (no passive force): the muscle can make any torque in [0, F0 r]. τ_ext = max(τ − F0 r, 0)
and the loss (weight 1) is τ_ext² / M², M the model's total mass.
"""
from __future__ import annotations

import math

import pytest
import torch

import torchmsk

G = 9.80665
ARM_MASS, C, B, H, L0 = 2.0, 0.3, 0.2, 0.1, 0.1
BASE_MASS = 1.0


def _model(tmp_path, theta: float, f0: float):
    length = math.sqrt(B * B + H * H - 2 * B * H * math.sin(theta))
    xml = f"""<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><Model name="pendulum">
 <gravity>0 -{G} 0</gravity>
 <BodySet><objects>
  <Body name="base"><mass>{BASE_MASS}</mass><mass_center>0 0 0</mass_center><inertia>0.01 0.01 0.01 0 0 0</inertia></Body>
  <Body name="arm"><mass>{ARM_MASS}</mass><mass_center>{C} 0 0</mass_center><inertia>0.001 0.02 0.02 0 0 0</inertia></Body>
 </objects></BodySet>
 <JointSet><objects>
  <WeldJoint name="weld"><socket_parent_frame>/ground</socket_parent_frame><socket_child_frame>/bodyset/base</socket_child_frame></WeldJoint>
  <PinJoint name="pin"><socket_parent_frame>/bodyset/base</socket_parent_frame><socket_child_frame>/bodyset/arm</socket_child_frame>
   <coordinates><Coordinate name="theta"><range>-3 3</range></Coordinate></coordinates></PinJoint>
 </objects></JointSet>
 <ForceSet><objects>
  <DeGrooteFregly2016Muscle name="lifter">
   <GeometryPath name="path"><PathPointSet><objects>
    <PathPoint name="p1"><socket_parent_frame>/bodyset/base</socket_parent_frame><location>0 {H} 0</location></PathPoint>
    <PathPoint name="p2"><socket_parent_frame>/bodyset/arm</socket_parent_frame><location>{B} 0 0</location></PathPoint>
   </objects></PathPointSet></GeometryPath>
   <max_isometric_force>{f0}</max_isometric_force>
   <optimal_fiber_length>{L0}</optimal_fiber_length>
   <tendon_slack_length>{length - L0!r}</tendon_slack_length>
   <pennation_angle_at_optimal>0</pennation_angle_at_optimal>
  </DeGrooteFregly2016Muscle>
 </objects></ForceSet>
</Model></OpenSimDocument>
"""
    path = tmp_path / f"pendulum_{theta}_{f0}.osim"
    path.write_text(xml)
    return torchmsk.load_model(path), length


@pytest.mark.parametrize("theta, f0", [(0.0, 50.0), (0.0, 100.0), (0.4, 40.0), (-0.3, 60.0)])
def test_loss_of_a_held_pendulum_by_hand(tmp_path, theta, f0):
    model, length = _model(tmp_path, theta, f0)
    tau = ARM_MASS * G * C * math.cos(theta)
    r = B * H * math.cos(theta) / length
    tau_ext = max(tau - f0 * r, 0.0)
    expected = tau_ext ** 2 / (ARM_MASS + BASE_MASS) ** 2
    loss = torchmsk.PhysiologicalLoss(model, family="degroote2016", tendon="rigid", passive=False,
                                      weights={"limits": 0.0})
    q = torch.full((1, 5, 1), theta, dtype=torch.float64)        # still: q̇ = q̈ = 0
    value, parts = loss(q, fps=60.0, return_parts=True)
    assert parts.balance.abs().max() == 0 and parts.skate.abs().max() == 0    # no feet: no ground
    assert float(value[0]) == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert torch.allclose(parts.tau_ext[0], torch.full((5,), expected, dtype=torch.float64), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("make, match", [
    (lambda q: q[:0], r"q is empty \(\(0, 5, 1\)\)"),
    (lambda q: q.float(), r"q is float32 but the model is float64: pass q.to\(model.dtype\)"),
    (lambda q: q.half(), r"q is float16 but the model is float64"),
    (lambda q: q.long(), r"q is int64 but the model is float64"),
])
def test_bad_inputs_are_named_before_any_work(tmp_path, make, match):
    """An empty batch or a q whose dtype is not the model's: one clear MotionError (they were raw
    reshape / matmul dtype errors from deep inside)."""
    from torchmsk.errors import MotionError
    model, _ = _model(tmp_path, 0.0, 50.0)
    loss = torchmsk.PhysiologicalLoss(model, family="degroote2016", tendon="rigid", passive=False)
    with pytest.raises(MotionError, match=match):
        loss(make(torch.zeros(2, 5, 1, dtype=torch.float64)), fps=60.0)


def test_half_precision_model_is_refused(tmp_path):
    from torchmsk.errors import ConfigError
    model, _ = _model(tmp_path, 0.0, 50.0)
    with pytest.raises(ConfigError, match="needs a float32 or float64 model, got torch.float16"):
        torchmsk.PhysiologicalLoss(model.half(), family="degroote2016")
