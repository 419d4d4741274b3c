"""Can a floor give these ground reactions? Per foot, measures of a ground-reaction wrench
against what a floor can exert through a foot: a normal force that pushes (never pulls), applied
at a centre of pressure (CoP) under the foot — inside the convex hull of its points on the ground
— and a free moment about the ground's normal only (the floor's friction twisting the foot).
A moment about a horizontal axis at the CoP is one no floor gives: a foot's wrench that needs one
acts, as a whole, at a point other than where it is said to (the CoP a force plate would measure
moves by n × τ_h / f_n).

:func:`grf_realizability` takes the written loads (a :class:`~torchmsk.dynamics.rnea.BodyLoads`,
all in ground: force, application point and free torque per load — what ``grf.mot`` holds) and
each load's support (the contact points under its foot), and returns, per load, the largest and
the RMS horizontal free moment over the frames it is loaded, the largest distance of its point
outside its foot, and its least normal force (negative: the floor would have to pull).
"""
from __future__ import annotations

import torch

from ..dynamics.contact import GroundPlane
from ..dynamics.support import closest_point_in_hull
from ..errors import ConfigError

__all__ = ["grf_realizability"]


def grf_realizability(loads, plane: GroundPlane, points: torch.Tensor, support: torch.Tensor,
                      names: list[str] | None = None, min_load: float = 20.0) -> dict:
    """Realizability of ground reactions by a floor, per load (foot).

    Args:
        loads: :class:`~torchmsk.dynamics.rnea.BodyLoads` with ``force``, ``point``, ``torque``
            ``(T, L, 3)`` in ground (the torque a free moment at the point).
        plane: the ground.
        points: ``(T, K, 3)`` contact points in ground; support: ``(T, L, K)`` bool, the points
            under load ``l`` that touch the ground in frame ``t`` (its foot's polygon).
        names: one per load (default ``load_0``, ...).
        min_load: a load counts as *loaded* in the frames where it pushes along the normal with
            more than this (N; 20 N, the usual force-plate threshold).
    Returns:
        ``{name: {...}, "all": {...}}``: per load ``frames_loaded``; ``free_moment_horizontal_max_Nm``
        and ``free_moment_horizontal_rms_Nm`` (the torque about the point's projection on the
        ground, less its part along the normal, over the loaded frames); ``cop_outside_max_m``
        (distance of the point's projection from the hull of its support, over the loaded frames
        with support; ``frames_loaded_without_support`` counts those without);
        ``normal_force_min_N`` (over all frames). ``"all"``: the largest of each over the loads,
        the RMS over all loaded load-frames, the frame counts summed.
    """
    F, P, tau = loads.force.detach(), loads.point.detach(), loads.torque.detach()
    if F.dim() != 3 or F.shape[-1] != 3:
        raise ConfigError(f"grf_realizability: loads over frames (T, L, 3) expected, got force {tuple(F.shape)}")
    T, L = F.shape[:2]
    if support.shape != (T, L, points.shape[-2]) or points.shape[:1] != (T,):
        raise ConfigError(f"grf_realizability: points (T={T}, K, 3) and support (T, L={L}, K) expected, got "
                          f"points {tuple(points.shape)}, support {tuple(support.shape)}")
    names = names or [f"load_{i}" for i in range(L)]
    if len(names) != L:
        raise ConfigError(f"grf_realizability: {len(names)} names for {L} loads")
    n = plane.normal.to(F)
    fn = F @ n                                                        # (T, L)
    on_plane = plane.project_along(P, n)
    about = tau + torch.linalg.cross(P - on_plane, F)                 # the moment about the projection
    horizontal = (about - (about @ n)[..., None] * n).norm(dim=-1)    # (T, L)
    loaded = fn > min_load
    has_support = support.any(-1)
    uv = plane.to_plane(points.detach().to(F))[:, None].expand(T, L, -1, 2)
    c, _ = closest_point_in_hull(plane.to_plane(on_plane), uv, torch.where(has_support[..., None], support,
                                                                             torch.ones_like(support)))
    outside = (c - plane.to_plane(on_plane)).norm(dim=-1)
    out = {}
    for i, name in enumerate(names):
        sel, cop_sel = loaded[:, i], loaded[:, i] & has_support[:, i]
        h = horizontal[sel, i]
        out[name] = {"frames_loaded": int(sel.sum()),
                     "frames_loaded_without_support": int((sel & ~has_support[:, i]).sum()),
                     "free_moment_horizontal_max_Nm": float(h.max()) if len(h) else 0.0,
                     "free_moment_horizontal_rms_Nm": float(h.pow(2).mean().sqrt()) if len(h) else 0.0,
                     "cop_outside_max_m": float(outside[cop_sel, i].max()) if bool(cop_sel.any()) else 0.0,
                     "normal_force_min_N": float(fn[:, i].min()) if T else 0.0}
    h_all = horizontal[loaded]
    out["all"] = {"frames_loaded": int(loaded.sum()),
                  "frames_loaded_without_support": sum(out[k]["frames_loaded_without_support"] for k in names),
                  "free_moment_horizontal_max_Nm": max(out[k]["free_moment_horizontal_max_Nm"] for k in names),
                  "free_moment_horizontal_rms_Nm": float(h_all.pow(2).mean().sqrt()) if len(h_all) else 0.0,
                  "cop_outside_max_m": max(out[k]["cop_outside_max_m"] for k in names),
                  "normal_force_min_N": min(out[k]["normal_force_min_N"] for k in names)}
    return out
