"""Physical-plausibility metrics of motions, as motion-generation papers report them.

On joint positions ``(..., T, J, 3)`` (metres, **Y up**, the ground at ``ground`` m; SMPL-22 order
for the foot and root indices, :data:`~torchmsk.adapters.skeletons.SMPL22`), each metric one value
per motion ``(...,)``:

- :func:`penetration`, :func:`floating`, :func:`skate`, :func:`phys_err` — PhysDiff (Yuan et al.,
  ICCV 2023, §5 and its evaluation as in UHC, Luo et al. 2021, ``uhc/smpllib/smpl_eval.py``), mm:
  *Penetrate* the depth of the lowest point below the ground, *Float* the height of the lowest
  point above the ground (both 0 within a 5 mm tolerance; means over frames), *Skate* the average
  horizontal displacement of the foot joints in contact in two adjacent frames (mean over frame
  pairs), *Phys-Err* their sum. PhysDiff measures Penetrate/Float on SMPL mesh vertices; on joints
  the lowest joint stands in (a toe joint is a few cm above the sole, so Float reads higher), and
  "contact" for Skate is a foot joint below ``contact_height`` (GMD's 5 cm).
- :func:`skating_ratio` — GMD (Karunratanakul et al., ICCV 2023, ``calculate_skating_ratio``):
  the share of frame pairs in which a foot joint (10, 11) is below 5 cm in both frames and moves
  horizontally faster than 0.5 m/s, both in that pair and in its 5-frame running mean.
- :func:`pfc` — EDGE's Physical Foot Contact score (Tseng et al., CVPR 2023,
  ``calc_physical_score``): mean over frames of a_root/max(a_root) · min(v_left ankle, v_left toe)
  · min(v_right ankle, v_right toe), root acceleration with its upward part clamped at ≥ 0, foot
  speeds horizontal displacements per frame; ×10⁴ as EDGE reports it.
- :func:`zmp_outside` — HUMOS's dynamic stability (Tripathi et al., ECCV 2024): the zero-moment point
  of the centre of mass (cart-table model on flat ground, p_zmp = c_h − c_y c̈_h / (c̈_y + g))
  (the vertical acceleration floored at −0.9 g) against the base of support (the convex hull of
  the feet in contact); share of supported
  frames with the ZMP outside (%) and its mean distance outside (mm). On joints the centre of
  mass is the segment-mass average of de Leva's (1996) segments on the SMPL joints and each foot
  in contact a 9 cm wide sole from 35 % of the ankle–toe length behind the ankle to 35 % ahead of
  the toe joint (HUMOS uses the SMPL mesh).

On model motions torchmsk's own, from :class:`~torchmsk.PhysiologicalLoss` ``(return_parts=True)``
(:func:`model_metrics`): τ_ext RMS (N·m/kg), share of infeasible frames (‖τ_ext‖ > 1 N·m), muscle
effort (mean a²), balance violation RMS (N·m/kg), and the ZMP outside the support polygon.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..dynamics.support import closest_point_in_hull
from ..errors import ConfigError, MotionError

__all__ = ["penetration", "floating", "skate", "phys_err", "skating_ratio", "pfc", "zmp_outside",
           "joint_metrics", "model_metrics", "center_of_mass", "JOINT_METRICS", "MODEL_METRICS"]

FEET = (10, 11)                 # SMPL left/right foot (toe-base) joints
ANKLES_AND_TOES = (7, 10, 8, 11)
GRAVITY = 9.81

# de Leva (1996) segment mass fractions (male), each on the SMPL joints its endpoints are (the
# segment's centre of mass at their midpoint); trunk split at spine3, head on neck→head
SEGMENTS = (  # (proximal, distal, mass fraction)
    (0, 9, 0.4346), (12, 15, 0.0694),
    (16, 18, 0.0271), (17, 19, 0.0271), (18, 20, 0.0162 + 0.0061), (19, 21, 0.0162 + 0.0061),
    (1, 4, 0.1416), (2, 5, 0.1416), (4, 7, 0.0433), (5, 8, 0.0433), (7, 10, 0.0137), (8, 11, 0.0137))


def _check(j: torch.Tensor, need: int = 22) -> None:
    if not isinstance(j, torch.Tensor) or j.dim() < 3 or j.shape[-1] != 3 or j.shape[-2] < need:
        shape = tuple(j.shape) if isinstance(j, torch.Tensor) else type(j).__name__
        raise MotionError(f"joint positions must be a (..., T, J>={need}, 3) tensor, got {shape}")
    if j.shape[-3] < 3:
        raise MotionError(f"joint positions have {j.shape[-3]} frames; the metrics need at least 3")
    if not torch.isfinite(j).all():
        idx = (~torch.isfinite(j)).nonzero()[0].tolist()
        raise MotionError(f"joint positions have NaN/inf values (first at index {tuple(idx)})")


def _heights(j: torch.Tensor, ground) -> torch.Tensor:
    """Heights above the ground ``(..., T, J)``; ``ground="auto"``: each motion's typical support
    level, the median over frames of its lowest joint (joints sit a few cm above the soles, so the
    lab's floor is not their floor; HumanML3D's floor, its clip's lowest joint at y = 0, is
    ``ground=0``)."""
    y = j[..., 1]
    if ground == "auto":
        return y - y.amin(-1).median(-1).values[..., None, None]
    if not isinstance(ground, (int, float)):
        raise ConfigError(f"ground must be a height (m) or 'auto', got {ground!r}")
    return y - ground


def penetration(j: torch.Tensor, ground=0.0, tolerance: float = 0.005) -> torch.Tensor:
    """PhysDiff's Penetrate (mm) ``(...,)`` of points ``(..., T, J, 3)``: per frame the depth of the
    lowest point where it is more than ``tolerance`` below the ground, else 0; mean over frames."""
    low = _heights(j, ground).amin(-1)
    return torch.where(low < -tolerance, -low, torch.zeros_like(low)).mean(-1) * 1000.0


def floating(j: torch.Tensor, ground=0.0, tolerance: float = 0.005) -> torch.Tensor:
    """PhysDiff's Float (mm) ``(...,)``: per frame the height of the lowest point above the ground
    where it is more than ``tolerance`` above it, else 0; mean over frames."""
    h = _heights(j, ground)
    low = torch.where(h > 0, h, torch.full_like(h, torch.inf)).amin(-1)
    return torch.where(torch.isfinite(low) & (low > tolerance), low, torch.zeros_like(low)).mean(-1) * 1000.0


def skate(j: torch.Tensor, ground=0.0, contact_height: float = 0.05, feet=FEET) -> torch.Tensor:
    """PhysDiff's Skate (mm) ``(...,)``: per pair of adjacent frames the mean horizontal displacement
    of the foot joints below ``contact_height`` in both (0 where none is), mean over pairs."""
    h = _heights(j, ground)[..., list(feet)]
    x = j[..., list(feet), :]
    on = (h[..., :-1, :] < contact_height) & (h[..., 1:, :] < contact_height)        # (..., T-1, F)
    d = (x[..., 1:, :, :] - x[..., :-1, :, :])[..., [0, 2]].norm(dim=-1)
    n = on.sum(-1)
    per = torch.where(n > 0, (d * on).sum(-1) / n.clamp(min=1), torch.zeros_like(d[..., 0]))
    return per.mean(-1) * 1000.0


def phys_err(j: torch.Tensor, ground=0.0, tolerance: float = 0.005, contact_height: float = 0.05
             ) -> torch.Tensor:
    """PhysDiff's Phys-Err (mm) ``(...,)``: Penetrate + Float + Skate."""
    return (penetration(j, ground, tolerance) + floating(j, ground, tolerance)
            + skate(j, ground, contact_height))


def skating_ratio(j: torch.Tensor, fps: float = 20.0, ground=0.0, height: float = 0.05,
                  speed: float = 0.5, window: int = 5, feet=FEET) -> torch.Tensor:
    """GMD's skating ratio ``(...,)`` in [0, 1] (module doc): ``scipy.ndimage.uniform_filter1d``'s
    zero-padded centred mean over ``window`` frame pairs for the running speed."""
    h = _heights(j, ground)[..., list(feet)]
    x = j[..., list(feet), :]
    v = (x[..., 1:, :, :] - x[..., :-1, :, :])[..., [0, 2]].norm(dim=-1) * fps         # (..., T-1, F)
    lead = v.shape[:-2]
    flat = v.transpose(-1, -2).reshape(-1, 1, v.shape[-2])
    left = (window - 1) // 2 if window % 2 else window // 2
    avg = F.avg_pool1d(F.pad(flat, (left, window - 1 - left)), window, stride=1)
    avg = avg.reshape(lead + (v.shape[-1], v.shape[-2])).transpose(-1, -2)
    on = (h[..., :-1, :] < height) & (h[..., 1:, :] < height)
    skating = (on & (v > speed) & (avg > speed)).any(-1)
    return skating.to(j.dtype).mean(-1)


def pfc(j: torch.Tensor, fps: float = 20.0) -> torch.Tensor:
    """EDGE's Physical Foot Contact score ×10⁴ ``(...,)`` (module doc; 0 for a motion whose root
    does not accelerate)."""
    root = j[..., 0, :] * fps
    a = (root[..., 2:, :] - 2 * root[..., 1:-1, :] + root[..., :-2, :]) * fps           # (..., T-2, 3)
    a = torch.stack([a[..., 0], a[..., 1].clamp(min=0), a[..., 2]], -1).norm(dim=-1)
    a = a / a.amax(-1, keepdim=True).clamp(min=1e-12)
    feet = j[..., list(ANKLES_AND_TOES), :]
    v = (feet[..., 2:, :, :] - feet[..., 1:-1, :, :])[..., [0, 2]].norm(dim=-1)         # (..., T-2, 4)
    left = torch.minimum(v[..., 0], v[..., 1])
    right = torch.minimum(v[..., 2], v[..., 3])
    return (left * right * a).mean(-1) * 1e4


def center_of_mass(j: torch.Tensor) -> torch.Tensor:
    """Whole-body centre of mass ``(..., T, 3)`` of SMPL-22 joints by de Leva's segment masses
    (:data:`SEGMENTS`), normalised to the fractions' sum."""
    p = torch.tensor([s[0] for s in SEGMENTS], device=j.device)
    d = torch.tensor([s[1] for s in SEGMENTS], device=j.device)
    m = j.new_tensor([s[2] for s in SEGMENTS])
    mid = 0.5 * (j[..., p, :] + j[..., d, :])
    return (mid * m[:, None]).sum(-2) / m.sum()


def _soles(j: torch.Tensor, h: torch.Tensor, contact_height: float, half_width: float = 0.045,
           reach: float = 0.35) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-plane corners ``(..., T, 8, 2)`` (x, z) of both soles and their contact mask."""
    corners, mask = [], []
    for ankle, toe in ((7, 10), (8, 11)):
        a, t = j[..., ankle, :][..., [0, 2]], j[..., toe, :][..., [0, 2]]
        d = t - a
        n = torch.stack([-d[..., 1], d[..., 0]], -1)
        n = half_width * n / n.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        heel, tip = a - reach * d, t + reach * d
        corners += [heel + n, heel - n, tip + n, tip - n]
        on_heel, on_toe = h[..., ankle] < contact_height + 0.05, h[..., toe] < contact_height
        mask += [on_heel, on_heel, on_toe, on_toe]
    return torch.stack(corners, -2), torch.stack(mask, -1)


def zmp_outside(j: torch.Tensor, fps: float = 20.0, ground=0.0, contact_height: float = 0.05
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """HUMOS-style ZMP outside the base of support on SMPL-22 joints (module doc): ``(share of
    supported frames with the ZMP outside in %, mean distance outside in mm over supported frames)``,
    each ``(...,)``. A toe joint is in contact below ``contact_height``, an ankle 5 cm higher."""
    h = _heights(j, ground)
    c = center_of_mass(j)
    acc = torch.zeros_like(c)
    acc[..., 1:-1, :] = (c[..., 2:, :] - 2 * c[..., 1:-1, :] + c[..., :-2, :]) * fps * fps
    acc[..., 0, :], acc[..., -1, :] = acc[..., 1, :], acc[..., -2, :]
    c_h = c[..., 1] - (j[..., 1] - h)[..., 0]                     # COM height above the ground
    # the ground pushes with at least a tenth of the body weight (where the motion asks for less
    # the cart-table ZMP runs off to infinity)
    denom = (acc[..., 1] + GRAVITY).clamp(min=0.1 * GRAVITY)
    zmp = c[..., [0, 2]] - (c_h / denom)[..., None] * acc[..., [0, 2]]
    pts, mask = _soles(j, h, contact_height)
    support = mask.any(-1)
    hull = torch.where(support[..., None], mask, torch.ones_like(mask))
    near, inside = closest_point_in_hull(zmp, pts, hull)
    dist = (zmp - near).norm(dim=-1) * support
    outside = (~inside) & support
    n = support.sum(-1).clamp(min=1).to(j.dtype)
    return 100.0 * outside.sum(-1).to(j.dtype) / n, 1000.0 * dist.sum(-1) / n


JOINT_METRICS = ("penetrate_mm", "float_mm", "skate_mm", "phys_err_mm", "skating_ratio", "pfc",
                 "zmp_outside_pct", "zmp_distance_mm")


def joint_metrics(j: torch.Tensor, fps: float = 20.0, ground=0.0) -> dict[str, torch.Tensor]:
    """Every joint-position metric of SMPL-22 motions ``(..., T, 22, 3)`` (Y up, metres), each
    ``(...,)``: :data:`JOINT_METRICS`."""
    _check(j)
    if not (isinstance(fps, (int, float)) and fps > 0):
        raise ConfigError(f"fps must be a positive number, got {fps!r}")
    pen, flo, sk = penetration(j, ground), floating(j, ground), skate(j, ground)
    zo, zd = zmp_outside(j, fps, ground)
    return {"penetrate_mm": pen, "float_mm": flo, "skate_mm": sk, "phys_err_mm": pen + flo + sk,
            "skating_ratio": skating_ratio(j, fps, ground), "pfc": pfc(j, fps),
            "zmp_outside_pct": zo, "zmp_distance_mm": zd}


MODEL_METRICS = ("tau_ext_rms_Nm_kg", "infeasible_share", "effort", "balance_rms_Nm_kg",
                 "model_zmp_outside_pct", "model_zmp_distance_mm")


def model_metrics(parts, mass: float, infeasible_Nm: float = 1.0, lengths=None) -> dict[str, torch.Tensor]:
    """torchmsk's own metrics ``(B,)`` from :class:`~torchmsk.loss.LossParts` of a batch of model
    motions (``PhysiologicalLoss(..., return_parts=True)``; ``mass`` the model's, kg):
    :data:`MODEL_METRICS` — τ_ext RMS and balance RMS over frames (N·m/kg), the share of frames
    with ‖τ_ext‖ > ``infeasible_Nm``, muscle effort (mean over frames and muscles of a²), the
    share of supported frames with the ZMP outside the support polygon (%) and its mean distance
    outside (mm). ``lengths`` (B,): parts of a padded batch (the loss's ``lengths``, its padded
    frames zero): the means are over each motion's own frames."""
    tau = parts.tau_ext.detach().clamp(min=0)
    support = parts.support
    n = support.sum(-1).clamp(min=1).to(tau.dtype)
    outside = (parts.zmp_distance > 1e-9) & support
    frames = (torch.full(tau.shape[:-1], tau.shape[-1], dtype=tau.dtype, device=tau.device) if lengths is None
              else torch.as_tensor(lengths, device=tau.device).to(tau.dtype))

    def mean(v):                                                # over each motion's own frames
        return v.sum(-1) / frames
    return {"tau_ext_rms_Nm_kg": mean(tau).sqrt(),
            "infeasible_share": mean((tau.sqrt() * mass > infeasible_Nm).to(tau.dtype)),
            "effort": mean(parts.effort),
            "balance_rms_Nm_kg": mean(parts.balance.detach()).sqrt(),
            "model_zmp_outside_pct": 100.0 * outside.sum(-1).to(tau.dtype) / n,
            "model_zmp_distance_mm": 1000.0 * parts.zmp_distance.sum(-1) / n}
