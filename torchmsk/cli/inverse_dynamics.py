"""``torchmsk id``: inverse dynamics of a motion, as OpenSim's InverseDynamicsTool.

Writes an OpenSim ``.sto`` with ``time`` and one ``<coordinate>_moment`` (rotational) or
``<coordinate>_force`` column per coordinate. Without ``--external-loads`` the ground reactions
are estimated by the paper's ground model, and ``<out>_balance.sto`` (ZMP, nearest support point,
balance violation τ+, infeasible force, feet shares, contact of every contact point) plus the
estimated reactions as an OpenSim GRF ``<out>_grf.mot`` with its ``<out>_grf.xml`` are written too.
"""
from __future__ import annotations

import os

import numpy as np
import torch

from ..dynamics.labels import coordinate_force_labels
from .common import add_model_args, float_list, load, time_range


def add_parser(sub) -> None:
    p = sub.add_parser("id", help="inverse dynamics (OpenSim's InverseDynamicsTool)",
                       description=__doc__)
    add_model_args(p)
    p.add_argument("--external-loads", default=None, help="OpenSim ExternalLoads XML (e.g. measured GRFs)")
    p.add_argument("--lowpass", type=float, default=None, metavar="HZ",
                   help="low-pass cutoff for the coordinates (OpenSim's filter); default none")
    p.add_argument("--time-range", default=None, metavar="START,END")
    p.add_argument("--gravity", default=None, metavar="X,Y,Z", help="gravity in ground (m/s^2)")
    p.add_argument("--contact-split", choices=["zmp", "com"], default="zmp",
                   help="double-support split of the estimated ground wrench (com: the paper's rule)")
    p.add_argument("--out", required=True, help="output .sto")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..dynamics.contact import GroundContact
    from ..dynamics.tool import prepare_motion, run_inverse_dynamics
    from ..io.external_loads import read_external_loads
    from ..io.grf import write_ground_reactions
    from ..io.storage import write_storage
    model, mot = load(args)
    gravity = float_list(args.gravity, "--gravity", 3) if args.gravity else None
    prepared = prepare_motion(model, mot, lowpass_hz=args.lowpass, time_range=time_range(args.time_range, mot),
                              missing="default" if args.missing_default else "error",
                              unknown="ignore" if args.ignore_unknown_columns else "error")
    loads = read_external_loads(args.external_loads) if args.external_loads else None
    contact = None if loads else GroundContact(model, split=args.contact_split).to(model.dtype)
    with torch.no_grad():
        res = run_inverse_dynamics(model, prepared, external_loads=loads, gravity=gravity, contact=contact,
                                   fit_plane=True)
    write_storage(args.out, res.time, coordinate_force_labels(model), res.tau.cpu().numpy(),
                  name="Inverse Dynamics Generalized Forces")
    print(f"wrote {len(res.time)} frames of {model.n_q} generalized forces to {args.out}")
    if res.balance is not None:
        b = res.balance
        stem = os.path.splitext(args.out)[0]
        cols = {f"zmp_{a}": b.zmp[:, i] for i, a in enumerate("xyz")}
        cols.update({f"support_{a}": b.cop[:, i] for i, a in enumerate("xyz")})
        cols["zmp_inside"] = b.inside.to(b.zmp.dtype)
        cols.update({f"tau_plus_{a}": b.s[:, i] for i, a in enumerate("xyz")})
        cols["tau_plus_norm"] = b.s.norm(dim=-1)
        cols.update({f"force_residual_{a}": b.force_residual[:, i] for i, a in enumerate("xyz")})
        cols["share_right"], cols["share_left"] = b.weights[:, 0], b.weights[:, 1]
        for k, name in enumerate(contact.names):
            cols[f"contact_{name}"] = b.contact[:, k].to(b.zmp.dtype)
            for i, a in enumerate("xyz"):
                cols[f"point_{name}_{a}"] = b.points[:, k, i]
        write_storage(stem + "_balance.sto", res.time, list(cols),
                      np.stack([c.cpu().numpy() for c in cols.values()], -1), name="Balance")
        write_ground_reactions(stem + "_grf.mot", stem + "_grf.xml", res.time, model, b.loads,
                               ["right", "left"])
        inside = float(b.inside.float().mean())
        print(f"estimated ground reactions: ZMP inside the support polygon in {100 * inside:.1f}% of "
              f"frames, balance violation RMS {float(b.s.norm(dim=-1).pow(2).mean().sqrt()):.2f} N·m; "
              f"wrote {stem}_balance.sto, {stem}_grf.mot, {stem}_grf.xml")
    return 0
