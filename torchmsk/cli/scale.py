"""``torchmsk scale``: OpenSim's ScaleTool — a generic model scaled to a subject from a static trial.

Runs a ScaleTool setup XML as OpenSim 4.6 does: the generic model with the setup's marker set
(GenericModelMaker); scale factors from marker-pair measurements on the static trial and/or the
setup's manual scales, applied to bodies, joint frames, muscle paths, wrap objects and markers,
masses set to the subject's, muscle fibre and tendon slack lengths by their default-pose length
ratio (ModelScaler); inverse kinematics of the static trial averaged over its time range, then the
markers moved onto the captured ones (MarkerPlacer). Files named in the setup resolve relative to
the setup's folder; the flags override them. Writes an ``.osim`` that OpenSim and torchmsk load.

Example (opensim-models' gait2392 pipeline; its setup names ``gait2392_simbody.osim``, which is not
shipped beside it)::

    torchmsk scale --setup opensim-models/Pipelines/Gait2392_Simbody/subject01_Setup_Scale.xml \\
        --model opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim \\
        --out subject01.osim --scale-set subject01_scales.xml --static-pose subject01_static.mot
"""
from __future__ import annotations

import math

from ..errors import ConfigError

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("scale", help="scale a generic model to a subject (OpenSim ScaleTool setup)",
                       description=__doc__)
    p.add_argument("--setup", required=True, help="OpenSim ScaleTool setup XML (path or data key)")
    p.add_argument("--model", default=None,
                   help="generic .osim model (path or data key); default: the setup's model_file")
    p.add_argument("--static", default=None,
                   help="static trial .trc; default: the setup's marker_file (ModelScaler and "
                        "MarkerPlacer)")
    p.add_argument("--mass", type=float, default=None,
                   help="subject mass in kg; default: the setup's <mass> (<= 0 keeps the model's)")
    p.add_argument("--out", required=True, help="the scaled model (.osim) to write")
    p.add_argument("--scale-set", default=None, metavar="FILE.xml",
                   help="also write the applied scale factors as an OpenSim ScaleSet (the "
                        "setup's output_scale_file)")
    p.add_argument("--static-pose", default=None, metavar="FILE.mot",
                   help="also write the MarkerPlacer's static pose (degrees; the setup's "
                        "output_motion_file)")
    p.add_argument("--skip", action="append", default=[], metavar="TAG",
                   help="leave out generic-model elements with this tag instead of failing "
                        "(repeatable); they are written back unscaled, which is refused for paths, "
                        "frames and wrap objects")
    p.add_argument("--device", default=None, help="torch device, e.g. cuda")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..optim.scale_tool import scale
    result = scale(args.setup, model=args.model, static=args.static, mass=args.mass, out=args.out,
                   skip=args.skip, device=args.device)
    uniform = {b: f for b, f in result.factors.items() if f != (1.0, 1.0, 1.0)}
    print(f"scaled {result.model_file} with {result.setup.file}")
    for body, f in uniform.items():
        print(f"  {body:24s} " + " ".join(f"{v:.5f}" for v in f))
    print(f"  total mass {result.model.total_mass:.3f} kg")
    if result.static_pose is not None:
        errors = list(result.marker_errors.values())
        rms = math.sqrt(sum(e * e for e in errors) / len(errors))
        worst = max(result.marker_errors, key=result.marker_errors.get)
        print(f"  static pose (IK of {', '.join(result.static_files)}): marker error RMS "
              f"{rms * 1000:.1f} mm, max {result.marker_errors[worst] * 1000:.1f} mm ({worst})")
        print(f"  {len(result.moved_markers)} markers placed"
              + (f"; deleted (not in the trial): {result.deleted_markers}"
                 if result.deleted_markers else ""))
    print(f"wrote {result.out}")
    if args.scale_set:
        from ..io.osim_writer import write_scale_set
        write_scale_set(args.scale_set, result.factors, name=result.setup.name)
        print(f"wrote {args.scale_set}")
    if args.static_pose:
        if result.static_pose is None:
            raise ConfigError("--static-pose: the setup has no applied <MarkerPlacer>, so there is "
                              "no static pose")
        from ..io.motion import write_motion
        write_motion(args.static_pose, result.model, [result.static_time], result.static_pose[None],
                     name="static pose")
        print(f"wrote {args.static_pose}")
    return 0
