"""Inverse kinematics: model coordinates from captured marker positions, all frames at once.

Per frame ``t`` the objective is OpenSim's (``InverseKinematicsSolver`` on Simbody's
``Assembler``, goals ``Markers`` and ``QValue``):

    f_t(q) = 1/2 sum_m w_m |x_m(q) - y_tm|^2 / sum_m w_m  +  1/2 sum_k W_k (q_k - v_tk)^2

over the markers ``m`` seen in that frame (NaN targets are skipped, so the normalisation changes
with them, as in Simbody's ``Markers::calcGoal``), ``x_m(q)`` the model point, ``w_m`` the
``IKMarkerTask`` weights, and ``W_k``, ``v_tk`` the ``IKCoordinateTask`` weights and values.
Coordinates that OpenSim *clamps* stay in their ranges (``Assembler::restrictQ``), locked ones keep
their value, and coupled (dependent) ones follow their independent coordinate
(``CoordinateCouplerConstraint``, enforced exactly). An optional temporal smoothness term
``1/2 lambda |q_t - q_{t-1}|^2`` ties neighbouring frames.

The solver is a projected Levenberg–Marquardt (Gauss–Newton with Marquardt's diagonal damping) on
the weighted residuals with the analytic point Jacobians of :meth:`Model.point_jacobians`: every
frame's normal equations are a small ``(n_q, n_q)`` block, and the blocks of all frames are solved
in one batched Cholesky factorisation. Bounds are handled by an active set: a coordinate at a
bound whose gradient pushes outward is held there for the step, and every step is projected
(clamped) onto the box. Per frame, a step is accepted only if it lowers ``f_t``; damping adapts per
frame. With smoothness the frames are solved alone first, then together: the block-tridiagonal
normal equations of the whole trial are solved by conjugate gradients preconditioned with the
per-frame blocks (still batched over frames), steps accepted on the total objective.

Warm starts (``warm_start=True``), instead of OpenSim's frame-after-frame sequence: the first frame
is solved from several headings of the root (the model may face any way in the lab) and random
poses; every eighth frame is then solved from that solution (the root's translation by one
Gauss–Newton step, then all coordinates), and all frames from those solutions interpolated in time
(cubic Hermite); finally frames whose error stands out (against the running median, or against both
neighbours) are re-solved from the nearest trusted frame's solution on either side, sweep after
sweep (local minima left by the batched start).

What it will not claim (``IKResult.status`` per frame, :data:`~torchmsk.optim.ik.core.STATUSES`):

- frames whose visible markers cannot determine the pose (:mod:`.determinacy`: a free
  coordinate that moves none of them, or a singular Gauss–Newton matrix at the solution) are
  ``undetermined`` and left out (``q`` NaN), or, as asked, interpolated when the gap is short
  (``interpolated``) or refused (``MotionError``);
- frames that still stand out after the neighbour repairs, or did not converge, get a coarse
  global solve, body by body down the tree (each marker-bearing body's joint coordinates from
  random starts in the model's ranges, fitted to that body's markers with its ancestors held,
  the best kept; then all coordinates together); frames that stand out even then are
  ``suspect``, not ``solved``. On noiseless markers at random in-range poses this recovers the
  pose on ≥ 99 % of frames (``tests/test_ik_honesty.py``);
- weighted markers never seen, and coordinates nothing observes (held at ``q0``), are warnings;
  the marker error is over the markers seen in each frame, and ``IKResult.summary()`` averages
  it over the solved frames only;
- rotation angles come back as the equivalent nearest the model's ranges (whole turns; for
  three orthogonal rotation axes the Euler dual), the same pose.
"""
from .bvh import (bvh_coordinate_targets, bvh_scale_factors, bvh_targets, model_to_bvh, run_bvh_ik,
                  scale_to_bvh)
from .core import STATUSES, CoordinateTargets, IKResult, marker_errors, model_marker_points
from .solver import solve_ik
from .tasks import coordinate_targets, run_ik

__all__ = ["IKResult", "STATUSES", "CoordinateTargets", "model_marker_points", "solve_ik", "run_ik",
           "bvh_targets", "bvh_scale_factors", "scale_to_bvh", "bvh_coordinate_targets", "run_bvh_ik",
           "coordinate_targets", "model_to_bvh", "marker_errors"]
