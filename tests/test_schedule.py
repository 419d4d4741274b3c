"""dynamics.schedule.shorten_stance on a hand-built walk schedule whose retimed phases and
footprints are known frame by frame."""
import numpy as np
import pytest
import torch

from torchmsk.dynamics.schedule import shorten_stance
from torchmsk.errors import ConfigError

T = 200
TIMES = np.arange(T) * 0.01
FOOT = torch.tensor([0, 1])                       # one point on the right foot, one on the left
V = torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64)   # a treadmill belt


def walk():
    on = torch.zeros(T, 2, dtype=torch.bool)
    on[20:82, 0] = on[120:182, 0] = True          # right stances (stride 1 s)
    on[0:32, 1] = on[70:132, 1] = True            # left stances: double supports 20-32, 70-82, 120-132
    prints = torch.randn(T, 2, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    return on, prints


def frames(col):
    return [k for k in range(T) if col[k]]


def test_stance_shortened_half_at_each_end_other_foot_covering():
    on, prints = walk()
    new, newp = shorten_stance(on, prints, TIMES, FOOT, side=0, shortening=0.04, ground_velocity=V)
    assert frames(new[:, 0]) == list(range(22, 80)) + list(range(122, 180))
    assert frames(new[:, 1]) == list(range(0, 34)) + list(range(68, 134))
    # the left point held where it was at its lift-off / landing, moving with the belt
    for k, src in ((32, 31), (33, 31), (68, 70), (69, 70), (132, 131), (133, 131)):
        assert torch.allclose(newp[k, 1], prints[src, 1] + (TIMES[k] - TIMES[src]) * V)
    untouched = torch.ones(T, dtype=torch.bool)
    untouched[[32, 33, 68, 69, 132, 133]] = False
    assert torch.equal(newp[untouched], prints[untouched])
    # whole stances 62 / 62 frames -> 58 / 66: the stance-time difference grows by 2 x 0.04 s
    assert int(new[20:100, 0].sum()) == 58 and int(new[50:150, 1].sum()) == 66
    assert torch.equal(on, walk()[0])             # inputs are not modified


def test_window_edges_keep_their_ends_and_zero_is_identity():
    on, prints = walk()
    new, _ = shorten_stance(on, prints, TIMES, FOOT, side=1, shortening=0.02)
    assert frames(new[:, 1]) == list(range(0, 31)) + list(range(71, 131))   # the first stance starts at 0
    assert frames(new[:, 0]) == list(range(19, 83)) + list(range(119, 182))  # the right covers both ends
    same, samep = shorten_stance(on, prints, TIMES, FOOT, side=0, shortening=0.0)
    assert torch.equal(same, on) and torch.equal(samep, prints)


def test_refusals():
    on, prints = walk()
    with pytest.raises(ConfigError, match="right foot's stance at 0.200–0.810 s"):
        shorten_stance(on, prints, TIMES, FOOT, side=0, shortening=0.7)
    with pytest.raises(ConfigError, match=">= 0"):
        shorten_stance(on, prints, TIMES, FOOT, side=0, shortening=-0.01)
    with pytest.raises(ConfigError, match="side"):
        shorten_stance(on, prints, TIMES, FOOT, side=2, shortening=0.01)


# ---- through the pipeline: the retimed schedule is the one converted and written ----------------
WINDOW = {"motion": {"start": 0.55, "end": 1.5}, "threads": 1}   # a whole right stance, 0.63-1.38 s
QUICK = {"lm_steps": 1, "progress": False, "effect": {"lm_steps": 1}}


def _stances(contact, foot, side):
    return int(contact[:, foot == side].any(-1).sum())


def test_the_pipeline_converts_on_the_retimed_schedule_and_keeps_the_best(data_root, tmp_path):
    """With one candidate the conversion's schedule (ground.json) is shorten_stance of the captured
    one; with two, both are converted, their rows reported, and the kept conversion is the
    feasible one with the lowest objective (none feasible: the lowest)."""
    import json
    import os

    from torchmsk import pipeline
    os.environ["TORCHMSK_DATA"] = str(data_root)
    problem = pipeline.load_problem(WINDOW)
    foot = problem.contact.foot
    effect = {"name": "injury", "strength": 0.2, "side": "right"}
    contact = {"stance_shortening": [0.04], "stance_side": "right"}
    pipeline.run({**WINDOW, "effect": effect, "optim": {**QUICK, "effect_contact": contact}}, tmp_path / "one")
    written = torch.tensor(json.loads((tmp_path / "one" / "ground.json").read_text())["contact"], dtype=torch.bool)
    expected, _ = shorten_stance(problem.phases, problem.footprints, problem.times, foot, 0, 0.04,
                                 pipeline.ground_velocity(problem.contact))
    assert torch.equal(written, expected) and not torch.equal(expected, problem.phases.bool())
    assert _stances(written, foot, 0) < _stances(problem.phases, foot, 0)

    contact["stance_shortening"] = [0.0, 0.04]
    report = pipeline.run({**WINDOW, "effect": effect, "optim": {**QUICK, "effect_contact": contact}},
                          tmp_path / "two")
    rows = report["stance_search"]
    assert [r["stance_shortening_s"] for r in rows] == [0.0, 0.04]
    best = min(rows, key=lambda r: (not (r["tau_ext_rms"] <= 1 and r["balance_rms"] <= 1
                                         and r["zmp_inside_fraction"] >= 0.99), r["objective_final"]))
    assert [r["chosen"] for r in rows] == [r is best for r in rows]
    assert report["effect"]["objective_final"] == best["objective_final"]
    written = torch.tensor(json.loads((tmp_path / "two" / "ground.json").read_text())["contact"], dtype=torch.bool)
    assert torch.equal(written, expected if best["stance_shortening_s"] else problem.phases.bool())


def test_each_end_moves_by_whole_frames_the_same_number_for_every_move():
    """At 60 Hz, 0.03 s is 0.9 frames per end: one frame off the right stance at each end, one
    frame more of left stance at each (not one removed and none added)."""
    t = np.arange(120) / 60.0
    on = torch.zeros(120, 2, dtype=torch.bool)
    on[10:50, 0] = on[45:100, 1] = on[0:15, 1] = True
    prints = torch.zeros(120, 2, 3, dtype=torch.float64)
    new, _ = shorten_stance(on, prints, t, FOOT, side=0, shortening=0.03)
    assert [k for k in range(120) if new[k, 0]] == list(range(11, 49))
    assert [k for k in range(120) if new[k, 1]] == list(range(0, 16)) + list(range(44, 100))
