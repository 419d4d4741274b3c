"""Scene geometry as plain arrays: the style, muscle tubes and colours, spheres, the ground grid
and the contact / ZMP / GRF overlays."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io.rundir import GroundFrame

__all__ = ["SceneStyle", "muscle_segments", "muscle_radii", "activation_colors", "tubes", "spheres",
           "overlay_geometry", "ground_geometry"]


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
