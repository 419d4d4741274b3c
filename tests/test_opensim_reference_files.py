"""Sanity of the OpenSim 4.6 reference files under tests/data/opensim/ (written by
scripts/make_model_reference.py): they load, have the documented shape, and are internally
consistent with OpenSim's own definitions. The comparisons of torchmsk against them live in the
model / kinematics / muscle-path tests."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

OPENSIM = Path(__file__).parent / "data" / "opensim"
MODELS = ["gait2392_thelen2003muscle", "subject01_simbody", "gait2392_millard2012muscle",
          "Rajagopal2016", "FullBodyModel_Hamner2010_v2_0", "arm26"]
POSES = ["default", "walk0", "walk1", "walk2", "random0", "random1"]


def _load(name: str) -> dict:
    return json.loads((OPENSIM / f"{name}.json").read_text())


@pytest.fixture(scope="module", params=MODELS)
def ref(request) -> dict:
    return _load(request.param)


@pytest.fixture(scope="module")
def functions() -> dict:
    return _load("functions")


def test_files_are_small():
    """Budget of the task: every committed reference file well under 1 MB."""
    for path in OPENSIM.glob("*.json"):
        assert path.stat().st_size < 1_000_000, path


def test_shapes_and_poses(ref):
    """Every model has the six poses, and each array matches the model's metadata lists."""
    assert ref["opensim_version"].startswith("4.6")
    assert [p["name"] for p in ref["poses"]] == POSES
    nq, nb, nmk, nm = (len(ref[k]) for k in ("coordinates", "bodies", "markers", "muscles"))
    for pose in ref["poses"]:
        assert len(pose["q"]) == len(pose["q_requested"]) == nq
        assert np.shape(pose["body_origin"]) == np.shape(pose["body_com"]) == (nb, 3)
        assert np.shape(pose["body_rotation"]) == (nb, 3, 3)
        assert np.shape(pose["marker_location"]) == ((nmk, 3) if nmk else (0,))
        assert len(pose["muscle_length"]) == nm
        for ma, fd, m in zip(pose["moment_arm"], pose["moment_arm_fd"], ref["muscles"]):
            assert len(ma) == len(fd) == len(m["moment_arm_coordinates"])


def test_rotations_are_proper(ref):
    """Analytic property: body rotations in ground are orthonormal with determinant +1."""
    R = np.array([p["body_rotation"] for p in ref["poses"]])
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-10)


def test_com_and_markers_follow_their_body_frame(ref):
    """Rigid-body identity p_ground = origin + R @ p_body, applied to each body's mass_center
    and each marker's location (both given in the body frame by the model)."""
    names = [b["name"] for b in ref["bodies"]]
    c_body = np.array([b["mass_center"] for b in ref["bodies"]])
    for pose in ref["poses"]:
        o, R = np.array(pose["body_origin"]), np.array(pose["body_rotation"])
        np.testing.assert_allclose(o + np.einsum("bij,bj->bi", R, c_body), pose["body_com"], atol=1e-10)
        for marker, x in zip(ref["markers"], pose["marker_location"]):
            b = names.index(marker["body"])
            np.testing.assert_allclose(o[b] + R[b] @ np.array(marker["location"]), x, atol=1e-10)


def test_moment_arm_is_minus_dl_dq_without_wrapping(ref):
    """OpenSim's definition r = -dL/dq: computeMomentArm against central differences of
    OpenSim's own getLength (recorded as moment_arm_fd) for muscles touching no wrap object."""
    check = ref["checks"]["moment_arm_fd"]["not_wrapping"]
    assert check["n_checked"] > 0 and check["max_abs_err_m"] < 1e-6, check
    for pose in ref["poses"]:
        wrapping = set(pose["wrapping_muscles"])
        for i, (ma, fd) in enumerate(zip(pose["moment_arm"], pose["moment_arm_fd"])):
            if i in wrapping:
                continue
            pairs = [(a, b) for a, b in zip(ma, fd) if b is not None]
            assert all(abs(a - b) < 1e-6 for a, b in pairs), (pose["name"], ref["muscles"][i]["name"])
    outside = ref["checks"]["moment_arm_outside_listed"]["not_wrapping"]
    assert outside["max_abs_m"] < 1e-12, outside


def test_locked_coordinates_stay_at_default(ref):
    """OpenSim ignores setValue on a locked coordinate: every pose has it at its default."""
    for j, c in enumerate(ref["coordinates"]):
        if c["locked"]:
            assert all(p["q"][j] == c["default"] for p in ref["poses"]), c["name"]
    for probe in ref["checks"]["locked_probe"]:
        assert probe["after_assemble"] == probe["default"] != probe["set_to"]


def test_coupled_coordinates_follow_their_constraint(ref):
    """CoordinateCouplerConstraint (Rajagopal's patellae): dependent = scale * f(independent),
    with f the LinearFunction 'slope intercept' given in the constraint's XML."""
    names = [c["name"] for c in ref["coordinates"]]
    for con in ref["constraints"]:
        slope, intercept = map(float, con["function_xml"].split("<coefficients>")[1].split("<")[0].split())
        (indep,) = con["independent_coordinates"]
        for pose in ref["poses"]:
            q = pose["q"]
            expected = con["scale_factor"] * (slope * q[names.index(indep)] + intercept)
            assert abs(q[names.index(con["dependent_coordinate"])] - expected) < 1e-7


def test_walk_poses_are_the_raw_ik_rows(ref, data_root):
    """The walk poses' requested values are the .mot rows (degrees -> radians for rotational
    coordinates only), read here with a plain text parser."""
    for pose in ref["poses"][1:4]:
        src = pose["source"]
        if src["kind"] != "ik":
            continue
        lines = (data_root / src["file"]).read_text().splitlines()
        start = next(i for i, line in enumerate(lines) if line.strip() == "endheader") + 1
        labels = lines[start].split()
        row = [float(v) for v in lines[start + 1 + src["row"]].split()]
        assert abs(row[0] - src["time"]) < 1e-9
        values = dict(zip(labels, row))
        for c, q in zip(ref["coordinates"], pose["q_requested"]):
            if c["name"] in values:
                v = values[c["name"]]
                expected = math.radians(v) if c["motion_type"] == "rotational" else v
                assert abs(q - expected) < 1e-11, c["name"]
            else:
                assert q == c["default"], c["name"]


def test_function_values(functions):
    """Analytic properties of OpenSim's function values: splines interpolate their knots, SimmSpline
    extrapolates linearly (d2 = 0 outside), a 2-knot SimmSpline is a line, Linear and Polynomial
    match their formulas (polynomial coefficients highest order first, as numpy.polyval)."""
    by_name = {f["name"]: f for f in functions["functions"]}
    for f in by_name.values():
        x, v = np.array(f["x"]), np.array(f["value"])
        if f["class"] in ("SimmSpline", "PiecewiseLinearFunction"):
            knots = np.array(f["params"]["x"])
            np.testing.assert_allclose(np.interp(knots, x, v), f["params"]["y"], atol=1e-12)
        if f["class"] == "SimmSpline":
            outside = (x < f["params"]["x"][0]) | (x > f["params"]["x"][-1])
            np.testing.assert_allclose(np.array(f["d2"])[outside], 0.0, atol=1e-12)
    s2 = by_name["simmspline_2"]
    (x0, x1), (y0, y1) = s2["params"]["x"], s2["params"]["y"]
    np.testing.assert_allclose(s2["value"], y0 + (np.array(s2["x"]) - x0) * (y1 - y0) / (x1 - x0), atol=1e-12)
    lin = by_name["linear"]
    np.testing.assert_allclose(lin["value"], lin["params"]["slope"] * np.array(lin["x"]) + lin["params"]["intercept"])
    poly = by_name["polynomial_cubic"]
    assert poly["params"]["order"] == "highest_first"
    np.testing.assert_allclose(poly["value"], np.polyval(poly["params"]["coefficients"], poly["x"]))
    np.testing.assert_allclose(poly["d1"], np.polyval(np.polyder(poly["params"]["coefficients"]), poly["x"]))


def test_natural_cubic_spline_is_read_as_simmspline(functions):
    """OpenSim 4.6 maps the XML type NaturalCubicSpline onto SimmSpline."""
    for r in functions["xml_probe"]["results"]:
        assert r["loaded_as"] == "SimmSpline" and r["max_abs_diff_to_simmspline"] == 0.0
