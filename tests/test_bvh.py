"""BVH reading, writing, forward kinematics, units and mapping files.

Independent sources: a hand-written BVH whose joint positions follow by hand (analytic), scipy's
rotations for arbitrary Euler orders, the CMU files' own headers (MANIFEST frame counts), known
segment lengths for the unit check.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from torchmsk.errors import DataNotFoundError, MotionError
from torchmsk.io.bvh import (bvh_from_global, bvh_global, bvh_map_path, bvh_points, bvh_unit_scale,
                             read_bvh, read_bvh_map, write_bvh)

SIMPLE = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -45 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.01
1 90 2 0 0 0 0 0 0
0 100 0 90 0 0 -90 0 0
"""


def test_hand_written_fk(tmp_path):
    """Analytic: frame 1 straight (knee 40 below hips, end 85 below); frame 2 the root turned
    +90 deg about Z (the leg points +x) and the knee -90 about Z (the shank back to -y)."""
    p = tmp_path / "s.bvh"
    p.write_text(SIMPLE)
    b = read_bvh(p)
    assert [j.name for j in b.joints] == ["hips", "knee"] and b.frame_time == 0.01
    R, x = bvh_global(b)
    np.testing.assert_allclose(x[0], [[1, 90, 2], [1, 50, 2]], atol=1e-9)
    np.testing.assert_allclose(x[1], [[0, 100, 0], [40, 100, 0]], atol=1e-9)
    end = bvh_points(b, [("knee/End", None)])
    np.testing.assert_allclose(end[:, 0], [[1, 5, 2], [40, 55, 0]], atol=1e-9)


def test_malformed(tmp_path):
    """A row with too few values and an unknown channel name the problem."""
    p = tmp_path / "bad.bvh"
    p.write_text(SIMPLE.replace("0 100 0 90 0 0 -90 0 0", "0 100 0 90"))
    with pytest.raises(MotionError, match="channels"):
        read_bvh(p)
    p.write_text(SIMPLE.replace("Zrotation Xrotation Yrotation\n    End", "Zrot Xrotation Yrotation\n    End"))
    with pytest.raises(MotionError, match="Zrot"):
        read_bvh(p)


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX", "ZYX"])
def test_write_read_any_order(tmp_path, order):
    """scipy: random global orientations written with any rotation order come back exactly."""
    rng = np.random.default_rng(0)
    T = 5
    R = Rotation.random(T * 3, random_state=1).as_matrix().reshape(T, 3, 3, 3)
    offsets = np.array([[0, 0, 0], [0, -40.0, 0], [0, -45.0, 0]])
    root = rng.normal(size=(T, 3)) * 10
    b = bvh_from_global(["a", "b", "c"], [-1, 0, 1], offsets, R, root, 0.02, order=order)
    write_bvh(tmp_path / "w.bvh", b)
    back = read_bvh(tmp_path / "w.bvh")
    assert back.joints[1].rotation_order == order
    R2, p2 = bvh_global(back)
    np.testing.assert_allclose(R2, R, atol=1e-6)
    np.testing.assert_allclose(p2[:, 0], root, atol=1e-5)
    np.testing.assert_allclose(p2[:, 1], root + np.einsum("tij,j->ti", R[:, 0], offsets[1]), atol=1e-5)


def test_cmu_files(data_root):
    """The shared CMU files: frames and joints as their MANIFEST says; Poser rotation order ZXY."""
    k = read_bvh(data_root / "cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh")
    assert k.n_frames == 802 and len(k.joints) == 43 and k.joints[0].name == "hip"
    assert k.joints[1].rotation_order == "ZXY" and k.frame_time == pytest.approx(1 / 120, rel=1e-3)
    w = read_bvh(data_root / "cmu-mocap/cmu_131_01_start_walk_stop.bvh")
    assert w.n_frames == 994 and len(w.joints) == 31 and w.joints[0].name == "Hips"


def test_units_from_segment_lengths(data_root):
    """Known lengths: an adult thigh 0.40 m and shank 0.42 m make the Poser kick cm and the
    cgspeed walk CMU's 1/0.45 in; lengths that fit no unit are an error naming them."""
    k = read_bvh(data_root / "cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh")
    segs = [("rThigh", "rShin"), ("rShin", "rFoot")]
    assert bvh_unit_scale(k, segs, [0.40, 0.42])[0] == "cm"
    w = read_bvh(data_root / "cmu-mocap/cmu_131_01_start_walk_stop.bvh")
    name, scale = bvh_unit_scale(w, [("RightHip", "RightKnee"), ("RightKnee", "RightAnkle")],
                                 [0.40, 0.42])
    assert name == "cmu" and scale == pytest.approx(0.0254 / 0.45)
    with pytest.raises(MotionError, match="cannot tell the BVH units"):
        bvh_unit_scale(k, segs, [7.0, 7.0])


def test_maps_found_by_name():
    """The shipped maps load by name from configs/bvh_maps; an unknown name lists them."""
    for name in ["cmu_poser_to_gait2392", "cmu_cgspeed_to_gait2392", "cmu_poser_to_rajagopal2016",
                 "cmu_cgspeed_to_rajagopal2016"]:
        m = read_bvh_map(name)
        assert m.units == "auto" and len(m.segments) == 4 and len(m.entries) >= 15
    assert bvh_map_path("cmu_poser_to_gait2392.yaml").is_file()
    with pytest.raises(DataNotFoundError, match="cmu_poser_to_gait2392"):
        bvh_map_path("no_such_map")
    assert read_bvh_map("cmu_poser_to_gait2392").scale["femur_r"] == ("rThigh", "rShin")


def test_map_scale_section_errors_name_the_key(tmp_path):
    from torchmsk.errors import ConfigError
    base = "markers:\n  hip: {body: pelvis}\n  rThigh: {body: femur_r}\n"
    for bad, match in [("scale:\n  femur_r: [rThigh]\n", "scale.femur_r must be a pair"),
                       ("scale:\n  femur_r: [rThigh, rKnee]\n", "rKnee"),
                       ("scale: [1, 2]\n", "scale must map"),
                       ("coordinates:\n  mtp_angle_r: {value: 3}\n", "coordinates.mtp_angle_r needs"),
                       ("coordinates:\n  mtp_angle_r: {weight: -1}\n", "weight must be >= 0")]:
        (tmp_path / "m.yaml").write_text(base + bad)
        with pytest.raises(ConfigError, match=match):
            read_bvh_map(tmp_path / "m.yaml")
