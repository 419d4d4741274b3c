"""A model's wrap objects as tensors (the table, their frames) and the parsers of OpenSim's
quadrant and wrapping-method strings."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from ...errors import ModelError
from .common import AXIAL, CYLINDER, ELLIPSOID, HYBRID, _KIND_BY_NAME, MIDPOINT, SPHERE


_QUADRANTS = {
    "-x": (0, -1), "-X": (0, -1),
    "x": (0, 1), "+x": (0, 1), "X": (0, 1), "+X": (0, 1),
    "-y": (1, -1), "-Y": (1, -1),
    "y": (1, 1), "+y": (1, 1), "Y": (1, 1), "+Y": (1, 1),
    "-z": (2, -1), "-Z": (2, -1),
    "z": (2, 1), "+z": (2, 1), "Z": (2, 1), "+Z": (2, 1),
    "all": (-1, 0), "ALL": (-1, 0), "All": (-1, 0), "Unassigned": (-1, 0),
}


def parse_quadrant(text: str) -> tuple[int, int]:
    """OpenSim ``WrapObject`` quadrant string -> ``(axis, sign)``; ``(-1, 0)`` for "all".

    Accepts exactly the spellings of ``WrapObject::extendFinalizeFromProperties``.
    """
    key = text.strip()
    if key not in _QUADRANTS:
        raise ModelError(
            f"WrapObject quadrant '{text}' is not one of OpenSim's quadrants "
            f"(all, x, +x, -x, y, +y, -y, z, +z, -z, any case as OpenSim accepts); "
            "fix the <quadrant> element of the wrap object.")
    return _QUADRANTS[key]


def parse_wrap_method(text: str) -> int:
    """OpenSim ``PathWrap`` ``method`` string -> HYBRID / MIDPOINT / AXIAL."""
    key = text.strip()
    if key in ("hybrid", "Hybrid", "HYBRID", "Unassigned", ""):
        return HYBRID
    if key in ("midpoint", "Midpoint", "MIDPOINT"):
        return MIDPOINT
    if key in ("axial", "Axial", "AXIAL"):
        return AXIAL
    raise ModelError(f"PathWrap method '{text}' is not hybrid, midpoint or axial; "
                     "fix the <method> element of the PathWrap.")

# --------------------------------------------------------------------------------------------
# wrap object table and frames
# --------------------------------------------------------------------------------------------
@dataclass
class WrapObjectTable:
    """The wrap objects of a model as tensors, indexed by object number.

    kind: (n,) int64 CYLINDER / SPHERE / ELLIPSOID; radius, length: (n,); dimensions: (n, 3);
    quadrant: (n, 2) int64 ``[axis, sign]``; active: (n,) bool; rotation: (n, 3, 3) and
    translation: (n, 3), each object's frame in its body's frame.
    """

    kind: Tensor
    radius: Tensor
    length: Tensor
    dimensions: Tensor
    quadrant: Tensor
    active: Tensor
    rotation: Tensor
    translation: Tensor

    @property
    def n_objects(self) -> int:
        return int(self.kind.shape[0])

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> "WrapObjectTable":
        """The table on another device and/or with another floating dtype."""
        def move(x: Tensor) -> Tensor:
            return x.to(device=device, dtype=dtype if x.is_floating_point() else None)
        return WrapObjectTable(*(move(getattr(self, f)) for f in _TABLE_FIELDS))

    def take(self, index: Tensor) -> "WrapObjectTable":
        """The objects at index (k,) int64, in that order (repeats allowed)."""
        index = torch.as_tensor(index, dtype=torch.long, device=self.kind.device)
        return WrapObjectTable(*(getattr(self, f)[index] for f in _TABLE_FIELDS))

    @classmethod
    def from_specs(cls, specs: Sequence, dtype: torch.dtype = torch.float64,
                   device: torch.device | str | None = None) -> "WrapObjectTable":
        """Build the table from parsed wrap objects (plain values, in model order).

        Each spec needs ``name``, ``kind`` ("cylinder" / "sphere" / "ellipsoid" or OpenSim's
        class names), ``quadrant``, ``active``, ``radius``, ``length``, ``dimensions`` and the
        object's pose in its body: either ``frame`` with ``R`` (3x3) and ``p`` (3) — the
        parser's :class:`torchmsk.model.spec.WrapObjectSpec` — or OpenSim's
        ``xyz_body_rotation`` and ``translation``. Raises ModelError for unknown kinds,
        quadrants or invalid sizes, naming the object (and ``where`` when the spec has it).
        """
        kinds, quads, rots, trans = [], [], [], []
        for spec in specs:
            where = f"{spec.where}: " if getattr(spec, "where", "") else ""
            label = f"{where}wrap object '{spec.name}'"
            if spec.kind not in _KIND_BY_NAME:
                raise ModelError(
                    f"{label} is a {spec.kind}; torchmsk wraps over WrapCylinder, WrapSphere and "
                    "WrapEllipsoid only (replace the object or remove its PathWraps).")
            kind = _KIND_BY_NAME[spec.kind]
            size_ok = {CYLINDER: spec.radius >= 0 and spec.length >= 0,
                       SPHERE: spec.radius >= 0,
                       ELLIPSOID: min(spec.dimensions) > 0}[kind]
            if not size_ok:
                raise ModelError(
                    f"{label} ({spec.kind}) has radius {spec.radius}, length {spec.length}, "
                    f"dimensions {tuple(spec.dimensions)}; OpenSim requires a non-negative "
                    "radius and length and positive ellipsoid dimensions.")
            try:
                quads.append(parse_quadrant(spec.quadrant))
            except ModelError as err:
                raise ModelError(f"{label}: {err}") from None
            kinds.append(kind)
            frame = getattr(spec, "frame", None)
            if hasattr(frame, "R") and hasattr(frame, "p"):
                rots.append(torch.as_tensor(frame.R, dtype=dtype, device=device).reshape(3, 3))
                trans.append(torch.as_tensor(frame.p, dtype=dtype, device=device).reshape(3))
            else:
                angles = torch.as_tensor(tuple(spec.xyz_body_rotation), dtype=dtype, device=device)
                rots.append(body_fixed_xyz_rotation(angles.reshape(3)))
                trans.append(torch.as_tensor(tuple(spec.translation), dtype=dtype,
                                             device=device).reshape(3))

        def t(values, **kw):
            return torch.tensor(values, device=device, **kw)

        n = len(specs)
        return cls(
            kind=t(kinds, dtype=torch.long).reshape(n),
            radius=t([float(s.radius) for s in specs], dtype=dtype).reshape(n),
            length=t([float(s.length) for s in specs], dtype=dtype).reshape(n),
            dimensions=t([tuple(map(float, s.dimensions)) for s in specs],
                         dtype=dtype).reshape(n, 3),
            quadrant=t(quads, dtype=torch.long).reshape(n, 2),
            active=t([bool(s.active) for s in specs], dtype=torch.bool).reshape(n),
            rotation=torch.stack(rots) if n else torch.zeros(0, 3, 3, dtype=dtype, device=device),
            translation=torch.stack(trans) if n else torch.zeros(0, 3, dtype=dtype, device=device),
        )


def path_wrap_tables(wraps: Sequence[Sequence], object_index: dict[str, int],
                     muscle_names: Sequence[str] | None = None,
                     device: torch.device | str | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """wrapped_path's per-muscle slot tables from parsed PathWraps.

    wraps: for each muscle, its PathWrapSet in order; each entry has ``wrap_object`` (a name),
        ``range`` (two ints) and ``method`` (string) — :class:`torchmsk.model.spec.PathWrapSpec`.
    object_index: wrap object name -> row of the WrapObjectTable.
    Returns ``(wrap_object (M, W), wrap_range (M, W, 2), wrap_method (M, W))`` int64, padded
    with -1 / -1 / HYBRID; W is the largest PathWrapSet (at least 1).
    """
    M = len(wraps)
    W = max([len(w) for w in wraps], default=0) or 1
    obj = torch.full((M, W), -1, dtype=torch.long)
    rng = torch.full((M, W, 2), -1, dtype=torch.long)
    meth = torch.full((M, W), HYBRID, dtype=torch.long)
    for m, row in enumerate(wraps):
        for k, pw in enumerate(row):
            who = f"muscle '{muscle_names[m]}'" if muscle_names else f"muscle {m}"
            if pw.wrap_object not in object_index:
                raise ModelError(f"{who} wraps over '{pw.wrap_object}', which is not a wrap "
                                 "object of the model; fix the PathWrap's <wrap_object>.")
            obj[m, k] = object_index[pw.wrap_object]
            rng[m, k, 0], rng[m, k, 1] = (int(v) for v in pw.range)
            try:
                meth[m, k] = parse_wrap_method(pw.method)
            except ModelError as err:
                raise ModelError(f"{who}: {err}") from None
    return obj.to(device), rng.to(device), meth.to(device)


_TABLE_FIELDS = ("kind", "radius", "length", "dimensions", "quadrant", "active", "rotation",
                 "translation")


def body_fixed_xyz_rotation(angles: Tensor) -> Tensor:
    """SimTK ``Rotation::setRotationToBodyFixedXYZ``: R = Rx(a0) Ry(a1) Rz(a2).

    angles: (..., 3) -> (..., 3, 3).
    """
    c, s = torch.cos(angles), torch.sin(angles)
    one, zero = torch.ones_like(c[..., 0]), torch.zeros_like(c[..., 0])
    rx = torch.stack([one, zero, zero, zero, c[..., 0], -s[..., 0], zero, s[..., 0], c[..., 0]],
                     -1).reshape(*angles.shape[:-1], 3, 3)
    ry = torch.stack([c[..., 1], zero, s[..., 1], zero, one, zero, -s[..., 1], zero, c[..., 1]],
                     -1).reshape(*angles.shape[:-1], 3, 3)
    rz = torch.stack([c[..., 2], -s[..., 2], zero, s[..., 2], c[..., 2], zero, zero, zero, one],
                     -1).reshape(*angles.shape[:-1], 3, 3)
    return rx @ ry @ rz


def wrap_object_frames(body_R: Tensor, body_p: Tensor,
                       objects: WrapObjectTable) -> tuple[Tensor, Tensor]:
    """Each wrap object's frame in ground from its body's pose.

    body_R: (..., n_objects, 3, 3), body_p: (..., n_objects, 3): the pose in ground of the body
    owning each object (gather body poses by the object's frame index first).
    Returns ``(object_R, object_p)`` with the same shapes.
    """
    R = body_R @ objects.rotation.to(body_R)
    p = body_p + (body_R @ objects.translation.to(body_p)[..., None])[..., 0]
    return R, p
