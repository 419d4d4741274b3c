"""Ground contact, ZMP and balance violation (paper §6.1–6.2, eq. 8): analytic cases, a second
convex-hull implementation (scipy.spatial), rotation invariance, and the estimated ground reactions
of the subject01 walk against its measured force plates."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull, Delaunay

import torchmsk
from torchmsk.dynamics.contact import GroundContact, GroundPlane, closest_point_in_hull, zero_moment_point
from torchmsk.dynamics.loads import measured_body_loads
from torchmsk.dynamics.rnea import inverse_dynamics
from torchmsk.dynamics.tool import prepare_motion
from torchmsk.io.external_loads import read_external_loads

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"
SUBJECT = PIPE + "OutputReference/subject01_simbody.osim"
f64 = torch.float64


def _hull_distance_scipy(p, pts):
    if len(pts) >= 3:
        try:
            hull = ConvexHull(pts)
        except Exception:        # collinear: fall through to segments
            hull = None
        if hull is not None:
            if Delaunay(pts[hull.vertices]).find_simplex(p) >= 0:
                return 0.0
            edges = [(pts[s[0]], pts[s[1]]) for s in hull.simplices]
        else:
            edges = [(a, b) for a in pts for b in pts]
    else:
        edges = [(a, b) for a in pts for b in pts]
    best = np.inf
    for a, b in edges:
        ab = b - a
        t = 0.0 if ab @ ab == 0 else np.clip((p - a) @ ab / (ab @ ab), 0, 1)
        best = min(best, np.linalg.norm(p - (a + t * ab)))
    return best


def test_closest_point_in_hull_matches_scipy():
    rng = np.random.default_rng(0)
    N = 300
    pts = rng.normal(size=(N, 8, 2))
    mask = np.zeros((N, 8), bool)
    for i in range(N):
        mask[i, rng.choice(8, rng.integers(1, 9), replace=False)] = True
    p = rng.normal(size=(N, 2)) * 1.5
    c, inside = closest_point_in_hull(torch.tensor(p), torch.tensor(pts), torch.tensor(mask))  # batched
    d = np.linalg.norm(c.numpy() - p, axis=-1)
    for i in range(N):
        expect = _hull_distance_scipy(p[i], pts[i][mask[i]])
        assert abs(d[i] - expect) < 1e-9
        assert bool(inside[i]) == (expect == 0.0 and mask[i].sum() >= 3)


def test_zmp_of_static_standing_is_com_projection(data_root):
    """Analytic: at rest the ground supplies f = −m g at the COM's vertical; ZMP = COM on ground."""
    model = torchmsk.load_model(data_root / SUBJECT)
    q = model.default_pose()
    zero = torch.zeros_like(q)
    need = inverse_dynamics(model, q, zero, zero, full=True)
    com = model.center_of_mass(q)
    plane = GroundPlane(point=(0.0, 0.1, 0.0)).double()
    zmp = zero_moment_point(plane, need.force, need.moment)
    assert torch.allclose(zmp, torch.tensor([com[0], 0.1, com[2]], dtype=f64), atol=1e-12)


def _square_foot_contact(model):
    from torchmsk.dynamics.contact import ContactPoint
    pts = [ContactPoint(f"c{i}", "calcn_r", loc, "right")
           for i, loc in enumerate([(0, -0.01, -0.05), (0.2, -0.01, -0.05), (0.2, -0.01, 0.05), (0, -0.01, 0.05)])]
    return GroundContact(model, pts).double()


def test_balance_violation_inside_outside_pull_and_flight(data_root):
    """s = 0 inside; outside, s is the tangential moment about the nearest polygon point,
    (p − p*) × f for a vertical force; pulling and flight give infeasible force residuals."""
    model = torchmsk.load_model(data_root / SUBJECT)
    gc = _square_foot_contact(model)
    q = model.default_pose()
    kin = model.kinematics(q)
    x = gc.positions(kin)
    gc.plane.point.copy_(torch.tensor([0.0, float(x[:, 1].mean()), 0.0], dtype=f64))
    x = gc.positions(kin)
    on = torch.ones(4, dtype=torch.bool)
    com = model.center_of_mass(q)
    g = model.gravity
    centre = x.mean(0)
    f = torch.tensor([0.0, 700.0, 0.0], dtype=f64)
    inside = gc.balance(kin, f, torch.linalg.cross(centre, f), on, com, g)
    assert inside.inside and inside.s.abs().max() < 1e-9 and inside.force_residual.abs().max() == 0
    p_out = centre + torch.tensor([0.5, 0.0, 0.0], dtype=f64)        # 0.5 m in front of the foot centre
    out = gc.balance(kin, f, torch.linalg.cross(p_out, f), on, com, g)
    assert not out.inside
    p_star = out.cop
    expect = torch.linalg.cross(p_out - p_star, f)
    assert torch.allclose(out.s, expect, atol=1e-9) and torch.allclose(out.zmp, p_out, atol=1e-9)
    assert abs(float((p_out - p_star)[0]) - (0.5 - 0.1)) < 1e-9     # foot spans x ± 0.1 about its centre
    pull = gc.balance(kin, -f, torch.linalg.cross(centre, -f), on, com, g)
    assert torch.allclose(pull.force_residual, -f)
    fly = gc.balance(kin, f, torch.linalg.cross(centre, f), torch.zeros(4, dtype=torch.bool), com, g)
    assert torch.allclose(fly.force_residual, f)


def test_tilted_plane_rotation_invariance():
    """A slope: rotating plane and wrench together rotates the ZMP with them, on the plane."""
    R = torch.tensor(torchmsk.model.osim.body_fixed_xyz([0.0, 0.0, np.deg2rad(30)]), dtype=f64)
    f = torch.tensor([30.0, 650.0, -10.0], dtype=f64)
    m = torch.tensor([20.0, 5.0, 60.0], dtype=f64)
    flat = GroundPlane((0, 1, 0), (0, 0, 0)).double()
    tilt = GroundPlane((R @ torch.tensor([0.0, 1.0, 0.0], dtype=f64)).tolist(), (0, 0, 0)).double()
    z_flat = zero_moment_point(flat, f, m)
    z_tilt = zero_moment_point(tilt, R @ f, R @ m)
    assert torch.allclose(R @ z_flat, z_tilt, atol=1e-12) and abs(float(tilt.height(z_tilt))) < 1e-12


@pytest.fixture(scope="module")
def walk(data_root):
    model = torchmsk.load_model(data_root / SUBJECT)
    motion = torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot")
    prepared = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.5, 2.5))
    kin = model.kinematics(prepared.q)
    measured = measured_body_loads(model, read_external_loads(data_root / PIPE / "subject01_walk1_grf.xml"),
                                   prepared.time, kin)
    return model, prepared, kin, measured


def test_estimated_ground_reactions_vs_force_plates(walk):
    """Estimated ground reactions against the treadmill's force plates on the subject01 walk.
    Tolerances from outside the code: each foot's vertical force within the RMS error of the
    standard kinematics-only split, the smooth transition assumption, in walking — 0.84 N/kg
    (8.6 % body weight; Park & Lee 2026, J. Sensor Sci. Technol. 35(3):225, against force plates)
    — and the default zmp split closer to the plates than the paper's com split (the README's
    claim; measured 4.7/5.1 % against 13.8/14.1 %); in single support the ZMP is the centre of
    pressure, so the estimate must fall within half a foot's width (5 cm) of the measured one on
    average, or it would not say which side of the foot carries the load (measured 3.4 cm)."""
    model, prepared, kin, measured = walk
    need = inverse_dynamics(model, prepared.q, prepared.qd, prepared.qdd, full=True)
    BW = model.total_mass * 9.80665
    results = {}
    for split in ("zmp", "com"):
        gc = GroundContact(model, split=split).double()
        gc.fit_plane_height(gc.positions(kin))
        x = gc.positions(kin)
        phases = gc.phases_from_motion(x, prepared.time)
        assert gc.estimated_ground_velocity[0] == pytest.approx(-1.15, abs=0.05)   # treadmill belt
        assert (phases == gc.phases_from_loads(x, measured)).float().mean() > 0.85
        b = gc.balance(kin, need.force, need.moment, phases, model.center_of_mass(prepared.q), model.gravity)
        # the feet carry exactly the wrench the motion needs: no pelvis residual
        tau = inverse_dynamics(model, prepared.q, prepared.qd, prepared.qdd, loads=b.loads)
        assert tau[:, :6].abs().max() < 1e-8
        rms = ((b.loads.force[..., 1] - measured.force[..., 1]) ** 2).mean(0).sqrt() / BW
        results[split] = rms
        single = (measured.force[..., 1] > 20).sum(-1) == 1
        cop = torch.where((measured.force[:, 0, 1] > 20)[:, None], measured.point[:, 0], measured.point[:, 1])
        dist = (b.zmp - cop)[single][:, [0, 2]].norm(dim=-1).mean()
        assert dist < 0.05
    assert (results["zmp"] < 0.84 / 9.80665).all()
    assert (results["zmp"] < results["com"]).all()


def test_closest_point_in_hull_edge_cases():
    """Analytic: a unit square's edge, vertex and centre are inside; points on a line have no area;
    a point outside maps to its orthogonal foot on the nearest edge; inactive points are ignored."""
    sq = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [5.0, 5.0]], dtype=f64)
    mask = torch.tensor([True, True, True, True, False])
    p = torch.tensor([[0.5, 0.0], [1.0, 1.0], [0.5, 0.5], [0.5, -2.0], [3.0, 3.0]], dtype=f64)
    c, inside = closest_point_in_hull(p, sq.expand(5, 5, 2), mask.expand(5, 5))
    assert inside.tolist() == [True, True, True, False, False]
    assert torch.allclose(c, torch.tensor([[0.5, 0.0], [1.0, 1.0], [0.5, 0.5], [0.5, 0.0], [1.0, 1.0]], dtype=f64))
    line = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], dtype=f64)
    c, inside = closest_point_in_hull(torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=f64), line.expand(2, 3, 2),
                                      torch.ones(2, 3, dtype=torch.bool))
    assert inside.tolist() == [False, False]
    assert torch.allclose(c, torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=f64))


def test_closest_point_in_hull_gradient():
    """Finite differences (gradcheck): the closest point outside is differentiable in p and the points."""
    pts = torch.tensor([[[0.0, 0.0], [1.0, 0.1], [0.9, 1.0], [0.1, 0.8]]], dtype=f64, requires_grad=True)
    p = torch.tensor([[0.4, -0.7]], dtype=f64, requires_grad=True)
    mask = torch.ones(1, 4, dtype=torch.bool)
    assert torch.autograd.gradcheck(lambda p, x: closest_point_in_hull(p, x, mask)[0], (p, pts))
