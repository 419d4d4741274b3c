"""Comparison videos and stills of a run directory: original and converted side by side (or
overlaid, the original as a ghost), or repetitions of a fatigue run, as MP4 / PNG / GIF.

>>> render_video("runs/limp", "limp.mp4", VideoSettings(layout="side-by-side"))
>>> render_still("runs/limp", "limp.png", time=1.2)

A video has one *panel* per body shown (``side-by-side``: original | converted; ``overlay``: one
panel, the converted motion with the original as a ghost; ``repetitions``: one panel per chosen
repetition of a fatigue run). Each panel is ``width / n_panels`` by ``height`` pixels, its camera
follows its body's pelvis from the side (up = against that motion's gravity, so a slope shows as a
tilted ground), and each motion plays on its own clock (``time="real"``; a shorter one holds its
last frame) or all are stretched to the same length (``time="normalized"``). Muscles are coloured
by activation (``activations.sto``) or, for repetitions, by fatigue (``repetitions/fatigue.sto``).

Everything of a frame is computed for all frames at once (forward kinematics and muscle paths in
one batched call); per frame the scene only moves body nodes and swaps the muscle/overlay meshes.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np
import torch

from ..atomic import atomic_path
from ..errors import ConfigError
from ..io.motion import Motion
from ..io.rundir import GroundTrack, RunDir, check_activations, read_run_dir
from ..io.storage import Storage
from ..model.coordinates import motion_coordinates
from .camera import Camera, follow
from .geometry import SceneStyle, activation_colors
from .gl import check_gl
from .meshes import MeshSettings, body_meshes
from .scene import ModelScene

__all__ = ["VideoSettings", "ComparisonRenderer", "render_video", "render_still",
           "render_from_config", "write_mp4", "LAYOUTS"]

LAYOUTS = ("side-by-side", "overlay", "repetitions")


@dataclass
class VideoSettings:
    """What a video shows and how (the ``render`` config group has the same keys)."""
    layout: str = "side-by-side"          # side-by-side | overlay | repetitions
    width: int = 640                      # whole frame, pixels (even, for H.264)
    height: int = 480
    fps: float = 30.0
    ghost: bool = False                   # side-by-side: the original as a ghost beside the converted
    muscles: bool = True
    color_by: str = "activation"          # activation | fatigue | none
    overlays: bool = True                 # contacts, support polygon, ZMP, GRF from ground.json
    repetitions: tuple = (1, 20, 50)      # the panels of layout=repetitions
    time: str = "real"                    # real | normalized
    labels: bool = True
    max_faces: int | None = 3000          # bone mesh triangle budget per body (None: all)
    samples: int = 4                      # MSAA samples (0: off, faster on a CPU)
    camera_distance: float = 3.6          # m
    camera_azimuth: float = 0.0           # degrees about up (0: the model's right side)
    camera_elevation: float = 8.0         # degrees
    yfov: float = 40.0                    # degrees
    crf: int = 20                         # H.264 quality (lower is better, 18-28 sensible)

    @classmethod
    def from_mapping(cls, cfg: Mapping | None) -> "VideoSettings":
        """Settings from a config mapping (e.g. Hydra's ``cfg.render``); unknown keys are errors.
        The keys ``enabled``, ``out`` and ``figures`` belong to :func:`render_from_config`."""
        cfg = dict(cfg or {})
        for k in ("enabled", "out", "figures", "still"):
            cfg.pop(k, None)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(cfg) - names)
        if unknown:
            raise ConfigError(f"render config: unknown key(s) {unknown}; known: {sorted(names)}")
        if "repetitions" in cfg:
            cfg["repetitions"] = tuple(int(r) for r in cfg["repetitions"])
        out = cls(**cfg)
        out.validate()
        return out

    def validate(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(f"render.layout must be one of {LAYOUTS}, got {self.layout!r}")
        if self.color_by not in ("activation", "fatigue", "none"):
            raise ConfigError(f"render.color_by must be activation|fatigue|none, got {self.color_by!r}")
        if self.time not in ("real", "normalized"):
            raise ConfigError(f"render.time must be real|normalized, got {self.time!r}")
        if self.width % 2 or self.height % 2 or self.width < 16 or self.height < 16:
            raise ConfigError(f"render.width/height must be even and >= 16 (H.264 needs even "
                              f"sizes), got {self.width}x{self.height}")
        if not self.fps > 0:
            raise ConfigError(f"render.fps must be > 0, got {self.fps}")


@dataclass
class _Track:
    """One motion to draw, sampled at the video's frames (filled by ComparisonRenderer)."""
    label: str
    motion: Motion
    activations: Storage | None
    ground: GroundTrack | None
    gravity: np.ndarray
    fatigue: np.ndarray | None = None     # (M,) constant colour values (repetitions)


@dataclass
class _Panel:
    label: str
    instances: list[int]                  # scene instances drawn (first: followed by the camera)


def _tracks_and_panels(run: RunDir, s: VideoSettings, model) -> tuple[list[_Track], list[tuple[int, bool]], list[_Panel]]:
    """The motions, the scene instances ``(track, ghost)`` and the panels of a layout."""
    g_orig = np.asarray(run.info.get("gravity_original", model.spec.gravity), dtype=np.float64)
    original = _Track(run.label("original"), run.original, run.activations_original,
                      run.ground_original, g_orig)
    if s.layout == "repetitions":
        if not run.repetitions:
            raise ConfigError(f"{run.path}: layout=repetitions needs repetitions/rep_XXX/ folders")
        tracks = []
        for n in s.repetitions:
            motion, act, ground = run.repetition(n)
            fat = None
            if s.color_by == "fatigue" and run.fatigue is not None:
                fat = _fatigue_row(run.fatigue, n, model.muscle_names)
            tracks.append(_Track(f"repetition {n}", motion, act, ground, run.gravity, fat))
        instances = [(k, False) for k in range(len(tracks))]
        return tracks, instances, [_Panel(t.label, [k]) for k, t in enumerate(tracks)]
    if run.converted is None:
        raise ConfigError(f"{run.path}: layout={s.layout} needs motion_converted.mot")
    converted = _Track(run.label("converted"), run.converted, run.activations, run.ground, run.gravity)
    tracks = [original, converted]
    if s.layout == "overlay":
        instances = [(1, False), (0, True)]
        return tracks, instances, [_Panel(f"{converted.label} (ghost: {original.label})", [0, 1])]
    instances = [(0, False), (1, False)] + ([(0, True)] if s.ghost else [])
    right = [1, 2] if s.ghost else [1]
    return tracks, instances, [_Panel(original.label, [0]), _Panel(converted.label, right)]


def _fatigue_row(fatigue: Storage, n: int, muscle_names: list[str]) -> np.ndarray:
    """Fatigue per model muscle ``(M,)`` at repetition ``n`` (NaN for muscles not in the file)."""
    row = int(np.abs(fatigue.time - n).argmin())
    out = np.full(len(muscle_names), np.nan)
    for j, name in enumerate(fatigue.labels):
        if name in muscle_names:
            out[muscle_names.index(name)] = fatigue.data[row, j]
    return out


def _interp_columns(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of ``values (T_src, n)`` at ``t (N,)`` (held at ends)."""
    if len(t_src) == 1:
        return np.repeat(values, len(t), axis=0)
    j = np.clip(np.searchsorted(t_src, t) - 1, 0, len(t_src) - 2)
    w = np.clip((t - t_src[j]) / (t_src[j + 1] - t_src[j]), 0.0, 1.0)[:, None]
    return (1 - w) * values[j] + w * values[j + 1]


def _muscle_values(storage: Storage, muscle_names: list[str], t: np.ndarray) -> np.ndarray:
    """Activations per model muscle ``(N, M)`` at times ``t`` (NaN for muscles the file lacks)."""
    out = np.full((len(t), len(muscle_names)), np.nan)
    cols = [(muscle_names.index(n), j) for j, n in enumerate(storage.labels) if n in muscle_names]
    if cols:
        mi, fj = zip(*cols)
        out[:, list(mi)] = _interp_columns(storage.time, storage.data[:, list(fj)], t)
    return out


def _colors(values: np.ndarray | None, style: SceneStyle) -> np.ndarray | None:
    """RGB per muscle from values in [0, 1]; muscles without a value get the plain muscle colour."""
    if values is None:
        return None
    rgb = activation_colors(np.nan_to_num(values, nan=0.0))
    return np.where(np.isnan(values)[..., None], np.asarray(style.muscle), rgb)


def _root_body(model) -> int:
    """The body the ground joint moves (the pelvis of a gait model): the camera follows it."""
    for j in model.spec.joints:
        if j.parent.body == "ground":
            return model.body_index[j.child.body]
    return 1


class ComparisonRenderer:
    """Renders the frames of a run directory's comparison (see the module doc).

    Attributes after construction: ``times (N,)`` the video's clock, ``n_frames``,
    ``panel_size (w, h)``, ``panels``; :meth:`camera_poses` gives each panel's camera at a frame.
    """

    def __init__(self, run: RunDir | str | os.PathLike, settings: VideoSettings | None = None, *,
                 model=None, meshes=None, style: SceneStyle | None = None):
        from ..model.model import load_model
        self.run = run if isinstance(run, RunDir) else read_run_dir(run)
        self.settings = s = settings or VideoSettings()
        s.validate()
        self.model = model if model is not None else load_model(self.run.model_file)
        self.style = style or SceneStyle()
        if not s.overlays:
            self.style = dataclasses.replace(self.style, overlays=())
        self.tracks, self.instances, self.panels = _tracks_and_panels(self.run, s, self.model)
        for t in self.tracks:
            if t.activations is not None:
                check_activations(t.activations, self.model.muscle_names)
        self.panel_size = (s.width // len(self.panels), s.height)
        self._clock()
        self._pose_all()
        self.camera = Camera(yfov=math.radians(s.yfov), distance=s.camera_distance,
                             azimuth=math.radians(s.camera_azimuth),
                             elevation=math.radians(s.camera_elevation))
        self._cameras()
        if meshes is None:
            meshes = body_meshes(self.model, MeshSettings(max_faces=s.max_faces))
        pelvis = np.concatenate([tr["p"][:, self.root] for tr in self.posed])
        center = pelvis.mean(axis=0)
        extent = float(np.ptp(pelvis[:, [0, 2]], axis=0).max()) if len(pelvis) else 0.0
        self.scene = ModelScene(self.model, meshes, instances=len(self.instances),
                                ghost=[g for _, g in self.instances], viewport=self.panel_size,
                                style=self.style, camera=self.camera, up=(0.0, 1.0, 0.0),
                                ground_center=center, ground_size=0.5 * extent + 6.0,
                                ground_height=float(self.run.info.get("ground_height", 0.0)),
                                samples=s.samples)

    # -- precomputation ------------------------------------------------------------------------------
    def _clock(self) -> None:
        s = self.settings
        durations = [float(t.motion.time[-1] - t.motion.time[0]) for t in self.tracks]
        longest = max(durations)
        self.n_frames = max(1, int(math.floor(longest * s.fps + 1e-9)) + 1)
        self.times = np.arange(self.n_frames) / s.fps
        self.local_times = []
        for t, d in zip(self.tracks, durations):
            if s.time == "normalized" and longest > 0:
                local = t.motion.time[0] + self.times / longest * d
            else:
                local = t.motion.time[0] + np.minimum(self.times, d)
            self.local_times.append(local)

    def _pose_all(self) -> None:
        """Forward kinematics, muscle paths and colours of every track at every frame (batched)."""
        model = self.model
        self.root = _root_body(model)
        self.posed = []
        for t, local in zip(self.tracks, self.local_times):
            q_src = motion_coordinates(t.motion, model).detach().cpu().numpy()
            q = torch.as_tensor(_interp_columns(t.motion.time, q_src, local), dtype=model.dtype)
            with torch.no_grad():
                q = model.enforce_couplers(q)
                kin = model.kinematics(q)
                pts, active = model.paths.points(kin.q, kin.R, kin.p)
            values = None
            if self.settings.color_by != "none":
                if t.fatigue is not None:
                    values = np.repeat(t.fatigue[None], len(local), axis=0)
                elif t.activations is not None:
                    values = _muscle_values(t.activations, model.muscle_names, local)
            ground = t.ground.at(local) if (t.ground is not None and self.settings.overlays) else None
            self.posed.append({"R": kin.R.numpy(), "p": kin.p.numpy(), "points": pts.numpy(),
                               "active": active.numpy(), "colors": _colors(values, self.style),
                               "ground": ground})

    def _cameras(self) -> None:
        """Per panel: up (against gravity), walking direction and smoothed pelvis targets."""
        self._panel_cams = []
        for panel in self.panels:
            track = self.instances[panel.instances[0]][0]
            up = -self.tracks[track].gravity
            up = up / np.linalg.norm(up) if np.linalg.norm(up) > 0 else np.array([0.0, 1.0, 0.0])
            pelvis = self.posed[track]["p"][:, self.root]
            walk = pelvis[-1] - pelvis[0]
            walk = walk - up * (walk @ up)
            forward = walk if np.linalg.norm(walk) > 0.2 else np.array([1.0, 0.0, 0.0])
            targets = follow(pelvis, up, self.settings.fps)
            self._panel_cams.append((up, forward, targets))

    def camera_poses(self, j: int) -> list[np.ndarray]:
        """Each panel's camera pose ``(4, 4)`` (camera to ground) at frame ``j``."""
        return [self.camera.pose(targets[j], up, forward) for up, forward, targets in self._panel_cams]

    # -- frames -----------------------------------------------------------------------------------------
    def _set_frame(self, j: int) -> None:
        s = self.settings
        for k, (track, ghost) in enumerate(self.instances):
            posed = self.posed[track]
            self.scene.set_pose(k, posed["R"][j], posed["p"][j])
            if s.muscles and not ghost:
                colors = None if posed["colors"] is None else posed["colors"][j]
                self.scene.set_muscles(k, posed["points"][j], posed["active"][j], colors)
            if posed["ground"] is not None and not ghost:
                self.scene.set_overlay(k, posed["ground"][j])

    def panel_images(self, j: int, *, segmentation: bool = False) -> list[np.ndarray]:
        """The panels of frame ``j``, each ``(h, w, 3)`` uint8 (unlabelled)."""
        self._set_frame(j)
        return [self.scene.render(panel.instances, pose, segmentation=segmentation)
                for panel, pose in zip(self.panels, self.camera_poses(j))]

    def frame(self, j: int) -> np.ndarray:
        """Frame ``j`` of the video: panels side by side, labelled, ``(height, width, 3)`` uint8."""
        s = self.settings
        images = self.panel_images(j)
        out = np.empty((s.height, s.width, 3), dtype=np.uint8)
        out[:] = (np.asarray(self.style.background) * 255).astype(np.uint8)
        w = self.panel_size[0]
        for i, im in enumerate(images):
            out[:, i * w:(i + 1) * w] = im
        if s.labels:
            out = self._label(out, j)
        return out

    def frames(self) -> Iterator[np.ndarray]:
        for j in range(self.n_frames):
            yield self.frame(j)

    def _label(self, image: np.ndarray, j: int) -> np.ndarray:
        from PIL import Image, ImageDraw
        im = Image.fromarray(image)
        draw = ImageDraw.Draw(im)
        font = _font(max(11, self.settings.height // 32))
        small = _font(max(10, self.settings.height // 40))
        w = self.panel_size[0]
        for i, panel in enumerate(self.panels):
            draw.text((i * w + 8, 6), panel.label, fill=(20, 20, 20), font=font)
            if i:
                draw.line([(i * w, 0), (i * w, self.settings.height)], fill=(150, 150, 150), width=1)
        draw.text((8, self.settings.height - 8), f"t = {self.times[j]:.2f} s", fill=(40, 40, 40),
                  font=small, anchor="lb")
        title = self.run.title
        if title:
            draw.text((self.settings.width - 8, self.settings.height - 8), title, fill=(40, 40, 40),
                      font=small, anchor="rb")
        if self.settings.muscles and any(p["colors"] is not None for p in self.posed):
            self._legend(draw, small)
        return np.asarray(im)

    def _legend(self, draw, font) -> None:
        s = self.settings
        name = "fatigue" if any(t.fatigue is not None for t in self.tracks) else "activation"
        x1, y0 = s.width - 10, 14 + max(11, s.height // 32)        # below the panel labels
        x0 = x1 - max(60, s.width // 8)
        ramp = activation_colors(np.linspace(0, 1, x1 - x0))
        for i, c in enumerate(ramp):
            draw.line([(x0 + i, y0), (x0 + i, y0 + 8)], fill=tuple(int(255 * v) for v in c))
        draw.text((x0 - 4, y0 + 4), f"{name} 0", fill=(40, 40, 40), font=font, anchor="rm")
        draw.text((x1, y0 + 12), "1", fill=(40, 40, 40), font=font, anchor="rt")

    def close(self) -> None:
        self.scene.close()

    def __enter__(self) -> "ComparisonRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _font(size: int):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=size)
    except TypeError:          # Pillow < 10.1 has only the small bitmap font
        return ImageFont.load_default()


# ---- writing ---------------------------------------------------------------------------------------
def write_mp4(out: str | os.PathLike, frames: Iterator[np.ndarray], size: tuple[int, int],
              fps: float, crf: int = 20) -> Path:
    """Encode RGB frames ``(h, w, 3)`` uint8 as H.264 MP4 with imageio-ffmpeg's bundled ffmpeg
    (``size = (w, h)``); written to a temporary file and renamed, so ``out`` is never partial."""
    import imageio_ffmpeg
    out = Path(out)
    with atomic_path(out) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp), size, fps=fps, codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
            quality=None, macro_block_size=2, ffmpeg_log_level="error",
            output_params=["-crf", str(int(crf)), "-preset", "veryfast", "-movflags", "+faststart"])
        writer.send(None)
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
    return out


def render_video(run_dir: str | os.PathLike | RunDir, out: str | os.PathLike,
                 settings: VideoSettings | None = None, *, progress: bool = False) -> Path:
    """Render a run directory's comparison video to ``out`` (MP4, or GIF by extension).

    Raises:
        RenderUnavailableError: no working offscreen OpenGL (says what to install).
        DataNotFoundError / ConfigError / MotionError: the run directory is incomplete or wrong.
    """
    check_gl()
    settings = settings or VideoSettings()
    with ComparisonRenderer(run_dir, settings) as r:
        frames: Iterator[np.ndarray] = r.frames()
        if progress:
            from tqdm import tqdm
            frames = tqdm(frames, total=r.n_frames, unit="frame", desc="render")
        if str(out).lower().endswith(".gif"):
            return _write_gif(Path(out), frames, settings.fps)
        return write_mp4(out, frames, (settings.width, settings.height), settings.fps, settings.crf)


def _write_gif(out: Path, frames: Iterator[np.ndarray], fps: float) -> Path:
    from PIL import Image
    images = [Image.fromarray(f).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for f in frames]
    with atomic_path(out) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=int(round(1000 / fps)), loop=0, optimize=True)
    return out


def render_still(run_dir: str | os.PathLike | RunDir, out: str | os.PathLike,
                 settings: VideoSettings | None = None, *, time: float | None = None) -> Path:
    """One labelled frame as PNG, at ``time`` seconds of the video's clock (None: the middle)."""
    from PIL import Image
    check_gl()
    with ComparisonRenderer(run_dir, settings or VideoSettings()) as r:
        j = r.n_frames // 2 if time is None else int(np.abs(r.times - time).argmin())
        image = r.frame(j)
    out = Path(out)
    with atomic_path(out) as tmp:
        Image.fromarray(image).save(tmp, format="PNG", optimize=True)
    return out


def render_from_config(run_dir: str | os.PathLike, cfg: Mapping | None) -> list[Path]:
    """What the ``render`` config group asks for at the end of a run: nothing when
    ``enabled`` is false (``render=none``); else the video ``out`` (relative to the run dir) and,
    with ``figures: true``, the figures in ``RUN_DIR/figures/``. Returns the files written."""
    cfg = dict(cfg or {})
    if not cfg.get("enabled", False):
        return []
    run = read_run_dir(run_dir)
    settings = VideoSettings.from_mapping(cfg)
    written = [render_video(run, run.path / str(cfg.get("out", "comparison.mp4")), settings)]
    if cfg.get("figures", False):
        from .figures import make_figures
        written += make_figures(run, run.path / "figures")
    return written
