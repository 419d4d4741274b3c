"""Offscreen scenes of a musculoskeletal model with pyrender: bones posed by forward kinematics,
muscles as tubes along their paths, a ground plane, contact / ZMP / GRF overlays, a camera.

>>> scene = ModelScene(model, body_meshes(model), instances=2, viewport=(320, 480))
>>> scene.set_pose(0, R, p); scene.set_muscles(0, points, active, colors)
>>> image = scene.render([0], camera.look_at(eye, target, up))       # (480, 320, 3) uint8

**Headless OpenGL.** Rendering goes through EGL (``PYOPENGL_PLATFORM=egl``, set here unless the
user chose a platform): Mesa's software rasteriser llvmpipe on a machine without a GPU, the GPU
driver's EGL where there is one. It needs the Debian packages ``libegl1 libgl1 libxrender1
libopengl0`` (``scripts/install_render_deps.sh``). :func:`check_gl` first renders a tiny frame in
a child process, so a broken GL stack becomes a :class:`RenderUnavailableError` naming what to
install instead of a crash (or a segfault) inside OpenGL.

**pyrender and NumPy 2.** pyrender 0.1.45, its last release, still uses ``np.infty`` (in
``Mesh.bounds``), an alias NumPy 2.0 removed. torchmsk needs NumPy 2 elsewhere (torch and SciPy
wheels are built against it), so a ``numpy<2`` pin is not an option; instead :func:`_pyrender`
restores that single alias (``np.infty = np.inf``, only when it is missing) before importing
pyrender. It is the only NumPy-2 incompatibility in pyrender 0.1.45 (checked by grepping its
sources; ``tests/test_render.py`` renders through the patched path).

Conventions: OpenSim's ground frame (y up unless gravity says otherwise, metres); a camera pose is
a 4x4 camera-to-ground transform looking along its -z axis with +y up in the image (OpenGL); the
image is ``(height, width, 3)`` uint8 with row 0 at the top.
"""
from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import TorchmskError
from .meshes import BodyMesh
from .rundir import GroundFrame

__all__ = ["RenderUnavailableError", "check_gl", "Camera", "look_at", "SceneStyle", "ModelScene",
           "muscle_segments", "muscle_radii", "activation_colors", "INSTALL_HINT"]

INSTALL_HINT = (
    "install the offscreen OpenGL libraries (Debian/Ubuntu: `sudo apt-get install -y libegl1 "
    "libgl1 libxrender1 libopengl0`, or run scripts/install_render_deps.sh) and the Python "
    "render extra (`pip install 'torchmsk[render]'`: pyrender, pymeshlab, imageio-ffmpeg, "
    "trimesh). With an NVIDIA GPU its driver's EGL is used; without one, Mesa's llvmpipe.")


class RenderUnavailableError(TorchmskError, RuntimeError):
    """Offscreen rendering cannot work here (no EGL/OpenGL, or the render extra is missing).
    ``reason`` is what failed; the message adds what to install."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(f"{reason}; {INSTALL_HINT}")


# ---- OpenGL set-up --------------------------------------------------------------------------------
_PROBE_TAG = "torchmsk-gl-probe:"


def _pyrender():
    """pyrender, imported for offscreen EGL rendering under NumPy 2 (see the module doc)."""
    if "OpenGL" not in sys.modules:
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    # pyrender 0.1.45 uses np.infty, removed in NumPy 2.0; restore only that alias, only if missing
    if not hasattr(np, "infty"):
        np.infty = np.inf
    try:
        import pyrender
    except ModuleNotFoundError as e:
        raise RenderUnavailableError(f"the Python package {e.name!r} is not installed") from e
    except Exception as e:     # PyOpenGL raises ImportError & co. when libEGL / libGL is missing
        platform = os.environ.get("PYOPENGL_PLATFORM", "")
        raise RenderUnavailableError(f"OpenGL (PYOPENGL_PLATFORM={platform}) does not load: "
                                     f"{type(e).__name__}: {e}") from e
    return pyrender


def _offscreen(pyrender, width: int, height: int):
    """A pyrender OffscreenRenderer; GL failures become RenderUnavailableError."""
    try:
        return pyrender.OffscreenRenderer(width, height)
    except Exception as e:      # EGL/GL errors come as RuntimeError, ValueError, GLError, ...
        platform = os.environ.get("PYOPENGL_PLATFORM", "")
        raise RenderUnavailableError(f"offscreen OpenGL (PYOPENGL_PLATFORM={platform}) does not "
                                     f"work here: {type(e).__name__}: {e}") from e


# The child process of check_gl: the same imports as _pyrender (without importing torchmsk, whose
# torch import would triple the time), then one 8x8 frame; it prints the GL renderer's name.
_PROBE = f"""
import os, sys
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
import numpy as np
if not hasattr(np, "infty"):
    np.infty = np.inf   # pyrender 0.1.45 under NumPy 2, as torchmsk.render.scene._pyrender
try:
    import pyrender
except ModuleNotFoundError as e:
    sys.exit("{_PROBE_TAG} the Python package %r is not installed" % e.name)
except Exception as e:
    sys.exit("{_PROBE_TAG} OpenGL (PYOPENGL_PLATFORM=%s) does not load: %s: %s"
             % (os.environ["PYOPENGL_PLATFORM"], type(e).__name__, e))
try:
    r = pyrender.OffscreenRenderer(8, 8)
except Exception as e:
    sys.exit("{_PROBE_TAG} offscreen OpenGL (PYOPENGL_PLATFORM=%s) does not work here: %s: %s"
             % (os.environ["PYOPENGL_PLATFORM"], type(e).__name__, e))
scene = pyrender.Scene()
scene.add(pyrender.PerspectiveCamera(yfov=1.0))
r.render(scene)
from OpenGL import GL
print(GL.glGetString(GL.GL_RENDERER).decode(), flush=True)
r.delete()
"""


_GL_RENDERER: str | None = None


def check_gl(*, isolated: bool = True, timeout: float = 120.0) -> str:
    """Make sure offscreen OpenGL works; return the renderer's name (e.g. ``llvmpipe (LLVM 15...)``).

    Args:
        isolated: try it in a child process first, so that a GL stack that crashes (even with a
            segfault) is reported instead of taking this process down.
    Raises:
        RenderUnavailableError: what failed and what to install.
    """
    global _GL_RENDERER
    if _GL_RENDERER is not None:
        return _GL_RENDERER
    if not isolated:
        _offscreen(_pyrender(), 8, 8).delete()
        _GL_RENDERER = "unknown"
        return _GL_RENDERER
    platform = os.environ.get("PYOPENGL_PLATFORM", "egl")
    env = dict(os.environ, PYOPENGL_PLATFORM=platform)
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise RenderUnavailableError(f"an offscreen OpenGL test frame (PYOPENGL_PLATFORM={platform}) "
                                     f"did not finish in {timeout:.0f} s") from None
    if done.returncode != 0:
        lines = [x.strip() for x in done.stderr.splitlines() if x.strip()]
        tagged = [x[len(_PROBE_TAG):].strip() for x in lines if x.startswith(_PROBE_TAG)]
        if tagged:
            why = tagged[-1]
        elif done.returncode < 0:
            why = f"the OpenGL test process was killed by signal {-done.returncode}"
        else:
            why = (f"the OpenGL test process failed ({lines[-1] if lines else f'exit status {done.returncode}'})")
        raise RenderUnavailableError(why)
    out = done.stdout.strip().splitlines()
    _GL_RENDERER = out[-1] if out else "unknown"
    return _GL_RENDERER


# ---- camera ---------------------------------------------------------------------------------------
def look_at(eye, target, up) -> np.ndarray:
    """Camera-to-ground pose ``(4, 4)`` of a camera at ``eye`` looking at ``target`` with ``up``
    upward in the image (OpenGL: the camera looks along its -z axis)."""
    eye, target, up = (np.asarray(x, dtype=np.float64) for x in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, np.cross(back, right), back, eye
    return pose


@dataclass
class Camera:
    """A perspective camera that follows a target (the pelvis) from the side.

    ``yfov``: vertical field of view (rad); ``distance`` from the target (m); ``azimuth``: angle
    about the up axis (rad, 0 = looking from the model's +z side, i.e. its right, so walking
    along +x goes to the right of the image); ``elevation`` above the horizontal (rad)."""
    yfov: float = float(np.deg2rad(40.0))
    distance: float = 3.6
    azimuth: float = 0.0
    elevation: float = float(np.deg2rad(8.0))
    znear: float = 0.05
    zfar: float = 100.0

    def pose(self, target, up=(0.0, 1.0, 0.0), forward=(1.0, 0.0, 0.0)) -> np.ndarray:
        """Pose ``(4, 4)`` looking at ``target`` from ``distance`` along the viewing direction."""
        up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        fwd = np.asarray(forward, dtype=np.float64)
        fwd = fwd - up * (fwd @ up)
        fwd /= np.linalg.norm(fwd)
        side = np.cross(fwd, up)                      # the model's +z for y up, x forward
        horizontal = np.cos(self.azimuth) * side - np.sin(self.azimuth) * fwd
        direction = np.cos(self.elevation) * horizontal + np.sin(self.elevation) * up
        target = np.asarray(target, dtype=np.float64)
        return look_at(target + self.distance * direction, target, up)


def follow(points: np.ndarray, up, fps: float, smooth_s: float = 0.6) -> np.ndarray:
    """Camera targets ``(T, 3)`` following ``points (T, 3)`` (the pelvis): moving along the ground
    with a centred moving average of ``smooth_s`` seconds, at a constant height (their mean along
    ``up``), so the camera neither shakes with the steps nor bobs."""
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    height = (points @ up).mean()
    flat = points - np.outer(points @ up, up)
    k = max(1, int(round(smooth_s * fps)) | 1)
    if len(flat) > 1 and k > 1:
        pad = np.pad(flat, ((k // 2, k // 2), (0, 0)), mode="edge")
        kernel = np.ones(k) / k
        flat = np.stack([np.convolve(pad[:, i], kernel, mode="valid") for i in range(3)], -1)
    return flat + height * up


# ---- style and geometry ---------------------------------------------------------------------------
@dataclass
class SceneStyle:
    """Colours (RGB in [0, 1]) and sizes of what a scene draws."""
    background: tuple = (0.93, 0.94, 0.96)
    bone: tuple = (0.90, 0.87, 0.80)
    muscle: tuple = (0.55, 0.55, 0.58)           # muscles without an activation to show: grey, off
                                                  # the blue-red activation scale
    ghost_alpha: float = 0.3
    ghost_tint: tuple = (0.55, 0.65, 0.95)
    ground: tuple = ((0.80, 0.80, 0.78), (0.70, 0.70, 0.68))   # the two checker colours
    tile: float = 0.5                             # checker tile edge (m)
    muscle_sides: int = 6
    muscle_radius: tuple = (0.002, 0.009)         # clipped range of tube radii (m)
    contact: tuple = (0.95, 0.75, 0.10)
    polygon: tuple = (0.20, 0.70, 0.30)
    zmp: tuple = (0.85, 0.10, 0.75)
    grf: tuple = (1.00, 0.55, 0.05)
    grf_scale: float = 1.0 / 1000.0               # arrow length per newton (m/N)
    overlays: tuple = ("contacts", "polygon", "zmp", "grf")


def muscle_radii(max_isometric_force: np.ndarray, lo: float = 0.002, hi: float = 0.009) -> np.ndarray:
    """Tube radius per muscle (m): proportional to sqrt(F0), as the cross-section is to F0
    (about 4 mm at 300 N), clipped to ``[lo, hi]``."""
    return np.clip(0.004 * np.sqrt(np.asarray(max_isometric_force, dtype=np.float64) / 300.0), lo, hi)


def activation_colors(values: np.ndarray) -> np.ndarray:
    """RGB ``(..., 3)`` of values in [0, 1] (activation or fatigue): blue (0) to red (1), as
    OpenSim colours muscles by activation (matplotlib's ``coolwarm`` map)."""
    from matplotlib import colormaps
    return colormaps["coolwarm"](np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0))[..., :3]


def muscle_segments(points: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Straight pieces of muscle paths: from each path point's previous *active* point to it.

    Args:
        points: ``(..., M, P, 3)`` path points in ground (:meth:`MusclePaths.points`).
        active: ``(..., M, P)`` which are active.
    Returns:
        ``starts, ends (..., M, P - 1, 3)``: piece k ends at point k+1; an inactive point (or the
        padding) gives a zero-length piece, so the tube mesh keeps one topology for all frames.
    """
    P = points.shape[-2]
    idx = np.where(active, np.arange(P), -1)
    prev = np.maximum.accumulate(idx, axis=-1)[..., :-1]      # last active index <= k
    ends_active = active[..., 1:] & (prev >= 0)
    start = np.take_along_axis(points, np.clip(prev, 0, None)[..., None], axis=-2)
    end = np.where(ends_active[..., None], points[..., 1:, :], start)
    return start, end


def _frames(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(S, 3)`` perpendicular to each (unit) axis and to each other."""
    helper = np.where(np.abs(axis[:, 1:2]) < 0.9, np.array([[0.0, 1.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(axis, u)


def tubes(starts: np.ndarray, ends: np.ndarray, radius: np.ndarray, colors: np.ndarray, sides: int = 6
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Open cylinders from ``starts`` to ``ends`` (``(S, 3)``), radii ``(S,)``, RGB ``(S, 3)``.

    Returns ``positions (2*sides*S, 3)``, ``normals``, ``colors`` and ``indices (2*sides*S, 3)``;
    zero-length pieces collapse to zero-area triangles (invisible, same topology)."""
    S = len(starts)
    d = ends - starts
    length = np.linalg.norm(d, axis=1, keepdims=True)
    axis = np.where(length > 1e-12, d / np.where(length > 1e-12, length, 1.0), np.array([[0.0, 1.0, 0.0]]))
    u, w = _frames(axis)
    theta = 2 * np.pi * np.arange(sides) / sides
    ring = np.cos(theta)[None, :, None] * u[:, None] + np.sin(theta)[None, :, None] * w[:, None]  # (S,k,3)
    r = np.where(length[:, 0] > 1e-12, radius, 0.0)[:, None, None]
    pos = np.concatenate([starts[:, None] + r * ring, ends[:, None] + r * ring], axis=1)   # (S,2k,3)
    nrm = np.concatenate([ring, ring], axis=1)
    a = np.arange(sides)
    b = (a + 1) % sides
    quad = np.concatenate([np.stack([a, b, a + sides], -1), np.stack([b, b + sides, a + sides], -1)])
    idx = quad[None] + (2 * sides * np.arange(S))[:, None, None]
    col = np.repeat(colors[:, None, :], 2 * sides, axis=1)
    return pos.reshape(-1, 3), nrm.reshape(-1, 3), col.reshape(-1, 3), idx.reshape(-1, 3)


_ICO: tuple[np.ndarray, np.ndarray] | None = None


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    global _ICO
    if _ICO is None:
        import trimesh
        s = trimesh.creation.icosphere(subdivisions=1)
        _ICO = (np.asarray(s.vertices), np.asarray(s.faces))
    return _ICO


def spheres(centers: np.ndarray, radius: float, color) -> tuple[np.ndarray, ...]:
    """Small spheres at ``centers (K, 3)``: positions, normals, colors, indices."""
    v, f = _icosphere()
    K = len(centers)
    pos = (centers[:, None] + radius * v[None]).reshape(-1, 3)
    nrm = np.tile(v, (K, 1))
    idx = (f[None] + len(v) * np.arange(K)[:, None, None]).reshape(-1, 3)
    return pos, nrm, np.tile(np.asarray(color, dtype=np.float64), (len(pos), 1)), idx


def _merge(parts: list[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, ...] | None:
    parts = [p for p in parts if len(p[3])]
    if not parts:
        return None
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
            np.concatenate([p[2] for p in parts]),
            np.concatenate([p[3] + o for p, o in zip(parts, offsets)]))


def overlay_geometry(frame: GroundFrame, up: np.ndarray, style: SceneStyle) -> tuple[np.ndarray, ...] | None:
    """Contact points, support polygon, ZMP and GRF arrows of one frame as one triangle soup."""
    parts = []
    lift = 0.002 * up                                  # above the ground plane, against z-fighting
    if "contacts" in style.overlays and len(frame.contacts):
        parts.append(spheres(np.asarray(frame.contacts) + lift, 0.012, style.contact))
    if "polygon" in style.overlays and len(frame.polygon) >= 2:
        poly = np.asarray(frame.polygon, dtype=np.float64) + lift
        nxt = np.roll(poly, -1, axis=0)
        parts.append(tubes(poly, nxt, np.full(len(poly), 0.006),
                           np.tile(style.polygon, (len(poly), 1)), sides=4))
        if len(poly) >= 3:
            fan = np.stack([np.zeros(len(poly) - 2, int), np.arange(1, len(poly) - 1),
                            np.arange(2, len(poly))], -1)
            c = np.tile(0.5 * (np.asarray(style.polygon) + 1.0), (len(poly), 1))
            n = np.tile(up, (len(poly), 1))
            parts.append((poly, n, c, np.concatenate([fan, fan[:, ::-1]])))
    if "zmp" in style.overlays and frame.zmp is not None:
        parts.append(spheres(np.asarray(frame.zmp, dtype=np.float64)[None] + 2 * lift, 0.018, style.zmp))
    if "grf" in style.overlays and len(frame.grf_forces):
        base = np.asarray(frame.grf_points, dtype=np.float64)
        tip = base + style.grf_scale * np.asarray(frame.grf_forces, dtype=np.float64)
        parts.append(tubes(base, tip, np.full(len(base), 0.008),
                           np.tile(style.grf, (len(base), 1)), sides=8))
        parts.append(spheres(tip, 0.015, style.grf))
    return _merge(parts)


def ground_geometry(center: np.ndarray, half_size: float, style: SceneStyle, height: float = 0.0
                    ) -> tuple[np.ndarray, ...]:
    """A checkerboard in the model's ground plane y = ``height`` around ``center`` (x, z)."""
    t = style.tile
    n = int(np.ceil(half_size / t))
    cx, cz = np.round(np.asarray(center)[[0, 2]] / t) * t
    i, j = np.meshgrid(np.arange(-n, n), np.arange(-n, n), indexing="ij")
    x0, z0 = (cx + i * t).ravel(), (cz + j * t).ravel()
    corners = np.array([[0, 0], [0, 1], [1, 1], [1, 0]], dtype=np.float64) * t
    pos = np.zeros((len(x0), 4, 3))
    pos[..., 0] = x0[:, None] + corners[:, 0]
    pos[..., 1] = height
    pos[..., 2] = z0[:, None] + corners[:, 1]
    parity = ((i + j) % 2).ravel()
    col = np.asarray(style.ground)[parity][:, None, :].repeat(4, axis=1)
    idx = np.array([[0, 1, 2], [0, 2, 3]])[None] + 4 * np.arange(len(x0))[:, None, None]
    nrm = np.tile([0.0, 1.0, 0.0], (len(x0) * 4, 1))
    return pos.reshape(-1, 3), nrm, col.reshape(-1, 3), idx.reshape(-1, 3)


def _matrix(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, p
    return m


# ---- shading ---------------------------------------------------------------------------------------
# pyrender's PBR fragment shader costs ~100 ms a frame on llvmpipe at 640x480 (it is fill-rate
# bound on a CPU). torchmsk lights per vertex instead (Gouraud: a headlight at the camera plus a
# key light above-left of it, a little specular) and the fragment shader only interpolates; the
# meshes are fine enough that it looks the same. It plugs in as pyrender's FLAT program.
_LIT_VERT = """#version 330 core
layout(location = 0) in vec3 position;
#ifdef NORMAL_LOC
layout(location = NORMAL_LOC) in vec3 normal;
#endif
#ifdef COLOR_0_LOC
layout(location = COLOR_0_LOC) in vec4 color_0;
#endif
layout(location = INST_M_LOC) in mat4 inst_m;
struct Material {
    vec3 emissive_factor;
#ifdef USE_METALLIC_MATERIAL
    vec4 base_color_factor;
    float metallic_factor;
    float roughness_factor;
#endif
};
uniform Material material;
uniform mat4 M;
uniform mat4 V;
uniform mat4 P;
uniform vec3 cam_pos;
out vec4 v_color;
void main()
{
    vec4 world = M * inst_m * vec4(position, 1.0);
    gl_Position = P * V * world;
    vec4 base = vec4(1.0);
#ifdef USE_METALLIC_MATERIAL
    base = material.base_color_factor;
#endif
#ifdef COLOR_0_LOC
    base *= color_0;
#endif
    vec3 rgb = base.rgb;
#ifdef NORMAL_LOC
    vec3 n = normalize(mat3(M * inst_m) * normal);
    vec3 eye = normalize(cam_pos - world.xyz);
    vec3 key = normalize(transpose(mat3(V)) * vec3(-0.45, 0.75, 0.5));
    float d = 0.55 * max(dot(n, eye), 0.0) + 0.35 * max(dot(n, key), 0.0);
    float s = 0.12 * pow(max(dot(n, normalize(eye + key)), 0.0), 24.0);
    rgb = base.rgb * (0.32 + d) + vec3(s);
#endif
    v_color = vec4(clamp(rgb, 0.0, 1.0), base.a);
}
"""
_LIT_FRAG = """#version 330 core
in vec4 v_color;
out vec4 frag_color;
void main()
{
    frag_color = v_color;
}
"""


def _shader_files() -> tuple[str, str]:
    """The vertex-lit shaders as files (pyrender loads programs by file name)."""
    import hashlib
    import tempfile
    tag = hashlib.sha256((_LIT_VERT + _LIT_FRAG).encode()).hexdigest()[:12]
    folder = os.path.join(tempfile.gettempdir(), f"torchmsk-shaders-{tag}")
    paths = (os.path.join(folder, "torchmsk_lit.vert"), os.path.join(folder, "torchmsk_lit.frag"))
    if not all(os.path.isfile(p) for p in paths):
        from ..io.storage import atomic_write_text
        for path, text in zip(paths, (_LIT_VERT, _LIT_FRAG)):
            atomic_write_text(path, text)
    return paths


def _tune(pyrender, renderer, samples: int) -> None:
    """Adapt a pyrender 0.1.45 OffscreenRenderer for speed on a CPU rasteriser:

    - draw RenderFlags.FLAT with the vertex-lit program (its program cache lives in
      ``renderer._renderer._program_cache``);
    - ``samples`` multisampling instead of pyrender's fixed 4 (0 turns it off; llvmpipe spends
      about half a frame on 4x MSAA), by re-allocating its multisample render buffers;
    - read back colour only (pyrender also blits, reads and linearises depth, unused here).
    """
    from OpenGL import GL
    vert, frag = _shader_files()
    inner = renderer._renderer

    class _Cache(pyrender.shader_program.ShaderProgramCache):
        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            if vertex_shader == "flat.vert":
                vertex_shader, fragment_shader = vert, frag   # absolute: os.path.join keeps them
            return super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)

    inner._program_cache = _Cache()
    configure = inner._configure_main_framebuffer

    def configure_with_samples():
        fresh = inner._main_fb is None or inner._main_fb_dims != (inner.viewport_width,
                                                                   inner.viewport_height)
        configure()
        if fresh and samples != 4:
            w, h = inner.viewport_width, inner.viewport_height
            for buf, fmt in ((inner._main_cb_ms, GL.GL_RGBA), (inner._main_db_ms, GL.GL_DEPTH_COMPONENT24)):
                GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, buf)
                GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, fmt, w, h)

    def read_color(scene, flags):
        w, h = inner._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, inner._main_fb)
        GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, GL.GL_COLOR_BUFFER_BIT, GL.GL_LINEAR)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)          # rows of any width, unpadded
        buf = GL.glReadPixels(0, 0, w, h, GL.GL_RGB, GL.GL_UNSIGNED_BYTE)
        return np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 3)[::-1], None

    inner._configure_main_framebuffer = configure_with_samples
    inner._read_main_framebuffer = read_color


# ---- the scene ------------------------------------------------------------------------------------
class ModelScene:
    """One pyrender scene holding ``instances`` copies of a model (e.g. original and converted),
    each with one node per body, a muscle mesh and an overlay mesh; a ground plane, lights, a
    camera and one offscreen renderer of ``viewport = (width, height)`` pixels.

    Body meshes are uploaded once; each frame only moves body nodes and replaces the muscle /
    overlay meshes (one draw call each), so a frame costs about 15 draw calls per instance.

    Args:
        model: a :class:`torchmsk.Model` (muscle radii come from its muscles' F0).
        meshes: prepared meshes by body name (:func:`torchmsk.render.meshes.body_meshes`).
        instances: how many copies.
        ghost: per instance, draw it transparent and tinted (the original in an overlay).
        up: the ground plane's normal in the model (y for OpenSim; overlays are lifted along it);
            ``ground_center``/``ground_size``/``ground_height`` place the checkerboard in the plane
            y = ground_height (None: no ground). A slope shows through the camera's up, not here.
        samples: multisample anti-aliasing samples per pixel (0: none, faster on a CPU).
    """

    def __init__(self, model, meshes: dict[str, BodyMesh], *, instances: int = 1,
                 ghost: Sequence[bool] | None = None, viewport: tuple[int, int] = (640, 480),
                 style: SceneStyle | None = None, camera: Camera | None = None,
                 up=(0.0, 1.0, 0.0), ground_center=None, ground_size: float = 8.0,
                 ground_height: float = 0.0, samples: int = 4):
        pr = _pyrender()
        self._pr = pr
        self.style = style or SceneStyle()
        self.camera = camera or Camera()
        self.viewport = (int(viewport[0]), int(viewport[1]))
        self.up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        self.n_instances = instances
        ghost = list(ghost) if ghost is not None else [False] * instances
        self.ghost = ghost
        self.body_names = list(model.body_names)
        spec_muscles = model.spec.muscles
        self.radii = muscle_radii([m.max_isometric_force for m in spec_muscles], *self.style.muscle_radius)
        self.scene = pr.Scene(bg_color=[*self.style.background, 1.0])
        self.body_nodes: list[dict[int, object]] = []
        for k in range(instances):
            nodes = {}
            for name, bm in meshes.items():
                mesh = pr.Mesh([self._primitive(bm.vertices, bm.normals, bm.colors[:, :3] *
                                                np.asarray(self.style.bone), bm.faces, ghost[k])])
                nodes[self.body_names.index(name)] = self.scene.add(mesh, name=f"{k}:{name}")
            self.body_nodes.append(nodes)
        self.muscle_nodes: list[object | None] = [None] * instances
        self.overlay_nodes: list[object | None] = [None] * instances
        self.ground_node = None
        if ground_center is not None:
            g = ground_geometry(np.asarray(ground_center), ground_size, self.style, ground_height)
            self.ground_node = self.scene.add(pr.Mesh([self._primitive(*g[:3], g[3], False)]),
                                              name="ground")
        cam = pr.PerspectiveCamera(yfov=self.camera.yfov, aspectRatio=self.viewport[0] / self.viewport[1],
                                   znear=self.camera.znear, zfar=self.camera.zfar)
        self.camera_node = self.scene.add(cam, pose=np.eye(4))
        self.renderer = _offscreen(pr, *self.viewport)
        _tune(pr, self.renderer, samples)

    def _primitive(self, positions, normals, colors, indices, ghost: bool):
        pr = self._pr
        rgb = np.asarray(colors, dtype=np.float32)
        if ghost:
            rgb = 0.5 * rgb + 0.5 * np.asarray(self.style.ghost_tint, dtype=np.float32)
        alpha = self.style.ghost_alpha if ghost else 1.0
        material = pr.MetallicRoughnessMaterial(
            baseColorFactor=[1.0, 1.0, 1.0, alpha], metallicFactor=0.0, roughnessFactor=0.7,
            alphaMode="BLEND" if ghost else "OPAQUE", doubleSided=False)
        color = np.concatenate([rgb, np.full((len(rgb), 1), alpha, np.float32)], axis=1)
        return pr.Primitive(positions=np.asarray(positions, dtype=np.float32),
                            normals=np.asarray(normals, dtype=np.float32), color_0=color,
                            indices=np.asarray(indices, dtype=np.uint32), material=material)

    # -- per frame ---------------------------------------------------------------------------------
    def set_pose(self, instance: int, R: np.ndarray, p: np.ndarray) -> None:
        """Move instance's bodies: ``R (n_bodies, 3, 3)``, ``p (n_bodies, 3)`` in ground (from
        :meth:`Model.body_poses`, body 0 = ground)."""
        for b, node in self.body_nodes[instance].items():
            self.scene.set_pose(node, _matrix(R[b], p[b]))

    def _replace(self, nodes: list, instance: int, geometry, name: str) -> None:
        if nodes[instance] is not None:
            self.scene.remove_node(nodes[instance])
            nodes[instance] = None
        if geometry is not None:
            mesh = self._pr.Mesh([self._primitive(*geometry[:3], geometry[3], self.ghost[instance])])
            nodes[instance] = self.scene.add(mesh, name=f"{instance}:{name}")

    def set_muscles(self, instance: int, points: np.ndarray | None, active: np.ndarray | None = None,
                    colors: np.ndarray | None = None) -> None:
        """Draw instance's muscles as tubes along ``points (M, P, 3)`` (``active (M, P)``),
        coloured ``colors (M, 3)`` (None: the style's muscle colour); ``points=None`` hides them."""
        geometry = None
        if points is not None:
            M, P = points.shape[:2]
            if active is None:
                active = np.ones((M, P), dtype=bool)
            if colors is None:
                colors = np.tile(self.style.muscle, (M, 1))
            s, e = muscle_segments(points, active)
            geometry = tubes(s.reshape(-1, 3), e.reshape(-1, 3), np.repeat(self.radii, P - 1),
                             np.repeat(np.asarray(colors, dtype=np.float64), P - 1, axis=0),
                             self.style.muscle_sides)
        self._replace(self.muscle_nodes, instance, geometry, "muscles")

    def set_overlay(self, instance: int, frame: GroundFrame | None) -> None:
        """Draw one frame of contact points, support polygon, ZMP and GRFs (None: none)."""
        geometry = None if frame is None else overlay_geometry(frame, self.up, self.style)
        self._replace(self.overlay_nodes, instance, geometry, "overlay")

    def _show(self, visible: Sequence[int]) -> None:
        for k in range(self.n_instances):
            on = k in visible
            for node in self.body_nodes[k].values():
                node.mesh.is_visible = on
            for node in (self.muscle_nodes[k], self.overlay_nodes[k]):
                if node is not None:
                    node.mesh.is_visible = on

    def render(self, visible: Sequence[int], camera_pose: np.ndarray, *, segmentation: bool = False,
               ground: bool = True) -> np.ndarray:
        """Render the instances in ``visible`` seen from ``camera_pose (4, 4)``.

        With ``segmentation``, every body of the visible instances is drawn unlit in its flat
        :meth:`segmentation_color`; muscles, overlays and ground are left out and the background
        is black.
        Returns:
            ``(height, width, 3)`` uint8.
        """
        pr = self._pr
        self._show(visible)
        if self.ground_node is not None:
            self.ground_node.mesh.is_visible = ground
        self.scene.set_pose(self.camera_node, camera_pose)
        if segmentation:
            seg = {node: self.segmentation_color(k, b) for k in visible
                   for b, node in self.body_nodes[k].items()}
            color, _ = self.renderer.render(self.scene, flags=pr.RenderFlags.SEG, seg_node_map=seg)
        else:
            color, _ = self.renderer.render(self.scene, flags=pr.RenderFlags.FLAT)
        return np.ascontiguousarray(color[..., :3])

    @staticmethod
    def segmentation_color(instance: int, body: int) -> tuple[int, int, int]:
        """The flat colour of body ``body`` of ``instance`` in a segmentation render."""
        return (40 * (instance + 1), body, 200)

    def close(self) -> None:
        self.renderer.delete()

    def __enter__(self) -> "ModelScene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
