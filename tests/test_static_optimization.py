"""Static optimisation against OpenSim 4.6's StaticOptimization on the subject01 walk (shared
reference), and the dual semismooth-Newton solver against scipy's SLSQP."""
from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import minimize

import torchmsk
from torchmsk.dynamics.actuators import read_actuators
from torchmsk.dynamics.tool import prepare_motion, run_inverse_dynamics
from torchmsk.io.external_loads import read_external_loads
from torchmsk.io.storage import read_storage
from torchmsk.optim.minnorm import regularized_feasibility, solve_min_norm
from torchmsk.optim.static_opt import static_optimization

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


def test_min_norm_solver_matches_scipy():
    """Random SO-shaped problems — 'muscle' columns in [0, 1] plus weakly weighted reserves on every
    row, as static optimisation has — against scipy's SLSQP."""
    gen = np.random.default_rng(0)
    F, nq, nm = 40, 6, 15
    Bm = gen.normal(size=(F, nq, nm))
    B = np.concatenate([Bm, np.broadcast_to(np.eye(nq), (F, nq, nq))], -1)
    n = nm + nq
    tau = np.einsum("fqn,fn->fq", Bm, gen.uniform(0.0, 1.0, size=(F, nm))) * gen.uniform(0.5, 3.0, size=(F, 1))
    lo = np.concatenate([np.zeros((F, nm)), -1000 * np.ones((F, nq))], -1)
    hi = np.concatenate([np.ones((F, nm)), 1000 * np.ones((F, nq))], -1)
    w = np.concatenate([gen.uniform(0.5, 2.0, size=(F, nm)), np.full((F, nq), 10.0)], -1)
    sol = solve_min_norm(*(torch.tensor(a) for a in (B, tau, lo, hi, w)))
    assert bool(sol.converged.all())
    for f in range(F):
        cons = {"type": "eq", "fun": lambda x: B[f] @ x - tau[f], "jac": lambda x: B[f]}
        ref = minimize(lambda x: 0.5 * (w[f] * x * x).sum(), np.zeros(n), jac=lambda x: w[f] * x,
                       bounds=list(zip(lo[f], hi[f])), constraints=[cons], method="SLSQP",
                       options={"ftol": 1e-12, "maxiter": 1000})
        assert ref.success, ref.message
        ours = 0.5 * (w[f] * sol.x[f].numpy() ** 2).sum()
        assert abs(ours - ref.fun) <= 1e-7 * (1 + ref.fun)
        assert np.abs(sol.x[f].numpy() - ref.x).max() < 1e-5


def test_min_norm_solver_with_residuals_on_some_rows_only():
    """Static optimisation with only residual actuators (the pipeline's weak residual file): the
    'muscle' rows are reached by muscle columns alone, all starting below their minimum activation
    (λ = 0), so the undamped Newton matrix is singular there — against scipy's SLSQP."""
    gen = np.random.default_rng(1)
    F, n_res, n_mus_rows, nm = 20, 3, 5, 16
    nq = n_res + n_mus_rows
    Bm = np.zeros((F, nq, nm))
    Bm[:, n_res:] = gen.normal(size=(F, n_mus_rows, nm))                 # muscles: their rows only
    Br = np.zeros((F, nq, n_res))
    Br[:, :n_res] = np.eye(n_res) + 0.1 * gen.normal(size=(F, n_res, n_res))
    B = np.concatenate([Bm, Br], -1)
    n = nm + n_res
    a_true = gen.uniform(0.01, 0.6, size=(F, nm))
    tau = np.einsum("fqn,fn->fq", Bm, a_true) + np.concatenate([gen.normal(size=(F, n_res)) * 10,
                                                                np.zeros((F, n_mus_rows))], -1)
    lo = np.concatenate([np.full((F, nm), 0.01), -1000 * np.ones((F, n_res))], -1)
    hi = np.concatenate([np.ones((F, nm)), 1000 * np.ones((F, n_res))], -1)
    sol = solve_min_norm(*(torch.tensor(a) for a in (B, tau, lo, hi)))
    assert bool(sol.converged.all()), sol.residual.abs().amax(-1)
    for f in range(F):
        cons = {"type": "eq", "fun": lambda x: B[f] @ x - tau[f], "jac": lambda x: B[f]}
        ref = minimize(lambda x: 0.5 * (x * x).sum(), np.clip(np.zeros(n), lo[f], hi[f]), jac=lambda x: x,
                       bounds=list(zip(lo[f], hi[f])), constraints=[cons], method="SLSQP",
                       options={"ftol": 1e-12, "maxiter": 1000})
        assert ref.success, ref.message
        assert np.abs(sol.x[f].numpy() - ref.x).max() < 1e-5


def test_infeasible_frames_are_reported():
    B = torch.eye(2, dtype=torch.float64)[None]
    sol = solve_min_norm(B, torch.tensor([[3.0, 0.5]], dtype=torch.float64),
                         torch.zeros(1, 2, dtype=torch.float64), torch.ones(1, 2, dtype=torch.float64),
                         max_iter=50)
    assert not bool(sol.converged[0]) and sol.residual[0, 0] > 1.9


def test_matches_opensim_static_optimization(data_root, shared_reference):
    """Mean |Δactivation| <= 0.03 over 92 muscles and 0.6–2.4 s and median per-muscle correlation
    >= 0.9 (measured: 1.7e-4 and 0.99999); the pelvis residuals and reserves too."""
    model = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim")
    prepared = prepare_motion(model, torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot"),
                              lowpass_hz=6.0, time_range=(0.5, 2.5))
    idr = run_inverse_dynamics(model, prepared,
                               external_loads=read_external_loads(data_root / PIPE / "subject01_walk1_grf.xml"))
    actuators = (read_actuators(data_root / PIPE / "gait2392_SO_weak_Residual_Actuators.xml")
                 + read_actuators(shared_reference / "SO" / "reserves_coordinate_actuators.xml"))
    so = static_optimization(model, prepared, idr.tau, actuators=actuators)
    assert bool(so.converged.all())
    ref = read_storage(shared_reference / "SO" / "subject01_walk1_StaticOptimization_activation.sto")
    window = (ref.time >= 0.6 - 1e-6) & (ref.time <= 2.4 + 1e-6)
    ours = so.activation.numpy()[window]
    theirs = np.stack([ref.column(n) for n in so.muscle_names], 1)[window]
    assert np.abs(ours - theirs).mean() <= 0.03
    assert np.abs(ours - theirs).mean() <= 1e-3                        # far tighter in practice
    corr = [np.corrcoef(ours[:, i], theirs[:, i])[0, 1] for i in range(ours.shape[1])]
    assert np.nanmedian(corr) >= 0.9
    for name in ("FX", "FY", "MZ", "reserve_knee_angle_r"):
        j = so.actuator_names.index(name)
        assert np.abs(so.controls[:, j].numpy()[window] - ref.column(name)[window]).max() < 0.05
    assert so.residual.abs().max() < 1e-6


def test_crowninshield_criterion_respects_hill_bounds(data_root):
    """The paper's criterion: forces within [f_min, f_max] of eq. 7 and summing to the torques."""
    model = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim")
    prepared = prepare_motion(model, torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot"),
                              lowpass_hz=6.0, time_range=(0.9, 1.1))
    idr = run_inverse_dynamics(model, prepared,
                               external_loads=read_external_loads(data_root / PIPE / "subject01_walk1_grf.xml"))
    so = static_optimization(model, prepared, idr.tau, criterion="crowninshield")
    assert bool(so.converged.all())
    from torchmsk.muscle.hill import HillMuscles
    h = HillMuscles(model.spec.muscles, family="thelen2003")
    l, r = model.moment_arms(prepared.q)
    f_min, f_max = h.bounds(l, -(r @ prepared.qd[..., None])[..., 0])
    assert (so.force >= f_min - 1e-6).all() and (so.force <= f_max + 1e-6).all()
    assert ((so.activation >= 0) & (so.activation <= 1)).all()


def test_so_cli(data_root, tmp_path, monkeypatch):
    from torchmsk.cli.main import main
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    assert main(["so", "--external-loads", PIPE + "subject01_walk1_grf.xml", "--lowpass", "6",
                 "--time-range", "1.0,1.2", "--out-dir", str(tmp_path), "--name", "walk"]) == 0
    act = read_storage(tmp_path / "walk_StaticOptimization_activation.sto")
    force = read_storage(tmp_path / "walk_StaticOptimization_force.sto")
    assert act.labels[:2] == ["glut_med1_r", "glut_med2_r"] and "FX" in act.labels
    assert "reserve_hip_flexion_r" in force.labels and len(act.time) == len(force.time) > 5


def test_regularized_feasibility_matches_scipy_and_gradcheck():
    """The Tikhonov-regularised feasibility QP: its value against scipy's lsq_linear on the
    augmented problem [A; √ε W], and gradcheck of its envelope gradients — including identical
    muscle columns, where the unregularised QP has kinks."""
    from scipy.optimize import lsq_linear
    gen = torch.Generator().manual_seed(4)
    F, nq, nm = 30, 5, 12
    A = torch.randn(F, nq, nm, generator=gen, dtype=torch.float64) * 0.03
    A[..., 1] = A[..., 0]                                      # two muscles with one moment arm
    lo = torch.rand(F, nm, generator=gen, dtype=torch.float64) * 50
    hi = lo + 200 + 800 * torch.rand(F, nm, generator=gen, dtype=torch.float64)
    tau = torch.randn(F, nq, generator=gen, dtype=torch.float64) * 20
    scale = 100 + 900 * torch.rand(nm, generator=gen, dtype=torch.float64)
    eps = 1e-2
    res = regularized_feasibility(A, tau, lo, hi, scale, eps)
    assert bool(res.converged.all())
    for f in range(F):
        aug = np.vstack([A[f].numpy(), np.sqrt(eps) * np.diag(1 / scale.numpy())])
        rhs = np.concatenate([tau[f].numpy(), np.zeros(nm)])
        ref = lsq_linear(aug, rhs, bounds=(lo[f].numpy(), hi[f].numpy()), method="bvls", tol=1e-14)
        assert abs(float(res.value[f]) - 0.5 * np.sum((aug @ ref.x - rhs) ** 2)) <= 1e-8 * (1 + ref.cost)
    args = [A[:4].clone().requires_grad_(), tau[:4].clone().requires_grad_(), lo[:4].clone().requires_grad_(),
            hi[:4].clone().requires_grad_()]
    assert torch.autograd.gradcheck(lambda a, t, l, h: regularized_feasibility(a, t, l, h, scale, eps).value,
                                    args, eps=1e-8, atol=1e-4, rtol=1e-4)
