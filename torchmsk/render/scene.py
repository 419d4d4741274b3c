"""Offscreen scenes of a musculoskeletal model with pyrender: bones posed by forward kinematics,
muscles as tubes along their paths, a ground plane, contact / ZMP / GRF overlays, a camera.

>>> scene = ModelScene(model, body_meshes(model), instances=2, viewport=(320, 480))
>>> scene.set_pose(0, R, p); scene.set_muscles(0, points, active, colors)
>>> image = scene.render([0], camera.look_at(eye, target, up))       # (480, 320, 3) uint8

Conventions: OpenSim's ground frame (y up unless gravity says otherwise, metres); a camera pose is
a 4x4 camera-to-ground transform looking along its -z axis with +y up in the image (OpenGL); the
image is ``(height, width, 3)`` uint8 with row 0 at the top.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..io.rundir import GroundFrame
from .camera import Camera
from .geometry import (
    ground_geometry,
    _matrix,
    muscle_radii,
    muscle_segments,
    overlay_geometry,
    SceneStyle,
    tubes,
)
from .gl import _offscreen, _pyrender, _tune
from .meshes import BodyMesh

__all__ = ["ModelScene"]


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
