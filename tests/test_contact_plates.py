"""Contact from the trial's force plates (``motion.external_loads``, ``contact.force_threshold``;
issue #17: the Hamner treadmill run).

- :meth:`GroundContact.phases_from_loads` on hand-built feet and loads with known answers (a foot
  is down where its plate pushes more than the threshold, strictly; its lowest points down — the
  heel of a foot held 80 mm above the ground — and any below the height threshold; a pulling
  plate, a plate below the threshold, and flight give none), against a plain per-frame loop on
  random feet, and the belt velocity of points riding a treadmill recovered exactly;
- the Hamner run's window (the generic model, whose feet are up to 82 mm above the fitted
  ground where the plates say they are down): each foot down exactly where the raw GRF columns
  push more than 20 N, the flight frames those where neither does, the belt speed the stance
  toes' markers move at; the motion rule (height and speed) misses half of those stance frames;
- on subject01's walk (a model scaled to its subject) the plate rule agrees with the motion rule;
- bad input, before any work: a missing file, the .mot instead of its ExternalLoads .xml, a
  window outside the plates' data, a force on a body without contact points, a threshold <= 0.
"""
from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest
import torch
import yaml

import torchmsk
from torchmsk.data import config_dir
from torchmsk.dynamics.contact import GroundContact
from torchmsk.dynamics.rnea import BodyLoads
from torchmsk.errors import ConfigError, MotionError

SUBJECT = "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
HAMNER = "opensim-models/Pipelines/Hamner/"
f64 = torch.float64


@pytest.fixture(scope="module")
def gait(data_root):
    model = torchmsk.load_model(data_root / SUBJECT)
    return model, GroundContact(model).double()


def _feet(gc, heights) -> torch.Tensor:
    """Contact points ``(T, K, 3)`` at the given heights (T, K) above the ground (y up), spread
    over x so that no two coincide."""
    h = torch.as_tensor(heights, dtype=f64)
    x = torch.zeros(h.shape + (3,), dtype=f64)
    x[..., 0] = torch.arange(h.shape[-1], dtype=f64) * 0.03
    x[..., 1] = h
    return x


def _loads(model, bodies, vertical) -> BodyLoads:
    """Loads ``(T, n, 3)`` pushing ``vertical`` (T, n) newtons up on ``bodies``."""
    fy = torch.as_tensor(vertical, dtype=f64)
    force = torch.zeros(fy.shape + (3,), dtype=f64)
    force[..., 1] = fy
    body = torch.tensor([model.body_index[b] for b in bodies])
    return BodyLoads(body, force, torch.zeros_like(force), torch.zeros_like(force))


def test_phases_from_loads_hand_built(gait):
    model, gc = gait
    assert gc.names[:6] == ["heel_medial_r", "heel_lateral_r", "meta1_r", "meta5_r", "hallux_r", "toe5_r"]
    assert gc.height_threshold == 0.04
    mm = 1e-3
    heights = mm * np.array([
        # right: heels, metatarsals, toes            left
        [80, 82, 130, 125, 150, 150,                 0, 0, 0, 0, 0, 0],              # R heel strike, 80 mm up
        [0, 0, 0, 0, 0, 0,                           0, 0, 0, 0, 0, 0],              # R 19 N, L exactly 20 N
        [-5, -5, -5, -5, -5, -5,                     120, 121, 10, 12, 15, 30],      # both: flat / forefoot
        [0, 0, 0, 0, 0, 0,                           100, 139.9, 140.1, 160, 200, 200],  # R pulls; L 100 mm up
        [0, 0, 0, 0, 0, 0,                           0, 0, 0, 0, 0, 0],              # flight
    ])
    push = [[500, 0], [19, 20], [800, 300], [-100, 600], [0, 0]]
    expect = np.array([
        [1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
        [0] * 12,
        [1, 1, 1, 1, 1, 1, 0, 0, 1, 1, 1, 1],
        [0, 0, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0],
        [0] * 12,
    ], bool)
    on = gc.phases_from_loads(_feet(gc, heights), _loads(model, ["calcn_r", "calcn_l"], push), 20.0)
    assert np.array_equal(on.numpy(), expect)
    # two loads on one foot (calcn and toes): the foot is down where either pushes
    on = gc.phases_from_loads(_feet(gc, heights[1:2]), _loads(model, ["calcn_r", "calcn_l", "toes_r"],
                                                              [[19, 0, 25]]), 20.0)
    assert on.numpy()[0].tolist() == [True] * 6 + [False] * 6
    # a higher threshold: the 300 N left foot of frame 2 is no longer down
    on = gc.phases_from_loads(_feet(gc, heights[2:3]), _loads(model, ["calcn_r", "calcn_l"], [push[2]]), 400.0)
    assert on.numpy()[0].tolist() == [True] * 6 + [False] * 6


def test_phases_from_loads_against_a_loop(gait):
    """Random feet and loads against the rule written out point by point."""
    model, gc = gait
    rng = np.random.default_rng(3)
    T, K = 200, len(gc.names)
    heights = rng.uniform(0.0, 0.15, (T, K)) + rng.uniform(-0.08, 0.1, (T, 1))   # feet sunk in, on, above
    push = rng.uniform(-50, 400, (T, 2)) * (rng.random((T, 2)) < 0.6)
    on = gc.phases_from_loads(_feet(gc, heights), _loads(model, ["calcn_r", "calcn_l"], push), 20.0).numpy()
    foot = gc.foot.numpy()
    ways = {"low only": 0, "lowest only": 0, "loaded, up": 0}
    for t in range(T):
        for k in range(K):
            f = foot[k]
            lowest = min(heights[t, j] for j in range(K) if foot[j] == f)
            low, near = heights[t, k] < 0.04, heights[t, k] - lowest < 0.04
            down = push[t, f] > 20.0 and (low or near)
            assert on[t, k] == down, (t, k)
            if push[t, f] > 20.0:
                ways["low only"] += low and not near
                ways["lowest only"] += near and not low
                ways["loaded, up"] += not down
    assert min(ways.values()) > 20, ways            # every branch of the rule exercised


def test_phases_from_loads_belt_velocity(gait):
    """Points down ride a treadmill belt at v; the others swing forward: the estimated ground
    velocity is v along the ground (its normal part dropped), exactly."""
    model, gc = gait
    gc = GroundContact(model).double()
    t = np.arange(30) / 60.0
    v = torch.tensor([-3.9, 0.2, 0.05], dtype=f64)
    x = _feet(gc, np.zeros((30, len(gc.names))))
    right = gc.foot == 0
    x[:, right] += torch.as_tensor(t)[:, None, None] * v
    x[:, ~right] += torch.as_tensor(t)[:, None, None] ** 2 * torch.tensor([5.0, 1.0, 0.0], dtype=f64)
    on = gc.phases_from_loads(x, _loads(model, ["calcn_r", "calcn_l"], [[700, 0]] * 30), 20.0, t)
    assert bool(on[:, right].all()) and not bool(on[:, ~right].any())
    assert torch.allclose(gc.estimated_ground_velocity, torch.tensor([-3.9, 0.0, 0.05], dtype=f64), atol=1e-12)
    given = GroundContact(model, ground_velocity=(-1.0, 0.0, 0.0)).double()
    given.phases_from_loads(x, _loads(model, ["calcn_r", "calcn_l"], [[700, 0]] * 30), 20.0, t)
    assert given.estimated_ground_velocity is None           # a given velocity is not estimated


def test_phases_from_loads_refuses(gait):
    model, gc = gait
    x = _feet(gc, np.zeros((1, len(gc.names))))
    with pytest.raises(ConfigError, match=r"a measured load acts on body 'tibia_r', which carries no contact "
                                          r"points \(they are on calcn_l, calcn_r, toes_l, toes_r\)"):
        gc.phases_from_loads(x, _loads(model, ["calcn_r", "tibia_r"], [[100, 100]]), 20.0)
    with pytest.raises(ConfigError, match=r"contact.force_threshold must be > 0 N, got 0"):
        gc.phases_from_loads(x, _loads(model, ["calcn_r"], [[100]]), 0.0)


# ---- the Hamner run --------------------------------------------------------------------------------
def _yaml(path):
    return yaml.safe_load((config_dir() / path).read_text())


def _hamner(**motion) -> dict:
    return {"model": _yaml("model/hamner2010.yaml"), "motion": {**_yaml("motion/hamner_run.yaml"), **motion}}


@pytest.fixture
def data_env(data_root, monkeypatch):
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    return data_root


def test_hamner_run_contact_from_the_plates(data_env):
    """The shared run (1.75-2.1 s: a right stance, a flight, the left strike): contact where the
    raw GRF columns say, flight where neither plate pushes, and the belt speed of the stance toes'
    markers (3.9-4.0 m/s, read off the .trc). The motion rule, on the same generic-model feet
    (46-82 mm up and 1.1-3.1 m/s off the belt in the first frames of the stance), finds 9 of its
    15 frames: none of the first five after the strike."""
    from torchmsk.io.storage import read_storage
    from torchmsk.io.trc import read_trc
    from torchmsk.pipeline.problem import load_problem
    problem = load_problem(_hamner(start=1.75, end=2.1))
    grf = read_storage(data_env / HAMNER / "subject02_running_grf.mot")
    t = problem.times
    plate = np.stack([np.interp(t, grf.time, grf.column(c)) for c in ("ground_force_vy", "1_ground_force_vy")], -1)
    foot = problem.contact.foot.numpy()
    down = np.stack([problem.phases.numpy()[:, foot == f].any(-1) for f in (0, 1)], -1)
    clear = np.abs(plate - 20.0) > 5.0                     # linear vs the loads' cubic interpolation
    assert clear.mean() > 0.9
    assert np.array_equal(down[clear], (plate > 20.0)[clear])
    flight = ~problem.phases.numpy().any(-1)
    assert flight.sum() == 7 and np.array_equal(flight[clear.all(-1)], (plate <= 20.0).all(-1)[clear.all(-1)])
    # the belt, from the stance toes' markers (mid-stance of the right foot)
    trc = read_trc(data_env / HAMNER / "subject02_running.trc")
    mid = (trc.time > 1.88) & (trc.time < 1.99)
    toes = [trc.names.index(n) for n in ("R.Toe.Tip", "R.Toe.Med", "R.Toe.Lat")]
    belt = np.median(np.gradient(trc.xyz[:, toes, 0], trc.time, axis=0)[mid])
    assert -4.1 < belt < -3.8
    v = problem.contact.estimated_ground_velocity
    assert abs(float(v[0]) - belt) < 0.3 and abs(float(v[1])) < 1e-12
    # the motion rule on the same feet and ground
    by_motion = GroundContact(problem.model).double()
    by_motion.plane.point.copy_(problem.contact.plane.point)
    stance = problem.phases.numpy().any(-1)
    moving = by_motion.phases_from_motion(problem.footprints, t).numpy().any(-1)
    assert not moving[~stance].any() and moving[stance].sum() == 9 and not moving[stance][:5].any()


def test_walk_plates_agree_with_the_motion_rule(data_env):
    """subject01's walk on its own scaled model: the plate rule and the height-and-speed rule
    give nearly the same contact (the feet do reach the fitted ground)."""
    from torchmsk.pipeline.problem import load_problem
    plates = load_problem({"motion": {"external_loads": "opensim-models/Pipelines/Gait2392_Simbody/"
                                                        "subject01_walk1_grf.xml"}})
    motion = load_problem({})
    assert np.array_equal(plates.footprints.numpy(), motion.footprints.numpy())
    assert (plates.phases == motion.phases).float().mean() > 0.9
    # a walk has no flight: every frame has a foot down by the plates
    assert bool(plates.phases.any(-1).all())


@pytest.fixture
def no_ik(monkeypatch):
    import torchmsk.optim.ik

    def fail(*args, **kwargs):
        raise AssertionError("inverse kinematics started before the input was checked")
    monkeypatch.setattr(torchmsk.optim.ik, "run_ik", fail)


def test_plates_refused_before_any_work(data_env, tmp_path, no_ik):
    from torchmsk.io.storage import read_storage, write_storage
    from torchmsk.pipeline.config import parse_config
    from torchmsk.pipeline.problem import load_problem
    with pytest.raises(ConfigError, match=r"input files not found:\n  - motion.external_loads='nowhere.xml'"):
        load_problem(_hamner(external_loads="nowhere.xml"))
    with pytest.raises(ConfigError, match=r"motion.external_loads='.*subject02_running_grf.mot': give the OpenSim "
                                          r"ExternalLoads .xml"):
        load_problem(_hamner(external_loads=HAMNER + "subject02_running_grf.mot"))
    with pytest.raises(ConfigError, match=r"motion.external_loads='.*Setup_IK.xml': .*no <ExternalLoads> element"):
        load_problem(_hamner(external_loads=HAMNER + "Setup_IK.xml"))
    xml = (data_env / HAMNER / "External_Loads.xml").read_text()
    grf = read_storage(data_env / HAMNER / "subject02_running_grf.mot")
    first = grf.time <= 1.5
    write_storage(tmp_path / "first_1.5s.mot", grf.time[first], list(grf.labels), grf.data[first])
    short = tmp_path / "short_loads.xml"
    short.write_text(xml.replace("<datafile>subject02_running_grf.mot", f"<datafile>{tmp_path}/first_1.5s.mot"))
    with pytest.raises(MotionError, match=r"short_loads.xml: the load data .*first_1.5s.mot cover 0..1.5 s but the "
                                          r"motion needs 1.78..2.5 s"):
        load_problem(_hamner(external_loads=str(short)))
    lab = tmp_path / "tibia_loads.xml"
    lab.write_text(xml.replace("<applied_to_body>calcn_l</applied_to_body>", "<applied_to_body>tibia_l</applied_to_body>")
                   .replace("<datafile>subject02_running_grf.mot", f"<datafile>{data_env / HAMNER}/subject02_running_grf.mot"))
    with pytest.raises(ConfigError, match=r"tibia_loads.xml: ExternalForce 'externalforce_left' acts on body "
                                          r"'tibia_l', which carries no contact points \(they are on calcn_l, "
                                          r"calcn_r, toes_l, toes_r\)"):
        load_problem(_hamner(external_loads=str(lab)))
    with pytest.raises(ConfigError, match=r"contact.force_threshold=0: must be > 0"):
        parse_config({**_hamner(), "contact": {"force_threshold": 0}})


def test_hamner_run_converts_through_a_flight(data_env, tmp_path):
    """Smoke: a few Levenberg-Marquardt steps on the run from the right toe-off through the flight
    to the left strike: the run's contact (ground.json) is the plates', flight frames included, and
    the objective falls."""
    import json

    from torchmsk import pipeline
    cfg = {**_hamner(start=1.98, end=2.2), "optim": {"lm_steps": 3, "progress": False}, "threads": 1}
    report = pipeline.run(cfg, tmp_path / "run")
    problem_phases = pipeline.load_problem(cfg).phases
    ground = json.loads((tmp_path / "run" / "ground.json").read_text())
    contact = np.asarray(ground["contact"], bool)
    assert np.array_equal(contact, problem_phases.numpy())
    flight = ~contact.any(-1)
    assert flight.sum() == 7 and contact[0].any() and contact[-1].any()       # 2.033-2.133 s: both plates <= 20 N
    r = report["retarget"]
    assert r["J_final"] < 0.1 * r["J_initial"] and math.isfinite(r["force_residual_rms"])
