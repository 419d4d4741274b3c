"""Biovision Hierarchy (``.bvh``) motions: read, write, forward kinematics, units.

A BVH file is a joint tree (``HIERARCHY``: every joint's ``OFFSET`` from its parent, its
``CHANNELS``, ``End Site`` leaves) and one row of channel values per frame (``MOTION``). A joint's
local transform is the translation ``OFFSET`` (+ any position channels), then the rotation
channels *in the order listed*, each about the axis of the frame left by the previous ones
(intrinsic): ``CHANNELS 3 Zrotation Xrotation Yrotation`` means ``R = Rz(a) @ Rx(b) @ Ry(c)``.
Any order is read and written (scipy's intrinsic Euler sequences, e.g. ``"ZXY"``).

Units are whatever the exporting tool used (cm, inches, CMU's ``1/0.45 in``): see
:func:`bvh_unit_scale`, which picks them by comparing segment lengths with known ones.

>>> bvh = read_bvh("cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh")
>>> R, p = bvh_global(bvh)            # (T, J, 3, 3), (T, J, 3) in BVH units

The files that map BVH joints onto a model's bodies are :mod:`torchmsk.io.bvh_map`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import MotionError
# the mapping files have their own module; imported here so that their old import path still works
from .bvh_map import BVHMap, BVHMapEntry, bvh_map_path, configs_dir, read_bvh_map
from .storage import atomic_write_text

__all__ = ["BVH", "BVHJoint", "read_bvh", "write_bvh", "bvh_global", "bvh_points", "bvh_unit_scale",
           "BVHMap", "BVHMapEntry", "read_bvh_map", "bvh_map_path", "configs_dir",
           "bvh_from_global", "UNIT_CANDIDATES"]

# metres per BVH unit, for the automatic unit check
UNIT_CANDIDATES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048,
                   "cmu": 0.0254 / 0.45}


@dataclass
class BVHJoint:
    name: str
    parent: int                         # index of the parent joint, -1 for the root
    offset: np.ndarray                  # (3,) in BVH units, in the parent's frame
    channels: list[str]                 # e.g. ["Xposition", ..., "Zrotation", "Xrotation", ...]
    end_site: np.ndarray | None = None  # (3,) offset of the End Site leaf, if any

    @property
    def rotation_order(self) -> str:
        """The intrinsic Euler sequence of the rotation channels, e.g. ``"ZXY"``."""
        return "".join(c[0].upper() for c in self.channels if c.lower().endswith("rotation"))


@dataclass
class BVH:
    """A BVH motion: ``joints`` (depth-first file order, parents before children), ``frame_time``
    (s) and ``motion (T, n_channels)`` (degrees for rotations, BVH units for positions)."""
    joints: list[BVHJoint]
    frame_time: float
    motion: np.ndarray
    file: str = ""
    names: dict[str, int] = field(default_factory=dict)

    def __post_init__(self):
        self.names = {j.name: i for i, j in enumerate(self.joints)}

    @property
    def n_frames(self) -> int:
        return self.motion.shape[0]

    @property
    def time(self) -> np.ndarray:
        return np.arange(self.n_frames) * self.frame_time

    def index(self, name: str) -> int:
        if name not in self.names:
            raise MotionError(f"{self.file or 'BVH'}: no joint {name!r}; joints are "
                              f"{list(self.names)}")
        return self.names[name]

    def channel_slices(self) -> list[slice]:
        out, k = [], 0
        for j in self.joints:
            out.append(slice(k, k + len(j.channels)))
            k += len(j.channels)
        return out


# ---- reading -------------------------------------------------------------------------------------
def _tokens(text: str):
    for lineno, line in enumerate(text.splitlines(), start=1):
        for tok in line.replace("{", " { ").replace("}", " } ").split():
            yield lineno, tok


def read_bvh(path: str | os.PathLike) -> BVH:
    """Read a ``.bvh`` file (a path or a data key, see :func:`torchmsk.resolve`).

    Raises:
        MotionError naming the file and line of a malformed hierarchy or motion block.
    """
    from ..data import resolve
    path = os.fspath(resolve(path))
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            text = f.read()
    except OSError as e:
        raise MotionError(f"cannot read BVH file {path}: {e}") from None
    head, sep, tail = text.partition("MOTION")
    if not sep or "HIERARCHY" not in head:
        raise MotionError(f"{path}: not a BVH file (needs a HIERARCHY and a MOTION section)")
    toks = list(_tokens(head[head.index("HIERARCHY") + len("HIERARCHY"):]))
    joints: list[BVHJoint] = []
    stack: list[int] = []
    i = 0

    def expect(k: int, what: str) -> tuple[int, str]:
        if k >= len(toks):
            raise MotionError(f"{path}: hierarchy ends early; expected {what}")
        return toks[k]

    def numbers(k: int, n: int) -> np.ndarray:
        vals = []
        for m in range(n):
            line, tok = expect(k + m, "a number")
            try:
                vals.append(float(tok))
            except ValueError:
                raise MotionError(f"{path}:{line}: expected a number, got {tok!r}") from None
        return np.array(vals)

    # stack: the open braces, each a joint index or END_SITE; opening: what the next "{" opens
    END_SITE = -2
    opening: int | None = None
    while i < len(toks):
        line, tok = toks[i]
        key = tok.upper()
        if opening is not None and tok != "{":
            raise MotionError(f"{path}:{line}: expected '{{' after the joint or End Site, got {tok!r}")
        if key in ("ROOT", "JOINT"):
            _, name = expect(i + 1, "a joint name")
            if key == "ROOT" and stack:
                raise MotionError(f"{path}:{line}: ROOT inside another joint")
            if key == "JOINT" and (not stack or stack[-1] == END_SITE):
                raise MotionError(f"{path}:{line}: JOINT {name!r} outside a joint's braces")
            if any(j.name == name for j in joints):
                raise MotionError(f"{path}:{line}: a second joint named {name!r}")
            joints.append(BVHJoint(name, stack[-1] if stack else -1, np.zeros(3), []))
            opening = len(joints) - 1
            i += 2
        elif key == "END":
            if not stack or stack[-1] == END_SITE or expect(i + 1, "'Site'")[1].upper() != "SITE":
                raise MotionError(f"{path}:{line}: 'End Site' must follow 'End' inside a joint's braces")
            opening = END_SITE
            i += 2
        elif tok == "{":
            if opening is None:
                raise MotionError(f"{path}:{line}: '{{' without a joint or End Site before it")
            stack.append(opening)
            opening = None
            i += 1
        elif tok == "}":
            if not stack:
                raise MotionError(f"{path}:{line}: unbalanced '}}'")
            stack.pop()
            i += 1
        elif key == "OFFSET":
            if not stack:
                raise MotionError(f"{path}:{line}: OFFSET outside a joint's braces")
            v = numbers(i + 1, 3)
            if not np.all(np.isfinite(v)):
                raise MotionError(f"{path}:{line}: OFFSET {v.tolist()} is not finite")
            if stack[-1] == END_SITE:
                joints[stack[-2]].end_site = v
            else:
                joints[stack[-1]].offset = v
            i += 4
        elif key == "CHANNELS":
            if not stack or stack[-1] == END_SITE:
                raise MotionError(f"{path}:{line}: CHANNELS outside a joint's braces")
            _, count = expect(i + 1, "a channel count")
            try:
                n = int(count)
            except ValueError:
                raise MotionError(f"{path}:{line}: CHANNELS count {count!r} is not an integer") from None
            if not 0 <= n <= 6:
                raise MotionError(f"{path}:{line}: CHANNELS count {n} is not in 0..6")
            names = [expect(i + 2 + m, "a channel name")[1] for m in range(n)]
            bad = [c for c in names if c.lower() not in
                   ("xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation")]
            if bad:
                raise MotionError(f"{path}:{line}: unknown channels {bad}")
            if len({c.lower() for c in names}) != n:
                raise MotionError(f"{path}:{line}: a channel appears twice in {names}")
            joints[stack[-1]].channels = names
            i += 2 + n
        else:
            raise MotionError(f"{path}:{line}: unexpected {tok!r} in the hierarchy")
    if stack or opening is not None:
        raise MotionError(f"{path}: the hierarchy ends with {len(stack) + (opening is not None)} "
                          f"unclosed brace(s)")
    if not joints:
        raise MotionError(f"{path}: the hierarchy has no joints")
    offset_line = text[:text.index("MOTION")].count("\n") + 1
    lines = tail.splitlines()
    frames, frame_time, k = None, None, 0
    while k < len(lines) and (frames is None or frame_time is None):
        s = lines[k].strip()
        where = f"{path}:{offset_line + k}"
        try:
            if s.lower().startswith("frames:"):
                frames = int(s.split(":", 1)[1])
            elif s.lower().startswith("frame time:"):
                frame_time = float(s.split(":", 1)[1])
            elif s:
                raise MotionError(f"{where}: expected 'Frames:' and 'Frame Time:', got {s[:40]!r}")
        except ValueError:
            raise MotionError(f"{where}: expected a number in {s[:40]!r}") from None
        k += 1
    if frames is None or frame_time is None:
        raise MotionError(f"{path}: the MOTION section lacks 'Frames:' or 'Frame Time:'")
    if frames < 1 or not (np.isfinite(frame_time) and frame_time > 0):
        raise MotionError(f"{path}: 'Frames: {frames}' must be >= 1 and 'Frame Time: {frame_time}' "
                          f"a positive number of seconds")
    n_ch = sum(len(j.channels) for j in joints)
    rows = [(offset_line + m, l) for m, l in enumerate(lines[k:], start=k) if l.strip()]
    if len(rows) < frames:
        raise MotionError(f"{path}: header says Frames: {frames} but {len(rows)} rows follow")
    motion = np.empty((frames, n_ch))
    for f, (lineno, r) in enumerate(rows[:frames]):
        values = r.split()
        if len(values) != n_ch:
            raise MotionError(f"{path}:{lineno}: motion frame {f + 1} has {len(values)} values "
                              f"but the hierarchy declares {n_ch} channels")
        try:
            motion[f] = [float(x) for x in values]
        except ValueError:
            raise MotionError(f"{path}:{lineno}: non-numeric value in motion frame {f + 1}") from None
        if not np.all(np.isfinite(motion[f])):
            raise MotionError(f"{path}:{lineno}: motion frame {f + 1} holds NaN/inf values")
    return BVH(joints, frame_time, motion, path)


# ---- kinematics ------------------------------------------------------------------------------------
def _local(bvh: BVH, frames: np.ndarray):
    """Local rotation (T, J, 3, 3) and translation (T, J, 3) of every joint."""
    T, J = frames.shape[0], len(bvh.joints)
    R = np.tile(np.eye(3), (T, J, 1, 1))
    t = np.tile(np.stack([j.offset for j in bvh.joints]), (T, 1, 1)).astype(float)
    for k, (j, sl) in enumerate(zip(bvh.joints, bvh.channel_slices())):
        vals = frames[:, sl]
        rot = [c for c in range(len(j.channels)) if j.channels[c].lower().endswith("rotation")]
        for c, name in enumerate(j.channels):
            if name.lower().endswith("position"):
                t[:, k, "xyz".index(name[0].lower())] += vals[:, c]
        if rot:
            order = j.rotation_order
            R[:, k] = Rotation.from_euler(order, vals[:, rot], degrees=True).as_matrix()
    return R, t


def bvh_global(bvh: BVH, frames: slice | np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Every joint's orientation ``(T, J, 3, 3)`` and position ``(T, J, 3)`` in the BVH's world
    frame (BVH units), for all frames or ``frames``."""
    values = bvh.motion if frames is None else bvh.motion[frames]
    Rl, tl = _local(bvh, np.atleast_2d(values))
    T, J = Rl.shape[:2]
    R = np.empty_like(Rl)
    p = np.empty_like(tl)
    for k, j in enumerate(bvh.joints):          # file order: parents come first
        if j.parent < 0:
            R[:, k], p[:, k] = Rl[:, k], tl[:, k]
        else:
            Rp = R[:, j.parent]
            R[:, k] = Rp @ Rl[:, k]
            p[:, k] = p[:, j.parent] + np.einsum("tij,tj->ti", Rp, tl[:, k])
    return R, p


def bvh_points(bvh: BVH, specs, R=None, p=None) -> np.ndarray:
    """World positions ``(T, n, 3)`` (BVH units) of points given as ``(joint, offset)`` pairs —
    ``offset (3,)`` in the joint's frame, BVH units; the joint name ``"J/End"`` is J's End Site."""
    if R is None or p is None:
        R, p = bvh_global(bvh)
    out = []
    for name, offset in specs:
        off = np.zeros(3) if offset is None else np.asarray(offset, float)
        if name.endswith("/End"):
            k = bvh.index(name[:-4])
            if bvh.joints[k].end_site is None:
                raise MotionError(f"{bvh.file}: joint {name[:-4]!r} has no End Site")
            off = off + bvh.joints[k].end_site
        else:
            k = bvh.index(name)
        out.append(p[:, k] + np.einsum("tij,j->ti", R[:, k], off))
    return np.stack(out, 1)


def bvh_unit_scale(bvh: BVH, segments: list[tuple[str, str]], lengths_m, *,
                   tolerance: float = 0.35) -> tuple[str, float]:
    """Pick the BVH's units by comparing segment lengths with known ones.

    Args:
        segments: pairs of joints (``"J/End"`` for an End Site) whose distance in the first frame
            is a segment length (e.g. hip to knee).
        lengths_m: the same segments' lengths in metres (e.g. of the model the motion goes on).
        tolerance: how far (as a fraction) the best candidate's median length ratio may be from 1.
    Returns:
        (unit name, metres per unit) among :data:`UNIT_CANDIDATES`.
    Raises:
        MotionError when no candidate unit gives lengths within ``tolerance`` of the known ones —
        the message lists the lengths so a user can pass the factor explicitly.
    """
    pts = bvh_points(bvh, [(a, None) for a, _ in segments] + [(b, None) for _, b in segments],
                     *bvh_global(bvh, slice(0, 1)))[0]
    n = len(segments)
    bvh_len = np.linalg.norm(pts[:n] - pts[n:], axis=-1)
    lengths_m = np.asarray(lengths_m, float)
    best, best_err = None, np.inf
    for name, k in UNIT_CANDIDATES.items():
        ratio = np.median(bvh_len * k / lengths_m)
        err = abs(np.log(ratio))
        if err < best_err:
            best, best_err = name, err
    if best_err > np.log(1 + tolerance):
        raise MotionError(
            f"{bvh.file}: cannot tell the BVH units: segment lengths {np.round(bvh_len, 3).tolist()} "
            f"(BVH units) vs {np.round(lengths_m, 3).tolist()} m fit none of "
            f"{list(UNIT_CANDIDATES)} within {tolerance:.0%}; give the metres per unit explicitly "
            f"(mapping file 'units:')")
    return best, UNIT_CANDIDATES[best]


# ---- writing -----------------------------------------------------------------------------------------
def bvh_from_global(names: list[str], parents: list[int], offsets: np.ndarray, R: np.ndarray,
                    root_position: np.ndarray, frame_time: float, *, order: str = "ZXY",
                    end_sites: dict[int, np.ndarray] | None = None) -> BVH:
    """A BVH whose joints take the global orientations ``R (T, J, 3, 3)``: joint ``k``'s channels
    are the Euler angles (``order``, intrinsic) of ``R[parent]^T R[k]``; the root also gets
    ``Xposition Yposition Zposition`` = ``root_position (T, 3)``. ``offsets (J, 3)`` are the fixed
    joint offsets in their parents' frames; parents must come before children."""
    order = order.upper()
    if len(order) != 3 or any(c not in "XYZ" for c in order):
        raise MotionError(f"rotation order must be three of X, Y, Z (e.g. 'ZXY'), got {order!r}")
    T, J = R.shape[:2]
    cols = []
    joints = []
    for k in range(J):
        par = parents[k]
        if par >= k:
            raise MotionError("bvh_from_global: parents must come before their children")
        Rl = R[:, k] if par < 0 else np.einsum("tji,tjk->tik", R[:, par], R[:, k])
        ang = Rotation.from_matrix(Rl).as_euler(order, degrees=True)
        ch = [f"{c}rotation" for c in order]
        if par < 0:
            ch = ["Xposition", "Yposition", "Zposition"] + ch
            cols.append(np.asarray(root_position, float) - offsets[k])
        cols.append(ang)
        joints.append(BVHJoint(names[k], par, np.asarray(offsets[k], float), ch,
                               None if end_sites is None else end_sites.get(k)))
    return BVH(joints, frame_time, np.concatenate(cols, axis=1))


def write_bvh(path: str | os.PathLike, bvh: BVH, *, precision: int = 6) -> None:
    """Write ``bvh`` as a ``.bvh`` file (atomic). Every joint without children gets an End Site
    (its own, or a zero offset) as the format requires."""
    children: dict[int, list[int]] = {}
    for k, j in enumerate(bvh.joints):
        children.setdefault(j.parent, []).append(k)
    lines = ["HIERARCHY"]

    def fmt(v) -> str:
        return " ".join(f"{x:.{precision}f}" for x in v)

    def emit(k: int, depth: int) -> None:
        j = bvh.joints[k]
        pad = "\t" * depth
        lines.append(f"{pad}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        lines.append(pad + "{")
        lines.append(f"{pad}\tOFFSET {fmt(j.offset)}")
        lines.append(f"{pad}\tCHANNELS {len(j.channels)} {' '.join(j.channels)}")
        for c in children.get(k, []):
            emit(c, depth + 1)
        if j.end_site is not None or not children.get(k):
            end = j.end_site if j.end_site is not None else np.zeros(3)
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {fmt(end)}", f"{pad}\t}}"])
        lines.append(pad + "}")

    roots = children.get(-1, [])
    if len(roots) != 1:
        raise MotionError(f"a BVH needs exactly one root joint, got {len(roots)}")
    emit(roots[0], 0)
    lines += ["MOTION", f"Frames: {bvh.n_frames}", f"Frame Time: {bvh.frame_time:.8f}"]
    lines += [" ".join(f"{x:.{precision}f}" for x in row) for row in bvh.motion]
    atomic_write_text(path, "\n".join(lines) + "\n")
