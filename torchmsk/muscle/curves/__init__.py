"""Normalised Hill-type muscle curves as torch modules (Komura et al. 2001, §5, eqs. 1–7).

The paper's muscle model (Delp et al.) needs four dimensionless curves, evaluated for every
muscle at every frame:

- the tendon force–strain curve        f̃_T(ε),   ε = (l_T − l_TS) / l_TS          (eq. 5)
- the active fibre force–length curve  f̃_L(l̃_M), l̃_M = l_M / l0                 (eq. 3)
- the passive fibre force–length curve f̃_PE(l̃_M)                                  (eq. 4)
- the force–velocity curve             f̃_V(ṽ_M), ṽ_M = v_M / v_max,
  v_max = max_contraction_velocity · l0 (OpenSim's max_contraction_velocity is in optimal
  fibre lengths per second; the paper uses 10 l0/s)                                  (eq. 3)

Three families are provided, each reproducing an OpenSim 4.6 muscle class:

- :class:`Thelen2003Curves` — ``Thelen2003Muscle``: exponential tendon toe and linear part,
  Gaussian active curve, exponential passive curve, and Thelen's force–velocity relation, which
  OpenSim defines as velocity-from-force (``calcdlceN``) with linear extrapolation beyond
  ``fv_linear_extrap_threshold``; its inverse is taken in closed form here.
- :class:`DeGrooteFregly2016Curves` — ``DeGrooteFregly2016Muscle`` (De Groote et al., Ann
  Biomed Eng 2016): smooth everywhere, so the default for gradient-based optimisation. By default
  OpenSim's constants (its refit of the published ones, so that f̃_L(1) = 1, f̃_V(0) = 1,
  f̃_V(−1) = 0, f̃_T(0) = 0); ``constants="published"`` gives the paper's supplement values.
- :class:`Millard2012Curves` — ``Millard2012EquilibriumMuscle``'s quintic Bézier curves
  (``ActiveForceLengthCurve``, ``FiberForceLengthCurve``, ``TendonForceLengthCurve``,
  ``ForceVelocityCurve``, ``ForceVelocityInverseCurve``), rebuilt from their parameters exactly as
  OpenSim's ``SmoothSegmentedFunctionFactory`` does (control points in numpy at construction),
  evaluated in torch by solving the Bézier parameter u(x) with a fixed number of vectorised
  bisection and Newton steps.

Every family is a :class:`MuscleCurves` (``torch.nn.Module``) with the same methods; per-muscle
constants are buffers of shape ``(n_muscles,)`` and every method takes tensors of shape
``(..., n_muscles)``, returns the same shape, and follows the input's dtype and device. Build one
with :func:`make_curves` from plain per-muscle parameter dicts keyed exactly like the OpenSim XML
elements (missing keys take OpenSim's class defaults).

Pennation follows OpenSim's ``MuscleFixedWidthPennationModel`` (constant fibre height
l0·sin α0): :func:`pennation_angle`, and the rigid-tendon fibre length
:func:`rigid_tendon_fiber_length` used by OpenSim's static optimisation.

The package: ``base`` (pennation, parameter reading, the interface), one module per family
(``thelen``, ``degroote``, ``millard``), ``bezier`` (OpenSim's smooth segmented functions) and
``factory`` (:func:`make_curves`).
"""
from .base import DEFAULT_MAXIMUM_PENNATION_ANGLE, MuscleCurves, pennation_angle, rigid_tendon_fiber_length
from .degroote import DeGrooteFregly2016Curves
from .factory import FAMILIES, make_curves
from .millard import Millard2012Curves
from .thelen import Thelen2003Curves

__all__ = [
    "DEFAULT_MAXIMUM_PENNATION_ANGLE",
    "FAMILIES",
    "MuscleCurves",
    "Thelen2003Curves",
    "DeGrooteFregly2016Curves",
    "Millard2012Curves",
    "make_curves",
    "pennation_angle",
    "rigid_tendon_fiber_length",
]
