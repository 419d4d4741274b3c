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


# ---- balance: a free box on four contact points ----------------------------------------------------
BOX_MASS, BOX_HEIGHT = 5.0, 0.8          # kg; m of the body origin (its centre of mass) above ground


def _box(tmp_path):
    xml = f"""<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><Model name="box">
 <gravity>0 -{G} 0</gravity>
 <BodySet><objects>
  <Body name="box"><mass>{BOX_MASS}</mass><mass_center>0 0 0</mass_center><inertia>0.1 0.1 0.1 0 0 0</inertia></Body>
 </objects></BodySet>
 <JointSet><objects>
  <FreeJoint name="free"><socket_parent_frame>/ground</socket_parent_frame><socket_child_frame>/bodyset/box</socket_child_frame>
   <coordinates><Coordinate name="rx"/><Coordinate name="ry"/><Coordinate name="rz"/>
    <Coordinate name="tx"><range>-5 5</range></Coordinate><Coordinate name="ty"><range>-5 5</range></Coordinate>
    <Coordinate name="tz"><range>-5 5</range></Coordinate></coordinates></FreeJoint>
 </objects></JointSet>
 <ForceSet><objects>
  <DeGrooteFregly2016Muscle name="tether"><!-- crosses only the root's coordinates: not in the QP -->
   <GeometryPath name="path"><PathPointSet><objects>
    <PathPoint name="p1"><socket_parent_frame>/ground</socket_parent_frame><location>0 2 0</location></PathPoint>
    <PathPoint name="p2"><socket_parent_frame>/bodyset/box</socket_parent_frame><location>0 0.1 0</location></PathPoint>
   </objects></PathPointSet></GeometryPath>
   <max_isometric_force>10</max_isometric_force><optimal_fiber_length>0.5</optimal_fiber_length>
   <tendon_slack_length>0.6</tendon_slack_length>
  </DeGrooteFregly2016Muscle>
 </objects></ForceSet>
</Model></OpenSimDocument>
"""
    path = tmp_path / "box.osim"
    path.write_text(xml)
    return torchmsk.load_model(path)


@pytest.mark.parametrize("offset, accel", [(0.0, 0.0), (0.15, 0.0), (0.0, 2.0), (-0.05, -1.5)])
def test_balance_violation_of_a_box_by_hand(tmp_path, offset, accel):
    """A box (centre of mass at height h) on a support square x ∈ [x0, x0 + 0.2] (two 'feet' of two
    points each), accelerating along x at a: the ZMP lies at x_c − h a / g; beyond the square's
    edge by d it leaves the balance violation |s| = d m g (the vertical force times the lever to the
    nearest support point), and the loss's balance part is |s|² / m²."""
    from torchmsk.dynamics.contact import ContactPoint
    model = _box(tmp_path)
    x0 = offset - 0.1                   # the square's back edge relative to the box at t = 0
    below = -BOX_HEIGHT                 # contact points on the ground, in the box's frame at t = 0
    points = [ContactPoint("r_back", "box", (x0, below, 0.1), "right"),
              ContactPoint("r_front", "box", (x0 + 0.2, below, 0.1), "right"),
              ContactPoint("l_back", "box", (x0, below, -0.1), "left"),
              ContactPoint("l_front", "box", (x0 + 0.2, below, -0.1), "left")]
    fps, T = 100.0, 7
    t = torch.arange(T, dtype=torch.float64) / fps
    q = torch.zeros(1, T, 6, dtype=torch.float64)
    q[0, :, model.coordinate_index["tx"]] = 0.5 * accel * t ** 2     # finite differences exact
    q[0, :, model.coordinate_index["ty"]] = BOX_HEIGHT
    contact = torch.ones(1, T, 4, dtype=torch.bool)
    loss = torchmsk.PhysiologicalLoss(model, contact_points=points, ground_height=0.0)
    _, parts = loss(q, fps=fps, contact=contact, return_parts=True)
    zmp_rel = -BOX_HEIGHT * accel / G   # ZMP relative to the box's centre of mass, along x
    d = max(x0 - zmp_rel, zmp_rel - (x0 + 0.2), 0.0)                # the square moves with the box
    expected = (d * G) ** 2
    assert torch.allclose(parts.balance[0], torch.full((T,), expected, dtype=torch.float64), rtol=1e-9, atol=1e-12)
    assert parts.tau_ext.abs().max() == 0          # a free body: its root is the ground's job
