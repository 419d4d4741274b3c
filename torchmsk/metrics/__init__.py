"""Physical-plausibility metrics of motions (joint positions or model motions), with their published
definitions: :mod:`.plausibility`."""
from __future__ import annotations
