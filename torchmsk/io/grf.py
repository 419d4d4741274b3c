"""Writing ground reactions as OpenSim does: a GRF ``.mot`` (force, point, torque columns per
load) and the ``ExternalLoads`` XML that applies them, so OpenSim's own tools can use them."""
from __future__ import annotations

import os

import numpy as np

from .storage import atomic_write_text, write_storage

__all__ = ["write_ground_reactions"]


def write_ground_reactions(mot_path: str | os.PathLike, xml_path: str | os.PathLike, time, model,
                           loads, names: list[str] | None = None) -> None:
    """Write ``loads`` (a :class:`~torchmsk.dynamics.rnea.BodyLoads` over ``time (T,)``, all in
    ground) as ``mot_path`` + ``xml_path``. Columns per load ``NAME``: ``NAME_force_v{x,y,z}``,
    ``NAME_force_p{x,y,z}``, ``NAME_torque_{x,y,z}``; the XML names the .mot relative to itself."""
    body = loads.body.tolist()
    names = names or [f"ground_{i}" for i in range(len(body))]
    F, P, M = (np.asarray(x.detach().cpu(), float) for x in (loads.force, loads.point, loads.torque))
    labels, cols = [], []
    for i, n in enumerate(names):
        labels += [f"{n}_force_v{a}" for a in "xyz"] + [f"{n}_force_p{a}" for a in "xyz"] + \
                  [f"{n}_torque_{a}" for a in "xyz"]
        cols += [F[:, i], P[:, i], M[:, i]]
    write_storage(mot_path, time, labels, np.concatenate(cols, axis=1), name="GroundReactions")
    forces = "".join(f"""
\t\t\t<ExternalForce name="{n}">
\t\t\t\t<applied_to_body>{model.body_names[b]}</applied_to_body>
\t\t\t\t<force_expressed_in_body>ground</force_expressed_in_body>
\t\t\t\t<point_expressed_in_body>ground</point_expressed_in_body>
\t\t\t\t<force_identifier>{n}_force_v</force_identifier>
\t\t\t\t<point_identifier>{n}_force_p</point_identifier>
\t\t\t\t<torque_identifier>{n}_torque_</torque_identifier>
\t\t\t</ExternalForce>""" for n, b in zip(names, body))
    rel = os.path.relpath(os.path.abspath(mot_path), os.path.dirname(os.path.abspath(xml_path)))
    atomic_write_text(xml_path, f"""<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
\t<ExternalLoads name="torchmsk_ground_reactions">
\t\t<objects>{forces}
\t\t</objects>
\t\t<groups />
\t\t<datafile>{rel}</datafile>
\t</ExternalLoads>
</OpenSimDocument>
""")
