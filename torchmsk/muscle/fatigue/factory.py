"""The fatigue models by name."""
from __future__ import annotations
from .giat import GiatFatigue, TABLE_1
from .three_compartment import ThreeCompartmentFatigue

from ...errors import ConfigError


def make_fatigue(name: str, n_muscles: int, **params) -> GiatFatigue | ThreeCompartmentFatigue:
    """Build a fatigue model by name: ``"giat"`` or ``"3cc-r"`` (case-insensitive).

    ``params`` are the model's keyword arguments; for "giat", Table 1 keys (c1 ... d7) may also be
    given directly and override the corresponding constants, e.g. ``make_fatigue("giat", 4, c3=0.05)``.

    Raises:
        ConfigError: unknown name or parameter.
    """
    key = str(name).strip().lower()
    try:
        if key == "giat":
            constants = dict(params.pop("constants", None) or {})
            constants.update({k: params.pop(k) for k in list(params) if k in TABLE_1})
            return GiatFatigue(n_muscles, constants, **params)
        if key == "3cc-r":
            return ThreeCompartmentFatigue(n_muscles, **params)
    except TypeError as error:
        raise ConfigError(f"make_fatigue({name!r}): invalid parameters {sorted(params)}: {error}.") from None
    raise ConfigError(f"make_fatigue: unknown fatigue model {name!r}; expected 'giat' or '3cc-r'.")
