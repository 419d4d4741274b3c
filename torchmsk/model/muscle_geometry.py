"""Muscle geometry of a :class:`~torchmsk.model.model.Model`: musculotendon lengths, moment arms
r = -dl_MT/dq and the per-QP muscle kinematics, from the model's kinematics and its
:class:`~torchmsk.model.paths.MusclePaths` (a mixin of :class:`Model`; it uses the model's
``kinematics``, ``paths`` and coupler buffers).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from ..errors import ModelError

if TYPE_CHECKING:
    from .model import Kinematics


class MuscleGeometry:
    def muscle_lengths(self, q: torch.Tensor) -> torch.Tensor:
        """Musculotendon lengths l_MT ``(..., n_muscles)`` in metres."""
        kin = self.kinematics(q)
        return self.paths.lengths(kin.q, kin.R, kin.p)

    def moment_arms(self, q: torch.Tensor, *, kin: "Kinematics | None" = None, create_graph: bool = False
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Musculotendon lengths and moment arms r = -dl_MT/dq (OpenSim's ``computeMomentArm``).

        Exact derivatives of the path lengths, for all muscles and coordinates at once: the
        gradient of each length with respect to its path points and wrap-object frames (closed
        form for straight paths, one reverse pass over the wrapping muscles) is the wrench that
        muscle's unit tension puts on the bodies, projected on the motion of every joint it
        crosses (see :meth:`MusclePaths.length_gradients`), plus the moving points' own motion.
        Coupled coordinates are folded in by the chain rule (their own columns are 0), as in
        OpenSim.

        Args:
            q: ``(..., n_q)``.
            kin: the :meth:`kinematics` of ``q`` with ``jacobians=True`` (folded or not) or
                ``"joints"``, if the caller has it: forward kinematics is then not computed again.
            create_graph: keep the result differentiable with respect to ``q`` (for optimisation
                through moment arms). Straight paths are differentiable in any case; this only
                decides whether the wrapping muscles' reverse pass keeps its graph.
        Returns:
            l_MT ``(..., n_muscles)`` and r ``(..., n_muscles, n_q)`` (metres).
        """
        l, r = self._moment_arms_frames_last(q, kin, create_graph)
        return l, r.movedim(-1, 0).reshape(q.shape[:-1] + r.shape[:2])

    def _moment_arms_frames_last(self, q: torch.Tensor, kin, create_graph: bool
                                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`moment_arms` with r frames last, ``(M, n_q, B)``: folded as
        :meth:`fold_couplers` does, on the coordinate dim."""
        if kin is None:
            kin = self.kinematics(q, jacobians="joints")
        elif kin.joint_w is None:
            raise ModelError("moment_arms: kin has no joint motion; pass model.kinematics(q, jacobians=True) "
                             "or jacobians='joints'")
        elif kin.q.shape != q.shape:
            raise ModelError(f"moment_arms: kin is of coordinates {tuple(kin.q.shape)}, q is {tuple(q.shape)}")
        l, dl = self.paths.length_gradients_frames_last(kin, create_graph=create_graph)
        r = -dl
        if len(self.coupler_dependent):
            if self._coupler_chained:
                raise NotImplementedError("Jacobians through chained couplers are not implemented")
            dfdq = (self.couplers(kin.q, order=1)[1] * self.coupler_scale).reshape(-1, len(self.coupler_dependent))
            r = r.index_add(1, self.coupler_independent, r.index_select(1, self.coupler_dependent) * dfdq.t())
            r = r.index_fill(1, self.coupler_dependent, 0.0)
        return l, r

    def muscle_kinematics(self, q: torch.Tensor, qd: torch.Tensor, coordinates: torch.Tensor, *,
                          kin: "Kinematics | None" = None, create_graph: bool = False, compiled: bool = False
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What a feasibility QP needs from the exact paths — the interface
        :meth:`~torchmsk.model.polynomial_paths.PolynomialPaths.muscle_kinematics` shares: lengths
        ``(..., M)``, lengthening speeds dl/dq q̇ ``(..., M)`` and the moment arms about
        ``coordinates`` (C,) as rows ``(..., C, M)``, without the dense ``(..., M, n_q)`` moment
        arms. ``kin``, ``create_graph``: as in :meth:`moment_arms`; ``compiled`` is accepted for
        the shared signature."""
        l, r = self._moment_arms_frames_last(q, kin, create_graph)             # (M, n_q, B)
        lead = q.shape[:-1]
        v = -(r * qd.reshape(-1, self.n_q).t()).sum(1)                         # (M, B)
        A = r.index_select(1, coordinates).movedim(-1, 0).transpose(-1, -2)    # (B, C, M)
        return (l, v.t().reshape(lead + v.shape[:1]),
                A.reshape(lead + A.shape[1:]))
