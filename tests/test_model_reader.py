"""The .osim reader on the shared OpenSim models, and its errors on bad input."""
from __future__ import annotations

import pytest

import torchmsk
from torchmsk.errors import ModelError
from torchmsk.model.osim import read_osim

MODELS = {
    "gait2392": "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim",
    "gait2392_millard": "opensim-models/Models/Gait2392_Simbody/gait2392_millard2012muscle.osim",
    "subject01": "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim",
    "rajagopal": "opensim-models/Models/Rajagopal/Rajagopal2016.osim",
    "hamner": "opensim-models/Models/Hamner/FullBodyModel_Hamner2010_v2_0.osim",
    "arm26": "opensim-models/Models/Arm26/arm26.osim",
}
# counts as OpenSim 4.6 reports them (Model.getNumBodies / getCoordinateSet / getMuscles)
COUNTS = {"gait2392": (12, 23, 92), "gait2392_millard": (12, 23, 92), "subject01": (12, 23, 92),
          "rajagopal": (22, 39, 80), "hamner": (20, 37, 92), "arm26": (3, 2, 6)}


@pytest.mark.parametrize("name", list(MODELS))
def test_shared_models_load(data_root, name):
    model = torchmsk.load_model(data_root / MODELS[name])
    assert (len(model.body_names) - 1, model.n_q, len(model.muscle_names)) == COUNTS[name]
    assert model.spec.skipped == []


def test_rajagopal_details(data_root):
    spec = read_osim(data_root / MODELS["rajagopal"])
    assert {(c.dependent, c.independent) for c in spec.couplers} == {
        ("knee_angle_r_beta", "knee_angle_r"), ("knee_angle_l_beta", "knee_angle_l")}
    kinds = {w.kind for b in spec.bodies for w in b.wrap_objects}
    assert kinds == {"cylinder"} and sum(len(b.wrap_objects) for b in spec.bodies) == 40
    types = {j.type for j in spec.joints}
    assert {"CustomJoint", "PinJoint", "UniversalJoint"} <= types
    motion = {c.name: c.motion_type for c in spec.coordinates}
    # OpenSim 4.6's Coordinate::getMotionType on this model
    assert motion["knee_angle_r"] == "rotational" and motion["knee_angle_r_beta"] == "coupled"
    assert all(m.type == "Millard2012EquilibriumMuscle" for m in spec.muscles)
    assert "ActiveForceLengthCurve" in spec.muscles[0].curves


def test_muscle_parameters_kept(data_root):
    spec = read_osim(data_root / MODELS["subject01"])
    m = {m.name: m for m in spec.muscles}["rect_fem_r"]
    assert m.max_isometric_force == 1169 and m.optimal_fiber_length == 0.114
    assert m.params["FmaxTendonStrain"] == pytest.approx(0.033) and m.params["KshapeActive"] == 0.5
    kinds = [p.kind for p in m.path]
    assert kinds == ["fixed", "conditional", "moving"]


# ---- bad input ---------------------------------------------------------------------------------
def _variant(data_root, tmp_path, name, old, new, count=1):
    text = (data_root / MODELS[name]).read_text()
    assert old in text
    path = tmp_path / f"{name}_variant.osim"
    path.write_text(text.replace(old, new, count))
    return path


def test_malformed_xml(data_root, tmp_path):
    text = (data_root / MODELS["arm26"]).read_text()
    path = tmp_path / "broken.osim"
    path.write_text(text[: len(text) // 2])
    with pytest.raises(ModelError, match=r"broken\.osim:\d+: malformed XML"):
        read_osim(path)


def test_unknown_joint_type_names_element_and_line(data_root, tmp_path):
    path = _variant(data_root, tmp_path, "arm26", '<CustomJoint name="r_shoulder">',
                    '<EllipticJoint name="r_shoulder">')
    text = path.read_text()
    path.write_text(text.replace("</CustomJoint>", "</EllipticJoint>", 1))
    with pytest.raises(ModelError, match=r"arm26_variant\.osim:\d+ .*EllipticJoint.*skip") as e:
        read_osim(path)
    assert "r_shoulder" in str(e.value)


def test_unknown_function_type(data_root, tmp_path):
    path = _variant(data_root, tmp_path, "subject01", "<SimmSpline>", "<SineWave>")
    path.write_text(path.read_text().replace("</SimmSpline>", "</SineWave>", 1))
    with pytest.raises(ModelError, match="SineWave"):
        read_osim(path)


def test_muscle_naming_missing_body(data_root, tmp_path):
    path = _variant(data_root, tmp_path, "arm26",
                    "<socket_parent_frame>/bodyset/r_humerus</socket_parent_frame>",
                    "<socket_parent_frame>/bodyset/r_femur</socket_parent_frame>")
    with pytest.raises(ModelError, match="r_femur"):
        read_osim(path)


def test_unknown_force_and_skip(data_root):
    """The shipped SoccerKick model has forces torchmsk does not model: an error naming the first,
    unless the user asks to skip them, and then the skipped elements are listed."""
    path = data_root / "opensim-models/Models/SoccerKick/SoccerKickingModel.osim"
    with pytest.raises(ModelError, match=r"CoordinateLimitForce.*skip"):
        read_osim(path)
    spec = read_osim(path, skip_unknown=True)
    assert any("CoordinateLimitForce" in s for s in spec.skipped)


def test_old_format_rejected(tmp_path):
    path = tmp_path / "old.osim"
    path.write_text('<?xml version="1.0"?>\n<OpenSimDocument Version="20302"><Model name="m"/></OpenSimDocument>\n')
    with pytest.raises(ModelError, match="OpenSim 3"):
        read_osim(path)


def test_negative_muscle_parameter(data_root, tmp_path):
    path = _variant(data_root, tmp_path, "arm26", "<optimal_fiber_length>0.13400000000000001</optimal_fiber_length>",
                    "<optimal_fiber_length>-0.134</optimal_fiber_length>")
    with pytest.raises(ModelError, match="optimal_fiber_length"):
        read_osim(path)
