"""Bone meshes for drawing: found as OpenSim finds them, scaled and placed as the model says,
prepared with pymeshlab (clean, merge per body, decimate, smooth) and cached on disk.

>>> meshes = body_meshes(model, MeshSettings(max_faces=3000))
>>> meshes["femur_r"].vertices (V, 3) in the femur's body frame, .faces (F, 3), .normals, .colors

A model's ``<Mesh>`` names a file (``femur_r.vtp``) on a frame of a body with ``scale_factors``.
:func:`find_mesh_file` looks where OpenSim's ``ModelVisualizer::findGeometryFile`` looks: the
path itself when absolute, the model file's folder, its ``Geometry/`` subfolder, then the shared
``Geometry`` folder beside the models (data key ``opensim-models/Geometry/<file>`` through
:func:`torchmsk.resolve`). A vertex ``v`` of the file lands at ``R @ (scale * v) + p`` in the
body, with ``(R, p)`` the mesh frame's offset on its body (OpenSim's ``Mesh``/``Geometry``).

Preparing merges all meshes of a body into one (so a frame draws one mesh per body), removes
duplicate and unreferenced vertices and zero-area faces, decimates with quadric edge collapse to
``max_faces`` and optionally Taubin-smooths (no shrinking). The result is cached under
``$TORCHMSK_CACHE/meshes`` (default ``~/.cache/torchmsk/meshes``), keyed by the SHA-256 of every
source file plus the scale, frame, colour and settings, so a changed file or setting never reuses
a stale mesh.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..data import cache_root, resolve
from ..errors import DataNotFoundError, ModelError
from ..io.vtp import read_vtp
from ..model.spec import MeshSpec

__all__ = ["MeshSettings", "BodyMesh", "find_mesh_file", "load_mesh", "prepare_body_mesh",
           "body_meshes", "mesh_cache_dir"]

_CACHE_FORMAT = 2          # bump when the preparation changes what a cached file holds
_GEOMETRY_KEY = "opensim-models/Geometry"


@dataclass(frozen=True)
class MeshSettings:
    """How meshes are prepared. ``max_faces``: triangle budget per body after merging (None keeps
    every triangle); ``smooth_steps``: Taubin smoothing iterations (0: none); ``clean``: remove
    duplicate / unreferenced vertices and degenerate faces; ``cache``: read and write the cache."""
    max_faces: int | None = 3000
    smooth_steps: int = 0
    clean: bool = True
    cache: bool = True


@dataclass
class BodyMesh:
    """One body's merged triangle mesh in its body frame: ``vertices (V, 3)``, ``faces (F, 3)``,
    ``normals (V, 3)``, ``colors (V, 4)`` RGBA in [0, 1] (the meshes' ``color`` and ``opacity``)."""
    body: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray

    @property
    def n_faces(self) -> int:
        return len(self.faces)


def mesh_cache_dir() -> Path:
    """``$TORCHMSK_CACHE/meshes`` (default ``~/.cache/torchmsk/meshes``)."""
    return cache_root() / "meshes"


def find_mesh_file(mesh_file: str, model_file: str | os.PathLike | None = None) -> Path:
    """The geometry file a model's ``<Mesh><mesh_file>`` names, searched as OpenSim does.

    Raises:
        DataNotFoundError: naming every place looked in and what to set.
    """
    name = Path(mesh_file)
    looked: list[str] = []
    if name.is_absolute():
        if name.is_file():
            return name
        looked.append(str(name))
    else:
        if model_file is not None:
            folder = Path(model_file).expanduser().resolve().parent
            for candidate in (folder / name, folder / "Geometry" / name):
                if candidate.is_file():
                    return candidate
                looked.append(str(candidate))
        key = f"{_GEOMETRY_KEY}/{name.as_posix()}"
        try:
            return resolve(key)
        except DataNotFoundError as e:
            looked.append(f"data key {key!r} ({e})")
    raise DataNotFoundError(
        f"mesh file {mesh_file!r} of model {model_file} not found; looked in: "
        f"{'; '.join(looked)}. Put it beside the model or in its Geometry/ folder, or set "
        f"TORCHMSK_DATA to a data root with {_GEOMETRY_KEY}/")


def _read_any(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (N, 3), triangles (F, 3))`` of a .vtp (our reader) or .obj/.stl (trimesh)."""
    if path.suffix.lower() == ".vtp":
        poly = read_vtp(path)
        return poly.points, poly.triangles()
    if path.suffix.lower() in (".obj", ".stl", ".ply"):
        import trimesh
        mesh = trimesh.load(path, force="mesh", process=False)
        return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    raise ModelError(f"{path}: mesh format {path.suffix!r} is not supported (.vtp, .obj, .stl, .ply)")


def load_mesh(spec: MeshSpec, model_file: str | os.PathLike | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """A model mesh in its body's frame: ``(vertices (N, 3) float64, triangles (F, 3) int64)``,
    scaled by ``spec.scale`` and placed by ``spec.frame`` (OpenSim's Mesh scale_factors)."""
    v, f = _read_any(find_mesh_file(spec.file, model_file))
    v = (v * np.asarray(spec.scale, dtype=np.float64)) @ np.asarray(spec.frame.R).T + spec.frame.p
    if np.linalg.det(np.diag(spec.scale)) < 0:      # a mirroring scale turns faces inside out
        f = f[:, ::-1]
    return v, f


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _cache_key(specs: list[MeshSpec], paths: list[Path], settings: MeshSettings) -> str:
    import pymeshlab
    parts = {
        "format": _CACHE_FORMAT,
        "pymeshlab": getattr(pymeshlab, "__version__", "") or pymeshlab.__file__,
        "settings": {k: v for k, v in asdict(settings).items() if k != "cache"},
        "meshes": [{"sha256": _file_hash(p), "scale": list(map(float, s.scale)),
                    "R": np.asarray(s.frame.R, dtype=float).round(12).tolist(),
                    "p": np.asarray(s.frame.p, dtype=float).round(12).tolist(),
                    "color": list(map(float, s.color)), "opacity": float(s.opacity)}
                   for s, p in zip(specs, paths)],
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:32]


def _pymeshlab_prepare(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], settings: MeshSettings
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Merge, clean, decimate and smooth ``(vertices, faces, rgba)`` parts with pymeshlab."""
    import pymeshlab
    ms = pymeshlab.MeshSet()
    for v, f, rgba in parts:
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v.astype(np.float64), face_matrix=f.astype(np.int32),
                                   v_color_matrix=rgba.astype(np.float64)))
    if len(parts) > 1:
        ms.generate_by_merging_visible_meshes(mergevisible=False, deletelayer=True,
                                              mergevertices=True, alsounreferenced=False)
    if settings.clean:
        ms.meshing_remove_duplicate_vertices()
        ms.meshing_remove_duplicate_faces()
        ms.meshing_remove_null_faces()
        ms.meshing_remove_unreferenced_vertices()
    if settings.max_faces is not None and ms.current_mesh().face_number() > settings.max_faces:
        # quadric edge collapse keeps the silhouette of thin bones better than clustering
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(settings.max_faces), preservenormal=True, optimalplacement=True,
            planarquadric=True, autoclean=True)
    if settings.smooth_steps > 0:
        ms.apply_coord_taubin_smoothing(stepsmoothnum=int(settings.smooth_steps))
    # decimation can leave zero-area faces and unreferenced vertices, both without a normal
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    ms.compute_normal_per_vertex()
    m = ms.current_mesh()
    v, f = m.vertex_matrix().copy(), m.face_matrix().astype(np.int64).copy()
    return v, f, _patch_normals(v, f, m.vertex_normal_matrix().copy()), m.vertex_color_matrix().copy()


def _patch_normals(v: np.ndarray, f: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Vertices whose face normals cancel (back-to-back sheets, e.g. thin ribs after decimation)
    take the normal of one of their faces instead of none."""
    length = np.linalg.norm(n, axis=1)
    bad = length < 1e-6
    if bad.any():
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
        owner = np.full(len(v), -1)
        owner[f[:, ::-1].ravel()] = np.repeat(np.arange(len(f)), 3)   # some face of each vertex
        fix = bad & (owner >= 0)
        n[fix] = fn[owner[fix]]
        n[bad & (owner < 0)] = (0.0, 1.0, 0.0)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _save_npz(path: Path, mesh: BodyMesh) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, vertices=mesh.vertices, faces=mesh.faces, normals=mesh.normals,
                 colors=mesh.colors)


def prepare_body_mesh(body: str, specs: list[MeshSpec], model_file: str | os.PathLike | None = None,
                      settings: MeshSettings = MeshSettings()) -> BodyMesh:
    """All of a body's meshes as one prepared mesh in the body frame (cached; see module doc).

    Raises:
        DataNotFoundError: a mesh file is nowhere OpenSim would look.
        ModelError: a mesh file cannot be read.
    """
    paths = [find_mesh_file(s.file, model_file) for s in specs]
    cache_file = None
    if settings.cache:
        cache_file = mesh_cache_dir() / f"{body}-{_cache_key(specs, paths, settings)}.npz"
        if cache_file.is_file():
            try:
                with np.load(cache_file) as z:
                    return BodyMesh(body, z["vertices"], z["faces"], z["normals"], z["colors"])
            except (OSError, ValueError, KeyError):
                pass            # a damaged cache entry is rebuilt below
    parts = []
    for s in specs:
        v, f = load_mesh(s, model_file)
        rgba = np.tile(np.array([*s.color, s.opacity], dtype=np.float64), (len(v), 1))
        parts.append((v, f, rgba))
    v, f, n, c = _pymeshlab_prepare(parts, settings)
    mesh = BodyMesh(body, v.astype(np.float32), f.astype(np.int32), n.astype(np.float32),
                    np.clip(c, 0, 1).astype(np.float32))
    if cache_file is not None:
        _save_npz(cache_file, mesh)
    return mesh


def body_meshes(model, settings: MeshSettings = MeshSettings(), *, ground: bool = False
                ) -> dict[str, BodyMesh]:
    """Prepared meshes of every body of a :class:`torchmsk.Model` that has any (``ground`` too if
    asked: e.g. a treadmill), by body name."""
    spec = model.spec
    out: dict[str, BodyMesh] = {}
    if ground and spec.ground_meshes:
        out["ground"] = prepare_body_mesh("ground", spec.ground_meshes, spec.file, settings)
    for b in spec.bodies:
        if b.meshes:
            out[b.name] = prepare_body_mesh(b.name, b.meshes, spec.file, settings)
    return out
