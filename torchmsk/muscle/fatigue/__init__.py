"""Muscle fatigue and recovery models as torch modules.

Two models share one interface (``rate``, ``integrate``, ``rest``, ``force_scale``,
``initial_state``); the state is a plain tensor that the caller carries across repetitions and
rest intervals — the modules keep no mutable state.

* :class:`GiatFatigue` — the model the paper uses (Komura et al. 2001, §5.2 and Appendix 3, after
  Giat, Mizrahi & Levy 1993/1996): the intracellular pH of each muscle falls along eq. 16 while the
  muscle works (activation above 0.5) and rises along eq. 17 while it rests; the force the
  contractile element can exert is scaled by the normalised force–pH relation f^N_pH (eqs. 18–20).
  Eqs. 16–17 are explicit functions of time since the start of an experiment; here they become an
  autonomous ODE in pH so that the phase may switch at any instant with pH continuous.
* :class:`ThreeCompartmentFatigue` — the 3CC-r model (Xia & Frey Law 2008, with the rest-recovery
  multiplier of Looft, Herkert & Frey Law 2018), as in MyoSuite's ``CumulativeFatigue``: the
  motor-unit pool is split into active M_A, fatigued M_F and resting M_R fractions; the remaining
  capacity 1 − M_F scales the peak force.

:func:`make_fatigue` builds either by name ("giat", "3cc-r"), e.g. from a Hydra config.

Time is in seconds, activation in [0, 1]. Shapes: Giat's state is the pH, ``(..., n_muscles)``;
3CC-r's state is ``(..., 3, n_muscles)`` with compartments ordered (M_A, M_F, M_R). Activation
histories are ``(..., T, n_muscles)`` sampled at ``times`` ``(T,)``; leading dims broadcast
against the state's.

The package: ``base`` (activation history, integration, rest), ``giat`` (Appendix 3),
``three_compartment`` (3CC-r) and ``factory`` (:func:`make_fatigue`).
"""
from .factory import make_fatigue
from .giat import TABLE_1, GiatFatigue
from .three_compartment import THREE_COMPARTMENT_DEFAULTS, ThreeCompartmentFatigue

__all__ = [
    "TABLE_1",
    "THREE_COMPARTMENT_DEFAULTS",
    "GiatFatigue",
    "ThreeCompartmentFatigue",
    "make_fatigue",
]
