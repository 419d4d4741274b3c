"""``torchmsk so``: static optimisation of a motion, as OpenSim's StaticOptimization analysis.

Writes ``<name>_StaticOptimization_activation.sto`` and ``<name>_StaticOptimization_force.sto``
in ``--out-dir``: one column per muscle (named as in the model), then the residual and reserve
actuators. Defaults reproduce OpenSim's formulation: activations squared, rigid tendon, active
force–length × force–velocity without passive force, activations in [0.01, 1], weak residuals on
the root body and a reserve on every other coordinate (optimal force 1, controls ±1000) unless
``--actuators`` files are given (OpenSim ``<ForceSet>`` files of Coordinate, Point and Torque
actuators, e.g. the pipeline's residual file; with them, only their actuators and the model's own
are applied). It prints the actuators it applies, counted by type, and refuses one that names a
body or coordinate the model lacks before any work. Without ``--external-loads`` the ground
reactions are estimated by the paper's ground model, as ``torchmsk id`` does.
"""
from __future__ import annotations

import os

import torch

from .common import add_model_args, float_list, load


def add_parser(sub) -> None:
    p = sub.add_parser("so", help="static optimisation (OpenSim's StaticOptimization)",
                       description=__doc__)
    add_model_args(p)
    p.add_argument("--external-loads", default=None, help="OpenSim ExternalLoads XML")
    p.add_argument("--lowpass", type=float, default=None, metavar="HZ")
    p.add_argument("--time-range", default=None, metavar="START,END")
    p.add_argument("--criterion", choices=["activation-squared", "crowninshield"],
                   default="activation-squared")
    p.add_argument("--actuators", action="append", default=[], metavar="XML",
                   help="ForceSet files of residual/reserve actuators (repeatable), instead of the "
                        "default residuals and reserves")
    p.add_argument("--name", default=None, help="output file prefix (default: the motion's file stem)")
    p.add_argument("--out-dir", required=True)
    p.set_defaults(run=run)


def run(args) -> int:
    from ..dynamics.actuators import (check_actuators, default_reserves, describe, from_model,
                                      read_actuators)
    from ..dynamics.tool import prepare_motion, run_inverse_dynamics
    from ..io.external_loads import read_external_loads
    from ..io.storage import write_storage
    from ..optim.static_opt import static_optimization
    model, mot = load(args)
    own = from_model(model)
    files = [(f, read_actuators(f)) for f in args.actuators]
    actuators = own + [a for _, acts in files for a in acts]
    if not args.actuators:
        actuators += default_reserves(model)
    check_actuators(model, actuators)
    print(f"actuators applied: {len(actuators)} ({describe(actuators)})")
    if own:
        print(f"  model's own: {describe(own)}")
    for f, acts in files:
        print(f"  {f}: {describe(acts)}")
    if not args.actuators:
        print("  default residuals and reserves (no --actuators): "
              f"{describe(actuators[len(own):])}")
    time_range = float_list(args.time_range, "--time-range", 2) if args.time_range else None
    prepared = prepare_motion(model, mot, lowpass_hz=args.lowpass, time_range=time_range,
                              missing="default" if args.missing_default else "error",
                              unknown="ignore" if args.ignore_unknown_columns else "error")
    loads = read_external_loads(args.external_loads) if args.external_loads else None
    with torch.no_grad():
        idr = run_inverse_dynamics(model, prepared, external_loads=loads)
        so = static_optimization(model, prepared, idr.tau, actuators=actuators, criterion=args.criterion)
    name = args.name or os.path.splitext(os.path.basename(str(args.motion)))[0]
    os.makedirs(args.out_dir, exist_ok=True)
    labels = so.muscle_names + so.actuator_names
    base = os.path.join(args.out_dir, f"{name}_StaticOptimization")
    write_storage(base + "_activation.sto", so.time, labels,
                  torch.cat([so.activation, so.controls], -1).cpu().numpy(), name="Static Optimization")
    write_storage(base + "_force.sto", so.time, labels,
                  torch.cat([so.force, so.actuator_force], -1).cpu().numpy(), name="Static Optimization")
    bad = int((~so.converged).sum())
    print(f"static optimisation ({args.criterion}) of {len(so.time)} frames: wrote {base}_activation.sto "
          f"and {base}_force.sto" + (f"; {bad} frames did not converge (see the residuals)" if bad else ""))
    return 0 if bad == 0 else 1
