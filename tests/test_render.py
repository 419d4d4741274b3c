"""Rendering: meshes, scenes, comparison videos, figures, the run-directory contract and what
happens without OpenGL.

Independent sources: forward kinematics (checked against OpenSim in test_kinematics.py) projected
through a pinhole camera written here from the field of view (not the renderer's code), compared
with where OpenGL actually put each body's pixels (a flat-colour segmentation pass); analytic
geometry (tube radii, segment ends, camera axes, point-in-polygon); hand-computed mesh placement;
pymeshlab's decimation checked by bounding boxes; ffmpeg's decoder reading the MP4 back.

Tests that need a working offscreen OpenGL (EGL; Mesa's llvmpipe here) are marked ``render``.
"""
from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np
import pytest
import torch

from torchmsk.errors import ConfigError, DataNotFoundError
from torchmsk.model.spec import FrameRef, MeshSpec

MODEL = "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
MOTION = "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot"


# ---- fixtures -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mesh_cache(tmp_path_factory):
    """A private mesh cache, so the tests neither read nor fill the user's."""
    old = os.environ.get("TORCHMSK_CACHE")
    os.environ["TORCHMSK_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield os.environ["TORCHMSK_CACHE"]
    if old is None:
        os.environ.pop("TORCHMSK_CACHE", None)
    else:
        os.environ["TORCHMSK_CACHE"] = old


@pytest.fixture(scope="module")
def model(data_root):
    import torchmsk
    return torchmsk.load_model(MODEL)


def _converted(model, q: torch.Tensor) -> torch.Tensor:
    """A clearly different 'converted' motion: right hip flexed 35 deg more, right knee 30 deg."""
    q = q.clone()
    q[:, model.coordinate_index["hip_flexion_r"]] += math.radians(35.0)
    q[:, model.coordinate_index["knee_angle_r"]] -= math.radians(30.0)
    return q


@pytest.fixture(scope="module")
def run_dir(model, tmp_path_factory):
    """A run directory as the contract says: the subject01 walk 0.5-0.9 s, a perturbed copy 20 %
    slower as 'converted', activations on part of the muscles, a ground.json."""
    import torchmsk
    from torchmsk.io.storage import write_storage
    from torchmsk.io.rundir import GroundFrame, write_ground_json, write_run_json
    out = tmp_path_factory.mktemp("run")
    motion = torchmsk.read_motion(MOTION).window(0.5, 0.9)
    q = torchmsk.motion_coordinates(motion, model)
    torchmsk.write_motion(out / "motion_original.mot", model, motion.time, q)
    slow = motion.time[0] + 1.2 * (motion.time - motion.time[0])
    torchmsk.write_motion(out / "motion_converted.mot", model, slow, _converted(model, q))
    names = model.muscle_names[:40]
    acts = 0.5 + 0.5 * np.sin(np.arange(len(slow))[:, None] * 0.2 + np.arange(len(names)))
    write_storage(out / "activations.sto", slow, names, acts, name="activations")
    frames = [GroundFrame(contacts=np.array([[0.5, 0, 0.1], [0.7, 0, 0.1], [0.6, 0, -0.1]]),
                          polygon=np.array([[0.5, 0, 0.1], [0.7, 0, 0.1], [0.6, 0, -0.1]]),
                          zmp=np.array([0.6, 0.0, 0.0]), grf_points=np.array([[0.6, 0, 0.0]]),
                          grf_forces=np.array([[10.0, 700.0, 0.0]]))] * len(slow)
    write_ground_json(out / "ground.json", slow, frames)
    write_run_json(out, MODEL, effect={"name": "test"}, gravity=model.spec.gravity, title="test run")
    return out


# ---- the camera written here: a pinhole from the field of view ---------------------------------
def project(points: np.ndarray, pose: np.ndarray, yfov: float, width: int, height: int) -> np.ndarray:
    """Pixel (column, row) of ground points ``(N, 3)`` seen by an OpenGL camera with pose
    ``pose`` (camera to ground, looking along -z, y up) and vertical field of view ``yfov``."""
    world_to_cam = np.linalg.inv(pose)
    c = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    f = 0.5 * height / math.tan(0.5 * yfov)
    depth = -c[:, 2]
    return np.stack([0.5 * width + f * c[:, 0] / depth, 0.5 * height - f * c[:, 1] / depth], -1)


# ---- no GL needed ------------------------------------------------------------------------------------
def test_muscle_segments_skip_inactive_points():
    """Analytic: points 0..3 with point 2 inactive give pieces 0->1, 1->1 (empty), 1->3."""
    from torchmsk.render.geometry import muscle_segments
    pts = np.array([[[0, 0, 0], [1, 0, 0], [5, 5, 5], [1, 2, 0]]], dtype=float)
    active = np.array([[True, True, False, True]])
    s, e = muscle_segments(pts, active)
    np.testing.assert_array_equal(s[0], [[0, 0, 0], [1, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(e[0], [[1, 0, 0], [1, 0, 0], [1, 2, 0]])


def test_tubes_lie_at_their_radius_with_outward_normals():
    """Analytic: every tube vertex is at distance r from its axis, normals are unit, radial and
    point outward, and triangles wind outward (their normal agrees with the vertex normals)."""
    from torchmsk.render.geometry import tubes
    rng = np.random.default_rng(1)
    s, e = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    r = np.array([0.1, 0.2, 0.05, 0.3, 0.01])
    pos, nrm, col, idx = tubes(s, e, r, np.ones((5, 3)), sides=7)
    seg = np.repeat(np.arange(5), 14)
    axis = (e - s) / np.linalg.norm(e - s, axis=1, keepdims=True)
    rel = pos - s[seg]
    radial = rel - (rel * axis[seg]).sum(1, keepdims=True) * axis[seg]
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), r[seg], rtol=1e-12)
    np.testing.assert_allclose(nrm, radial / r[seg, None], atol=1e-12)
    tri = pos[idx]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all((face_n * nrm[idx].sum(1)).sum(1) > 0)


def test_look_at_and_camera_pose_are_rigid_and_aim_at_the_target():
    """The pose is a rotation (orthonormal, det 1); the target projects to the image centre by the
    pinhole written in this file; the model's right (+z) side is seen from a 0 azimuth."""
    from torchmsk.render.camera import Camera, look_at
    pose = look_at([1.0, 2.0, 3.0], [0.2, 1.0, -0.5], [0.0, 1.0, 0.0])
    R = pose[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(project(np.array([[0.2, 1.0, -0.5]]), pose, 0.7, 320, 240), [[160, 120]], atol=1e-9)
    cam = Camera(distance=3.0, elevation=0.0)
    p = cam.pose([0.0, 1.0, 0.0])
    np.testing.assert_allclose(p[:3, 3], [0.0, 1.0, 3.0], atol=1e-12)
    # walking along +x goes to the right of the image
    uv = project(np.array([[0.5, 1.0, 0.0], [-0.5, 1.0, 0.0]]), p, cam.yfov, 320, 240)
    assert uv[0, 0] > 160 > uv[1, 0]


def test_follow_keeps_height_and_tracks_steady_walking():
    """A pelvis moving at constant speed and bobbing: targets keep the mean height and, away from
    the ends, coincide with the pelvis path (a centred moving average of a line is the line)."""
    from torchmsk.render.camera import follow
    t = np.arange(120) / 60
    pelvis = np.stack([1.2 * t, 1.0 + 0.03 * np.sin(2 * np.pi * 2 * t), 0.01 * np.sin(2 * np.pi * t)], -1)
    tgt = follow(pelvis, [0, 1, 0], 60.0, smooth_s=0.5)
    np.testing.assert_allclose(tgt[:, 1], pelvis[:, 1].mean(), atol=1e-12)
    np.testing.assert_allclose(tgt[20:-20, 0], pelvis[20:-20, 0], atol=1e-9)


def test_inside_polygon_analytic():
    from torchmsk.render.figures import inside_polygon
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]], dtype=float)
    assert inside_polygon(np.array([0.5, 0.0, 0.5]), square)
    assert inside_polygon(np.array([1.0, 0.0, 0.5]), square)          # on an edge
    assert not inside_polygon(np.array([1.2, 0.0, 0.5]), square)
    assert not inside_polygon(np.array([0.5, 0.0, 0.5]), square[:2])


def test_ground_json_round_trip_and_errors(tmp_path):
    """The schema in torchmsk.io.rundir: written, read back; malformed content is named."""
    from torchmsk.io.rundir import GroundFrame, read_ground_json, write_ground_json
    f = GroundFrame(contacts=np.array([[0.1, 0, 0.2]]), polygon=np.zeros((0, 3)), zmp=None,
                    grf_points=np.array([[0.1, 0, 0.2]]), grf_forces=np.array([[1.0, 700.0, -2.0]]),
                    balance_violation=3.5)
    write_ground_json(tmp_path / "g.json", [0.0, 0.1], [f, GroundFrame(zmp=np.array([1.0, 0, 2.0]))])
    track = read_ground_json(tmp_path / "g.json")
    np.testing.assert_array_equal(track.time, [0.0, 0.1])
    np.testing.assert_array_equal(track.frames[0].grf_forces, [[1.0, 700.0, -2.0]])
    assert track.frames[0].balance_violation == 3.5 and track.frames[0].zmp is None
    np.testing.assert_array_equal(track.at([0.09])[0].zmp, [1.0, 0.0, 2.0])
    data = json.loads((tmp_path / "g.json").read_text())
    data["frames"][1]["contacts"] = [[1.0, 2.0]]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=r"bad.json: frames\[1\].contacts"):
        read_ground_json(tmp_path / "bad.json")


def test_run_dir_contract_errors_say_what_is_missing(tmp_path):
    from torchmsk.io.rundir import read_run_dir, write_run_json
    with pytest.raises(DataNotFoundError, match="does not exist"):
        read_run_dir(tmp_path / "nope")
    with pytest.raises(DataNotFoundError, match="run.json is missing"):
        read_run_dir(tmp_path)
    write_run_json(tmp_path, "no/such/model.osim", gravity=(0, -9.8, 0))
    (tmp_path / "motion_original.mot").write_text("x\nendheader\ntime\tq\n0\t0\n")
    with pytest.raises(DataNotFoundError, match="motion_converted.mot is missing"):
        read_run_dir(tmp_path)
    (tmp_path / "run.json").write_text(json.dumps({"model": "m.osim", "gravity": [0, -9.8]}))
    with pytest.raises(ConfigError, match="gravity"):
        read_run_dir(tmp_path)


def test_history_keeps_numbers_and_skips_the_stage_column(tmp_path):
    from torchmsk.io.rundir import _read_history
    path = tmp_path / "history.csv"
    path.write_text("iteration,stage,objective,J\n0,lm,3.5,2.0\n1,lbfgs,1.5,1.0\n")
    h = _read_history(path)
    assert set(h) == {"iteration", "objective", "J"} and h["J"].tolist() == [2.0, 1.0]
    path.write_text("iteration,J\n0,abc\n")
    with pytest.raises(ConfigError, match="history.csv: non-numeric"):
        _read_history(path)


def test_render_configs_match_the_settings():
    """configs/render/*.yaml: none is disabled; every key of video.yaml is a VideoSettings field
    (or one of render_from_config's), and its values validate."""
    import yaml
    from torchmsk.render.video import VideoSettings
    root = os.path.join(os.path.dirname(__file__), "..", "configs", "render")
    none = yaml.safe_load(open(os.path.join(root, "none.yaml")))
    assert none == {"enabled": False}
    video = yaml.safe_load(open(os.path.join(root, "video.yaml")))
    s = VideoSettings.from_mapping(video)
    assert (s.layout, s.width, s.height) == ("side-by-side", 640, 480)
    with pytest.raises(ConfigError, match="unknown key"):
        VideoSettings.from_mapping({"layuot": "overlay"})
    with pytest.raises(ConfigError, match="even"):
        VideoSettings.from_mapping({"width": 641})


def test_mesh_files_are_found_where_opensim_looks(tmp_path, data_root):
    """Beside the model, in its Geometry/ folder, then the shared Geometry folder (data key)."""
    from torchmsk.render.meshes import find_mesh_file
    model_file = tmp_path / "m.osim"
    model_file.write_text("")
    (tmp_path / "Geometry").mkdir()
    (tmp_path / "Geometry" / "femur_r.vtp").write_text("x")
    assert find_mesh_file("femur_r.vtp", model_file) == tmp_path / "Geometry" / "femur_r.vtp"
    (tmp_path / "femur_r.vtp").write_text("x")
    assert find_mesh_file("femur_r.vtp", model_file) == tmp_path / "femur_r.vtp"
    assert find_mesh_file("tibia_r.vtp", model_file) == data_root / "opensim-models" / "Geometry" / "tibia_r.vtp"
    with pytest.raises(DataNotFoundError, match="nothing.vtp"):
        find_mesh_file("nothing.vtp", model_file)


def test_meshes_are_scaled_and_placed_as_the_model_says(tmp_path):
    """Hand-computed: a tetrahedron scaled by (2, 3, 4), then rotated 90 deg about z and moved."""
    from torchmsk.io.vtp import write_vtp
    from torchmsk.render.meshes import load_mesh
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    write_vtp(tmp_path / "tet.vtp", v, f)
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    spec = MeshSpec("tet.vtp", FrameRef("b", Rz, np.array([0.1, 0.2, 0.3])), (2.0, 3.0, 4.0))
    model_file = tmp_path / "m.osim"
    got, faces = load_mesh(spec, model_file)
    expected = np.array([[0.1, 0.2, 0.3], [0.1, 2.2, 0.3], [-2.9, 0.2, 0.3], [0.1, 0.2, 4.3]])
    np.testing.assert_allclose(got, expected, atol=1e-12)
    np.testing.assert_array_equal(faces, f)


@pytest.mark.data
def test_prepared_meshes_keep_their_shape_and_are_cached(model, mesh_cache):
    """pymeshlab's merge + decimation of the torso (26k triangles) to 2000 keeps its bounding box
    within 1 cm of the unprepared meshes' (under 2 pixels at the default 640x480 view); a second
    call is a cache hit; another budget, another cache file."""
    from torchmsk.render.meshes import MeshSettings, load_mesh, mesh_cache_dir, prepare_body_mesh
    torso = model.spec.body("torso")
    raw = np.concatenate([load_mesh(m, model.spec.file)[0] for m in torso.meshes])
    prepared = prepare_body_mesh("torso", torso.meshes, model.spec.file, MeshSettings(max_faces=2000))
    assert prepared.n_faces <= 2000
    np.testing.assert_allclose(prepared.vertices.min(0), raw.min(0), atol=1e-2)
    np.testing.assert_allclose(prepared.vertices.max(0), raw.max(0), atol=1e-2)
    np.testing.assert_allclose(np.linalg.norm(prepared.normals, axis=1), 1.0, atol=1e-5)
    files = set(mesh_cache_dir().glob("torso-*.npz"))
    again = prepare_body_mesh("torso", torso.meshes, model.spec.file, MeshSettings(max_faces=2000))
    np.testing.assert_array_equal(again.vertices, prepared.vertices)
    assert set(mesh_cache_dir().glob("torso-*.npz")) == files
    prepare_body_mesh("torso", torso.meshes, model.spec.file, MeshSettings(max_faces=1500))
    assert len(set(mesh_cache_dir().glob("torso-*.npz"))) == len(files) + 1


@pytest.mark.data
def test_figures_are_written(model, run_dir, tmp_path):
    """Every figure the run has data for is a PNG (no display needed)."""
    from torchmsk.io.storage import write_storage
    from torchmsk.render.figures import make_figures, plot_fatigue, plot_objective, plot_residuals
    from torchmsk.io.rundir import read_run_dir
    written = make_figures(read_run_dir(run_dir), tmp_path, model=model)
    assert {p.name for p in written} == {"coordinates.png", "activations.png", "zmp.png"}
    write_storage(tmp_path / "fatigue.sto", [1, 20, 50], model.muscle_names[:5],
                  np.linspace(0, 0.8, 15).reshape(3, 5), name="fatigue")
    write_storage(tmp_path / "res.sto", [0, 0.1], ["hip_flexion_r", "balance_x", "balance_y", "balance_z"],
                  np.ones((2, 4)), name="residuals")
    from torchmsk.io.storage import read_storage
    extra = [plot_fatigue(read_storage(tmp_path / "fatigue.sto"), model.muscle_names, tmp_path / "f.png"),
             plot_residuals(tmp_path / "r.png", read_storage(tmp_path / "res.sto")),
             plot_objective({"iteration": np.arange(5.0), "J": np.array([5, 3, 2, 1.5, 1.4])}, tmp_path / "j.png")]
    for p in written + extra:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---- without a working GL -----------------------------------------------------------------------------
def _no_egl(monkeypatch):
    """A machine whose EGL finds no driver: libglvnd pointed at a vendor list that does not exist."""
    import torchmsk.render.gl as gl
    monkeypatch.setattr(gl, "_GL_RENDERER", None)
    monkeypatch.setenv("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent/egl_vendor.json")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")


def test_without_gl_check_gl_says_what_to_install(monkeypatch):
    """The GL check runs in a child process: a broken EGL is an error naming the packages."""
    from torchmsk.render.gl import RenderUnavailableError, check_gl
    _no_egl(monkeypatch)
    with pytest.raises(RenderUnavailableError) as e:
        check_gl()
    msg = str(e.value)
    assert "apt-get install -y libegl1 libgl1 libxrender1 libopengl0" in msg
    assert "scripts/install_render_deps.sh" in msg and "PYOPENGL_PLATFORM=egl" in msg


def test_without_gl_the_cli_fails_cleanly_before_anything_else(monkeypatch, tmp_path, capsys):
    """``torchmsk render`` stops with exit status 1 and the install message (not a traceback from
    inside OpenGL), even before it looks at the run directory."""
    from torchmsk.cli import render
    from torchmsk.errors import TorchmskError
    _no_egl(monkeypatch)
    p = argparse.ArgumentParser(prog="torchmsk")
    render.add_parser(p.add_subparsers(dest="tool"))
    args = p.parse_args(["render", "--run", str(tmp_path / "missing"), "--out", str(tmp_path / "x.mp4")])
    with pytest.raises(TorchmskError, match="libegl1 libgl1 libxrender1 libopengl0"):
        args.run(args)
    assert not (tmp_path / "x.mp4").exists()


def test_without_pyrender_the_error_names_the_package(monkeypatch):
    import sys
    from torchmsk.render.gl import RenderUnavailableError, _pyrender
    monkeypatch.setitem(sys.modules, "pyrender", None)
    with pytest.raises(RenderUnavailableError, match="'pyrender' is not installed.*torchmsk\\[render\\]"):
        _pyrender()


# ---- with GL -----------------------------------------------------------------------------------------
NEIGHBOURS = {"pelvis": ("pelvis", "femur_r", "femur_l", "torso"), "femur_r": ("femur_r", "pelvis", "tibia_r"),
              "tibia_l": ("tibia_l", "femur_l", "talus_l"), "calcn_r": ("calcn_r", "talus_r", "toes_r", "tibia_r")}


@pytest.fixture(scope="module")
def meshes(model, mesh_cache):
    from torchmsk.render.meshes import MeshSettings, body_meshes
    return body_meshes(model, MeshSettings(max_faces=1500))


def _mask(seg: np.ndarray, instance: int, body: int) -> np.ndarray:
    from torchmsk.render.scene import ModelScene
    return np.all(seg == ModelScene.segmentation_color(instance, body), axis=-1)


def _check_bodies(seg, model, meshes, R, p, pose, yfov, instance=0, x_offset=0):
    """Each body's pixels sit inside the box of its projected mesh vertices, the projected vertices
    land on (or within 2 px of) drawn pixels, and the projected origins of pelvis, femur_r, tibia_l, calcn_r land on
    that body or a neighbour."""
    h, w = seg.shape[:2]
    drawn = np.any(seg != 0, axis=-1)
    for name, bm in meshes.items():
        b = model.body_index[name]
        uv = project(bm.vertices @ R[b].T + p[b], pose, yfov, w, h) + [x_offset, 0]
        mask = _mask(seg, instance, b)
        assert mask.sum() >= 5, f"{name}: only {mask.sum()} pixels"
        rows, cols = np.nonzero(mask)
        inside = ((cols >= uv[:, 0].min() - 2) & (cols <= uv[:, 0].max() + 2)
                  & (rows >= uv[:, 1].min() - 2) & (rows <= uv[:, 1].max() + 2))
        assert inside.mean() > 0.99, f"{name}: {1 - inside.mean():.1%} of its pixels outside its projection"
        in_view = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        assert in_view.mean() > 0.5, f"{name}: mostly out of view"
        iu = np.round(uv[in_view]).astype(int).clip(0, [w - 1, h - 1])
        near = np.zeros(len(iu), bool)
        # within 2 pixels: thin bones (toes, ribs) are under a pixel wide at these sizes, and
        # rasterisation skips pixels whose centres they miss
        for du in range(-2, 3):
            for dv in range(-2, 3):
                near |= drawn[np.clip(iu[:, 1] + dv, 0, h - 1), np.clip(iu[:, 0] + du, 0, w - 1)]
        assert near.mean() > 0.97, f"{name}: {1 - near.mean():.1%} of projected vertices on background"
    for name, around in NEIGHBOURS.items():
        u, v = np.round(project(p[model.body_index[name]][None], pose, yfov, w, h)[0] + [x_offset, 0]).astype(int)
        window = seg[max(v - 3, 0):v + 4, max(u - 3, 0):u + 4].reshape(-1, 3)
        ok = {tuple(c) for c in window} & {_color(instance, model.body_index[n]) for n in around}
        assert ok, f"{name}: its projected origin ({u}, {v}) is not on its bones"


def _color(instance, body):
    from torchmsk.render.scene import ModelScene
    return ModelScene.segmentation_color(instance, body)


@pytest.mark.render
@pytest.mark.data
def test_bodies_are_drawn_where_forward_kinematics_puts_them(model, meshes):
    """One frame of the walk from a known camera (portrait 300x450, 35 deg fov, from the front
    right): every body's pixels against this file's own pinhole projection of its FK-posed mesh
    and origin."""
    import torchmsk
    from torchmsk.render.camera import Camera, look_at
    from torchmsk.render.scene import ModelScene
    q = torchmsk.motion_coordinates(torchmsk.read_motion(MOTION), model)[40]
    R, p = (x.numpy() for x in model.body_poses(q))
    pelvis = p[model.body_index["pelvis"]]
    pose = look_at(pelvis + [1.0, 0.2, 3.4], pelvis - [0.0, 0.1, 0.0], [0.0, 1.0, 0.0])
    yfov = math.radians(35.0)
    with ModelScene(model, meshes, viewport=(300, 450), camera=Camera(yfov=yfov), samples=0) as scene:
        scene.set_pose(0, R, p)
        seg = scene.render([0], pose, segmentation=True)
        shaded = scene.render([0], pose)
    assert seg.shape == (450, 300, 3)
    _check_bodies(seg, model, meshes, R, p, pose, yfov)
    # the shaded image has the bones where the segmentation has them (background elsewhere)
    bg = np.round(np.asarray(scene.style.background) * 255)
    body = np.any(seg != 0, axis=-1)
    assert np.abs(shaded[~body].astype(float) - bg).max() <= 1
    assert (np.abs(shaded[body].astype(float) - bg).max(axis=1) > 10).mean() > 0.95


@pytest.mark.render
@pytest.mark.data
def test_side_by_side_panels_show_each_motion_in_its_half(model, meshes, run_dir):
    """layout=side-by-side: the left panel holds only the original body, the right only the
    converted one, each where its own motion's FK puts it (the converted right leg is 35 deg
    further forward, so the two projections differ), and the labelled frame is both panels."""
    from torchmsk.render.video import ComparisonRenderer, VideoSettings
    s = VideoSettings(width=480, height=320, fps=10, max_faces=1500, samples=0, overlays=False)
    with ComparisonRenderer(run_dir, s, model=model, meshes=meshes) as r:
        j = r.n_frames // 2
        segs = r.panel_images(j, segmentation=True)
        poses = r.camera_poses(j)
        frame = r.frame(j)
        panels = r.panel_images(j)
    w = s.width // 2
    assert frame.shape == (320, 480, 3)
    for k in range(2):
        # away from the labels (top rows: names, legend; bottom rows: time, title)
        assert np.array_equal(frame[64:-32, k * w + 2:(k + 1) * w - 2], panels[k][64:-32, 2:-2])
        posed = r.posed[k]
        R, p = posed["R"][j], posed["p"][j]
        _check_bodies(segs[k], model, meshes, R, p, poses[k], r.camera.yfov, instance=k)
        other = 1 - k
        assert not any(_mask(segs[k], other, b).any() for b in range(len(model.body_names)))
    # the converted knee (tibia_r origin) is where the converted motion puts it, not the original
    b = model.body_index["tibia_r"]
    for k in range(2):
        own = project(r.posed[k]["p"][j][b][None], poses[k], r.camera.yfov, w, 320)[0]
        alien = project(r.posed[1 - k]["p"][j][b][None], poses[k], r.camera.yfov, w, 320)[0]
        assert np.linalg.norm(own - alien) > 15
        rows, cols = np.nonzero(_mask(segs[k], k, b))
        top = np.argmin(rows)                     # the tibia's top is at the knee
        knee = np.array([cols[top], rows[top]])
        assert np.linalg.norm(knee - own) < np.linalg.norm(knee - alien)


@pytest.mark.render
@pytest.mark.data
def test_render_video_writes_the_whole_motion_as_mp4(model, run_dir, tmp_path, mesh_cache):
    """The MP4 decodes (ffmpeg) to one frame per 1/fps of the longer motion, at the asked size,
    and its frames are the renderer's frames (up to H.264 loss)."""
    import imageio_ffmpeg
    from torchmsk.render.video import ComparisonRenderer, VideoSettings, render_video
    s = VideoSettings(width=320, height=240, fps=10, max_faces=800, samples=0)
    out = render_video(run_dir, tmp_path / "cmp.mp4", s)
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    frames = [np.frombuffer(f, np.uint8).reshape(240, 320, 3) for f in reader]
    duration = 1.2 * 0.4                          # the converted motion is 20 % slower
    assert meta["size"] == (320, 240)
    assert len(frames) == math.floor(duration * 10 + 1e-9) + 1
    with ComparisonRenderer(run_dir, s, model=model) as r:
        expected = r.frame(len(frames) - 1)
    assert np.abs(frames[-1].astype(float) - expected).mean() < 4.0
    assert np.abs(frames[0].astype(float) - frames[-1]).mean() > 0.5     # it moves


@pytest.mark.render
@pytest.mark.data
def test_render_cli_writes_video_still_and_figures(run_dir, tmp_path, mesh_cache):
    """``torchmsk render --run ... --out ... --still ... --figures ...`` (overlay layout)."""
    from torchmsk.cli import render
    p = argparse.ArgumentParser(prog="torchmsk")
    render.add_parser(p.add_subparsers(dest="tool"))
    args = p.parse_args(["render", "--run", str(run_dir), "--out", str(tmp_path / "o.gif"),
                         "--still", str(tmp_path / "s.png"), "--figures", str(tmp_path / "fig"),
                         "--layout", "overlay", "--width", "160", "--height", "120", "--fps", "5",
                         "--max-faces", "600", "--samples", "0"])
    assert args.run(args) == 0
    assert (tmp_path / "o.gif").read_bytes()[:6] == b"GIF89a"
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "fig" / "coordinates.png").is_file()
