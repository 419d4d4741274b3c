"""Muscle-path wrapping over OpenSim's wrap surfaces, batched and differentiable.

Reproduces OpenSim 4.6's ``WrapCylinder``, ``WrapSphere`` and ``WrapEllipsoid`` (``wrapLine``:
what one wrap object does to one straight path segment, in the object's own frame) and
``GeometryPath::applyWrapObjects`` / ``calcPathLength`` (which segment of a path wraps over which
object, in which order, with ``PathWrap`` ``range``, quadrants, mandatory vs optional wraps and up
to eight passes when a path has several PathWraps). Everything is vectorised over leading batch
dimensions; the Python loops run over wrap slots, OpenSim's passes and the iterations of its
solvers, and stop early only once every batch element is done (which changes no result).

Conventions follow OpenSim: a cylinder's axis is its frame's z axis and it is centred on z = 0;
quadrants are ``[axis, sign]`` (``axis = -1``: unconstrained, "all"); status codes are
``WrapObject::WrapAction`` (0 noWrap, 1 insideRadius, 2 wrapped, 3 mandatoryWrap).

OpenSim 4.6 behaviours reproduced on purpose (they decide its numbers):

- ``WrapCylinder::_make_spiral_path`` takes the signed angle atan2 from r1 to r2 about the axis
  and uses ``2 pi - angle`` for a long wrap, so a long wrap whose short way is clockwise sweeps
  more than a full turn. Its tangent points come from a plane construction, not a geodesic; with
  two or more PathWraps (``singleWrap`` false) they are then slid along the axis up to 100 times
  until the straight parts meet the spiral within 0.1 deg.
- ``WrapSphere`` reports a far-side wrap's length as ``-R (2 pi - angle)``.
- ``WrapEllipsoid``: the wrapping plane through p, s and a surface point c1 from OpenSim's
  "Frans" and "fan" (298 closest-point samples) estimates; c1 mirrored into the active quadrant
  (the fan-weight shrink only applies when the fan ran, because ``EQUAL_WITHIN_ERROR(-inf, -inf)``
  is false); the length of the polyline of ~1 mm pieces OpenSim samples (at most 499).
- ``Point::getLocationInGround`` caches a wrap point's ground location the first time it is read
  in a state, although later passes of ``applyWrapObjects`` move the point. Straight-segment
  lengths in ``calcPathLength`` / ``calcPathLengthChange`` read the cached value, wrapping reads
  the current one (see _GroundCache). This only matters for paths with several PathWraps.
- ``applyWrapObjects`` returns early (later slots unevaluated) when a ``range`` holds no active
  path point; so do we, per batch element.

Deviations from OpenSim (path lengths within 1e-6 m in the reference tests, usually 1e-15 m for
cylinders and spheres and 1e-8 m for ellipsoids):

- ``WrapEllipsoid::calcTangentPoint`` finds the tangent point by a damped Gauss-Newton search
  from c1 that stops at a residual of 1e-8. We run that search without gradients only to learn
  which of the two tangent points it reaches, and return that point from the closed-form solution
  (exact and differentiable).
- Closest points on an ellipsoid (Eberly's Newton iteration): OpenSim stops at |f| < 1e-9, which
  leaves the root off by up to ~1e-5 (normalised) where f is flat and makes the result jump as
  the last step changes. We iterate (without gradients, at most 64 steps) until the step is below
  1e-14 and then take one Newton step with gradients, the implicit-function derivative of a
  smooth function.
- Wrapping methods: ``hybrid`` (OpenSim's default, the only one in arm26 and Rajagopal2016) and
  ``midpoint`` are reproduced; ``axial`` seeds the ellipsoid tangent points from OpenSim's
  previous wrap when the axial sample lies outside the chord, state history we do not keep: we
  seed from c1 as in the other methods.
- A sphere segment passing within 1e-5 (relative) of the centre makes OpenSim reuse the previous
  wrap's tangent points (state history again); we compute them as in the generic case.

Moment arms: autograd of these lengths equals the finite difference of OpenSim's lengths.
OpenSim's ``computeMomentArm`` uses the path's force directions instead and disagrees with its
own length derivative wherever its wrap is not a geodesic (long cylinder wraps, quadrant-flipped
ellipsoids, multi-wrap paths); elsewhere the two agree within 2 mm in the tests.

The package: ``common`` (status codes, kinds, tolerances, guarded vector helpers, the per-segment
result), one module per surface (``cylinder``, ``sphere``, ``ellipsoid``), ``objects`` (the wrap
object table, frames, quadrant/method parsing) and ``path`` (the path algorithm).
"""
from .common import (AXIAL, CYLINDER, ELLIPSOID, HYBRID, INSIDE_RADIUS, MANDATORY_WRAP, MIDPOINT,
                     NO_WRAP, SPHERE, WRAPPED, SegmentWrap)
from .cylinder import first_order_gradients, wrap_cylinder
from .ellipsoid import wrap_ellipsoid
from .objects import (WrapObjectTable, body_fixed_xyz_rotation, parse_quadrant, parse_wrap_method,
                      path_wrap_tables, wrap_object_frames)
from .path import WrappedPath, wrapped_path
from .sphere import wrap_sphere

__all__ = [
    "NO_WRAP", "INSIDE_RADIUS", "WRAPPED", "MANDATORY_WRAP", "CYLINDER", "SPHERE", "ELLIPSOID",
    "HYBRID", "MIDPOINT", "AXIAL", "SegmentWrap", "WrapObjectTable", "WrappedPath",
    "parse_quadrant", "parse_wrap_method", "path_wrap_tables", "body_fixed_xyz_rotation",
    "wrap_object_frames", "wrap_cylinder", "first_order_gradients", "wrap_sphere", "wrap_ellipsoid", "wrapped_path",
]
