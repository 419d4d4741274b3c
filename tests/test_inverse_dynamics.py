"""Inverse dynamics against OpenSim 4.6's InverseDynamicsTool (shared reference), against an
independent Lagrangian formulation (kinetic and potential energy of the forward kinematics,
differentiated by autograd), and gradcheck; plus the external-load readers' errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk.dynamics.loads import measured_body_loads
from torchmsk.dynamics.rnea import BodyLoads, body_wrenches, generalized_forces, inverse_dynamics, mass_matrix
from torchmsk.dynamics.tool import prepare_motion, run_inverse_dynamics
from torchmsk.errors import ModelError, MotionError
from torchmsk.io.external_loads import read_external_loads
from torchmsk.io.storage import read_storage

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"
SUBJECT = PIPE + "OutputReference/subject01_simbody.osim"
RAJAGOPAL = "opensim-models/Models/Rajagopal/Rajagopal2016.osim"
ARM = "opensim-models/Models/Arm26/arm26.osim"


def test_matches_opensim_inverse_dynamics_tool(data_root, shared_reference):
    """Every coordinate whose OpenSim peak exceeds 5 N·m (or N): RMS difference over 0.6–2.4 s
    at most 2% of that peak (measured: ~1e-6 %)."""
    model = torchmsk.load_model(data_root / SUBJECT)
    motion = torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot")
    prepared = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.5, 2.5))
    ref = read_storage(shared_reference / "ID" / "ID_subject01_walk1.sto")
    assert np.abs(prepared.time - ref.time).max() < 1e-9          # OpenSim's own time stamps
    res = run_inverse_dynamics(model, prepared,
                               external_loads=read_external_loads(data_root / PIPE / "subject01_walk1_grf.xml"))
    window = (ref.time >= 0.6 - 1e-6) & (ref.time <= 2.4 + 1e-6)
    checked = 0
    for j, c in enumerate(model.spec.coordinates):
        label = c.name + ("_moment" if c.motion_type == "rotational" else "_force")
        expect = ref.column(label)[window]
        peak = np.abs(expect).max()
        if peak <= 5.0:
            continue
        rms = np.sqrt(((res.tau[:, j].numpy()[window] - expect) ** 2).mean())
        assert rms <= 0.02 * peak, (label, rms, peak)
        assert rms <= 1e-4 * peak, (label, rms, peak)                # far tighter in practice
        checked += 1
    assert checked >= 18


def _lagrangian_tau(model, q, qd, qdd):
    """τ = d/dt ∂T/∂q̇ − ∂T/∂q + ∂V/∂q with T, V from forward kinematics only."""
    g = model.gravity

    def fk(x):
        R, p = model.body_poses(x)
        return R, p + (R @ model.body_com[..., None])[..., 0]

    def T(q, qd):
        (R, c), (dR, dc) = torch.func.jvp(fk, (q,), (qd,))
        W = dR @ R.transpose(-1, -2)
        w = torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], -1)
        I = R @ model.body_inertia @ R.transpose(-1, -2)
        return 0.5 * (model.body_mass * (dc * dc).sum(-1)).sum() + 0.5 * (w * (I @ w[..., None])[..., 0]).sum()

    def V(q):
        return -(model.body_mass * (fk(q)[1] @ g)).sum()
    momentum = lambda q, qd: torch.func.grad(T, argnums=1)(q, qd)
    _, dmom = torch.func.jvp(momentum, (q, qd), (qd, qdd))
    return dmom - torch.func.grad(T, argnums=0)(q, qd) + torch.func.grad(V)(q)


@pytest.mark.parametrize("key", [SUBJECT, RAJAGOPAL, ARM])
def test_rnea_equals_lagrangian_and_mass_matrix(data_root, key):
    model = torchmsk.load_model(data_root / key)
    gen = torch.Generator().manual_seed(3)
    for _ in range(3):
        q = model.default_pose() + 0.3 * torch.randn(model.n_q, generator=gen, dtype=torch.float64)
        qd = torch.randn(model.n_q, generator=gen, dtype=torch.float64)
        qdd = torch.randn(model.n_q, generator=gen, dtype=torch.float64)
        qd[model.dependent] = 0
        qdd[model.dependent] = 0
        tau = inverse_dynamics(model, q, qd, qdd, fold=True)
        ref = _lagrangian_tau(model, model.enforce_couplers(q), qd, qdd)
        ref[model.dependent] = 0
        assert torch.allclose(tau, ref, atol=1e-9, rtol=0), (tau - ref).abs().max()
        zero = torch.zeros_like(q)
        Mqdd = inverse_dynamics(model, q, zero, qdd, fold=True) - inverse_dynamics(model, q, zero, zero, fold=True)
        assert torch.allclose(mass_matrix(model, q) @ qdd, Mqdd, atol=1e-9)


FLOATING_CHAIN = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><Model name="chain">
 <gravity>0 -9.81 0</gravity>
 <BodySet><objects>
  <Body name="a"><mass>2</mass><mass_center>0.1 0.02 0</mass_center><inertia>0.03 0.02 0.04 0.001 0 0.002</inertia></Body>
  <Body name="b"><mass>1</mass><mass_center>0 -0.2 0.01</mass_center><inertia>0.01 0.005 0.01 0 0 0</inertia></Body>
 </objects></BodySet>
 <JointSet><objects>
  <FreeJoint name="free"><socket_parent_frame>/ground</socket_parent_frame><socket_child_frame>/bodyset/a</socket_child_frame>
   <coordinates><Coordinate name="rx"/><Coordinate name="ry"/><Coordinate name="rz"/><Coordinate name="tx"/><Coordinate name="ty"/><Coordinate name="tz"/></coordinates></FreeJoint>
  <PinJoint name="pin"><socket_parent_frame>a_off</socket_parent_frame><socket_child_frame>/bodyset/b</socket_child_frame>
   <coordinates><Coordinate name="hinge"/></coordinates>
   <frames><PhysicalOffsetFrame name="a_off"><socket_parent>/bodyset/a</socket_parent><translation>0.3 0 0</translation><orientation>0.2 0 0.1</orientation></PhysicalOffsetFrame></frames></PinJoint>
 </objects></JointSet>
</Model></OpenSimDocument>
"""


def test_gradcheck_floating_chain_and_arm26(tmp_path, data_root):
    path = tmp_path / "chain.osim"
    path.write_text(FLOATING_CHAIN)
    chain = torchmsk.load_model(path)
    arm = torchmsk.load_model(data_root / ARM)
    for model in (chain, arm):
        gen = torch.Generator().manual_seed(0)
        args = [torch.randn(2, model.n_q, generator=gen, dtype=torch.float64, requires_grad=True) for _ in range(3)]
        assert torch.autograd.gradcheck(lambda q, qd, qdd: inverse_dynamics(model, q, qd, qdd), args)
    # and the floating chain obeys the Lagrangian too
    gen = torch.Generator().manual_seed(5)
    q, qd, qdd = (torch.randn(7, generator=gen, dtype=torch.float64) for _ in range(3))
    assert torch.allclose(inverse_dynamics(chain, q, qd, qdd), _lagrangian_tau(chain, q, qd, qdd), atol=1e-10)


def test_gravity_and_point_loads_map_through_jacobians(data_root):
    """Static pose: τ = −Σ J_cᵀ m g (any gravity); a point force F at x on body b adds −J_xᵀ F."""
    model = torchmsk.load_model(data_root / SUBJECT)
    q = model.default_pose() + 0.2 * torch.randn(model.n_q, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    zero = torch.zeros_like(q)
    g = torch.tensor([1.0, -9.0, 2.0], dtype=torch.float64)
    kin = model.kinematics(q, jacobians=True)
    coms = model.body_coms(q)
    Jc = model.point_jacobians(kin, torch.arange(len(model.body_names)), coms)
    expect = -(Jc.transpose(-1, -2) @ (model.body_mass[:, None] * g)[..., None])[..., 0].sum(0)
    assert torch.allclose(inverse_dynamics(model, q, zero, zero, gravity=g), expect, atol=1e-10)
    b = model.body_index["calcn_r"]
    x = kin.p[b] + torch.tensor([0.05, -0.02, 0.01], dtype=torch.float64)
    F = torch.tensor([10.0, 700.0, -5.0], dtype=torch.float64)
    loads = BodyLoads(torch.tensor([b]), F[None], x[None], torch.zeros(1, 3, dtype=torch.float64))
    Jx = model.point_jacobians(kin, torch.tensor([b]), x[None])[0]
    diff = inverse_dynamics(model, q, zero, zero, loads=loads) - inverse_dynamics(model, q, zero, zero)
    assert torch.allclose(diff, -(Jx.T @ F), atol=1e-10)
    # moving: one forward pass (with the kinematics given) serves both load sets, the loads adding
    # −J_xᵀ F and the net wrench losing F and x × F
    gen = torch.Generator().manual_seed(2)
    qd, qdd = (torch.randn(model.n_q, generator=gen, dtype=torch.float64) for _ in range(2))
    wr = body_wrenches(model, q, qd, qdd, kin=model.kinematics(q))
    diff = generalized_forces(model, wr, loads=loads) - generalized_forces(model, wr)
    assert torch.allclose(diff, -(Jx.T @ F), atol=1e-10)
    full = inverse_dynamics(model, q, qd, qdd, full=True)
    f, m = wr.net_wrench(loads)
    assert torch.allclose(f, full.force - F, atol=1e-10)
    assert torch.allclose(m, full.moment - torch.linalg.cross(x, F), atol=1e-10)


# ---- bad input ---------------------------------------------------------------------------------
def _loads_variant(data_root, tmp_path, old, new):
    src = (data_root / PIPE / "subject01_walk1_grf.xml").read_text()
    assert old in src
    xml = tmp_path / "loads.xml"
    xml.write_text(src.replace(old, new).replace("subject01_walk1_grf.mot",
                                                 str(data_root / PIPE / "subject01_walk1_grf.mot")))
    return xml


def test_loads_naming_missing_body(data_root, tmp_path):
    model = torchmsk.load_model(data_root / SUBJECT)
    loads = read_external_loads(_loads_variant(data_root, tmp_path, "calcn_r", "foot_r"))
    with pytest.raises(ModelError, match="foot_r"):
        measured_body_loads(model, loads, np.array([1.0]))


def test_loads_naming_missing_column(data_root, tmp_path):
    with pytest.raises(MotionError, match="1_ground_force_q"):
        read_external_loads(_loads_variant(data_root, tmp_path, "1_ground_force_p", "1_ground_force_q"))


def test_grf_time_range_must_cover_motion(data_root):
    model = torchmsk.load_model(data_root / SUBJECT)
    motion = torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot")   # runs to 4.0 s
    prepared = prepare_motion(model, motion)
    loads = read_external_loads(data_root / PIPE / "subject01_walk1_grf.xml")      # stops at 2.5 s
    with pytest.raises(MotionError, match="cover"):
        run_inverse_dynamics(model, prepared, external_loads=loads)


def test_grf_in_millimetres_detected(data_root, tmp_path):
    src = read_storage(data_root / PIPE / "subject01_walk1_grf.mot")
    from torchmsk.io.storage import write_storage
    data = src.data.copy()
    for i, l in enumerate(src.labels):
        if "_p" in l:
            data[:, i] *= 1000.0
    write_storage(tmp_path / "grf_mm.mot", src.time, src.labels, data)
    xml = tmp_path / "loads.xml"
    xml.write_text((data_root / PIPE / "subject01_walk1_grf.xml").read_text().replace(
        "subject01_walk1_grf.mot", str(tmp_path / "grf_mm.mot")))
    model = torchmsk.load_model(data_root / SUBJECT)
    motion = torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot")
    prepared = prepare_motion(model, motion, time_range=(0.6, 1.0))
    with pytest.raises(MotionError, match="millimetres"):
        run_inverse_dynamics(model, prepared, external_loads=read_external_loads(xml))


def test_id_cli_writes_opensim_columns(data_root, tmp_path, monkeypatch):
    from torchmsk.cli.main import main
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    out = tmp_path / "id.sto"
    assert main(["id", "--lowpass", "6", "--time-range", "0.6,1.2", "--out", str(out)]) == 0
    s = read_storage(out)
    assert s.labels[0] == "pelvis_tilt_moment" and "pelvis_tx_force" in s.labels and len(s.labels) == 23
    bal = read_storage(tmp_path / "id_balance.sto")
    assert {"zmp_x", "tau_plus_norm", "zmp_inside"} <= set(bal.labels)
    assert (tmp_path / "id_grf.mot").exists() and (tmp_path / "id_grf.xml").exists()
