"""Offscreen OpenGL for the renderer: pyrender imported safely, EGL probed in a child process,
and the per-vertex lighting shaders.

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
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from ..errors import TorchmskError

__all__ = ["RenderUnavailableError", "check_gl", "INSTALL_HINT"]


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
    np.infty = np.inf   # pyrender 0.1.45 under NumPy 2, as torchmsk.render.gl._pyrender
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
