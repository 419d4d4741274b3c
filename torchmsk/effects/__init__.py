"""Effects (paper §3 step 2): each a registered class of its parameters that changes the body
(injury, fatigue) or the world (slope, gravity, spring) — never the solver. See
:mod:`torchmsk.effects.base` for the interface; importing this package registers the built-in
effects."""
from .base import EFFECTS, Body, Effect, Outcome, World, blend, effect_class, register_effect
from .fatigue import Fatigue
from .gravity import Gravity, Slope, slope_gravity
from .injury import Injury
from .spring import Spring

__all__ = ["EFFECTS", "Body", "Effect", "Outcome", "World", "blend", "effect_class", "register_effect",
           "Fatigue", "Gravity", "Slope", "slope_gravity", "Injury", "Spring"]
