"""``torchmsk scale`` (OpenSim's ScaleTool): scaling rules on a hand-built two-body model with
answers worked out by hand, the whole tool on a synthetic static trial whose pose and marker
offsets are known, subject01 against OpenSim's scaled model (``OutputReference``, read with
torchmsk's reader) and OpenSim 4.6's own ScaleTool output (scripts/make_scale_reference.py), the
written .osim read back, and bad input stopped before the work with errors naming file and
element."""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk.errors import ConfigError, ModelError, MotionError
from torchmsk.io.osim_writer import write_scaled_osim
from torchmsk.io.trc import MarkerData, read_trc, write_trc
from torchmsk.optim import scale_tool
from torchmsk.optim.scale import scale_model

REF = Path(__file__).parent / "data" / "opensim"
S01 = "opensim-models/Pipelines/Gait2392_Simbody"
GENERIC = "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim"

# Two bodies: thigh (CustomJoint on ground: rotation q_hip about z, pelvis-like free translation
# off), shank (CustomJoint on an offset frame 0.4 m below the thigh origin: rotation q_knee about z
# and a translation along y of 0.01 * q_knee — a coupled translation that scaling must multiply).
# A muscle from the thigh to the shank; three wrap objects on the thigh (unused by the path).
TWO_BODY = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
  <Model name="two_body">
    <gravity>0 -9.80665 0</gravity>
    <Ground name="ground"/>
    <BodySet name="bodyset"><objects>
      <Body name="thigh">
        <mass>10</mass>
        <mass_center>0 -0.2 0</mass_center>
        <inertia>0.1 0.02 0.1 0 0 0</inertia>
        <attached_geometry><Mesh name="thigh_geom"><scale_factors>1 1 1</scale_factors><mesh_file>femur.vtp</mesh_file></Mesh></attached_geometry>
        <WrapObjectSet name="wrapobjectset"><objects>
          <WrapCylinder name="cyl">
            <xyz_body_rotation>1.5707963267948966 0 0</xyz_body_rotation>
            <translation>0.01 -0.3 0.02</translation>
            <radius>0.05</radius>
            <length>0.2</length>
          </WrapCylinder>
          <WrapEllipsoid name="ell"><translation>0 -0.1 0</translation><dimensions>0.03 0.04 0.05</dimensions></WrapEllipsoid>
          <WrapSphere name="sph"><translation>0 0 0</translation><radius>0.06</radius></WrapSphere>
        </objects></WrapObjectSet>
      </Body>
      <Body name="shank">
        <mass>4</mass>
        <mass_center>0 -0.18 0</mass_center>
        <inertia>0.05 0.005 0.05 0 0 0</inertia>
      </Body>
    </objects></BodySet>
    <JointSet name="jointset"><objects>
      <CustomJoint name="hip">
        <socket_parent_frame>ground_offset</socket_parent_frame>
        <socket_child_frame>thigh_offset</socket_child_frame>
        <coordinates><Coordinate name="q_hip"><default_value>0</default_value></Coordinate></coordinates>
        <frames>
          <PhysicalOffsetFrame name="ground_offset"><socket_parent>/ground</socket_parent><translation>0 1 0</translation></PhysicalOffsetFrame>
          <PhysicalOffsetFrame name="thigh_offset"><socket_parent>/bodyset/thigh</socket_parent><translation>0 0 0</translation></PhysicalOffsetFrame>
        </frames>
        <SpatialTransform>
          <TransformAxis name="rotation1"><coordinates>q_hip</coordinates><axis>0 0 1</axis><LinearFunction><coefficients>1 0</coefficients></LinearFunction></TransformAxis>
          <TransformAxis name="rotation2"><axis>1 0 0</axis></TransformAxis>
          <TransformAxis name="rotation3"><axis>0 1 0</axis></TransformAxis>
          <TransformAxis name="translation1"><axis>1 0 0</axis></TransformAxis>
          <TransformAxis name="translation2"><axis>0 1 0</axis></TransformAxis>
          <TransformAxis name="translation3"><axis>0 0 1</axis></TransformAxis>
        </SpatialTransform>
      </CustomJoint>
      <CustomJoint name="knee">
        <socket_parent_frame>thigh_offset</socket_parent_frame>
        <socket_child_frame>shank_offset</socket_child_frame>
        <coordinates><Coordinate name="q_knee"><default_value>0</default_value><range>-2 0.5</range></Coordinate></coordinates>
        <frames>
          <PhysicalOffsetFrame name="thigh_offset"><socket_parent>/bodyset/thigh</socket_parent><translation>0 -0.4 0</translation></PhysicalOffsetFrame>
          <PhysicalOffsetFrame name="shank_offset"><socket_parent>/bodyset/shank</socket_parent><translation>0 0 0</translation></PhysicalOffsetFrame>
        </frames>
        <SpatialTransform>
          <TransformAxis name="rotation1"><coordinates>q_knee</coordinates><axis>0 0 1</axis><LinearFunction><coefficients>1 0</coefficients></LinearFunction></TransformAxis>
          <TransformAxis name="rotation2"><axis>1 0 0</axis></TransformAxis>
          <TransformAxis name="rotation3"><axis>0 1 0</axis></TransformAxis>
          <TransformAxis name="translation1"><axis>1 0 0</axis></TransformAxis>
          <TransformAxis name="translation2"><coordinates>q_knee</coordinates><axis>0 1 0</axis><LinearFunction><coefficients>0.01 0</coefficients></LinearFunction></TransformAxis>
          <TransformAxis name="translation3"><axis>0 0 1</axis></TransformAxis>
        </SpatialTransform>
      </CustomJoint>
    </objects></JointSet>
    <ForceSet name="forceset"><objects>
      <Thelen2003Muscle name="vas">
        <GeometryPath name="geometrypath"><PathPointSet><objects>
          <PathPoint name="vas-P1"><socket_parent_frame>/bodyset/thigh</socket_parent_frame><location>0.03 -0.1 0</location></PathPoint>
          <PathPoint name="vas-P2"><socket_parent_frame>/bodyset/shank</socket_parent_frame><location>0.03 -0.05 0</location></PathPoint>
        </objects></PathPointSet></GeometryPath>
        <max_isometric_force>1000</max_isometric_force>
        <optimal_fiber_length>0.1</optimal_fiber_length>
        <tendon_slack_length>0.2</tendon_slack_length>
        <pennation_angle_at_optimal>0</pennation_angle_at_optimal>
      </Thelen2003Muscle>
    </objects></ForceSet>
  </Model>
</OpenSimDocument>
"""

# the markers, in a MarkerSet file (GenericModelMaker's marker_set_file)
MARKERS = {"T1": ("thigh", (0.05, -0.05, 0.02)), "T2": ("thigh", (0.05, -0.35, 0.0)),
           "T3": ("thigh", (-0.04, -0.2, 0.05)), "S1": ("shank", (0.04, -0.05, 0.0)),
           "S2": ("shank", (0.04, -0.35, 0.03)), "S3": ("shank", (-0.03, -0.2, -0.04)),
           "LOOSE": ("shank", (0.0, -0.1, 0.06)), "PINNED": ("thigh", (0.0, -0.1, -0.06)),
           "UNSEEN": ("thigh", (0.0, 0.0, 0.1))}


def _marker_set() -> str:
    items = "".join(f'<Marker name="{n}"><socket_parent_frame>/bodyset/{b}</socket_parent_frame>'
                    f'<location>{" ".join(map(str, x))}</location>'
                    f'<fixed>{"true" if n == "PINNED" else "false"}</fixed></Marker>'
                    for n, (b, x) in MARKERS.items())
    return (f'<?xml version="1.0" encoding="UTF-8" ?><OpenSimDocument Version="40000">'
            f'<MarkerSet name="markers"><objects>{items}</objects></MarkerSet></OpenSimDocument>')


def _setup(tasks: dict[str, float], measurement_pairs=(("T1", "T2"),), manual=("shank", 1.1)) -> str:
    pairs = "".join(f"<MarkerPair><markers>{a} {b}</markers></MarkerPair>" for a, b in measurement_pairs)
    task_xml = "".join(f'<IKMarkerTask name="{n}"><apply>true</apply><weight>{w}</weight></IKMarkerTask>'
                       for n, w in tasks.items())
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><ScaleTool name="subject_x">
  <mass>21</mass>
  <GenericModelMaker><model_file>two_body.osim</model_file><marker_set_file>markers.xml</marker_set_file></GenericModelMaker>
  <ModelScaler>
    <scaling_order> measurements manualScale </scaling_order>
    <MeasurementSet><objects>
      <Measurement name="thigh_length"><apply>true</apply>
        <MarkerPairSet><objects>{pairs}</objects></MarkerPairSet>
        <BodyScaleSet><objects><BodyScale name="thigh"><axes>X Y Z</axes></BodyScale></objects></BodyScaleSet>
      </Measurement>
    </objects></MeasurementSet>
    <ScaleSet><objects><Scale><scales>{manual[1]} {manual[1]} {manual[1]}</scales><segment>{manual[0]}</segment><apply>true</apply></Scale></objects></ScaleSet>
    <marker_file>static.trc</marker_file>
    <time_range>0 0.1</time_range>
    <preserve_mass_distribution>true</preserve_mass_distribution>
  </ModelScaler>
  <MarkerPlacer>
    <IKTaskSet><objects>{task_xml}</objects></IKTaskSet>
    <marker_file>static.trc</marker_file>
    <time_range>0 0.1</time_range>
  </MarkerPlacer>
</ScaleTool></OpenSimDocument>"""


TASKS = {"T1": 1.0, "T2": 1.0, "T3": 1.0, "S1": 1.0, "S2": 1.0, "S3": 1.0}
K_THIGH = 1.25                      # the subject's thigh, relative to the generic one
Q_STATIC = {"q_hip": 0.3, "q_knee": -0.4}
LOOSE_SHIFT = np.array([0.01, -0.02, 0.005])   # where LOOSE sits on the subject (shank frame), m


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _subject_markers() -> dict[str, np.ndarray]:
    """The subject's markers in ground at Q_STATIC, by hand: thigh scaled by K_THIGH, shank by
    1.1, LOOSE moved by LOOSE_SHIFT; the knee translation 0.01 q_knee along the thigh's y scales
    with the thigh (its parent)."""
    R_thigh = _rz(Q_STATIC["q_hip"])
    o_thigh = np.array([0.0, 1.0, 0.0])
    knee = o_thigh + R_thigh @ (np.array([0.0, -0.4 * K_THIGH, 0.0])
                                + np.array([0.0, 0.01 * K_THIGH * Q_STATIC["q_knee"], 0.0]))
    R_shank = R_thigh @ _rz(Q_STATIC["q_knee"])
    out = {}
    for n, (b, x) in MARKERS.items():
        x = np.array(x)
        if b == "thigh":
            out[n] = o_thigh + R_thigh @ (K_THIGH * x)
        else:
            local = 1.1 * x + (LOOSE_SHIFT if n == "LOOSE" else 0.0)
            out[n] = knee + R_shank @ local
    return out


@pytest.fixture()
def case(tmp_path):
    """The hand-built model, marker set, a 6-frame static trial (0..0.1 s, tiny noise-free sway
    free) and a setup writer."""
    (tmp_path / "two_body.osim").write_text(TWO_BODY)
    (tmp_path / "markers.xml").write_text(_marker_set())
    pos = _subject_markers()
    names = [n for n in pos if n != "UNSEEN"]
    T = 6
    xyz = np.repeat(np.stack([pos[n] for n in names])[None], T, axis=0)
    write_trc(tmp_path / "static.trc", MarkerData(np.arange(T) * 0.02, names, xyz, 50.0))

    def setup(**kw) -> Path:
        path = tmp_path / "setup.xml"
        path.write_text(_setup(kw.pop("tasks", TASKS), **kw))
        return path
    setup.dir = tmp_path
    return setup


def test_scaling_rules_by_hand(tmp_path):
    """Model::scale on the two-body model with non-uniform factors, against numbers worked out by
    hand from OpenSim's rules (Body::scaleInertialProperties' cylinder, Wrap*::extendScale,
    OffsetFrame::extendScale, SpatialTransform::scale, Muscle::postScale), and the written .osim
    read back."""
    (tmp_path / "two_body.osim").write_text(TWO_BODY)
    generic = torchmsk.load_model(tmp_path / "two_body.osim")
    s = (1.2, 1.5, 0.8)
    scaled = scale_model(generic, {"thigh": s, "shank": (1.1, 1.1, 1.1)})
    thigh, shank = scaled.spec.body("thigh"), scaled.spec.body("shank")
    # mass by the volume factor 1.2 * 1.5 * 0.8 = 1.44; cylinder about y (smallest moment):
    # r^2 = 2 * 0.02 / 10 = 0.004, L^2 = 12 (0.1 - 0.25 * 10 * 0.004) / 10 = 0.108;
    # r'^2 = 0.004 * 1.2 * 0.8 = 0.00384, L'^2 = 0.108 * 1.5^2 = 0.243
    assert thigh.mass == pytest.approx(14.4, rel=1e-12)
    iyy = 0.5 * 14.4 * 0.00384
    ixx = 14.4 * (0.243 / 12 + 0.25 * 0.00384)
    np.testing.assert_allclose(thigh.inertia, [ixx, iyy, ixx, 0, 0, 0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(thigh.mass_center, [0, -0.3, 0], atol=1e-15)
    # uniform 1.1: mass * 1.331, inertia * 1.331 * 1.21
    assert shank.mass == pytest.approx(4 * 1.331, rel=1e-12)
    np.testing.assert_allclose(shank.inertia[:3], np.array([0.05, 0.005, 0.05]) * 1.331 * 1.21, rtol=1e-12)
    wraps = {w.name: w for w in thigh.wrap_objects}
    # the cylinder turned 90 deg about x: its x, y, z axes are the body's x, z, -y
    assert wraps["cyl"].radius == pytest.approx(0.05 * (1.2 + 0.8) / 2, rel=1e-12)
    assert wraps["cyl"].length == pytest.approx(0.2 * 1.5, rel=1e-12)
    np.testing.assert_allclose(wraps["cyl"].frame.p, [0.012, -0.45, 0.016], atol=1e-15)
    np.testing.assert_allclose(wraps["ell"].dimensions, [0.036, 0.06, 0.04], rtol=1e-12)
    assert wraps["sph"].radius == pytest.approx(0.06 * 3.5 / 3, rel=1e-12)
    knee = next(j for j in scaled.spec.joints if j.name == "knee")
    np.testing.assert_allclose(knee.parent.p, [0, -0.6, 0], atol=1e-15)
    assert knee.axes[4].function.scale == pytest.approx(1.5)          # |(0,1,0)| . s_thigh
    # the path at the default pose: (0.03, -0.1) on the thigh to (0.03, -0.45) (knee + shank point)
    # before: 0.35 m; after: thigh point (0.036, -0.15), shank point (0.033, -0.6 - 0.055)
    ratio = math.hypot(0.036 - 0.033, -0.15 + 0.655) / 0.35
    m = scaled.spec.muscles[0]
    assert m.params["optimal_fiber_length"] == pytest.approx(0.1 * ratio, rel=1e-12)
    assert m.params["tendon_slack_length"] == pytest.approx(0.2 * ratio, rel=1e-12)

    # preserved distribution with a subject mass: masses keep their ratio, total 21 kg
    kept = scale_model(generic, {"thigh": s}, preserve_mass_distribution=True, mass=21.0).spec
    assert kept.body("thigh").mass == pytest.approx(15.0) and kept.body("shank").mass == pytest.approx(6.0)
    # with the mass kept, the cylinder's moments use the unscaled mass 10, then * 21/14
    np.testing.assert_allclose(kept.body("thigh").inertia[1], 0.5 * 10 * 0.00384 * 1.5, rtol=1e-12)

    # written and read back: the same model
    write_scaled_osim(scaled.spec, tmp_path / "out.osim", scales={"thigh": s, "shank": (1.1,) * 3},
                      name="subject")
    text = (tmp_path / "out.osim").read_text()
    assert '<Model name="subject">' in text and "<MultiplierFunction" in text
    assert "<scale_factors>1.2 1.5 0.8</scale_factors>" in text          # the thigh's mesh
    back = torchmsk.load_model(tmp_path / "out.osim")
    q = torch.tensor([[0.3, -0.4], [-0.2, 0.3]], dtype=torch.float64)
    for a, b in zip(scaled.body_poses(q), back.body_poses(q)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-14)
    torch.testing.assert_close(scaled.muscle_lengths(q), back.muscle_lengths(q), rtol=0, atol=1e-14)
    for b1, b2 in zip(scaled.spec.bodies, back.spec.bodies):
        assert b1.mass == b2.mass and np.allclose(b1.inertia, b2.inertia, rtol=1e-15)
        for w1, w2 in zip(b1.wrap_objects, b2.wrap_objects):
            assert (w1.radius, w1.length, w1.dimensions) == (w2.radius, w2.length, w2.dimensions)
    assert back.spec.muscles[0].params["optimal_fiber_length"] == m.params["optimal_fiber_length"]


def test_tool_on_a_known_subject(case, monkeypatch):
    """The whole ScaleTool on a static trial made by hand from a subject with a 1.25x thigh, a
    1.1x shank (manual scale), standing at Q_STATIC, with marker LOOSE placed elsewhere on the
    shank: the measurement gives 1.25, the IK finds Q_STATIC, LOOSE moves by LOOSE_SHIFT (it has
    no IK task), PINNED stays (fixed), UNSEEN (not in the trial) is deleted, masses sum to 21 kg."""
    result = torchmsk.scale(case())
    assert result.factors["thigh"] == pytest.approx((K_THIGH,) * 3, rel=1e-8)   # the .trc: 1e-6 mm
    assert result.factors["shank"] == (1.1, 1.1, 1.1)
    assert result.model.total_mass == pytest.approx(21.0, rel=1e-12)
    model = result.model
    for name, value in Q_STATIC.items():
        assert float(result.static_pose[model.coordinate_index[name]]) == pytest.approx(value, abs=1e-7)
    markers = {m.name: m for m in model.spec.markers}
    assert "UNSEEN" not in markers and result.deleted_markers == ["UNSEEN"]
    np.testing.assert_allclose(markers["LOOSE"].location,
                               1.1 * np.array(MARKERS["LOOSE"][1]) + LOOSE_SHIFT, atol=1e-7)
    np.testing.assert_allclose(markers["PINNED"].location, K_THIGH * np.array(MARKERS["PINNED"][1]),
                               atol=1e-9)
    assert "PINNED" not in result.moved_markers
    np.testing.assert_allclose(markers["T2"].location, K_THIGH * np.array(MARKERS["T2"][1]), atol=1e-7)
    assert result.model.spec.name == "subject_x"

    # the command line writes what the function returns
    from torchmsk.cli.main import main
    out = case.dir / "subject.osim"
    assert main(["scale", "--setup", str(case.dir / "setup.xml"), "--out", str(out)]) == 0
    back = torchmsk.load_model(out)
    assert back.marker_names == model.marker_names
    torch.testing.assert_close(back.markers(back.default_pose()), model.markers(model.default_pose()),
                               rtol=0, atol=1e-12)
    # --mass overrides the setup's; the applied ScaleSet and the static pose on request
    scales, pose = case.dir / "scales.xml", case.dir / "static.mot"
    assert main(["scale", "--setup", str(case.dir / "setup.xml"), "--mass", "42", "--out", str(out),
                 "--scale-set", str(scales), "--static-pose", str(pose)]) == 0
    assert torchmsk.load_model(out).total_mass == pytest.approx(42.0, rel=1e-12)
    from torchmsk.io.ik_setup import read_scale_set
    assert read_scale_set(scales) == result.factors
    motion = torchmsk.read_motion(pose)
    assert motion.in_degrees and motion.time.tolist() == [0.0]
    for name, value in Q_STATIC.items():
        assert motion.values[0, motion.labels.index(name)] == pytest.approx(math.degrees(value), abs=1e-5)


def test_max_marker_movement_warns(case):
    """OpenSim's MarkerData::averageFrames warns when a marker moves more than the placer's
    max_marker_movement (file units, mm here) over the averaged frames."""
    from torchmsk.io.scale_setup import read_scale_setup
    setup = read_scale_setup(case())
    data = read_trc(case.dir / "static.trc")
    data.xyz[3, data.names.index("S3"), 1] += 0.002                    # 2 mm in one frame
    write_trc(case.dir / "static.trc", data)
    setup.placer.max_marker_movement = 1.5
    with pytest.warns(UserWarning, match=r"markers \['S3'\] move more than <max_marker_movement> 1\.5 mm"):
        torchmsk.scale(setup)
    setup.placer.max_marker_movement = 2.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torchmsk.scale(setup)


def _no_work(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("the work started before the input was checked")
    monkeypatch.setattr(scale_tool, "scale_model", boom)
    monkeypatch.setattr("torchmsk.optim.ik.run_ik", boom)


def test_bad_input_is_named_before_the_work(case, monkeypatch):
    _no_work(monkeypatch)
    # an IK task naming a marker the static trial lacks
    with pytest.raises(MotionError, match=r"setup\.xml.*IKMarkerTasks \['GHOST'\].*static\.trc"):
        scale_tool.scale(case(tasks={**TASKS, "GHOST": 1.0}))
    # ... and a measurement pair naming one (the model has it)
    with pytest.raises(MotionError, match=r"setup\.xml: Measurement 'thigh_length': the static trial "
                                          r".*static\.trc has no markers \['UNSEEN'\]"):
        scale_tool.scale(case(measurement_pairs=(("T1", "UNSEEN"),)))
    # a measurement pair naming a marker the model lacks
    with pytest.raises(ModelError, match=r"setup\.xml: Measurement 'thigh_length'.*\['NOPE'\]"):
        scale_tool.scale(case(measurement_pairs=(("T1", "T2"), ("T1", "NOPE"))))
    # NaN frames of a used marker inside the time range
    data_path = case.dir / "static.trc"
    data = read_trc(data_path)
    data.xyz[2, data.names.index("S2")] = np.nan
    write_trc(data_path, data)
    with pytest.raises(MotionError, match=r"static\.trc.*misses \(NaN\) markers \['S2'\] in 1 of the 6 "
                                          r"frames.*first at 0\.04 s"):
        scale_tool.scale(case())
    # a placer time range between two frames
    setup = scale_tool.read_scale_setup(case())
    setup.placer.time_range = (0.021, 0.039)
    with pytest.raises(ConfigError, match=r"<time_range> \(0\.021, 0\.039\) holds no frame of .*static\.trc"):
        scale_tool.scale(setup)
    # a setup naming files that are not there
    with pytest.raises(ConfigError, match=r"cannot run as written:\n  - <GenericModelMaker><model_file> "
                                          r"names .*elsewhere\.osim, which does not exist"):
        path = case()
        path.write_text(path.read_text().replace("two_body.osim", "elsewhere.osim"))
        scale_tool.scale(path)


def _factor_in(scaled, generic, body: str) -> float:
    """A body's scale factor as a scaled model shows it: the largest coordinate, over the mass
    centre and the joint frames on the body, scaled over generic."""
    pairs = [(scaled.body(body).mass_center, generic.body(body).mass_center)]
    for js, jg in zip(scaled.joints, generic.joints):
        pairs += [(fs.p, fg.p) for fs, fg in ((js.parent, jg.parent), (js.child, jg.child))
                  if fg.body == body]
    a, b = max(((np.asarray(x)[i], np.asarray(y)[i]) for x, y in pairs for i in range(3)),
               key=lambda ab: abs(ab[1]))
    return float(a / b)


def test_subject01_reproduces_opensim(data_root, tmp_path):
    """subject01_Setup_Scale.xml on subject01_static.trc against OpenSim's scaled model
    OutputReference/subject01_simbody.osim (read with torchmsk's reader): body scale factors (its
    mass centres and joint frames over the generic's; the file has 6-7 digits) within 1e-5, masses
    within 1e-6, placed markers within 0.2 mm (the issue asks 2 mm); optimal fibre and tendon slack lengths against OpenSim 4.6's ScaleTool
    (OutputReference, from an older OpenSim, kept the generic values: checked too); the written
    file read back gives OpenSim 4.6's path lengths at the default pose."""
    pipe = data_root / S01
    out = tmp_path / "subject01.osim"
    with pytest.warns(UserWarning, match=r"Measurement 'thigh' scales \['patella_l', 'patella_r'\], "
                                         r"which are not bodies"):     # as OpenSim, skipped
        result = torchmsk.scale(pipe / "subject01_Setup_Scale.xml", model=data_root / GENERIC, out=out)
    ref = torchmsk.load_model(pipe / "OutputReference/subject01_simbody.osim")
    generic = torchmsk.load_model(data_root / GENERIC)
    model = result.model
    osim46 = json.load(open(REF / "subject01_scale_tool.json"))
    for body, g, r in zip(model.spec.bodies, generic.spec.bodies, ref.spec.bodies):
        k_ref = _factor_in(ref.spec, generic.spec, body.name)
        np.testing.assert_allclose(result.factors[body.name], k_ref, rtol=1e-5, err_msg=body.name)
        np.testing.assert_allclose(result.factors[body.name], osim46["scales"][body.name], rtol=1e-5)
        assert body.mass == pytest.approx(r.mass, rel=1e-6), body.name
    placed = {m.name: m for m in ref.spec.markers}
    assert sorted(placed) == sorted(model.marker_names)
    for m in model.spec.markers:
        assert m.frame.body == placed[m.name].frame.body
        np.testing.assert_allclose(m.location, placed[m.name].location, atol=2e-4, err_msg=m.name)
    for m, g, r in zip(model.spec.muscles, generic.spec.muscles, ref.spec.muscles):
        for key in ("optimal_fiber_length", "tendon_slack_length"):
            assert r.params[key] == g.params[key]                 # OutputReference: not post-scaled
            assert m.params[key] == pytest.approx(osim46["placed"]["muscles"][m.name][key], rel=1e-6)
    back = torchmsk.load_model(out)
    lengths = back.muscle_lengths(back.default_pose()).numpy()
    expected = [osim46["placed"]["muscles"][n]["length_default_pose"] for n in back.muscle_names]
    np.testing.assert_allclose(lengths, expected, atol=1e-9)
    assert back.spec.name == "subject01" and back.total_mass == pytest.approx(72.6)


def test_shipped_setups_that_cannot_run(data_root):
    """Rajagopal's scale_setup_walk.xml names an input model and a static trial that are not
    shipped; subject01's names gait2392_simbody.osim, which is not beside it: one error naming the
    setup, each element and file, and the flag to pass."""
    with pytest.raises(ConfigError) as e:
        scale_tool.scale(data_root / "opensim-models/Pipelines/Rajagopal/Scale/scale_setup_walk.xml")
    msg = str(e.value)
    assert "scale_setup_walk.xml" in msg and "subject_scaled_walk.osim, which does not exist" in msg
    assert "static_walk_2.trc, which does not exist (pass --static" in msg
    with pytest.raises(ConfigError, match=r"gait2392_simbody\.osim, which does not exist \(pass --model"):
        scale_tool.scale(data_root / S01 / "subject01_Setup_Scale.xml")


@pytest.mark.parametrize("case, n_wraps", [("rajagopal", 40), ("hamner", 0)])
def test_manual_scales_match_opensim(data_root, tmp_path, case, n_wraps):
    """Manual ScaleSets against OpenSim 4.6's ScaleTool (scripts/make_scale_reference.py):
    Rajagopal's applied factors (non-uniform on the pelvis and feet, which carry 40 wrap cylinders
    and ellipsoids turned in their bodies; given as ``<ScaleSet file=...>``) on Rajagopal2016, and
    made-up non-uniform factors on Hamner2010 (pelvis, femur, torso, arm; masses preserved at
    80 kg): every body's mass, inertia and mass centre, joint frame, wrap object, marker and
    muscle length; the written file read back has OpenSim's path lengths at the default pose."""
    ref = json.load(open(REF / f"{case}_scale_tool.json"))
    setup = ref["setup"]
    for key in ("generic_model", "scale_set"):
        if key in ref:
            setup = setup.replace(Path(ref[key]).name, str(data_root / ref[key]))
    (tmp_path / "setup.xml").write_text(setup)
    result = torchmsk.scale(tmp_path / "setup.xml", out=tmp_path / "scaled.osim")
    want = ref["placed"]
    spec = result.model.spec
    for b in spec.bodies:
        r = want["bodies"][b.name]
        assert b.mass == pytest.approx(r["mass"], rel=1e-10), b.name
        np.testing.assert_allclose(b.inertia, r["inertia"], atol=1e-11, err_msg=b.name)
        np.testing.assert_allclose(b.mass_center, r["mass_center"], atol=1e-11, err_msg=b.name)
        for w in b.wrap_objects:
            rw = want["wrap_objects"][w.name]
            np.testing.assert_allclose(w.frame.p, rw["translation"], atol=1e-11, err_msg=w.name)
            if w.kind == "ellipsoid":
                np.testing.assert_allclose(w.dimensions, rw["dimensions"], atol=1e-11, err_msg=w.name)
            else:
                assert w.radius == pytest.approx(rw["radius"][0], abs=1e-11), w.name
            if w.kind == "cylinder":
                assert w.length == pytest.approx(rw["length"][0], abs=1e-11), w.name
    assert sum(len(b.wrap_objects) for b in spec.bodies) == len(want["wrap_objects"]) == n_wraps
    for j in spec.joints:
        np.testing.assert_allclose(j.parent.p, want["joints"][j.name]["parent"], atol=1e-11)
        np.testing.assert_allclose(j.child.p, want["joints"][j.name]["child"], atol=1e-11)
    for m in spec.markers:
        np.testing.assert_allclose(m.location, want["markers"][m.name]["location"], atol=1e-11)
    for m in spec.muscles:
        for key in ("optimal_fiber_length", "tendon_slack_length"):
            assert m.params[key] == pytest.approx(want["muscles"][m.name][key], rel=1e-9), m.name
    back = torchmsk.load_model(tmp_path / "scaled.osim")
    lengths = back.muscle_lengths(back.default_pose()).numpy()
    np.testing.assert_allclose(lengths, [want["muscles"][n]["length_default_pose"] for n in back.muscle_names],
                               atol=1e-10)
    q = back.default_pose() + 0.1
    torch.testing.assert_close(back.markers(q), result.model.markers(q), rtol=0, atol=1e-13)


def test_rajagopal_marker_placement_against_opensim(data_root, tmp_path):
    """Rajagopal's own placer setup (Scale/scale_setup_walk.xml) made runnable as the flags do:
    --model Rajagopal2016 scaled with markerset_walk_preScale.xml, --static static_walk_1.trc;
    against OpenSim 4.6 doing the same (scripts/make_scale_reference.py). The same markers deleted
    (not in the trial) and kept; fixed ones where OpenSim left them; at OpenSim's static pose the
    markers are placed where OpenSim placed them; and our static pose fits the markers better
    than OpenSim's (OpenSim's Assembler stops early: up to 46 deg apart in pronation, so placed
    markers differ by up to 2 cm)."""
    ref = json.load(open(REF / "rajagopal_placer_scale_tool.json"))
    for key in ("opensim-models/Models/Rajagopal/Rajagopal2016.osim",
                "opensim-models/Pipelines/Rajagopal/Scale/scaleSet_applied_walk.xml", ref["marker_set"]):
        (tmp_path / Path(key).name).write_bytes((data_root / key).read_bytes())
    (tmp_path / "first.xml").write_text(ref["first_setup"])
    torchmsk.scale(tmp_path / "first.xml", out=tmp_path / "first.osim")
    result = torchmsk.scale(data_root / ref["setup"], model=tmp_path / "first.osim",
                            static=data_root / ref["static"])
    want = ref["placed"]["markers"]
    model = result.model
    assert sorted(model.marker_names) == sorted(want)
    for m in model.spec.markers:
        assert m.frame.body == want[m.name]["body"] and m.fixed == want[m.name]["fixed"]
        if m.fixed:
            np.testing.assert_allclose(m.location, want[m.name]["location"], atol=1e-11)
    q_osim = result.static_pose.clone()
    for name, value in ref["static_pose"].items():
        q_osim[model.coordinate_index[name]] = value
    data = read_trc(data_root / ref["static"])
    ik_rows, place_rows, _ = scale_tool._placer_rows(data, result.setup.placer)
    placed, moved = scale_tool._place_markers(model, q_osim, data, place_rows)
    assert len(moved) == sum(not m["fixed"] for m in want.values())
    for m in placed:
        np.testing.assert_allclose(m.location, want[m.name]["location"], atol=2e-6, err_msg=m.name)

    # OpenSim's IK objective (Markers goal, weights of the applied tasks; no coordinate tasks)
    tasks = {n: w for n, w in result.setup.placer.tasks.marker_weights.items() if w > 0}
    target = data.select(list(tasks)).xyz[ik_rows].mean(axis=0)
    w = np.array(list(tasks.values()))
    generic = torchmsk.load_model(tmp_path / "first.osim")      # markers before the placement
    index = [generic.marker_names.index(n) for n in tasks]

    def objective(q):
        e = ((generic.markers(q)[index].numpy() - target) ** 2).sum(-1)
        return 0.5 * (w * e).sum() / w.sum()
    ours, theirs = objective(result.static_pose), objective(q_osim)
    assert ours <= theirs and theirs / ours > 1.1          # 1.30e-4 vs 1.47e-4 (recorded)


def test_sets_in_their_own_files(case):
    """``<MeasurementSet file=...>``, ``<ScaleSet file=...>`` and ``<IKTaskSet file=...>`` (as the
    OpenSim GUI writes setups) read the same as inline sets."""
    import re
    from torchmsk.io.scale_setup import read_scale_setup
    inline = case()
    text = inline.read_text()
    for tag in ("MeasurementSet", "ScaleSet", "IKTaskSet"):
        body = re.search(rf"<{tag}>.*?</{tag}>", text, re.S).group(0)
        (case.dir / f"{tag}.xml").write_text(f'<?xml version="1.0" encoding="UTF-8" ?>\n'
                                             f'<OpenSimDocument Version="40000">{body}</OpenSimDocument>')
        text = text.replace(body, f'<{tag} file="{tag}.xml"/>')
    split = case.dir / "split.xml"
    split.write_text(text)
    a, b = read_scale_setup(inline), read_scale_setup(split)
    assert a.scaler.measurements == b.scaler.measurements and len(b.scaler.measurements) == 1
    assert a.scaler.scales == b.scaler.scales == {"shank": (1.1, 1.1, 1.1)}
    assert a.placer.tasks.marker_weights == b.placer.tasks.marker_weights == TASKS
    (case.dir / "IKTaskSet.xml").unlink()
    with pytest.raises(ModelError, match=r"split\.xml:\d+ .*<IKTaskSet file=\.\.\.> names .*IKTaskSet\.xml, "
                                         r"which does not exist"):
        read_scale_setup(split)


def test_skipped_elements(tmp_path):
    """Elements read with skip= are written back as they were when scaling would not change them
    (a contact force, as OpenSim leaves it), and refused when it would (a ligament's path)."""
    contact = '<HuntCrossleyForce name="contact"><stiffness>1e6</stiffness></HuntCrossleyForce>'
    extra = (contact + '<Ligament name="lig"><GeometryPath name="geometrypath"><PathPointSet><objects>'
             '<PathPoint name="a"><socket_parent_frame>/bodyset/thigh</socket_parent_frame><location>0 -0.3 0</location></PathPoint>'
             '<PathPoint name="b"><socket_parent_frame>/bodyset/shank</socket_parent_frame><location>0 -0.1 0</location></PathPoint>'
             '</objects></PathPointSet></GeometryPath><resting_length>0.2</resting_length></Ligament>')
    (tmp_path / "m.osim").write_text(TWO_BODY.replace("</Thelen2003Muscle>", "</Thelen2003Muscle>" + extra))
    scales = {"thigh": (1.2, 1.2, 1.2)}
    with pytest.raises(ModelError, match="HuntCrossleyForce"):
        torchmsk.load_model(tmp_path / "m.osim")
    model = torchmsk.load_model(tmp_path / "m.osim", skip=["HuntCrossleyForce", "Ligament"])
    with pytest.raises(ConfigError, match=r"Ligament lig at .*\['GeometryPath', 'PathPointSet'\], which "
                                          r"scaling changes"):
        write_scaled_osim(scale_model(model, scales).spec, tmp_path / "out.osim", scales=scales)
    (tmp_path / "m.osim").write_text(TWO_BODY.replace("</Thelen2003Muscle>", "</Thelen2003Muscle>" + contact))
    model = torchmsk.load_model(tmp_path / "m.osim", skip=["HuntCrossleyForce"])
    write_scaled_osim(scale_model(model, scales).spec, tmp_path / "out.osim", scales=scales)
    assert contact in (tmp_path / "out.osim").read_text()
    assert torchmsk.load_model(tmp_path / "out.osim", skip=["HuntCrossleyForce"]).spec.body("thigh").mass == \
        pytest.approx(10 * 1.2 ** 3)


def test_translational_coupler_scales(tmp_path):
    """CoordinateCouplerConstraint::extendScale: a coupler driving a translation multiplies its
    scale_factor by the joint parent's (uniform) factor; non-uniform factors are refused, as in
    OpenSim; the written file carries the new factor."""
    slide = ('<Coordinate name="q_slide"><default_value>0</default_value></Coordinate>')
    text = TWO_BODY.replace('<range>-2 0.5</range></Coordinate>', '<range>-2 0.5</range></Coordinate>' + slide)
    text = text.replace('<TransformAxis name="translation1"><axis>1 0 0</axis></TransformAxis>\n'
                        '          <TransformAxis name="translation2"><coordinates>q_knee',
                        '<TransformAxis name="translation1"><coordinates>q_slide</coordinates><axis>1 0 0</axis>'
                        '<LinearFunction><coefficients>1 0</coefficients></LinearFunction></TransformAxis>\n'
                        '          <TransformAxis name="translation2"><coordinates>q_knee')
    text = text.replace("</JointSet>", "</JointSet><ConstraintSet><objects><CoordinateCouplerConstraint name="
                        '"slide_coupler"><coupled_coordinates_function><LinearFunction><coefficients>0.02 0'
                        "</coefficients></LinearFunction></coupled_coordinates_function>"
                        "<independent_coordinate_names>q_knee</independent_coordinate_names>"
                        "<dependent_coordinate_name>q_slide</dependent_coordinate_name>"
                        "<scale_factor>1</scale_factor></CoordinateCouplerConstraint></objects></ConstraintSet>")
    (tmp_path / "m.osim").write_text(text)
    model = torchmsk.load_model(tmp_path / "m.osim")
    assert [c.name for c in model.spec.couplers] == ["slide_coupler"]
    scaled = scale_model(model, {"thigh": (1.25, 1.25, 1.25)})
    assert scaled.spec.couplers[0].scale_factor == pytest.approx(1.25)
    write_scaled_osim(scaled.spec, tmp_path / "out.osim", scales={"thigh": (1.25,) * 3})
    assert torchmsk.load_model(tmp_path / "out.osim").spec.couplers[0].scale_factor == pytest.approx(1.25)
    with pytest.raises(ModelError, match=r"coupler 'slide_coupler' drives the translation 'q_slide'.*non-uniform"):
        scale_model(model, {"thigh": (1.25, 1.0, 1.0)})
    assert scale_model(model, {"shank": (2.0, 1.0, 1.0)}).spec.couplers[0].scale_factor == 1.0
