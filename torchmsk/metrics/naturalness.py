"""Does a motion look human? Naturalness measures of one model motion in physical units, each
beside its literature band where one exists (issue #16), and the bands the paper experiments
must meet.

:func:`naturalness` takes a model and one motion ``q (T, n_q)`` over ``times (T,)`` and returns
``{name: {"value", "unit", "band", "source", ...}}``; a measure the model or the inputs cannot give
(no ``lumbar_extension`` coordinate, no contact schedule, ...) is there with ``"value": None`` and
``"absent"`` saying why. Coordinates are looked up by OpenSim's names (gait2392, Rajagopal2016,
Hamner2010: ``pelvis_tilt``, ``lumbar_extension``, ``hip_flexion_r``, ``knee_angle_r``,
``ankle_angle_r``, ...), bodies by name (``pelvis``; ``torso``/``thorax``/``trunk``; the foot
``calcn_r``/``foot_r``/``talus_r``; the toes ``toes_r``), so any model built on those names works.

Conventions:

- **vertical** is against ``gravity`` (default the model's; on a slope pass the turned one), the
  **ground** is the plane through ``ground_height`` along ``ground_normal`` (default: against the
  model's own gravity — the floor a slope effect leaves in place);
- **forward** is the pelvis body's x axis (OpenSim's anterior axis) projected on the horizontal,
  per frame, so a turning walk leans along its own heading;
- **trunk lean** is measured on the torso body's rotation (its y axis against vertical: the
  unsigned *tilt*, and the signed *forward lean* in the plane of forward and vertical) and, as
  joint coordinates, as −(pelvis_tilt + lumbar_extension) (both rotate about the same z axis in
  gait2392-type models; positive forward);
- **knee flexion** is positive whatever the model's sign: the sign of the coordinate's larger
  range side (gait2392's ``knee_angle_r`` is −120…10°, Rajagopal's 0…120°); hip flexion and ankle
  dorsiflexion are positive in all of them;
- **gait events** come from the contact schedule ``contact (T, K)`` of the contact points on feet
  ``contact_foot (K,)`` (0 right, 1 left; :class:`torchmsk.dynamics.contact.GroundContact`'s
  ``foot``): a foot is on the ground when any of its points is, strikes on the first frame on and
  leaves on the first frame off. Stance time is the percentage of each whole gait cycle (strike
  to the next strike of the same foot) on the ground; step length the distance, along forward,
  from the other foot's heel to the striking foot's heel at each strike (the heel: the foot
  body's origin); cadence 60 / the mean time between successive strikes of either foot; walking
  speed the pelvis's mean velocity along the ground relative to the ground surface
  (``ground_velocity``, e.g. a treadmill belt; default: the median velocity of the feet on the
  ground, which is zero overground and the belt's on a treadmill);
- **a kick's ball contact** is the frame of the kicking toe's peak speed (the toes body's origin,
  the metatarsophalangeal joint); the kicking side is the one with the faster toe.

The literature bands and the paper experiments' bands (:func:`check_bands`) are
:mod:`torchmsk.metrics.bands`, imported here as well.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ..errors import ConfigError, MotionError
from .bands import _SIDES, BANDS, EXPERIMENT_BANDS, EXPERIMENT_KIND, check_bands  # re-exported

__all__ = ["naturalness", "check_bands", "BANDS", "EXPERIMENT_BANDS", "EXPERIMENT_KIND"]

_RAD = 180.0 / math.pi
_TORSO = ("torso", "thorax", "trunk")
_FOOT = ("calcn_{s}", "foot_{s}", "talus_{s}")
_TOES = ("toes_{s}",)

def _metric(value, unit: str, kind: str | None, name: str, **extra) -> dict:
    band, source = BANDS.get(kind or "", {}).get(name, (None, None))
    out = {"value": None if value is None else (value if isinstance(value, str) else float(value)),
           "unit": unit, "band": band, "source": source}
    out.update(extra)
    return out


def _absent(unit: str, reason: str, kind: str | None = None, name: str = "") -> dict:
    return _metric(None, unit, kind, name, absent=reason)


def _first_body(model, patterns: Sequence[str], side: str = "") -> str | None:
    for p in patterns:
        name = p.format(s=side)
        if name in model.body_index:
            return name
    return None


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _horizontal(v: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """Unit vectors ``(..., 3)`` of ``v`` with its part along ``up`` removed."""
    return _unit(v - (v @ up)[..., None] * up)


def _foot_on(contact: torch.Tensor, foot: torch.Tensor) -> torch.Tensor:
    """``(T, 2)``: foot 0 (right) / 1 (left) has any contact point on the ground."""
    return torch.stack([contact[:, foot == s].any(-1) for s in (0, 1)], -1)


def _events(on: torch.Tensor) -> tuple[list[int], list[int]]:
    """Strike frames (first frame on) and lift-off frames (first frame off) of one foot ``(T,)``."""
    o = on.to(torch.int8)
    d = o[1:] - o[:-1]
    strikes = (torch.nonzero(d == 1).flatten() + 1).tolist()
    offs = (torch.nonzero(d == -1).flatten() + 1).tolist()
    return strikes, offs


def _trunk_sway(R: torch.Tensor) -> torch.Tensor:
    """RMS angle (rad) of rotations ``(T, 3, 3)`` about their mean orientation (the rotation
    nearest to the arithmetic mean, by SVD)."""
    U, _, Vt = torch.linalg.svd(R.mean(0))
    mean = U @ torch.diag(torch.stack([U.new_ones(()), U.new_ones(()), torch.linalg.det(U @ Vt)])) @ Vt
    rel = mean.transpose(-1, -2) @ R
    angle = torch.arccos(((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    return angle.pow(2).mean().sqrt()


def naturalness(model, times, q: torch.Tensor, *, contact: torch.Tensor | None = None,
                contact_foot: torch.Tensor | None = None, reference_q: torch.Tensor | None = None,
                kind: str | None = None, activations: torch.Tensor | None = None,
                gravity=None, ground_normal=None, ground_height: float = 0.0, ground_velocity=None,
                limit_tolerance_deg: float = 0.5) -> dict[str, dict]:
    """Naturalness measures of one motion (see the module docstring for every convention).

    Args:
        model: a :class:`torchmsk.Model`.
        times: ``(T,)`` seconds, increasing.
        q: ``(T, n_q)`` coordinates (rad, m) in the model's order.
        contact: ``(T, K)`` bool contact schedule of the contact points, with ``contact_foot
            (K,)`` (0 right, 1 left); None leaves out the gait measures.
        reference_q: ``(T_ref, n_q)`` the captured (or base) motion: lumbar extension against its
            mean, and, with ``T_ref == T``, frame-by-frame differences.
        kind: ``"walk"``, ``"uphill"``, ``"kick"`` (adds the kick's measures) or None: which
            literature bands (:data:`BANDS`) are attached.
        activations: ``(T, M)`` muscle activations for the effort ``mean a²``.
        gravity: ``(3,)`` the world's gravity (vertical); default the model's.
        ground_normal: ``(3,)`` the ground plane's normal; default against the model's gravity.
        ground_height: the ground plane's offset along its normal (m).
        ground_velocity: ``(3,)`` the ground surface's velocity (a treadmill belt); None estimates it.
        limit_tolerance_deg: a coordinate closer than this to a limit of its range rests on it.
    Returns:
        ``{name: {"value": float | str | None, "unit", "band": [lo, hi] | None, "source": str |
        None, ...}}``.
    """
    if kind not in (None, *BANDS):
        raise ConfigError(f"naturalness: kind must be one of {sorted(BANDS)} or None, got {kind!r}")
    model.check_q(q)
    if q.dim() != 2:
        raise MotionError(f"naturalness takes one motion q of shape (T, {model.n_q}), got {tuple(q.shape)}")
    dtype, device = q.dtype, q.device
    T = q.shape[0]
    t = torch.as_tensor(times, dtype=dtype, device=device).reshape(-1)
    if t.shape[0] != T or T < 3:
        raise MotionError(f"naturalness: times has {t.shape[0]} entries for {T} frames of q (need >= 3 frames)")
    if not bool((t[1:] > t[:-1]).all()):
        raise MotionError("naturalness: times must increase")
    q = q.detach()
    g = model.gravity if gravity is None else torch.as_tensor(gravity)
    g = g.to(dtype=dtype, device=device)
    up = _unit(-g)
    n = _unit(-model.gravity.to(dtype=dtype, device=device)) if ground_normal is None else \
        _unit(torch.as_tensor(ground_normal, dtype=dtype, device=device))
    idx = model.coordinate_index
    out: dict[str, dict] = {}

    def coordinate(name):
        return q[:, idx[name]] if name in idx else None

    with torch.no_grad():
        kin = model.kinematics(q)
    R, p = kin.R, kin.p
    pelvis = "pelvis" if "pelvis" in model.body_index else None
    forward_up = _horizontal(R[:, model.body_index[pelvis], :, 0], up) if pelvis else None    # (T, 3)
    forward_ground = _horizontal(R[:, model.body_index[pelvis], :, 0], n) if pelvis else None

    # ---- trunk: torso body against vertical, pelvis tilt + lumbar extension -----------------------
    torso = _first_body(model, _TORSO)
    if torso is None:
        for name in ("torso_tilt_max_deg", "torso_forward_lean_mean_deg", "torso_forward_lean_max_deg", "trunk_sway_deg"):
            out[name] = _absent("deg", f"model has no {'/'.join(_TORSO)} body", kind, name)
        lean = None
    else:
        axis = R[:, model.body_index[torso], :, 1]                                       # (T, 3)
        tilt = torch.arccos((axis @ up).clamp(-1, 1)) * _RAD
        out["torso_tilt_max_deg"] = _metric(tilt.max(), "deg", kind, "torso_tilt_max_deg",
                                            frame=int(tilt.argmax()))
        if forward_up is not None:
            lean = torch.atan2((axis * forward_up).sum(-1), axis @ up) * _RAD
            out["torso_forward_lean_mean_deg"] = _metric(lean.mean(), "deg", kind, "torso_forward_lean_mean_deg")
            out["torso_forward_lean_max_deg"] = _metric(lean.max(), "deg", kind, "torso_forward_lean_max_deg")
        else:
            lean = None
            for name in ("torso_forward_lean_mean_deg", "torso_forward_lean_max_deg"):
                out[name] = _absent("deg", "model has no pelvis body (forward direction)", kind, name)
        out["trunk_sway_deg"] = _metric(_trunk_sway(R[:, model.body_index[torso]]) * _RAD, "deg", kind, "trunk_sway_deg")

    tilt_c, lumbar = coordinate("pelvis_tilt"), coordinate("lumbar_extension")
    if tilt_c is not None:
        out["pelvis_anterior_tilt_mean_deg"] = _metric(-tilt_c.mean() * _RAD, "deg", kind, "pelvis_anterior_tilt_mean_deg")
    else:
        out["pelvis_anterior_tilt_mean_deg"] = _absent("deg", "model has no pelvis_tilt coordinate", kind)
    if tilt_c is not None and lumbar is not None:
        pitch = -(tilt_c + lumbar) * _RAD
        out["trunk_pitch_coordinates_mean_deg"] = _metric(pitch.mean(), "deg", kind, "trunk_pitch_coordinates_mean_deg")
        out["trunk_pitch_coordinates_max_deg"] = _metric(pitch.max(), "deg", kind, "trunk_pitch_coordinates_max_deg")
    else:
        for name in ("trunk_pitch_coordinates_mean_deg", "trunk_pitch_coordinates_max_deg"):
            out[name] = _absent("deg", "model lacks pelvis_tilt or lumbar_extension", kind, name)

    if lumbar is None:
        for name in ("lumbar_extension_mean_deg", "lumbar_extension_min_deg", "lumbar_extension_range_deg"):
            out[name] = _absent("deg", "model has no lumbar_extension coordinate", kind, name)
    else:
        out["lumbar_extension_mean_deg"] = _metric(lumbar.mean() * _RAD, "deg", kind, "lumbar_extension_mean_deg")
        out["lumbar_extension_min_deg"] = _metric(lumbar.min() * _RAD, "deg", kind, "lumbar_extension_min_deg")
        out["lumbar_extension_range_deg"] = _metric((lumbar.max() - lumbar.min()) * _RAD, "deg", kind,
                                                    "lumbar_extension_range_deg")

    # ---- against the reference (captured / base) motion -------------------------------------------
    ref_names = ("lumbar_extension_reference_mean_deg", "lumbar_extension_from_reference_mean_max_deg",
                 "lumbar_extension_vs_reference_max_deg", "torso_forward_lean_vs_reference_max_deg")
    if reference_q is None:
        for name in ref_names:
            out[name] = _absent("deg", "no reference_q given", kind, name)
        ref = None
    else:
        model.check_q(reference_q, "reference_q")
        ref = reference_q.detach().to(dtype=dtype, device=device)
        if ref.dim() != 2:
            raise MotionError(f"naturalness: reference_q must be (T_ref, {model.n_q}), got {tuple(ref.shape)}")
        same = ref.shape[0] == T
        why = f"reference_q has {ref.shape[0]} frames, q {T}: no frame-by-frame comparison"
        if lumbar is None:
            for name in ref_names[:3]:
                out[name] = _absent("deg", "model has no lumbar_extension coordinate", kind, name)
        else:
            lref = ref[:, idx["lumbar_extension"]]
            out[ref_names[0]] = _metric(lref.mean() * _RAD, "deg", kind, ref_names[0])
            out[ref_names[1]] = _metric((lumbar - lref.mean()).abs().max() * _RAD, "deg", kind, ref_names[1])
            out[ref_names[2]] = (_metric((lumbar - lref).abs().max() * _RAD, "deg", kind, ref_names[2]) if same
                                 else _absent("deg", why, kind, ref_names[2]))
        if lean is not None and same:
            rk = model.kinematics(ref)
            raxis = rk.R[:, model.body_index[torso], :, 1]
            rfwd = _horizontal(rk.R[:, model.body_index[pelvis], :, 0], up)
            rlean = torch.atan2((raxis * rfwd).sum(-1), raxis @ up) * _RAD
            out[ref_names[3]] = _metric((lean - rlean).abs().max(), "deg", kind, ref_names[3])
        else:
            out[ref_names[3]] = _absent("deg", why if lean is not None else "no torso forward lean", kind, ref_names[3])

    # ---- joint angles: peaks, limits ---------------------------------------------------------------
    for s in _SIDES:
        for name, coord, sign in ((f"hip_flexion_{s}_peak_deg", f"hip_flexion_{s}", 1.0),
                                  (f"knee_flexion_{s}_peak_deg", f"knee_angle_{s}", None),
                                  (f"ankle_dorsiflexion_{s}_peak_deg", f"ankle_angle_{s}", 1.0),
                                  (f"ankle_plantarflexion_{s}_peak_deg", f"ankle_angle_{s}", -1.0)):
            v = coordinate(coord)
            if v is None:
                out[name] = _absent("deg", f"model has no {coord} coordinate", kind, name)
                continue
            sign = _knee_sign(model, coord) if sign is None else sign
            out[name] = _metric((sign * v).max() * _RAD, "deg", kind, name)

    out["at_limit_fraction_max"] = _at_limit(model, q, math.radians(limit_tolerance_deg), kind)

    # ---- effort ------------------------------------------------------------------------------------
    if activations is None:
        out["effort_mean_a2"] = _absent("1", "no activations given", kind, "effort_mean_a2")
    else:
        a = torch.as_tensor(activations, dtype=dtype, device=device)
        if a.dim() != 2 or a.shape[0] != T:
            raise MotionError(f"naturalness: activations must be (T={T}, M), got {tuple(a.shape)}")
        out["effort_mean_a2"] = _metric(a.pow(2).mean(), "1", kind, "effort_mean_a2")

    # ---- gait --------------------------------------------------------------------------------------
    out.update(_gait(model, t, p, contact, contact_foot, forward_ground, n, pelvis, ground_velocity, kind))
    out.update(_knee_in_swing(model, q, contact, contact_foot, kind))

    # ---- kick --------------------------------------------------------------------------------------
    if kind == "kick":
        out.update(_kick(model, t, q, p, ref, n, ground_height, kind))
    return out


def _knee_sign(model, coord: str) -> float:
    """+1 if the knee coordinate is positive in flexion, -1 if negative: its larger range side."""
    i = model.coordinate_index[coord]
    lo, hi = float(model.range_lo[i]), float(model.range_hi[i])
    return -1.0 if abs(lo) > abs(hi) else 1.0


def _at_limit(model, q: torch.Tensor, tol: float, kind) -> dict:
    """The largest fraction of frames any rotational coordinate with a finite range spends within
    ``tol`` (rad) of a limit; ``by_coordinate`` lists the non-zero ones."""
    rot = [i for i, c in enumerate(model.spec.coordinates) if c.motion_type == "rotational"
           and math.isfinite(c.range[0]) and math.isfinite(c.range[1]) and not c.locked]
    if not rot:
        return _absent("fraction", "model has no rotational coordinate with a finite range", kind, "at_limit_fraction_max")
    i = torch.tensor(rot, device=q.device)
    v, lo, hi = q[:, i], model.range_lo[i].to(q), model.range_hi[i].to(q)
    frac = ((v <= lo + tol) | (v >= hi - tol)).to(q.dtype).mean(0)
    k = int(frac.argmax())
    by = {model.coordinate_names[rot[j]]: float(f) for j, f in enumerate(frac.tolist()) if f > 0}
    return _metric(frac[k], "fraction", kind, "at_limit_fraction_max",
                   coordinate=model.coordinate_names[rot[k]], by_coordinate=by)


def _gait(model, t, p, contact, foot, forward, n, pelvis, ground_velocity, kind) -> dict:
    names = {"stance_r_pct": "%", "stance_l_pct": "%", "stance_asymmetry_pp": "pp", "cadence_steps_per_min": "1/min",
             "step_length_m": "m", "walking_speed_m_s": "m/s"}
    if contact is None or foot is None:
        return {k: _absent(u, "no contact schedule given", kind, k) for k, u in names.items()}
    contact = torch.as_tensor(contact, device=t.device).bool()
    foot = torch.as_tensor(foot, device=t.device).long().reshape(-1)
    T = t.shape[0]
    if contact.shape != (T, foot.shape[0]):
        raise MotionError(f"naturalness: contact must be (T={T}, K={foot.shape[0]}) for contact_foot (K,), "
                          f"got {tuple(contact.shape)}")
    on = _foot_on(contact, foot)
    feet = [_first_body(model, _FOOT, s) for s in _SIDES]
    out: dict[str, dict] = {}

    stance = []
    for k, s in enumerate(_SIDES):
        strikes, offs = _events(on[:, k])
        fractions = []
        for a, b in zip(strikes, strikes[1:]):
            off = next((o for o in offs if a < o <= b), None)
            if off is not None:
                fractions.append(float((t[off] - t[a]) / (t[b] - t[a])))
        name = f"stance_{s}_pct"
        if fractions:
            stance.append(100.0 * sum(fractions) / len(fractions))
            out[name] = _metric(stance[-1], "%", kind, name, cycles=len(fractions))
        else:
            stance.append(None)
            out[name] = _absent("%", f"no whole gait cycle of the {'right' if k == 0 else 'left'} foot in the window",
                                kind, name)
    out["stance_asymmetry_pp"] = (_metric(stance[0] - stance[1], "pp", kind, "stance_asymmetry_pp")
                                  if None not in stance else _absent("pp", "a foot has no whole gait cycle", kind))

    strikes = sorted((f, k) for k in (0, 1) for f in _events(on[:, k])[0])
    if len(strikes) >= 2:
        st = t[torch.tensor([f for f, _ in strikes], device=t.device)]
        out["cadence_steps_per_min"] = _metric(60.0 / (st[1:] - st[:-1]).mean(), "1/min", kind,
                                               "cadence_steps_per_min", steps=len(strikes) - 1)
    else:
        out["cadence_steps_per_min"] = _absent("1/min", "fewer than two foot strikes in the window", kind)

    if None in feet or forward is None:
        for k in ("step_length_m", "walking_speed_m_s"):
            out[k] = _absent(names[k], "model lacks a pelvis or a foot body (calcn/foot/talus) on each side", kind, k)
        return out
    heel = p[:, [model.body_index[b] for b in feet]]                                # (T, 2, 3)
    lengths = [float(((heel[f, k] - heel[f, 1 - k]) * forward[f]).sum()) for f, k in strikes if bool(on[f, 1 - k])]
    out["step_length_m"] = (_metric(sum(lengths) / len(lengths), "m", kind, "step_length_m", steps=len(lengths))
                            if lengths else _absent("m", "no foot strike with the other foot on the ground", kind))

    v = torch.gradient(p[:, model.body_index[pelvis]], spacing=(t,), dim=0)[0]       # (T, 3)
    if ground_velocity is None:
        vf = torch.gradient(heel, spacing=(t,), dim=0)[0]                           # (T, 2, 3)
        if not bool(on.any()):
            out["walking_speed_m_s"] = _absent("m/s", "no foot on the ground to estimate the ground velocity", kind)
            return out
        belt = vf[on].median(0).values
        estimated = True
    else:
        belt = torch.as_tensor(ground_velocity, dtype=t.dtype, device=t.device).reshape(3)
        estimated = False
    rel = (v - belt).mean(0)
    rel = rel - (rel @ n) * n
    out["walking_speed_m_s"] = _metric(rel.norm(), "m/s", kind, "walking_speed_m_s",
                                       ground_velocity=[float(x) for x in belt],
                                       ground_velocity_estimated=estimated)
    return out


def _knee_in_swing(model, q, contact, foot, kind) -> dict:
    out = {}
    for k, s in enumerate(_SIDES):
        name, coord = f"knee_flexion_{s}_swing_peak_deg", f"knee_angle_{s}"
        if coord not in model.coordinate_index:
            out[name] = _absent("deg", f"model has no {coord} coordinate", kind, name)
            continue
        if contact is None or foot is None:
            out[name] = _absent("deg", "no contact schedule given", kind, name)
            continue
        swing = ~_foot_on(torch.as_tensor(contact, device=q.device).bool(),
                          torch.as_tensor(foot, device=q.device).long().reshape(-1))[:, k]
        if not bool(swing.any()):
            out[name] = _absent("deg", f"the {'right' if k == 0 else 'left'} foot never leaves the ground", kind, name)
            continue
        v = _knee_sign(model, coord) * q[swing, model.coordinate_index[coord]]
        out[name] = _metric(v.max() * _RAD, "deg", kind, name)
    return out


def _kick(model, t, q, p, ref, n, ground_height, kind) -> dict:
    names = {"kicking_side": "", "ball_contact_time_s": "s", "kick_foot_peak_speed_m_s": "m/s",
             "support_knee_flexion_at_contact_deg": "deg", "kicking_knee_flexion_at_contact_deg": "deg",
             "kick_height_m": "m", "non_kicking_joints_rms_vs_reference_max_deg": "deg"}
    toes = [_first_body(model, _TOES, s) for s in _SIDES]
    if None in toes:
        return {k: _absent(u, "model has no toes_r/toes_l bodies", kind, k) for k, u in names.items()}
    x = p[:, [model.body_index[b] for b in toes]]                                   # (T, 2, 3)
    speed = torch.gradient(x, spacing=(t,), dim=0)[0].norm(dim=-1)                   # (T, 2)
    k = int(speed.max(0).values.argmax())
    s, o = _SIDES[k], _SIDES[1 - k]
    f = int(speed[:, k].argmax())
    out = {"kicking_side": _metric("right" if k == 0 else "left", "", kind, "kicking_side"),
           "ball_contact_time_s": _metric(t[f], "s", kind, "ball_contact_time_s", frame=f),
           "kick_foot_peak_speed_m_s": _metric(speed[f, k], "m/s", kind, "kick_foot_peak_speed_m_s")}
    for name, side in (("support_knee_flexion_at_contact_deg", o), ("kicking_knee_flexion_at_contact_deg", s)):
        coord = f"knee_angle_{side}"
        out[name] = (_metric(_knee_sign(model, coord) * q[f, model.coordinate_index[coord]] * _RAD, "deg", kind, name)
                     if coord in model.coordinate_index else _absent("deg", f"model has no {coord}", kind, name))
    h = (x[:, k] @ n) - ground_height
    out["kick_height_m"] = _metric(h.max(), "m", kind, "kick_height_m", frame=int(h.argmax()))
    name = "non_kicking_joints_rms_vs_reference_max_deg"
    if ref is None or ref.shape[0] != q.shape[0]:
        out[name] = _absent("deg", "no reference_q with the motion's frames", kind, name)
    else:
        others = [i for i, c in enumerate(model.spec.coordinates)
                  if c.motion_type == "rotational" and not c.name.endswith(f"_{s}")]
        rms = (q[:, others] - ref[:, others]).pow(2).mean(0).sqrt() * _RAD
        j = int(rms.argmax())
        out[name] = _metric(rms[j], "deg", kind, name, coordinate=model.coordinate_names[others[j]])
    return out
