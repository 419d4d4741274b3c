"""Ground contact, ZMP and balance violation (paper §6.1–6.2, eq. 8): analytic cases, a second
convex-hull implementation (scipy.spatial), rotation invariance, and the estimated ground reactions
of the subject01 walk against its measured force plates."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull, Delaunay

import torchmsk
from torchmsk.dynamics.contact import (ContactPoint, GroundContact, GroundPlane, closest_point_in_hull,
                                       split_support, zero_moment_point)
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


def test_balance_margin_is_the_violation_about_the_shrunk_foot(data_root):
    """Closed form: the margin moves each of the rectangle's corners the margin m towards its
    centre (all at L = √(0.1² + 0.05²) from it), i.e. scales the foot by 1 − m/L about its
    centre, so s_margin is (p − p_m) × f about the shrunk front edge's midpoint
    p_m = centre + (1 − m/L)(p* − centre); a ZMP inside the foot but past the shrunk edge has
    s = 0 and s_margin ≠ 0; with margin 0, s_margin is s."""
    model = torchmsk.load_model(data_root / SUBJECT)
    m = 0.02
    plain = _square_foot_contact(model)
    gc = GroundContact(model, [ContactPoint(n, "calcn_r", tuple(loc.tolist()), "right")
                               for n, loc in zip(plain.names, plain.local)], margin=m).double()
    q = model.default_pose()
    kin = model.kinematics(q)
    x = gc.positions(kin)
    for c in (gc, plain):
        c.plane.point.copy_(torch.tensor([0.0, float(x[:, 1].mean()), 0.0], dtype=f64))
    x = gc.positions(kin)
    on, com, g = torch.ones(4, dtype=torch.bool), model.center_of_mass(q), model.gravity
    centre, f = x.mean(0), torch.tensor([0.0, 700.0, 0.0], dtype=f64)
    front = centre + torch.tensor([0.1, 0.0, 0.0], dtype=f64)
    p_m = centre + (1 - m / np.hypot(0.1, 0.05)) * (front - centre)
    for ahead in (0.5, 0.09):                                   # outside; inside, past the shrunk edge
        p = centre + torch.tensor([ahead, 0.0, 0.0], dtype=f64)
        b = gc.balance(kin, f, torch.linalg.cross(p, f), on, com, g)
        assert torch.allclose(b.s_margin, torch.linalg.cross(p - p_m, f), atol=1e-9)
        assert torch.allclose(b.s, torch.linalg.cross(p - front, f) if ahead > 0.1 else torch.zeros(3, dtype=f64),
                              atol=1e-9)
        assert torch.equal(plain.balance(kin, f, torch.linalg.cross(p, f), on, com, g).s_margin,
                           plain.balance(kin, f, torch.linalg.cross(p, f), on, com, g).s)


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
    claim; measured 3.0/4.0 % against 4.0/4.7 % with the split a floor can give, 4.7/5.1 % against
    13.8/14.1 % with the paper's shares everywhere and the CoPs clamped into the feet); in single
    support the ZMP is the centre of pressure, so the estimate must fall within half a foot's width (5 cm) of the measured one on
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


# --- ground reactions a floor can give (split_support) ---------------------------------------

def _box(cx, cz, hx, hz):
    return [(cx - hx, cz - hz), (cx + hx, cz - hz), (cx + hx, cz + hz), (cx - hx, cz + hz)]


# two feet side by side (plane coordinates), each 0.2 × 0.08 m
FEET = torch.tensor(_box(0.0, -0.1, 0.1, 0.04) + _box(0.0, 0.1, 0.1, 0.04), dtype=f64)
FOOT = torch.tensor([0] * 4 + [1] * 4)


def _paper_shares(p, uv, contact, foot, eps=1e-3):
    """§6.1: shares in proportion to the inverse distance of each foot's centre from p."""
    w = []
    for f in (0, 1):
        m = (contact & (foot == f)).to(uv.dtype)
        centre = (uv * m[..., None]).sum(-2) / m.sum(-1, keepdim=True)
        w.append(1.0 / ((centre - p).norm(dim=-1) + eps))
    w = torch.stack(w, -1)
    return w / w.sum(-1, keepdim=True)


def test_split_support_two_feet_closed_form():
    """Analytic (box feet, so the constraints separate by axis): at p = (0.09, −0.1), inside the
    right foot 1 cm from its front, the paper's shares (0.708, 0.292) cannot put p between CoPs
    inside the feet — along z, w₀c₀ + w₁c₁ = −0.1 with c₀ ≤ −0.06, c₁ ≥ 0.06 needs w₀ ≥ 0.8 — so
    w = (0.8, 0.2) and the CoPs are the corners (0.1, −0.14), (0.05, 0.06) (KKT: the x share of
    the constraint binds at the right foot's front edge); at p = (0.09, 0.05) the paper's shares
    can, but their nearest CoPs c_i = centre_i + w_i μ put the left one 6 mm past its front: it
    stops there, c₁ = (0.1, 0.1 + w₁μ_z), and c₀ = ((0.09 − 0.1 w₁)/w₀, −0.1 + w₀μ_z)."""
    on = torch.ones(8, dtype=torch.bool)
    p = torch.tensor([[0.09, -0.1], [0.09, 0.05]], dtype=f64)
    paper = _paper_shares(p, FEET, on, FOOT)
    W, c = split_support(p, FEET, on.expand(2, 8), FOOT, paper)
    assert float(paper[0, 0]) == pytest.approx(0.7077, abs=1e-4)
    assert torch.allclose(W[0], torch.tensor([0.8, 0.2], dtype=f64), atol=1e-12)
    assert torch.allclose(c[0], torch.tensor([[0.1, -0.14], [0.05, 0.06]], dtype=f64), atol=1e-12)
    w0, w1 = paper[1]
    mu_z = (0.05 - (-0.1 * w0 + 0.1 * w1)) / (w0 ** 2 + w1 ** 2)
    assert torch.equal(W[1], paper[1])
    assert torch.allclose(c[1], torch.stack([torch.stack([(0.09 - 0.1 * w1) / w0, -0.1 + w0 * mu_z]),
                                             torch.stack([torch.tensor(0.1, dtype=f64), 0.1 + w1 * mu_z])]),
                          atol=1e-12)
    assert torch.allclose((W[..., None] * c).sum(-2), p, atol=1e-12)     # the forces act at p


def _hull_halfplanes(pts):
    """scipy.spatial's hull facets as A x + b ≤ 0 (a point or a segment: its bounding box and line)."""
    if len(pts) >= 3:
        try:
            eq = ConvexHull(pts).equations
            return eq[:, :2], eq[:, 2]
        except Exception:
            pass
    lo, hi = pts.min(0), pts.max(0)
    A = [[1, 0], [-1, 0], [0, 1], [0, -1]]
    b = [-hi[0], lo[0], -hi[1], lo[1]]
    if len(pts) >= 2 and np.ptp(pts, 0).max() > 0:
        d = pts[-1] - pts[0]
        nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        A += [nrm, -nrm]
        b += [-nrm @ pts[0], nrm @ pts[0]]
    return np.array(A, float), np.array(b, float)


def _scipy_split(p, P0, P1, paper0):
    """Independent solution: scipy linprog for the interval of shares with CoPs inside the feet
    (variables w₀, y₀ = w₀c₀: y₀ ∈ w₀P₀, p − y₀ ∈ (1 − w₀)P₁), the paper's share clamped to it,
    then SLSQP for the CoPs nearest the feet's centres with w₀c₀ + w₁c₁ = p."""
    from scipy.optimize import linprog, minimize
    A0, b0 = _hull_halfplanes(P0)
    A1, b1 = _hull_halfplanes(P1)
    A_ub = np.vstack([np.column_stack([b0, A0]), np.column_stack([-b1, -A1])])
    b_ub = np.concatenate([np.zeros(len(b0)), -b1 - A1 @ p])
    bounds = [(0, 1), (None, None), (None, None)]
    lo = linprog([1, 0, 0], A_ub=A_ub, b_ub=b_ub, bounds=bounds).x[0]
    hi = linprog([-1, 0, 0], A_ub=A_ub, b_ub=b_ub, bounds=bounds).x[0]
    w0 = min(max(paper0, lo), hi)
    w1 = 1 - w0
    ctr0, ctr1 = P0.mean(0), P1.mean(0)
    if min(w0, w1) < 1e-9:          # one foot takes it all, at p; the other's CoP stays at its centre
        return w0, (np.stack([p, ctr1]) if w0 > 0.5 else np.stack([ctr0, p])), None
    cons = [{"type": "eq", "fun": lambda x: w0 * x[:2] + w1 * x[2:] - p},
            {"type": "ineq", "fun": lambda x: -(A0 @ x[:2] + b0)},
            {"type": "ineq", "fun": lambda x: -(A1 @ x[2:] + b1)}]
    x0 = np.concatenate([ctr0, ctr1])
    res = minimize(lambda x: ((x - x0) ** 2).sum(), x0, jac=lambda x: 2 * (x - x0), constraints=cons,
                   method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
    c = res.x.reshape(2, 2)
    assert np.abs(w0 * c[0] + w1 * c[1] - p).max() < 1e-8, res.message     # a solution, if not
    assert max((A0 @ c[0] + b0).max(), (A1 @ c[1] + b1).max()) < 1e-8, res.message   # converged exactly
    return w0, c, res.fun


def test_split_support_matches_scipy():
    """Random feet (3–6 points each, some touching with one or two), ZMPs inside the hull of both
    (half of them on its boundary, where the paper's shares rarely fit), batched: the shares and
    CoPs against scipy (linprog + SLSQP); the forces act at the ZMP; every CoP inside its foot."""
    rng = np.random.default_rng(1)
    N, K = 120, 12
    uv = np.concatenate([rng.normal([0.05, -0.1], [0.08, 0.03], (N, 6, 2)),
                         rng.normal([0.15, 0.12], [0.08, 0.03], (N, 6, 2))], 1)
    contact = np.zeros((N, K), bool)
    for n in range(N):
        for f in (0, 1):
            k = rng.choice([1, 2, 3, 4, 6], p=[0.1, 0.1, 0.2, 0.2, 0.4])
            contact[n, 6 * f + rng.choice(6, k, replace=False)] = True
    foot = torch.tensor([0] * 6 + [1] * 6)
    p = np.zeros((N, 2))
    for n in range(N):
        pts = uv[n][contact[n]]
        w = rng.dirichlet(np.ones(len(pts)) * 0.3)
        p[n] = w @ pts
    edge = rng.random(N) < 0.5                  # half on the boundary of the support
    far = p + rng.normal(0, 1, (N, 2))
    c_edge, _ = closest_point_in_hull(torch.tensor(far), torch.tensor(uv), torch.tensor(contact))
    p = np.where(edge[:, None], c_edge.numpy(), p)
    ut, ct, pt = torch.tensor(uv), torch.tensor(contact), torch.tensor(p)
    paper = _paper_shares(pt, ut, ct, foot)
    W, c = split_support(pt, ut, ct, foot, paper)
    assert torch.allclose((W[..., None] * c).sum(-2), pt, atol=1e-10)
    W2, c2 = split_support(pt.reshape(2, 60, 2), ut.reshape(2, 60, K, 2), ct.reshape(2, 60, K), foot,
                           paper.reshape(2, 60, 2))                       # two leading dims
    assert torch.allclose(W2.reshape(N, 2), W, atol=1e-15) and torch.allclose(c2.reshape(N, 2, 2), c, atol=1e-15)
    moved = 0
    for n in range(N):
        P0, P1 = uv[n, :6][contact[n, :6]], uv[n, 6:][contact[n, 6:]]
        w0, cs, best = _scipy_split(p[n], P0, P1, float(paper[n, 0]))
        moved += abs(w0 - float(paper[n, 0])) > 1e-6
        assert float(W[n, 0]) == pytest.approx(w0, abs=1e-7), n
        if best is not None:     # no worse than scipy's (the optimum is unique: strictly convex)
            ours = ((c[n].numpy() - np.stack([P0.mean(0), P1.mean(0)])) ** 2).sum()
            assert ours <= best + 1e-10, n
        assert np.abs(c[n].numpy() - cs).max() < 1e-4, n
        for f, P in ((0, P0), (1, P1)):
            assert _hull_distance_scipy(c[n, f].numpy(), P) < 1e-9
    assert moved >= 10          # the case the split exists for is exercised


def test_split_support_unchanged_where_paper_fits():
    """Where the paper's shares with the nearest CoPs c_i = centre_i + w_i μ (μ = (p − Σ w_i
    centre_i)/Σ w_i²) already lie in their feet — checked with scipy's Delaunay — the split is
    the paper's (to rounding); single support gives the whole wrench at p."""
    rng = np.random.default_rng(2)
    N = 400
    on = torch.ones(N, 8, dtype=torch.bool)
    p = torch.tensor(rng.uniform([-0.1, -0.14], [0.1, 0.14], (N, 2)))
    paper = _paper_shares(p, FEET, on, FOOT)
    W, c = split_support(p, FEET.expand(N, 8, 2), on, FOOT, paper)
    centres = torch.stack([FEET[:4].mean(0), FEET[4:].mean(0)])
    mu = (p - paper @ centres) / (paper ** 2).sum(-1, keepdim=True)
    c_paper = centres + paper[..., None] * mu[:, None]
    fits = np.array([all(Delaunay(FEET[4 * f:4 * f + 4].numpy()).find_simplex(c_paper[n, f].numpy()) >= 0
                         for f in (0, 1)) for n in range(N)])
    assert 50 < fits.sum() < N
    assert torch.equal(W[fits], paper[fits]) and torch.allclose(c[fits], c_paper[fits], rtol=0, atol=1e-15)
    assert (c[~fits] - c_paper[~fits]).abs().amax((-1, -2)).min() > 1e-6     # elsewhere they move
    single = on.clone()
    single[:, 4:] = False
    W1, c1 = split_support(p[:3] * 0 + FEET[:4].mean(0), FEET, single[:3], FOOT,
                           torch.tensor([[1.0, 0.0]] * 3, dtype=f64))
    assert torch.equal(W1, torch.tensor([[1.0, 0.0]] * 3, dtype=f64))
    assert torch.allclose(c1[:, 0], FEET[:4].mean(0).expand(3, 2))


def test_split_support_gradient():
    """Finite differences (gradcheck) through both binding cases of the closed-form test: the
    shares moved to the end of their interval, and a CoP held on its foot's edge."""
    on = torch.ones(2, 8, dtype=torch.bool)
    # the boxes' corners moved by ≤ 2 mm: no two points tie for a support direction (a kink)
    feet = FEET + 2e-3 * torch.tensor(np.random.default_rng(3).uniform(-1, 1, (8, 2)))
    uv = feet.expand(2, 8, 2).clone().requires_grad_()
    p = torch.tensor([[0.09, -0.1], [0.09, 0.05]], dtype=f64, requires_grad=True)
    shares = _paper_shares(p.detach(), feet, on, FOOT).requires_grad_()
    W, c = split_support(p, uv, on, FOOT, shares)
    centres = torch.stack([feet[:4].mean(0), feet[4:].mean(0)])
    mu = (p[1] - shares[1] @ centres) / (shares[1] ** 2).sum()
    assert W[0, 0] != shares[0, 0] and torch.equal(W[1], shares[1])     # the two cases still:
    assert (c[1] - (centres + shares[1, :, None] * mu)).abs().max() > 1e-3  # the CoPs held in

    def f(p, uv, shares):
        W, c = split_support(p, uv, on, FOOT, shares)
        return torch.cat([W, c.flatten(-2)], -1)
    assert torch.autograd.gradcheck(f, (p, uv, shares))


def test_support_function_matches_amax_with_ties():
    """The support functions h(ν) of several point sets (values, and gradients with respect to
    the directions and the points) equal ``amax``'s and its autograd, ties included (integer
    points, axis directions: exact ties, whose gradient amax splits evenly), and −inf for an
    empty set; the same-foot pair lists equal a brute-force enumeration."""
    from torchmsk.dynamics.support import _same_foot_pairs, _support
    g = torch.Generator().manual_seed(0)
    uv = torch.randint(-2, 3, (5, 7, 2), generator=g).to(f64)
    normals = torch.cat([torch.eye(2, dtype=f64), -torch.eye(2, dtype=f64),
                         torch.randn(6, 2, generator=g, dtype=f64)]).expand(5, 10, 2)
    masks = torch.rand(5, 3, 7, generator=g) < 0.6
    masks[0, 2] = False                                                     # an empty set
    w = torch.randn(5, 3, 10, generator=g, dtype=f64)

    def grads(fn):
        x, n = uv.clone().requires_grad_(), normals.clone().requires_grad_()
        h = fn(n, x)
        torch.where(torch.isfinite(h), h * w, 0.0).sum().backward()
        return h.detach(), x.grad, n.grad
    ref = grads(lambda n, x: torch.where(masks[..., :, None, :], (n @ x.mT)[..., None, :, :], -torch.inf).amax(-1))
    new = grads(lambda n, x: _support(n, x[:, None], masks))
    assert torch.isneginf(new[0][0, 2]).all() and torch.equal(new[0], ref[0])
    for a, b in zip(new[1:], ref[1:]):
        assert torch.allclose(a, b, atol=1e-12)
    foot = torch.tensor([1, 0, 0, 1, 1, 0, 1])
    for diagonal in (False, True):
        i, j, *seg = _same_foot_pairs(foot, diagonal)
        brute = [(a, b) for a in range(7) for b in range(7) if foot[a] == foot[b] and (a < b or diagonal and a == b)]
        assert list(zip(i.tolist(), j.tolist())) == brute
        if diagonal:
            assert [[n for n, (a, b) in enumerate(brute) if a != b and foot[a] == f] for f in (0, 1)] == \
                [s.tolist() for s in seg]


def _two_foot_contact(model, kin, feet_uv):
    """Contact points on calcn_r / calcn_l placed (through the default pose) at ground points
    (x, z) = ``feet_uv``, all at one height, the plane through them."""
    from torchmsk.dynamics.contact import ContactPoint
    y = 0.0
    pts = []
    for k, (x, z) in enumerate(feet_uv.tolist()):
        body = "calcn_r" if k < 4 else "calcn_l"
        b = model.body_index[body]
        R, o = kin.R[b], kin.p[b]
        local = R.T @ (torch.tensor([x, y, z], dtype=f64) - o)
        pts.append(ContactPoint(f"c{k}", body, tuple(local.tolist()), "right" if k < 4 else "left"))
    return GroundContact(model, pts).double()


def test_balance_two_feet_no_horizontal_free_moment(data_root):
    """The whole ground model on a two-foot stance (the closed-form case at p = (0.09, −0.1), the
    ZMP inside the support): the paper's shares would need a free moment about a horizontal axis
    of at least 1.9 cm × 700 N (with them, Σ w_i c_i reaches z = −0.0815 at best); the feet now
    carry none, their forces w_i f act at CoPs inside them, and together they give exactly the
    wrench (inverse dynamics with the loads leaves no pelvis residual)."""
    model = torchmsk.load_model(data_root / SUBJECT)
    q = model.default_pose()
    kin = model.kinematics(q)
    # the feet's plane coordinates (x, z) for a y-up ground: GroundPlane's basis
    plane = GroundPlane((0.0, 1.0, 0.0)).double()
    xz = torch.linalg.solve(plane.basis[:, [0, 2]].T, FEET.T).T        # uv → (x, z)
    gc = _two_foot_contact(model, kin, xz)
    x = gc.positions(kin)
    assert torch.allclose(gc.plane.to_plane(x), FEET, atol=1e-12)
    p_uv = torch.tensor([0.09, -0.1], dtype=f64)
    zmp = gc.plane.from_plane(p_uv)
    f = torch.tensor([30.0, 700.0, -20.0], dtype=f64)
    m = torch.linalg.cross(zmp, f) + 5.0 * gc.plane.normal            # plus a free moment about the normal
    on = torch.ones(8, dtype=torch.bool)
    b = gc.balance(kin, f, m, on, model.center_of_mass(q), model.gravity)
    assert b.inside and b.s.abs().max() < 1e-12
    n = gc.plane.normal
    tau_h = b.loads.torque - (b.loads.torque @ n)[..., None] * n
    assert tau_h.abs().max() < 1e-10
    assert torch.allclose(b.weights, torch.tensor([0.8, 0.2], dtype=f64), atol=1e-12)
    assert torch.allclose(gc.plane.to_plane(b.loads.point), torch.tensor([[0.1, -0.14], [0.05, 0.06]], dtype=f64),
                          atol=1e-12)
    total = (torch.linalg.cross(b.loads.point, b.loads.force) + b.loads.torque).sum(0)
    assert torch.allclose(b.loads.force.sum(0), f, atol=1e-10) and torch.allclose(total, m, atol=1e-10)
    w0 = float(_paper_shares(p_uv, FEET, on, FOOT)[0])
    reach = -0.14 * w0 + 0.06 * (1 - w0)          # the most negative z that the paper's shares reach
    assert (reach - (-0.1)) * 700.0 > 12.0


def test_grf_realizability_hand_built():
    """Known answers on hand-built wrenches (y-up floor at 0, two square feet): a vertical free
    moment is realisable (0 horizontal); a torque (2, 0, −1.5) N·m is 2.5 N·m about a horizontal
    axis; a point 0.1 m above the floor with f = (100, 400, 0) N is, about its projection,
    (0.1 ĵ) × f = −10 k̂ N·m; a point at z = 0.3 lies 0.15 m outside a foot spanning z 0.05…0.15;
    a pull of 50 N is the least normal force (and not a loaded frame)."""
    from torchmsk.dynamics.rnea import BodyLoads
    from torchmsk.metrics import grf_realizability
    plane = GroundPlane((0.0, 1.0, 0.0)).double()
    sq = lambda x0, z0: [(x0, 0.0, z0), (x0 + 0.2, 0.0, z0), (x0 + 0.2, 0.0, z0 + 0.1), (x0, 0.0, z0 + 0.1)]
    points = torch.tensor([sq(0.0, -0.05) + sq(0.4, 0.05)] * 2, dtype=f64)           # (T=2, K=8, 3)
    support = torch.zeros(2, 2, 8, dtype=torch.bool)
    support[:, 0, :4] = support[:, 1, 4:] = True
    force = torch.tensor([[[0, 500, 0], [10, 300, 0]], [[0, -50, 0], [100, 400, 0]]], dtype=f64)
    point = torch.tensor([[[0.1, 0, 0], [0.5, 0, 0.3]], [[0.1, 0, 0], [0.5, 0.1, 0.1]]], dtype=f64)
    torque = torch.tensor([[[0, 3, 0], [2, 0, -1.5]], [[0, 0, 0], [0, 0, 0]]], dtype=f64)
    out = grf_realizability(BodyLoads(torch.tensor([0, 1]), force, point, torque), plane, points, support,
                            names=["right", "left"])
    r, l, a = out["right"], out["left"], out["all"]
    assert r["frames_loaded"] == 1 and r["free_moment_horizontal_max_Nm"] == pytest.approx(0, abs=1e-12)
    assert r["cop_outside_max_m"] == pytest.approx(0, abs=1e-12) and r["normal_force_min_N"] == -50
    assert l["frames_loaded"] == 2 and l["free_moment_horizontal_max_Nm"] == pytest.approx(10)
    assert l["free_moment_horizontal_rms_Nm"] == pytest.approx(np.sqrt((2.5 ** 2 + 10 ** 2) / 2))
    assert l["cop_outside_max_m"] == pytest.approx(0.15) and l["normal_force_min_N"] == 300
    assert a["frames_loaded"] == 3 and a["free_moment_horizontal_rms_Nm"] == pytest.approx(np.sqrt((2.5 ** 2 + 100) / 3))
    assert a["free_moment_horizontal_max_Nm"] == pytest.approx(10) and a["normal_force_min_N"] == -50
    with pytest.raises(torchmsk.errors.ConfigError, match="support"):
        grf_realizability(BodyLoads(torch.tensor([0, 1]), force, point, torque), plane, points, support[:, :1])


def test_walk_feet_carry_horizontal_moment_only_where_zmp_outside(walk):
    """The captured subject01 walk (ZMP often outside its support): each foot's moment about a
    horizontal axis is its share of the balance violation, w_i s — none where the ZMP is inside
    (s = 0) — and its CoP lies inside its own foot (scipy's hull, by the metric)."""
    model, prepared, kin, _ = walk
    need = inverse_dynamics(model, prepared.q, prepared.qd, prepared.qdd, full=True)
    gc = GroundContact(model).double()
    gc.fit_plane_height(gc.positions(kin))
    phases = gc.phases_from_motion(gc.positions(kin), prepared.time)
    b = gc.balance(kin, need.force, need.moment, phases, model.center_of_mass(prepared.q), model.gravity)
    n = gc.plane.normal
    tau_h = b.loads.torque - (b.loads.torque @ n)[..., None] * n
    assert torch.allclose(tau_h, b.weights[..., None] * b.s[:, None], atol=1e-9)
    assert (~b.inside).sum() > 10 and tau_h[b.inside].abs().max() < 1e-9
    for t in range(len(phases)):
        for f in (0, 1):
            pts = gc.plane.to_plane(b.points[t][phases[t] & (gc.foot == f)]).numpy()
            if b.weights[t, f] > 0:
                assert _hull_distance_scipy(gc.plane.to_plane(b.loads.point[t, f]).numpy(), pts) < 1e-9
