"""``torchmsk id`` and ``so`` on the Rajagopal2016 walk against OpenSim 4.6's tools (issue #17).

Reference: ``scripts/make_rajagopal_id_so_reference.py`` → ``tests/data/opensim/rajagopal_walk_*``:
the generic model scaled by the pipeline's ScaleSet (torchmsk reproduces OpenSim's scaled bodies to
1e-9, tests/test_ik.py), OpenSim's IK of the walk as coordinates, the pipeline's GRFs, 6 Hz filter.
"""
from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import torchmsk
from torchmsk.dynamics.actuators import default_reserves, from_model
from torchmsk.dynamics.tool import prepare_motion, run_inverse_dynamics
from torchmsk.io.external_loads import read_external_loads
from torchmsk.io.ik_setup import read_marker_set, read_scale_set
from torchmsk.io.motion import Motion
from torchmsk.optim.scale import scale_model
from torchmsk.optim.static_opt import static_optimization

DATA = Path(__file__).parent / "data"
PIPE = "opensim-models/Pipelines/Rajagopal/"


def _csv(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=float)


@pytest.fixture(scope="module")
def walk(data_root):
    """The scaled model, OpenSim's IK motion and the pipeline's loads."""
    gen = torchmsk.load_model(data_root / "opensim-models/Models/Rajagopal/Rajagopal2016.osim")
    markers = read_marker_set(data_root / PIPE / "Scale/subject_scaled_walk_markerset.xml", gen.body_names)
    model = scale_model(gen, read_scale_set(data_root / PIPE / "Scale/scaleSet_applied_walk.xml"), markers=markers)
    labels, ik = _csv(DATA / "ik" / "rajagopal_walk_ik_osim46.csv")
    n = sum(not l.startswith("marker_error") for l in labels)
    motion = Motion(ik[:, 0], labels[1:n], ik[:, 1:n], True, name="walk", file="rajagopal_walk_ik_osim46.csv")
    loads = read_external_loads(data_root / PIPE / "ID/grf_walk.xml")
    return model, motion, loads


def test_inverse_dynamics_matches_opensim(walk):
    """Every coordinate whose OpenSim peak exceeds 5 N·m (or N), 0.55–1.7 s of the 0.45–1.8 s
    run: RMS difference at most 2 % of that peak (measured: worst 0.44 %, pelvis_tx)."""
    model, motion, loads = walk
    labels, ref = _csv(DATA / "opensim" / "rajagopal_walk_id.csv")
    prepared = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.45, 1.8))
    assert np.abs(prepared.time - ref[:, 0]).max() < 1e-6
    tau = run_inverse_dynamics(model, prepared, external_loads=loads).tau.numpy()
    window = (ref[:, 0] >= 0.55 - 1e-6) & (ref[:, 0] <= 1.7 + 1e-6)
    checked, worst = 0, 0.0
    for j, c in enumerate(model.spec.coordinates):
        expect = ref[window, labels.index(c.name + ("_moment" if c.motion_type == "rotational" else "_force"))]
        peak = np.abs(expect).max()
        if peak <= 5.0:
            continue
        rms = np.sqrt(((tau[window, j] - expect) ** 2).mean())
        assert rms <= 0.02 * peak, (c.name, rms, peak)
        worst = max(worst, rms / peak)
        checked += 1
    assert checked >= 20
    assert worst <= 0.01                                          # far tighter in practice


def test_force_per_activation_matches_opensim(walk):
    """What SO multiplies each activation by, at the walk's IK pose of 0.9 s (zero speeds), against
    OpenSim's ``calcInextensibleTendonActiveFiberForce(s, 1)``: within 0.5 % for every muscle whose
    path length agrees within 0.1 mm (measured: 0.31 % over 57 muscles; 10 % without the 1/cos α).
    OpenSim's Millard muscles leave cos α out (its value is F0 f_L within 0.31 %, while cos α
    reaches 0.88), and so does torchmsk's SO."""
    from torchmsk.muscle.hill import HillMuscles
    from torchmsk.optim.static_opt import opensim_force_per_activation
    model, motion, _ = walk
    with open(DATA / "opensim" / "rajagopal_so_force_per_activation.csv") as f:
        rows = list(csv.reader(f))
    names = [r[0] for r in rows[1:]]
    ref = {key: np.array([float(r[j]) for r in rows[1:]]) for j, key in enumerate(rows[0]) if j}
    q = model.enforce_couplers(
        torchmsk.motion_coordinates(motion, model)[np.argmin(np.abs(motion.time - 0.9))])[None]
    l_mt = model.muscle_lengths(q)
    # OpenSim's own post-scale F0, l0, l_TS (torchmsk's scaling rescales them by its consistent
    # path lengths, up to 3 % apart on wrapping muscles; that is tests/test_ik.py's business)
    scaled = json.loads((DATA / "opensim" / "rajagopal_walk_id_so.json").read_text())["scaled_muscles"]
    specs = [replace(m, params={**m.params, **scaled[m.name]}) for m in model.spec.muscles]
    muscles = HillMuscles(specs, family="millard2012", tendon="rigid", passive=False).to(model.dtype)
    unit = opensim_force_per_activation(muscles, [m.type for m in model.spec.muscles], l_mt,
                                        l_mt.new_zeros(l_mt.shape))[0].numpy()
    assert np.abs(ref["force_per_activation"] / ref["F0_fL"] - 1).max() < 5e-3
    assert ref["cos_alpha"].min() < 0.9
    index = {n: i for i, n in enumerate(muscles.names)}
    checked = 0
    for k, name in enumerate(names):
        i = index[name]
        if abs(float(l_mt[0, i]) - ref["mt_length"][k]) > 1e-4:
            continue                  # wrapping paths: OpenSim's getLength is stale (issue #17)
        assert unit[i] == pytest.approx(ref["force_per_activation"][k], rel=5e-3), name
        checked += 1
    assert checked >= 50


def test_static_optimization_matches_opensim(walk):
    """0.5–1.5 s (101 frames), the model's 17 coordinate actuators plus pelvis residuals (optimal
    force 100, see the reference script) and reserves: every frame solved by both; mean |Δa| <= 0.03
    over the 80 muscles (measured 0.022: the gastrocnemii, iliacus and their partners, whose
    wrapping moment arms differ from OpenSim's, issue #17), and every residual's and actuator's
    mean |force| within 30 % of OpenSim's (measured: residuals < 0.5 %)."""
    model, motion, loads = walk
    meta = json.loads((DATA / "opensim" / "rajagopal_walk_id_so.json").read_text())
    labels, ref = _csv(DATA / "opensim" / "rajagopal_walk_so.csv")
    prepared = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.5, 1.5))
    assert np.abs(prepared.time - ref[:, 0]).max() < 1e-6
    tau = run_inverse_dynamics(model, prepared, external_loads=loads).tau
    own = from_model(model)
    reserves = default_reserves(model, residual_force=meta["so_residual_optimal_force"])
    assert [a.name for a in reserves if a.type == "CoordinateActuator"] == meta["so_reserves"]
    so = static_optimization(model, prepared, tau, actuators=own + reserves)
    assert bool(so.converged.all()) and not meta["so_failed_frame_times"]
    col = {n: i for i, n in enumerate(labels)}
    theirs = ref[:, [col[m] for m in so.muscle_names]]
    d_act = np.abs(so.activation.numpy() - theirs).mean()
    assert d_act <= 0.03, d_act
    ours = dict(zip(so.actuator_names, np.abs(so.actuator_force.numpy()).mean(0)))
    checked = 0
    for name, mean in meta["so_actuator_mean_abs_force"].items():
        if mean > 1.0:                                              # residuals, lumbar and arm actuators
            assert ours[name] == pytest.approx(mean, rel=0.30), name
            checked += 1
    assert checked >= 12
    for name in ("FX", "FY", "FZ", "MX", "MY", "MZ"):
        assert ours[name] == pytest.approx(meta["so_actuator_mean_abs_force"][name], rel=0.01), name
