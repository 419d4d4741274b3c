"""Cameras: a look-at pose and a smoothed follow path."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Camera", "look_at", "follow"]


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
