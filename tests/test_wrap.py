"""Tests of torchmsk.model.wrap: OpenSim's wrap objects and GeometryPath wrapping logic.

Independent sources: OpenSim 4.6 (tests/data/wrap_reference.json, made by
scripts/make_wrap_reference.py: lengths, moment arms, path points and wrap frames of synthetic
pin-joint models, arm26 and Rajagopal2016), closed-form geodesics on cylinders and spheres,
finite differences, and torch.autograd.gradcheck.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from torchmsk.errors import ModelError
from torchmsk.model import wrap as W
from torchmsk.model.spec import FrameRef, PathWrapSpec, WrapObjectSpec

DT = torch.float64
REF = json.loads((Path(__file__).parent / "data" / "wrap_reference.json").read_text())
LENGTH_TOL = 1e-6  # m, paths over cylinders and spheres only
ELLIPSOID_LENGTH_TOL = 1e-4  # m, paths with an ellipsoid


def t(x, dtype=DT):
    return torch.tensor(x, dtype=dtype)


# --------------------------------------------------------------------------------------------
# building wrapped_path inputs from the reference file
# --------------------------------------------------------------------------------------------
def object_table(case) -> W.WrapObjectTable:
    """The case's wrap objects, with the parameters OpenSim reported."""
    return W.WrapObjectTable.from_specs([SimpleNamespace(**o) for o in case["objects"]], dtype=DT)


def path_tables(case):
    """(wrap_object, wrap_range, wrap_method, uses_ellipsoid) for the case's muscles."""
    index = {o["name"]: i for i, o in enumerate(case["objects"])}
    wraps = [[SimpleNamespace(wrap_object=w["object"], range=w["range"], method=w["method"])
              for w in m["wraps"]] for m in case["muscles"]]
    obj, rng, method = W.path_wrap_tables(wraps, index)
    kinds = [o["kind"] for o in case["objects"]]
    ellipsoid = torch.tensor([any(kinds[index[w.wrap_object]] == "WrapEllipsoid" for w in row)
                              for row in wraps])
    return obj, rng, method, ellipsoid


def frame_tensors(case, frames):
    """Path points (F, M, P, 3), active (F, M, P), object frames (F, n, 3, 3), (F, n, 3)."""
    n_points = max(len(m["points"]) for m in case["muscles"])
    F, M = len(frames), len(case["muscles"])
    points = torch.zeros(F, M, n_points, 3, dtype=DT)
    active = torch.zeros(F, M, n_points, dtype=torch.bool)
    for f, fr in enumerate(frames):
        for i, (pts, act) in enumerate(zip(fr["points"], fr["active"])):
            points[f, i, :len(pts)] = t(pts)
            active[f, i, :len(act)] = torch.tensor(act)
    R = t([fr["object_R"] for fr in frames])
    p = t([fr["object_p"] for fr in frames])
    return points, active, R, p


def reference_lengths(case_name: str):
    case = REF[case_name]
    obj, rng, method, ellipsoid = path_tables(case)
    points, active, R, p = frame_tensors(case, case["frames"])
    out = W.wrapped_path(points, active, obj, rng, object_table(case), R, p, wrap_method=method)
    ref = t([fr["length"] for fr in case["frames"]])
    return out, ref, ellipsoid


def assert_lengths(length, ref, ellipsoid, names):
    err = (length - ref).abs()
    tol = torch.where(ellipsoid, ELLIPSOID_LENGTH_TOL, LENGTH_TOL)
    bad = [(names[m], float(err[:, m].max())) for m in range(len(names))
           if bool((err[:, m] > tol[m]).any())]
    assert not bad, f"lengths off OpenSim's (muscle, max error m): {bad}"


# --------------------------------------------------------------------------------------------
# the synthetic pin-joint model: forward kinematics with one joint angle per muscle
# --------------------------------------------------------------------------------------------
class PinModel:
    """The reference's ground + arm PinJoint model with torch forward kinematics.

    Every muscle gets its own copy of its wrap objects and its own joint angle, so one backward
    pass of the summed lengths gives every muscle's -moment arm.
    """

    def __init__(self, case):
        self.case = case
        joint = case["joint"]
        self.R_parent = W.body_fixed_xyz_rotation(t(joint["parent_orientation"]))
        self.o_parent = t(joint["parent_location"])
        obj, self.rng, self.method, self.ellipsoid = path_tables(case)
        M, n_slots = obj.shape
        copies = obj.clamp(min=0).reshape(-1)
        self.objects = object_table(case).take(copies)
        self.wrap_object = torch.where(obj >= 0, torch.arange(M * n_slots).reshape(M, n_slots), -1)
        self.owner = torch.arange(M).repeat_interleave(n_slots)
        self.on_arm = torch.tensor([case["objects"][k]["frame"] == "arm" for k in copies.tolist()])
        self.n_points = max(len(m["points"]) for m in case["muscles"])

    def arm_pose(self, q):
        c, s = torch.cos(q), torch.sin(q)
        zero, one = torch.zeros_like(q), torch.ones_like(q)
        Rz = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).reshape(*q.shape, 3, 3)
        return self.R_parent @ Rz, self.o_parent.expand(*q.shape, 3)

    def inputs(self, q):
        """q (F, M) -> wrapped_path's points (F, M, P, 3), object_R, object_p."""
        R_arm, p_arm = self.arm_pose(q)
        rows = []
        for i, m in enumerate(self.case["muscles"]):
            row = []
            for pt in m["points"]:
                loc = t(pt["location"])
                row.append(loc.expand(q.shape[0], 3) if pt["frame"] == "ground"
                           else p_arm[:, i] + (R_arm[:, i] @ loc[:, None])[..., 0])
            row += [torch.zeros(q.shape[0], 3, dtype=DT)] * (self.n_points - len(row))
            rows.append(torch.stack(row, -2))
        eye = torch.eye(3, dtype=DT)
        body_R = torch.where(self.on_arm[:, None, None], R_arm[:, self.owner], eye)
        body_p = torch.where(self.on_arm[:, None], p_arm[:, self.owner], torch.zeros(3, dtype=DT))
        object_R, object_p = W.wrap_object_frames(body_R, body_p, self.objects)
        return torch.stack(rows, -3), object_R, object_p

    def path(self, q, active) -> W.WrappedPath:
        points, object_R, object_p = self.inputs(q)
        return W.wrapped_path(points, active, self.wrap_object, self.rng, self.objects,
                              object_R, object_p, wrap_method=self.method)


@pytest.fixture(scope="module")
def synthetic():
    """Lengths and autograd moment arms of the synthetic model at OpenSim's joint angles."""
    case = REF["synthetic"]
    model = PinModel(case)
    M = len(case["muscles"])
    q = t([fr["q"] for fr in case["frames"]])[:, None].repeat(1, M).requires_grad_(True)
    _, active, _, _ = frame_tensors(case, case["frames"])
    path = model.path(q, active)
    (grad,) = torch.autograd.grad(path.length.sum(), q)
    return dict(case=case, model=model, q=q.detach(), active=active,
                length=path.length.detach(), wrapped=path.wrapped, moment_arm=-grad)


# --------------------------------------------------------------------------------------------
# parsing and tables
# --------------------------------------------------------------------------------------------
def test_parse_quadrant_spellings():
    """Source: WrapObject::extendFinalizeFromProperties's list of quadrant strings."""
    assert W.parse_quadrant("all") == (-1, 0)
    assert W.parse_quadrant("Unassigned") == (-1, 0)
    assert W.parse_quadrant("x") == W.parse_quadrant("+X") == (0, 1)
    assert W.parse_quadrant("-y") == W.parse_quadrant("-Y") == (1, -1)
    assert W.parse_quadrant("+z") == (2, 1)
    for bad in ("xy", "+w", "none", "-all"):
        with pytest.raises(ModelError, match="quadrant"):
            W.parse_quadrant(bad)
    with pytest.raises(ModelError, match="method"):
        W.parse_wrap_method("geodesic")


def cylinder(**kw):
    base = dict(name="c", kind="cylinder", frame=FrameRef.identity("arm"), radius=0.01,
                length=0.1)
    return WrapObjectSpec(**{**base, **kw})


def test_object_table_from_parsed_specs():
    """Source: OpenSim's property checks, and the parser's frames passed through unchanged."""
    R = W.body_fixed_xyz_rotation(t([0.3, -0.2, 0.1])).numpy()
    table = W.WrapObjectTable.from_specs([
        cylinder(frame=FrameRef("arm", R, [0.01, 0.02, 0.03]), quadrant="-y"),
        WrapObjectSpec("s", "sphere", FrameRef.identity("ground"), radius=0.02, active=False),
        WrapObjectSpec("e", "WrapEllipsoid", FrameRef.identity("ground"),
                       dimensions=(0.01, 0.02, 0.03))])
    assert table.kind.tolist() == [W.CYLINDER, W.SPHERE, W.ELLIPSOID]
    assert table.quadrant.tolist() == [[1, -1], [-1, 0], [-1, 0]]
    assert table.active.tolist() == [True, False, True]
    assert torch.allclose(table.rotation[0], t(R))
    assert table.translation[0].tolist() == [0.01, 0.02, 0.03]
    assert table.take(torch.tensor([2, 0])).kind.tolist() == [W.ELLIPSOID, W.CYLINDER]
    single = table.to(dtype=torch.float32)
    assert single.radius.dtype == torch.float32 and single.kind.dtype == torch.long
    with pytest.raises(ModelError, match="WrapTorus"):
        W.WrapObjectTable.from_specs([cylinder(kind="WrapTorus")])
    with pytest.raises(ModelError, match="radius"):
        W.WrapObjectTable.from_specs([cylinder(radius=-1.0)])
    with pytest.raises(ModelError, match="a.osim:12: wrap object 'c'.*quadrant"):
        W.WrapObjectTable.from_specs([cylinder(quadrant="q", where="a.osim:12")])


def test_path_wrap_tables():
    """Source: OpenSim's PathWrapSet semantics (order kept, -1 padding, method names)."""
    obj, rng, method = W.path_wrap_tables(
        [[PathWrapSpec("b", "midpoint", (2, 3)), PathWrapSpec("a")], []], {"a": 0, "b": 1},
        muscle_names=["m1", "m2"])
    assert obj.tolist() == [[1, 0], [-1, -1]]
    assert rng.tolist() == [[[2, 3], [-1, -1]], [[-1, -1], [-1, -1]]]
    assert method.tolist() == [[W.MIDPOINT, W.HYBRID], [W.HYBRID, W.HYBRID]]
    with pytest.raises(ModelError, match="muscle 'm1' wraps over 'x'"):
        W.path_wrap_tables([[PathWrapSpec("x")]], {"a": 0}, muscle_names=["m1"])


def test_pin_model_matches_opensim_kinematics():
    """Source: OpenSim's path points and wrap-object frames in ground for the synthetic model."""
    case = REF["synthetic"]
    model = PinModel(case)
    q = t([fr["q"] for fr in case["frames"]])
    points, R, p = model.inputs(q[:, None].repeat(1, len(case["muscles"])))
    ref_points, active, ref_R, ref_p = frame_tensors(case, case["frames"])
    obj, _, _, _ = path_tables(case)
    copies = obj.clamp(min=0).reshape(-1)
    assert torch.allclose(points[active], ref_points[active], atol=1e-12)
    assert torch.allclose(R, ref_R[:, copies], atol=1e-12)
    assert torch.allclose(p, ref_p[:, copies], atol=1e-12)


# --------------------------------------------------------------------------------------------
# single segments: closed-form cases
# --------------------------------------------------------------------------------------------
def planar_wrap_lengths(a: float, b: float, R: float):
    """Closed-form lengths for points (-a, b), (a, b) around a circle of radius R at the origin.

    Returns (short, long): the path over the near side and over the far side of the circle.
    """
    D = math.hypot(a, b)
    tangent = math.sqrt(D * D - R * R)
    alpha = math.acos(R / D)
    half = math.atan(abs(b) / a)
    return (2 * tangent + R * (math.pi - 2 * half - 2 * alpha),
            2 * tangent + R * (math.pi + 2 * half - 2 * alpha))


def path_length(res: W.SegmentWrap, p, s):
    return torch.where(res.wrapped, (p - res.r1).norm(dim=-1) + res.arc_length
                       + (res.r2 - s).norm(dim=-1), (p - s).norm(dim=-1))


def test_cylinder_matches_planar_geodesic():
    """Source: closed-form circle wrap (tangent lines plus arc) for points in one z plane."""
    R, a = 0.03, 0.08
    short, _ = planar_wrap_lengths(a, 0.01, R)
    p, s = t([[-a, 0.01, 0.02], [-a, -0.05, 0.0]]), t([[a, 0.01, 0.02], [a, -0.05, 0.0]])
    res = W.wrap_cylinder(p, s, t(R), t(0.5), torch.tensor([[-1, 0], [1, 1]]))
    assert res.status.tolist() == [W.MANDATORY_WRAP, W.WRAPPED]
    _, far = planar_wrap_lengths(a, -0.05, R)
    assert torch.allclose(path_length(res, p, s), t([short, far]), atol=1e-12)
    # tangent points lie on the surface
    assert torch.allclose(res.r1[..., :2].norm(dim=-1), t(R).expand(2), atol=1e-12)


def test_sphere_and_round_ellipsoid_match_great_circle():
    """Source: closed-form great-circle wrap for points in a plane through the centre."""
    R, a, b = 0.03, 0.08, 0.012
    short, _ = planar_wrap_lengths(a, b, R)
    p, s = t([-a, b, 0.0]), t([a, b, 0.0])
    sphere = W.wrap_sphere(p, s, t(R), torch.tensor([-1, 0]))
    assert sphere.status.item() == W.WRAPPED
    assert abs(path_length(sphere, p, s).item() - short) < 1e-12
    # OpenSim's ellipsoid samples the arc as a polyline of ~1 mm pieces: within 1e-5 m
    ell = W.wrap_ellipsoid(p, s, t([R, R, R]), torch.tensor([-1, 0]))
    assert ell.status.item() == W.MANDATORY_WRAP
    assert abs(path_length(ell, p, s).item() - short) < 1e-5


def test_status_codes():
    """Source: OpenSim's WrapAction rules (inside, miss, intersect) on constructed segments."""
    quad = torch.tensor([-1, 0])
    p = t([[0.01, 0.0, 0.0], [-0.1, 0.1, 0.0], [-0.1, 0.01, 0.0]])
    s = t([[0.1, 0.0, 0.0], [0.1, 0.1, 0.0], [0.1, 0.01, 0.0]])
    expect = [W.INSIDE_RADIUS, W.NO_WRAP]
    cyl = W.wrap_cylinder(p, s, t(0.03), t(0.2), quad)
    sph = W.wrap_sphere(p, s, t(0.03), quad)
    ell = W.wrap_ellipsoid(p, s, t([0.03, 0.04, 0.05]), quad)
    assert cyl.status.tolist() == expect + [W.MANDATORY_WRAP]
    assert sph.status.tolist() == expect + [W.WRAPPED]
    assert ell.status.tolist() == expect + [W.MANDATORY_WRAP]
    for res in (cyl, sph, ell):
        assert (res.arc_length[:2] == 0).all()
        assert torch.equal(res.r1[:2], p[:2]) and torch.equal(res.r2[:2], s[:2])


def test_segment_broadcasting():
    """Source: the same segments wrapped one at a time (batched result must agree)."""
    p = t([[-0.08, 0.01, 0.0], [-0.08, 0.02, 0.01], [-0.07, -0.01, 0.0]]).reshape(3, 1, 3)
    s = t([[0.08, 0.015, 0.0], [0.09, -0.01, 0.0]]).reshape(1, 2, 3)
    quad = torch.tensor([[-1, 0], [1, 1]])
    batched = W.wrap_sphere(p, s, t(0.03), quad)
    assert batched.status.shape == (3, 2)
    for i in range(3):
        for j in range(2):
            one = W.wrap_sphere(p[i, 0], s[0, j], t(0.03), quad[j])
            assert one.status.item() == batched.status[i, j].item()
            assert torch.allclose(one.arc_length, batched.arc_length[i, j], atol=0)


# --------------------------------------------------------------------------------------------
# gradients
# --------------------------------------------------------------------------------------------
def _segment_length_fn(kind):
    quad = torch.tensor([1, 1])
    if kind == "cylinder":
        return lambda p, s: path_length(W.wrap_cylinder(p, s, t(0.03), t(0.3), quad), p, s)
    if kind == "cylinder-multi":
        return lambda p, s: path_length(W.wrap_cylinder(p, s, t(0.03), t(0.3), quad,
                                                        single_wrap=False), p, s)
    if kind == "sphere":
        return lambda p, s: path_length(W.wrap_sphere(p, s, t(0.03), quad), p, s)
    return lambda p, s: path_length(W.wrap_ellipsoid(p, s, t([0.04, 0.03, 0.035]), quad), p, s)


@pytest.mark.parametrize("kind", ["cylinder", "cylinder-multi", "sphere", "ellipsoid"])
def test_gradcheck_wrapped_length(kind):
    """Source: torch.autograd.gradcheck (finite differences) of |p-r1| + arc + |r2-s|."""
    p = t([-0.07, -0.02, 0.012], DT).requires_grad_(True)
    s = t([0.075, -0.01, -0.02], DT).requires_grad_(True)
    fn = _segment_length_fn(kind)
    assert bool(fn(p, s) > (p - s).norm())  # the configuration wraps
    assert torch.autograd.gradcheck(fn, (p, s), eps=1e-7, atol=1e-6, rtol=1e-4)


def test_gradients_finite_in_degenerate_cases():
    """Source: the backward pass itself; guarded sqrt/acos/division give no NaN anywhere."""
    # coincident points, misses, a point inside, a chord through the centre, one along the
    # axis, one outside the surfaces, and a wrapping chord parallel to two coordinate planes
    p = t([[0.0, 0.0, 0.0], [-0.1, 0.1, 0.0], [0.01, 0.0, 0.0], [-0.1, 0.0, 0.0],
           [0.05, 0.05, 0.05], [0.1, 0.0, 0.0], [-0.08, 0.01, 0.0]]).requires_grad_(True)
    s = t([[0.0, 0.0, 0.0], [0.1, 0.1, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.0],
           [0.05, 0.05, 0.15], [0.2, 0.0, 0.0], [0.08, 0.01, 0.0]]).requires_grad_(True)
    for quad in (torch.tensor([-1, 0]), torch.tensor([1, -1])):
        total = sum(path_length(res, p, s).sum() for res in (
            W.wrap_cylinder(p, s, t(0.03), t(0.2), quad, single_wrap=False),
            W.wrap_sphere(p, s, t(0.03), quad),
            W.wrap_ellipsoid(p, s, t([0.03, 0.04, 0.05]), quad)))
        gp, gs = torch.autograd.grad(total, (p, s))
        assert torch.isfinite(gp).all() and torch.isfinite(gs).all()


# --------------------------------------------------------------------------------------------
# whole paths against OpenSim
# --------------------------------------------------------------------------------------------
def test_synthetic_lengths_match_opensim(synthetic):
    """Source: OpenSim 4.6 GeometryPath::getLength of the synthetic pin-joint model."""
    case = synthetic["case"]
    ref = t([fr["length"] for fr in case["frames"]])
    assert_lengths(synthetic["length"], ref, synthetic["model"].ellipsoid,
                   [m["name"] for m in case["muscles"]])


def test_synthetic_sweep_wraps(synthetic):
    """Source: the reference model's design; the sweep must exercise wrapping, not lines only."""
    names = [m["name"] for m in synthetic["case"]["muscles"]]
    wraps = synthetic["wrapped"].any(-1)
    never = [n for n, w in zip(names, wraps.any(0).tolist()) if not w and n != "m_inactive"]
    assert not never, f"never wrap in the sweep: {never}"
    assert not bool(wraps[:, names.index("m_inactive")].any())
    assert not bool(wraps.all(0).all())  # and some frames do not wrap


def test_synthetic_moment_arms_match_length_derivative(synthetic):
    """Source: central differences (h = 1e-5) of OpenSim's lengths, and of our own (h = 1e-6)."""
    case, model = synthetic["case"], synthetic["model"]
    h = case["fd_step"]
    plus = t([fr["length_plus"] for fr in case["frames"]])
    minus = t([fr["length_minus"] for fr in case["frames"]])
    opensim_fd = -(plus - minus) / (2 * h)
    ma = synthetic["moment_arm"]
    err = (ma - opensim_fd).abs()
    # ellipsoid: OpenSim's iterative tangent points leave ~1e-9 m of noise in its lengths
    tol = torch.where(model.ellipsoid, 1e-3, 1e-6)
    assert bool((err <= tol).all()), f"max |ours - OpenSim's dL/dq| {err.max(0).values.tolist()}"

    with torch.no_grad():  # every third frame keeps the test short
        step, q, active = 1e-6, synthetic["q"][::3], synthetic["active"][::3]
        lengths = model.path(torch.cat([q + step, q - step]), active.repeat(2, 1, 1)).length
        own_fd = -(lengths[:len(q)] - lengths[len(q):]) / (2 * step)
    assert torch.allclose(ma[::3], own_fd, atol=1e-5, rtol=0)


def test_synthetic_moment_arms_match_opensim(synthetic):
    """Source: OpenSim 4.6 computeMomentArm, where it agrees with its own length derivative.

    OpenSim's moment arm comes from the path's force directions, not from dL/dq; where its
    approximate wrap makes the two differ (long cylinder wraps, quadrant-flipped ellipsoids,
    multi-wrap paths) our moment arm follows OpenSim's length. Elsewhere it must match within
    2 mm, and that must be most of the sweep.
    """
    case = synthetic["case"]
    h = case["fd_step"]
    plus = t([fr["length_plus"] for fr in case["frames"]])
    minus = t([fr["length_minus"] for fr in case["frames"]])
    opensim_fd = -(plus - minus) / (2 * h)
    opensim_ma = t([fr["moment_arm"] for fr in case["frames"]])
    consistent = (opensim_fd - opensim_ma).abs() < 2e-4
    assert consistent.double().mean() > 0.85
    err = (synthetic["moment_arm"] - opensim_ma).abs()[consistent]
    assert bool((err < 2e-3).all()), f"max moment-arm error {err.max().item():.2e} m"


def test_arm26_lengths_match_opensim():
    """Source: OpenSim 4.6 muscle lengths of arm26 at 10 poses (its own points and frames)."""
    out, ref, ellipsoid = reference_lengths("arm26")
    assert_lengths(out.length, ref, ellipsoid, [m["name"] for m in REF["arm26"]["muscles"]])
    assert bool(out.wrapped.any())


def test_arm26_moment_arms_from_recorded_points():
    """Source: OpenSim 4.6 lengths at q +- 1e-4 (finite differences) and computeMomentArm."""
    case = REF["arm26"]
    obj, rng, method, _ = path_tables(case)
    coords = ("r_shoulder_elev", "r_elbow_flex")
    frames = [fr["fd"][c][side] for c in coords for side in range(2) for fr in case["frames"]]
    points, active, R, p = frame_tensors(case, frames)
    ours = W.wrapped_path(points, active, obj, rng, object_table(case), R, p,
                          wrap_method=method).length.reshape(2, 2, len(case["frames"]), -1)
    theirs = t([fr["length"] for fr in frames]).reshape(ours.shape)
    h = case["fd_step"]
    ma = -(ours[:, 0] - ours[:, 1]) / (2 * h)
    opensim_fd = -(theirs[:, 0] - theirs[:, 1]) / (2 * h)
    opensim_ma = t([[fr["moment_arm"][c] for fr in case["frames"]] for c in coords])
    assert torch.allclose(ma, opensim_fd, atol=1e-4, rtol=0)
    consistent = (opensim_fd - opensim_ma).abs() < 2e-4
    assert consistent.double().mean() > 0.8
    assert bool(((ma - opensim_ma).abs()[consistent] < 2e-3).all())


def test_rajagopal_lengths_match_opensim():
    """Source: OpenSim 4.6 lengths of Rajagopal2016 cylinder-wrapping muscles at 5 poses."""
    out, ref, ellipsoid = reference_lengths("rajagopal")
    assert_lengths(out.length, ref, ellipsoid, [m["name"] for m in REF["rajagopal"]["muscles"]])
    assert bool(out.wrapped.any())


# --------------------------------------------------------------------------------------------
# wrapped_path interface
# --------------------------------------------------------------------------------------------
def test_wrapped_path_batch_dims_and_tangent_points():
    """Source: the flat-batch result (batch dims must not change it) and the wrap geometry."""
    case = REF["rajagopal"]
    obj, rng, method, _ = path_tables(case)
    table = object_table(case)
    points, active, R, p = frame_tensors(case, case["frames"][:4])
    flat = W.wrapped_path(points, active, obj, rng, table, R, p, wrap_method=method)
    nested = W.wrapped_path(points.reshape(2, 2, *points.shape[1:]),
                            active.reshape(2, 2, *active.shape[1:]), obj, rng, table,
                            R.reshape(2, 2, *R.shape[1:]), p.reshape(2, 2, *p.shape[1:]),
                            wrap_method=method)
    assert nested.length.shape == (2, 2, len(case["muscles"]))
    assert torch.allclose(nested.length.reshape(flat.length.shape), flat.length, atol=0)
    # reported tangent points of the (cylinder) wraps lie on the cylinders' surfaces
    f, m, w = torch.nonzero(flat.wrapped, as_tuple=True)
    o = obj[m, w]
    for r in (flat.r1, flat.r2):
        local = torch.einsum("nji,nj->ni", R[f, o], r[f, m, w] - p[f, o])
        assert torch.allclose(local[:, :2].norm(dim=-1), table.radius[o], atol=1e-9)


def test_wrapped_path_rejects_gapped_slots():
    """Source: the interface contract (PathWrapSet order, -1 padding after used slots)."""
    table = W.WrapObjectTable.from_specs([cylinder()])
    points = torch.zeros(1, 2, 3, dtype=DT)
    active = torch.ones(1, 2, dtype=torch.bool)
    R, p = torch.eye(3, dtype=DT)[None], torch.zeros(1, 3, dtype=DT)
    with pytest.raises(ModelError, match="pad with -1"):
        W.wrapped_path(points, active, torch.tensor([[-1, 0]]), torch.full((1, 2, 2), -1),
                       table, R, p)
    with pytest.raises(ModelError, match="object numbers"):
        W.wrapped_path(points, active, torch.tensor([[3]]), torch.full((1, 1, 2), -1),
                       table, R, p)


def test_wrapped_path_without_wraps_is_straight():
    """Source: the straight-line length of the active points (inactive ones skipped)."""
    points = t([[[0.0, 0.0, 0.0], [0.3, 0.4, 0.0], [1.0, 1.0, 1.0], [0.3, 0.4, 1.2]]])
    active = torch.tensor([[True, True, False, True]])
    table = W.WrapObjectTable.from_specs([cylinder()])
    out = W.wrapped_path(points, active, torch.tensor([[-1]]), torch.full((1, 1, 2), -1), table,
                         torch.eye(3, dtype=DT)[None], torch.zeros(1, 3, dtype=DT))
    assert torch.allclose(out.length, t([1.7]), atol=1e-15)
    assert not bool(out.wrapped.any())
