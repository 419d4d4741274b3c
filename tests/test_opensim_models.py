"""Forward kinematics, markers, centres of mass and muscle paths of six shared models against
OpenSim 4.6 (tests/data/opensim/*.json, made by scripts/make_model_reference.py with the OpenSim
Python API): body origins, centres of mass and markers within 0.1 mm at the default, three
walk/run poses and two random poses; muscle lengths within 0.1 mm; moment arms of non-wrapping
muscles within 0.1 mm of OpenSim's computeMomentArm; moment arms of wrapping muscles within 2 mm of
-dL/dq of OpenSim's own lengths (OpenSim's computeMomentArm is not -dL/dq for wrapping paths,
see the reference README)."""
from __future__ import annotations

import json

import pytest
import torch

import torchmsk

from conftest import REFERENCE

MODELS = ["gait2392_thelen2003muscle", "subject01_simbody", "gait2392_millard2012muscle",
          "Rajagopal2016", "FullBodyModel_Hamner2010_v2_0", "arm26"]
TOL = 1e-4


def _load(data_root, name):
    ref = json.loads((REFERENCE / "opensim" / f"{name}.json").read_text())
    model = torchmsk.load_model(data_root / ref["model_file"])
    assert model.coordinate_names == [c["name"] for c in ref["coordinates"]]
    return model, ref


def _t(x):
    return torch.tensor(x, dtype=torch.float64)


def _q(ref, pose):
    return torch.tensor(pose["q"], dtype=torch.float64)


@pytest.mark.parametrize("name", MODELS)
def test_bodies_markers_com(data_root, name):
    model, ref = _load(data_root, name)
    bodies = [model.body_index[b["name"]] for b in ref["bodies"]]
    markers = [model.marker_names.index(m["name"]) for m in ref["markers"]]
    assert len(ref["poses"]) == 6
    for pose in ref["poses"]:
        q = _q(ref, pose)
        R, p = model.body_poses(q)
        assert (p[bodies] - _t(pose["body_origin"])).abs().max() < TOL, pose["name"]
        assert (R[bodies] - _t(pose["body_rotation"])).abs().max() < 1e-7, pose["name"]
        com = model.body_coms(q)[bodies]
        assert (com - _t(pose["body_com"])).abs().max() < TOL, pose["name"]
        if markers:
            mk = model.markers(q)[markers]
            assert (mk - _t(pose["marker_location"])).abs().max() < TOL, pose["name"]


@pytest.mark.parametrize("name", MODELS)
def test_muscle_lengths_and_moment_arms(data_root, name):
    model, ref = _load(data_root, name)
    order = [model.muscle_names.index(m["name"]) for m in ref["muscles"]]
    for pose in ref["poses"]:
        l, r = model.moment_arms(_q(ref, pose))
        ref_l = torch.tensor(pose["muscle_length"], dtype=torch.float64)
        assert (l[order] - ref_l).abs().max() < TOL, pose["name"]
        wrapping = set(pose["wrapping_muscles"])
        for i, (m, row) in enumerate(zip(ref["muscles"], r[order])):
            cols = [model.coordinate_index[c] for c in m["moment_arm_coordinates"]]
            for j, c in enumerate(cols):
                if model.dependent[c]:
                    continue
                if i in wrapping:
                    expect, tol = pose["moment_arm_fd"][i][j], 2e-3
                else:
                    expect, tol = pose["moment_arm"][i][j], TOL
                assert abs(row[c].item() - expect) < tol, (pose["name"], m["name"], m["moment_arm_coordinates"][j])
            # OpenSim reports no moment arms about locked coordinates (ours are geometric)
            others = [k for k in range(model.n_q) if k not in cols and not model.locked[k]]
            assert not others or row[others].abs().max() < 1e-9, (pose["name"], m["name"])


@pytest.mark.parametrize("name", MODELS)
def test_coordinates_match_opensim(data_root, name):
    """Motion types (OpenSim's rule: a LinearFunction of slope ±1 on a rotation / translation axis),
    defaults, ranges, locked and clamped flags as OpenSim 4.6 reports them."""
    model, ref = _load(data_root, name)
    for c, r in zip(model.spec.coordinates, ref["coordinates"]):
        assert c.motion_type == r["motion_type"], c.name
        assert c.locked == r["locked"] and c.clamped == r["clamped"], c.name
        assert c.default_value == pytest.approx(r["default"]) and tuple(c.range) == pytest.approx(tuple(r["range"]))
