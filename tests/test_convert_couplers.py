"""Coupled coordinates in the converter (issue #17): Rajagopal2016's knee beta coordinates follow
their ``CoordinateCouplerConstraint`` (``knee_angle_*_beta = 1 · knee_angle_* + 0``, a
``LinearFunction`` with scale factor 1 in the ``.osim``) — no residual depends on the spline's own
values for them, and a conversion's motion carries q, q̇, q̈ of the couplers, not of the spline."""
from __future__ import annotations

import os

import pytest
import torch

from torchmsk.optim.converter import MotionConverter
from torchmsk.optim.feasibility import Feasibility
from torchmsk.optim.trajectory import BSplineTrajectory
from torchmsk.pipeline.config import default_settings

COUPLED = {"knee_angle_r_beta": "knee_angle_r", "knee_angle_l_beta": "knee_angle_l"}


@pytest.fixture(scope="module")
def walk(data_root):
    """Seven frames of the shared Rajagopal walk, from its markers (model=rajagopal2016_walk)."""
    from torchmsk import pipeline
    from torchmsk.data import config_dir
    from torchmsk.pipeline.config import _load_yaml
    os.environ["TORCHMSK_DATA"] = str(data_root)
    cfg = {"model": _load_yaml(config_dir() / "model" / "rajagopal2016_walk.yaml"),
           "motion": {**_load_yaml(config_dir() / "motion" / "rajagopal_walk.yaml"), "start": 1.0, "end": 1.06}}
    return pipeline.load_problem(cfg)


def _converter(problem, **settings):
    feas = Feasibility(problem.model, problem.muscles, problem.contact, actuators=problem.actuators)
    return MotionConverter(feas, default_settings(progress=False, **settings))


def _columns(model):
    names = model.coordinate_names
    dep = [names.index(d) for d in COUPLED]
    return dep, [names.index(i) for i in COUPLED.values()]


def test_the_couplers_are_the_osim_files(walk):
    model = walk.model
    dep, ind = _columns(model)
    assert sorted(int(i) for i in model.coupler_dependent) == sorted(dep)
    q = walk.q.clone()
    q[:, dep] = 0.0
    assert torch.equal(model.enforce_couplers(q)[:, dep], q[:, ind])


def test_residuals_ignore_the_coupled_coordinates_own_values(walk):
    """q, q̇, q̈ of the beta coordinates moved by up to 0.3 rad (rad/s, rad/s²): every residual
    column the same (the QP from cold warm starts both times)."""
    conv = _converter(walk)
    dep, _ = _columns(walk.model)
    traj = BSplineTrajectory.fit(walk.times, walk.q, knot_spacing=0.05)
    with torch.no_grad():
        q, qd, qdd = traj()
        args = (walk.q, walk.phases.bool(), walk.footprints, qdd)
        conv._set_warm_start(None)
        rho, _ = conv.residuals(q, qd, qdd, *args)
        gen = torch.Generator().manual_seed(0)
        moved = []
        for x in (q, qd, qdd):
            x = x.clone()
            x[:, dep] += 0.3 * (2 * torch.rand(len(x), len(dep), generator=gen, dtype=x.dtype) - 1)
            moved.append(x)
        conv._set_warm_start(None)
        rho_moved, _ = conv.residuals(*moved, *args)
    assert rho.abs().max() > 1.0
    torch.testing.assert_close(rho_moved, rho, rtol=1e-9, atol=1e-9)


def test_a_conversion_carries_the_couplers_rates(walk):
    """The knees' spline coefficients moved as an optimiser moves them (no residual gives the
    beta coefficients a gradient, so the spline's own beta curve stays where it was fitted): the
    conversion's q, q̇, q̈ of each beta equal its knee's."""
    conv = _converter(walk, adam_steps=0, lm_steps=0, lbfgs_steps=0)
    dep, ind = _columns(walk.model)
    traj = BSplineTrajectory.fit(walk.times, walk.q, knot_spacing=0.05)
    with torch.no_grad():
        traj.delta[:, ind] += 0.05 * torch.linspace(-1.0, 1.0, traj.delta.shape[0], dtype=traj.delta.dtype)[:, None]
        q_spline, qd_spline, _ = traj()
    assert (q_spline[:, dep] - q_spline[:, ind]).abs().max() > 1e-2       # the spline's beta left behind
    assert (qd_spline[:, dep] - qd_spline[:, ind]).abs().max() > 1e-2
    out = conv.convert(walk.times, walk.q, walk.q, walk.phases, walk.footprints, trajectory=traj)
    for x in (out.q, out.qd, out.qdd):
        torch.testing.assert_close(x[:, dep], x[:, ind], rtol=0, atol=1e-12)
    torch.testing.assert_close(out.q[:, ind], q_spline[:, ind], rtol=0, atol=0)
