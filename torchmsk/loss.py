"""PhysiologicalLoss: the paper's feasibility measure as a differentiable loss for motion models.

For a batch of motions q ``(B, T, n_q)`` (model coordinates, radians / metres, sampled at ``fps``)
it returns, per sample, the mean over frames of

    w_tau ‖τ_ext‖² + w_balance ‖s‖² + w_pull ‖0.1 m · f_pull‖²          (paper eq. 11, per frame)
  + w_limits ‖range violation‖² + w_skate ‖contact-point slip‖² + w_penetration ‖depth‖²

with τ_ext the torque no muscle can make (Hill bounds, eq. 7, and the §7 QP), s the balance
violation τ+ (eq. 8) from the zero-moment point and the support polygon, f_pull the ground force
that would have to pull. Torques are divided by the body mass (N·m/kg) so that the weights are
comparable across subjects; lengths are in metres and speeds in m/s.

Derivatives: q̇ and q̈ by second-order finite differences on the frame grid (central inside,
one-sided second-order at the first and last frame) — local, exact for quadratics, and what a
per-frame network output implies. Noisy outputs make noisy accelerations: smooth them (or train
with the loss, which penalises the torques they imply).

Contact: per frame and contact point, either given (``contact`` (B, T, K) bool) or detected from
the motion: height above the ground plane below ``height_threshold`` and speed below
``speed_threshold`` (not differentiable: contact is a label, the forces are what is optimised).

Everything is batched over B×T at once (frames are independent given q, q̇, q̈), runs on any
device and dtype the model is moved to, and is differentiable end to end.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .adapters.padding import check_lengths, hold, valid_frames
from .dynamics.contact import GroundContact, GroundPlane
from .errors import ConfigError, MotionError
from .model.guards import check_coordinates
from .muscle.hill import HillMuscles, model_family, select_muscles
from .optim.feasibility import ACTUATOR_CAP, PULL_LEVER, Feasibility, select_actuators

__all__ = ["PhysiologicalLoss", "JointsLoss", "LossParts", "finite_differences", "model_family"]

ZMP_CAP = 1.0       # m, the largest ZMP distance outside the support polygon LossParts reports

DEFAULT_WEIGHTS = {"tau_ext": 1.0, "balance": 1.0, "pull": 1.0, "limits": 100.0, "skate": 1.0,
                   "penetration": 100.0}


# the curve family of each OpenSim muscle class; classes without curves of their own
# (RigidTendonMuscle) take the smooth De Groote family
def finite_differences(q: torch.Tensor, dt: float, lengths: torch.Tensor | None = None
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """q̇, q̈ of ``q (..., T, n)`` on a uniform grid: second-order central differences inside,
    second-order one-sided ones at both ends. T >= 3.

    With ``lengths`` (B,) (``q (B, T, n)``, sample b in its first ``lengths[b]`` frames,
    :mod:`torchmsk.adapters.padding`) each sample's last frame is its own end (one-sided
    differences over its frames only) and the padded frames get zero."""
    T = q.shape[-2]
    if T < 3:
        raise MotionError(f"finite differences need at least 3 frames, got {T}")
    d1 = torch.empty_like(q)
    d1[..., 1:-1, :] = (q[..., 2:, :] - q[..., :-2, :]) / (2 * dt)
    d1[..., 0, :] = (-3 * q[..., 0, :] + 4 * q[..., 1, :] - q[..., 2, :]) / (2 * dt)
    d1[..., -1, :] = (3 * q[..., -1, :] - 4 * q[..., -2, :] + q[..., -3, :]) / (2 * dt)
    d2 = torch.empty_like(q)
    d2[..., 1:-1, :] = (q[..., 2:, :] - 2 * q[..., 1:-1, :] + q[..., :-2, :]) / (dt * dt)
    if T >= 4:
        d2[..., 0, :] = (2 * q[..., 0, :] - 5 * q[..., 1, :] + 4 * q[..., 2, :] - q[..., 3, :]) / (dt * dt)
        d2[..., -1, :] = (2 * q[..., -1, :] - 5 * q[..., -2, :] + 4 * q[..., -3, :] - q[..., -4, :]) / (dt * dt)
    else:
        d2[..., 0, :] = d2[..., 1, :]
        d2[..., -1, :] = d2[..., 1, :]
    if lengths is None:
        return d1, d2
    B, n = q.shape[0], q.shape[-1]
    last = lengths - 1                                                        # (B,)

    def at(k):                       # frame last − k of each sample (clamped to frame 0), (B, n)
        return q.gather(1, (last - k).clamp_min(0).reshape(B, 1, 1).expand(B, 1, n))[:, 0]
    q0, q1, q2, q3 = at(0), at(1), at(2), at(3)
    short = (lengths < 4)[:, None]                       # 3 frames: q̈ constant, the central one
    end1 = (3 * q0 - 4 * q1 + q2) / (2 * dt)
    end2 = torch.where(short, (q0 - 2 * q1 + q2), (2 * q0 - 5 * q1 + 4 * q2 - q3)) / (dt * dt)
    first2 = torch.where(short, d2[:, 1], d2[:, 0])
    t = torch.arange(T, device=q.device)[None, :, None]
    d2 = torch.cat([first2[:, None], d2[:, 1:]], 1)
    end = t == last[:, None, None]
    inside = t < last[:, None, None]
    d1 = torch.where(end, end1[:, None], torch.where(inside, d1, torch.zeros_like(d1)))
    d2 = torch.where(end, end2[:, None], torch.where(inside, d2, torch.zeros_like(d2)))
    return d1, d2


@dataclass
class LossParts:
    """Per-frame parts of the loss, each ``(B, T)`` (before weighting)."""
    tau_ext: torch.Tensor        # ‖τ_ext‖² / m², (N·m/kg)² (with regularisation: 2V / m²)
    balance: torch.Tensor        # ‖s‖² / m²
    pull: torch.Tensor           # ‖0.1 m · pulling force‖² / m²
    limits: torch.Tensor         # ‖coordinate range violation‖² (rad², m²)
    skate: torch.Tensor          # Σ over contact points in contact of their slip speed² (m²/s²)
    penetration: torch.Tensor    # Σ over contact points of (depth below ground)² (m²)
    contact: torch.Tensor        # (B, T, K) bool: the contact used
    # diagnostics (not in the loss): mean over muscles of a², a = (f − f_min)/(f_max − f_min) from
    # the QP's forces (the activation itself with rigid tendons); the ZMP's distance outside the
    # support polygon (m, 0 inside or in flight; at most ZMP_CAP: where the motion asks the ground
    # for almost no normal force the ZMP runs off to infinity); frames with support (any contact
    # point in contact)
    effort: torch.Tensor | None = None
    zmp_distance: torch.Tensor | None = None
    support: torch.Tensor | None = None


class PhysiologicalLoss(nn.Module):
    """The paper's feasibility measure as a loss.

    Args:
        model: a :class:`torchmsk.Model` (move it with ``.to(device, dtype)`` first).
        family: muscle curve family (``degroote2016``, ``thelen2003``, ``millard2012``), or
            ``"model"`` (default): the model's own muscle class's (:func:`model_family`).
        tendon: ``"rigid"`` (default: fast, no equilibrium iterations) or ``"elastic"``.
        passive: include the passive fibre force in the muscle force bounds; default: only with
            elastic tendons. A rigid tendon puts all of a musculotendon's stretch into its fibres
            and so stretches long-tendon fibres (soleus, gastrocnemii) into passive forces no
            muscle has: the defaults (model's curves, rigid tendon, no passive force) are OpenSim
            static optimisation's muscle model. On the real subject01 walk (6 Hz, own scaled
            model, six 60-frame windows) τ_ext RMS is 5.86 N·m at the defaults; 86.5 N·m with
            rigid tendons and passive force, 16.1 N·m with rigid tendons on De Groote curves,
            8.11 N·m with elastic tendons and passive force (De Groote; README, "Calibrated on
            real motion", for every shared trial).
        weights: overrides of :data:`DEFAULT_WEIGHTS`.
        gravity: ``(3,)`` (default the model's).
        strength: per-muscle strength factors ``(n_muscles,)`` (fatigue, injury), or a mapping
            ``{"side": "right", "strength": 0.2}`` / ``{"muscles": [...], "strength": ...}``.
        ground_height: the ground plane's height (m along −gravity), or ``"auto"``: per sample, the
            level of its lowest contact points (captured feet rarely touch the lab's exact zero).
        ground_velocity: the ground surface's velocity (3,) (a treadmill belt), or ``"auto"``:
            per sample, the median velocity of its contact points near the ground.
        height_threshold, speed_threshold: contact detection (m, m/s).
        split: double-support split of the ground wrench (``zmp`` or the paper's ``com``).
        regularization: ε (N·m)² of the feasibility QP's Tikhonov term on normalised muscle forces
            (see :class:`~torchmsk.optim.feasibility.Feasibility`). 0 (default) solves the paper's
            QP exactly: where muscles share a moment arm (arm26's triceps heads) and the motion is
            infeasible its minimiser is not unique and the loss has kinks, where the gradient
            returned is one of its Clarke subgradients (as a ReLU's is). ε > 0 (e.g. 1e-4) makes
            the loss continuously differentiable there, at about ten times the QP's cost.
        ground: use the ground model (contact, balance, skate, penetration); ``"auto"``: when the
            model has feet (Delp-style calcn/toes bodies) or ``contact_points`` are given — an arm
            welded to ground has none. ``True`` on a model without feet needs ``contact_points``.
        contact_points: the contact points (:class:`~torchmsk.dynamics.contact.ContactPoint`: body,
            location in the body's frame, foot); default the model's Delp-style feet
            (:func:`~torchmsk.dynamics.contact.default_contact_points`).
        actuators: ideal actuators that share the QP with the muscles
            (:func:`~torchmsk.optim.feasibility.select_actuators`): ``"unmuscled"`` (default) — the
            model's own ideal actuators plus a ±``max_torque`` torque actuator on each actuated
            coordinate no muscle crosses and no actuator drives, so that a full-body model's arms
            and lumbar (Rajagopal2016's own arm/lumbar actuators, Hamner2010's arms) are torque
            driven and only the muscled coordinates are measured; ``"model"`` — the model's own only;
            None — none (every actuated coordinate must be muscle driven: the paper's measure); or
            a list of :class:`~torchmsk.dynamics.actuators.Actuator` (e.g.
            ``read_actuators(FILE)``). gait2392 and arm26 have muscles everywhere and no
            actuators: the default adds none there.
        max_torque: the bound (N·m; N for point actuators) of an infinite control and of the
            unmuscled coordinates' actuators (default
            :data:`~torchmsk.optim.feasibility.ACTUATOR_CAP`, 1000).
        paths: ``"exact"`` (default: the model's path geometry) or a
            :class:`~torchmsk.model.polynomial_paths.PolynomialPaths` fitted around the motions the
            loss will see (``PolynomialPaths.fit(model, around=q_train)``): 1.5–2× faster
            forwards and backwards on CPU (BENCHMARKS.md), within its recorded fit errors
            (``paths.errors``).
        compile: run the hot functions through ``torch.compile`` (:mod:`torchmsk.compiling`:
            the QP's interior-point step, kinematics, inverse dynamics, polynomial paths, rigid
            muscle bounds): about 1.4× faster forwards and backwards on CPU (BENCHMARKS.md) after
            a first call that compiles (about a minute; seconds once inductor's cache holds the
            kernels). Needs inductor's C++ compiler on CPU.
        check: refuse implausible coordinates (:func:`torchmsk.model.guards.check_coordinates`:
            a rotational coordinate beyond 2π or three range widths outside its range, e.g.
            degrees passed as radians) with a MotionError naming sample and frame; one reduction
            per call, skipped inside ``torch.compile``. ``check=False`` turns it off.
    """

    def __init__(self, model, *, family: str = "model", tendon: str = "rigid",
                 passive: bool | None = None, weights: dict | None = None, gravity=None, strength=None, ground_height=0.0,
                 ground_velocity=(0.0, 0.0, 0.0), height_threshold: float = 0.04,
                 speed_threshold: float = 0.6, split: str = "zmp", regularization: float = 0.0,
                 ground="auto", paths="exact", compile: bool = False, check: bool = True,
                 contact_points=None, actuators="unmuscled", max_torque: float = ACTUATOR_CAP):
        super().__init__()
        if model.dtype not in (torch.float32, torch.float64):
            raise ConfigError(f"the loss needs a float32 or float64 model, got {model.dtype} (half precision "
                              f"cannot resolve the muscle equilibrium and the QP): model.to(torch.float32)")
        self.check = check
        unknown = set(weights or {}) - set(DEFAULT_WEIGHTS)
        if unknown:
            raise ConfigError(f"unknown loss weights {sorted(unknown)}; the parts are {sorted(DEFAULT_WEIGHTS)}")
        self.weights = {**DEFAULT_WEIGHTS, **(weights or {})}
        self.model = model
        if tendon not in ("rigid", "elastic"):
            raise ConfigError(f"tendon must be 'rigid' or 'elastic', got {tendon!r}")
        passive = (tendon == "elastic") if passive is None else bool(passive)
        family = model_family(model) if family == "model" else family
        muscles = HillMuscles(model.spec.muscles, family=family, tendon=tendon,
                              passive=passive).to(device=model.device, dtype=model.dtype)
        if strength is not None:
            if isinstance(strength, dict):
                idx = select_muscles(muscles.names, strength.get("muscles"), strength.get("pattern"),
                                     strength.get("side"))
                muscles.set_strength(float(strength.get("strength", 1.0)), idx)
            else:
                muscles.set_strength(torch.as_tensor(strength, dtype=model.dtype, device=model.device))
        g = model.gravity if gravity is None else torch.as_tensor(gravity, dtype=model.dtype, device=model.device)
        up = (-g / g.norm()).tolist()
        if not (ground_height == "auto" or isinstance(ground_height, (int, float))):
            raise ConfigError(f"ground_height must be a number or 'auto', got {ground_height!r}")
        if not (ground_velocity == "auto" or len(ground_velocity) == 3):
            raise ConfigError(f"ground_velocity must be 3 numbers or 'auto', got {ground_velocity!r}")
        self.ground_height, self.ground_velocity = ground_height, ground_velocity
        h0 = 0.0 if ground_height == "auto" else float(ground_height)
        plane = GroundPlane(up, [h0 * u for u in up])
        if ground == "auto":
            ground = contact_points is not None or {"calcn_r", "calcn_l"} <= set(model.body_names)
        contact = (GroundContact(model, points=contact_points, plane=plane, split=split,
                                 height_threshold=height_threshold,
                                 speed_threshold=speed_threshold).to(device=model.device, dtype=model.dtype)
                   if ground else None)
        if isinstance(paths, str) and paths != "exact":
            raise ConfigError(f"paths must be 'exact' or a PolynomialPaths, got {paths!r}")
        if not isinstance(paths, str) and (getattr(paths, "names", None) != list(model.muscle_names)):
            raise ConfigError("paths was fitted for a model with other muscles than this one's")
        if not (isinstance(max_torque, (int, float)) and 0 < max_torque < float("inf")):
            raise ConfigError(f"max_torque must be a positive finite number (N·m), got {max_torque!r}")
        self.feasibility = Feasibility(model, muscles, contact, gravity=g, regularization=regularization,
                                       paths=None if isinstance(paths, str) else paths, compiled=compile,
                                       actuators=select_actuators(model, actuators, bound=max_torque),
                                       max_torque=max_torque)
        m = model
        self._free = ~(m.locked | m.dependent)
        self.mass = float(m.total_mass)

    @property
    def contact(self) -> GroundContact:
        return self.feasibility.contact

    @classmethod
    def from_joints(cls, model, skeleton: str = "smpl22", fps: float = 20.0, up: str = "y", *,
                    iterations: int = 60, tol: float | None = None, hessian: str = "exact",
                    **kwargs) -> "JointsLoss":
        """The loss on joint positions ``(B, T, J, 3)``: :class:`~torchmsk.adapters.joints.JointsToModel`
        (its IK's gradient by the implicit function theorem) then this loss, built with
        ``kwargs`` (``ground_height`` defaults to ``"auto"``: the joints' floor is not the soles')."""
        from .adapters.joints import JointsToModel
        kwargs.setdefault("ground_height", "auto")
        ik = JointsToModel(model, skeleton=skeleton, up=up, fps=fps, iterations=iterations, tol=tol,
                           hessian=hessian)
        return JointsLoss(cls(model, **kwargs), ik, features=False)

    @classmethod
    def from_humanml3d(cls, model, mean=None, std=None, **kwargs) -> "JointsLoss":
        """The loss on HumanML3D features ``(B, T, 263)`` (20 fps, Y up):
        :func:`~torchmsk.adapters.humanml3d.features_to_joints`, then :meth:`from_joints`. With
        ``mean``, ``std`` ``(263,)`` (the dataset's ``Mean.npy``, ``Std.npy``) the input is a
        model's normalised output, de-normalised first as ``x * std + mean``."""
        inner = cls.from_joints(model, skeleton="smpl22", fps=20.0, up="y", **kwargs)
        stats = None
        if (mean is None) != (std is None):
            raise ConfigError("from_humanml3d: give both mean and std (the dataset's Mean.npy, Std.npy) or neither")
        if mean is not None:
            stats = tuple(torch.as_tensor(v, dtype=model.dtype, device=model.device) for v in (mean, std))
            if any(v.shape != (263,) for v in stats):
                raise ConfigError(f"from_humanml3d: mean and std must have 263 values, got "
                                  f"{tuple(stats[0].shape)} and {tuple(stats[1].shape)}")
        return JointsLoss(inner.loss, inner.ik, features=True, stats=stats)

    def _check(self, q: torch.Tensor, fps: float):
        if not isinstance(q, torch.Tensor) or q.dim() != 3:
            raise MotionError("q must be a (B, T, n_q) tensor")
        if q.shape[-1] != self.model.n_q:
            raise MotionError(f"q has {q.shape[-1]} coordinates per frame; model "
                              f"{self.model.spec.name!r} has {self.model.n_q} (in its coordinate order: "
                              f"model.coordinate_names)")
        if not (isinstance(fps, (int, float)) and fps > 0):
            raise ConfigError(f"fps must be a positive number, got {fps!r}")
        if q.shape[0] == 0 or q.shape[1] == 0:
            raise MotionError(f"q is empty ({tuple(q.shape)}): the loss needs at least one sample of 3 frames")
        if q.dtype != self.model.dtype:
            raise MotionError(f"q is {str(q.dtype).removeprefix('torch.')} but the model is "
                              f"{str(self.model.dtype).removeprefix('torch.')}: pass q.to(model.dtype), or move "
                              f"the model (and build the loss) with model.to(dtype)")
        if q.device != self.model.device:
            raise MotionError(f"q is on {q.device} but the model on {self.model.device}: move one of them")
        if not torch.isfinite(q).all():
            b, t = (~torch.isfinite(q)).any(-1).nonzero()[0].tolist()
            raise MotionError(f"q has NaN/inf values (first at sample {b}, frame {t})")
        if self.check:
            check_coordinates(self.model, q, where="PhysiologicalLoss q", warn=False)

    def forward(self, q: torch.Tensor, fps: float, contact: torch.Tensor | None = None,
                return_parts: bool = False, lengths=None):
        """Per-sample losses ``(B,)`` (and :class:`LossParts` with ``return_parts``).

        ``lengths`` (B,): motions of different lengths padded to T — sample b's motion is its
        first ``lengths[b]`` frames (each at least 3); the padded frames, whatever they hold,
        count nowhere: its derivatives end at its own last frame, its floor and belt come from
        its frames, the loss is the mean over them, and every per-frame part (and ``contact``,
        ``support``) is zero there. The losses and parts equal those of each motion alone."""
        if lengths is not None:
            if not isinstance(q, torch.Tensor) or q.dim() != 3:
                raise MotionError("q must be a (B, T, n_q) tensor")
            lengths = check_lengths(lengths, q.shape[0], q.shape[1], q.device)
            q = hold(q, lengths)
        self._check(q, fps)
        B, T, n = q.shape
        dt = 1.0 / float(fps)
        q = self.model.enforce_couplers(q)
        qd, qdd = finite_differences(q, dt, lengths)
        lo, hi = self.model.range_lo, self.model.range_hi
        over = torch.relu(q - hi) + torch.relu(lo - q)
        limits = (over[..., self._free] ** 2).sum(-1)
        valid = None if lengths is None else valid_frames(lengths, T)          # (B, T)
        # the per-frame dynamics on the frames of the motions only: (B, T, ...) ⇄ (frames, ...)
        rows = None if valid is None else valid.flatten().nonzero().squeeze(-1)

        def pick(t):
            t = t.reshape((B * T,) + t.shape[2:])
            return t if rows is None else t.index_select(0, rows)

        def put(v):
            if rows is not None:
                v = v.new_zeros((B * T,) + v.shape[1:]).index_copy(0, rows, v)
            return v.reshape((B, T) + v.shape[1:])
        if self.contact is None:
            terms = self.feasibility(pick(q), pick(qd), pick(qdd), None, warm_start=False)
            zero = torch.zeros_like(limits)
            parts = LossParts(self._tau_ext(terms, put), zero, zero,
                              limits, zero, zero, torch.zeros(B, T, 0, dtype=torch.bool, device=q.device),
                              effort=self._effort(terms, put), zmp_distance=zero,
                              support=torch.zeros(B, T, dtype=torch.bool, device=q.device))
            return self._combine(parts, return_parts, valid, lengths)
        kin = self.feasibility.kinematics(pick(q))
        x = put(self.contact.positions(kin))                                   # (B, T, K, 3)
        v = finite_differences(x.flatten(-2), dt, lengths)[0].reshape(x.shape)
        h = self.contact.plane.height(x)                                     # (B, T, K)
        if self.ground_height == "auto":   # each sample's own floor: its lowest contact points
            hd = h.detach() if valid is None else torch.where(valid[..., None], h.detach(), torch.nan)
            h = h - torch.nanquantile(hd.flatten(-2), 0.02, dim=-1).reshape(B, 1, 1)
        n_up = self.contact.plane.normal
        belt = (v.new_tensor(self.ground_velocity) if self.ground_velocity != "auto" else None)
        if belt is None:
            with torch.no_grad():
                low = h.detach() < self.contact.height_threshold
                low = low if valid is None else low & valid[..., None]
                vv = torch.where(low[..., None], v.detach(), torch.full_like(v, float("nan")))
                belt = vv.flatten(1, 2).nanmedian(dim=1).values.nan_to_num(0.0)[:, None, None, :]
                belt = belt - (belt @ n_up)[..., None] * n_up
        slip = v - belt
        slip = slip - (slip @ n_up)[..., None] * n_up
        if contact is None:
            with torch.no_grad():
                contact = (h < self.contact.height_threshold) & (slip.norm(dim=-1) < self.contact.speed_threshold)
        elif contact.shape != x.shape[:-1] or contact.dtype != torch.bool:
            raise MotionError(f"contact must be a bool tensor of shape {tuple(x.shape[:-1])} "
                              f"(B, T, contact points {self.contact.names})")
        if valid is not None:
            contact = contact & valid[..., None]
        terms = self.feasibility(pick(q), pick(qd), pick(qdd), pick(contact), warm_start=False, kin=kin)
        m2 = self.mass ** 2
        parts = LossParts(
            tau_ext=self._tau_ext(terms, put),
            balance=put((terms.balance.s ** 2).sum(-1)) / m2,
            pull=(PULL_LEVER ** 2) * put((terms.balance.force_residual ** 2).sum(-1)) / m2,
            limits=limits,
            skate=((slip ** 2).sum(-1) * contact.to(q.dtype)).sum(-1),
            penetration=(torch.relu(-h) ** 2).sum(-1),
            contact=contact,
            effort=self._effort(terms, put),
            zmp_distance=put((terms.balance.zmp - terms.balance.cop).detach().norm(dim=-1).clamp(max=ZMP_CAP))
            * contact.any(-1).to(q.dtype),
            support=contact.any(-1))
        return self._combine(parts, return_parts, valid, lengths)

    @staticmethod
    def _effort(terms, put) -> torch.Tensor:
        """Mean a² per frame, ``put`` onto ``(B, T)``."""
        with torch.no_grad():
            span = (terms.f_max - terms.f_min).clamp(min=1e-9)
            a = ((terms.muscle_force - terms.f_min) / span).clamp(0.0, 1.0)
            return put((a ** 2).mean(-1))

    def _tau_ext(self, terms, put) -> torch.Tensor:
        return put(2.0 * terms.qp_value) / self.mass ** 2

    def _combine(self, parts: LossParts, return_parts: bool, valid=None, lengths=None):
        w = self.weights
        if valid is not None:                          # padded frames: every part zero, not averaged
            for k in (*DEFAULT_WEIGHTS, "effort", "zmp_distance"):
                setattr(parts, k, torch.where(valid, getattr(parts, k), torch.zeros_like(getattr(parts, k))))
            parts.support = parts.support & valid
        total = sum(w[k] * getattr(parts, k) for k in DEFAULT_WEIGHTS)
        loss = total.mean(-1) if lengths is None else total.sum(-1) / lengths.to(total.dtype)
        return (loss, parts) if return_parts else loss


class JointsLoss(nn.Module):
    """:class:`PhysiologicalLoss` on joint positions or HumanML3D features (built by
    :meth:`PhysiologicalLoss.from_joints` / :meth:`~PhysiologicalLoss.from_humanml3d`)."""

    def __init__(self, loss: PhysiologicalLoss, ik, features: bool, stats=None):
        super().__init__()
        self.loss, self.ik, self.features, self.stats = loss, ik, features, stats

    def forward(self, x: torch.Tensor, contact: torch.Tensor | None = None, return_parts: bool = False,
                lengths=None):
        """Per-sample losses ``(B,)`` (and :class:`LossParts`) of joints ``(B, T, J, 3)`` or
        features ``(B, T, 263)``; ``lengths`` (B,): padded motions of different lengths (the
        padding counts nowhere: :meth:`PhysiologicalLoss.forward`; each motion's IK on its own
        frames, :meth:`~torchmsk.adapters.joints.JointsToModel.forward`)."""
        if self.features:
            from .adapters.humanml3d import features_to_joints
            if self.stats is not None:
                x = x * self.stats[1] + self.stats[0]
            if lengths is not None and isinstance(x, torch.Tensor) and x.dim() == 3:
                x = hold(x, check_lengths(lengths, x.shape[0], x.shape[1], x.device))
            x = features_to_joints(x)           # causal: a motion's joints do not see its padding
        if x.dim() != 4:
            raise MotionError(f"joint positions must be a (B, T, J, 3) tensor, got {tuple(x.shape)}")
        return self.loss(self.ik(x, lengths=lengths), self.ik.fps, contact=contact,
                         return_parts=return_parts, lengths=lengths)
