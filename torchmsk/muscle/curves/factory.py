"""The curve families by name."""
from __future__ import annotations

from collections.abc import Mapping, Sequence

from ...errors import ConfigError
from .base import MuscleCurves
from .degroote import DeGrooteFregly2016Curves
from .millard import Millard2012Curves
from .thelen import Thelen2003Curves


FAMILIES = {
    "thelen2003": Thelen2003Curves,
    "degroote2016": DeGrooteFregly2016Curves,
    "millard2012": Millard2012Curves,
}


def make_curves(family: str, params: Sequence[Mapping], **options) -> MuscleCurves:
    """The curves of one family for a list of muscles.

    Args:
        family: ``"thelen2003"``, ``"degroote2016"`` or ``"millard2012"`` (case-insensitive).
        params: one dict per muscle, keyed like the OpenSim XML elements (an optional ``"name"``
            names the muscle in error messages); missing keys take OpenSim's defaults.
        options: family-specific keyword arguments (``constants=`` for degroote2016).

    Raises:
        ConfigError: unknown family or option. ModelError: an invalid muscle parameter.
    """
    key = str(family).lower()
    if key not in FAMILIES:
        raise ConfigError(f"unknown muscle curve family {family!r}; choose one of {sorted(FAMILIES)}")
    try:
        return FAMILIES[key](params, **options)
    except TypeError as err:
        if "unexpected keyword" in str(err):
            raise ConfigError(f"muscle curve family {key!r} does not take option(s) {sorted(options)}: {err}") from None
        raise
