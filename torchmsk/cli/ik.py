"""``torchmsk ik``: inverse kinematics — model coordinates from captured markers or a BVH motion,
written as an OpenSim ``.mot`` (degrees) that ``torchmsk id``, ``so`` and ``convert`` read.

Markers (``--markers FILE.trc|.c3d``): OpenSim's IK objective, solved for all frames at once. With
``--setup IK_SETUP.xml`` the OpenSim setup's ``IKTaskSet`` (marker and coordinate weights) and
``time_range`` are used, and its ``model_file`` / ``marker_file`` unless given here; without one
every marker the model and the file share has weight 1. OpenSim's rules: markers missing in a
frame are skipped in that frame; clamped coordinates keep to their ranges; locked ones stay put.

Frames whose visible markers cannot determine the pose (all markers of a body missing, too few
left on it) are not solved: ``--undetermined skip`` (default) leaves them out of the ``.mot``,
``interpolate`` fills gaps of at most ``--max-gap`` frames between solved ones, ``error`` refuses.
Every frame's status (``solved``, ``undetermined``, ``interpolated``, ``suspect`` — an error that
stands out from the trial even after restarts —, ``not_converged``), the markers seen and its
marker error go to a status table beside the output (``--status``); the summary's marker error
is over the solved frames.

BVH (``--bvh FILE.bvh --map MAP``): virtual markers at the BVH joint centres tied to model points
by a map (a path, or a name under ``configs/bvh_maps/`` such as ``cmu_poser_to_gait2392``); the
BVH units are checked against the model's segment lengths; every joint range is respected.

Examples::

    torchmsk ik --model subject01_simbody.osim --markers subject01_walk1.trc \\
        --setup subject01_Setup_IK.xml --out walk_ik.mot
    torchmsk ik --model gait2392_thelen2003muscle.osim --bvh cmu_10_01_soccer_kick_poserskel.bvh \\
        --map cmu_poser_to_gait2392 --out kick.mot
    torchmsk ik --model Rajagopal2016.osim --scale-set Scale/scaleSet_applied_walk.xml \\
        --marker-set Scale/subject_scaled_walk_markerset.xml --setup IK/ik_setup_walk.xml --out walk.mot
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import ConfigError
from ..io.trc import read_markers

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("ik", help="inverse kinematics from markers (.trc/.c3d) or BVH",
                       description=__doc__)
    p.add_argument("--model", default=None,
                   help="OpenSim .osim model (path or data key); default: the setup's model_file")
    p.add_argument("--skip", action="append", default=[], metavar="TAG",
                   help="leave out model elements with this tag instead of failing (repeatable)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--markers", default=None, help="marker trajectories: .trc or .c3d")
    src.add_argument("--bvh", default=None, help="a BVH motion (needs --map)")
    p.add_argument("--setup", default=None, help="OpenSim InverseKinematicsTool setup XML")
    p.add_argument("--scale-set", default=None,
                   help="scale the model first by this OpenSim ScaleSet XML (ScaleTool's output)")
    p.add_argument("--marker-set", default=None,
                   help="replace / add the model's markers with this OpenSim MarkerSet XML (e.g. "
                        "ScaleTool's placed markers)")
    p.add_argument("--map", default=None, help="BVH map: a YAML path or a name in configs/bvh_maps/")
    p.add_argument("--out", required=True, help="output .mot")
    p.add_argument("--time-range", default=None, metavar="START,END",
                   help="seconds (default: the setup's time_range, else all frames)")
    p.add_argument("--units", default=None,
                   help="marker units when the file's header lacks them or is wrong (m, cm, mm)")
    p.add_argument("--up", default=None,
                   help="vertical axis of the marker file: y, z, x (or -y ...), or 'auto' to detect "
                        "it (default: y for .trc as OpenSim writes them, auto for .c3d)")
    p.add_argument("--bounds", choices=("clamped", "all", "none"), default=None,
                   help="coordinate ranges to respect (default: clamped for markers, all for BVH)")
    p.add_argument("--smoothness", type=float, default=0.0,
                   help="weight of the temporal smoothness term 1/2 w |q_t - q_(t-1)|^2")
    p.add_argument("--iterations", type=int, default=40, help="Levenberg-Marquardt iterations")
    p.add_argument("--undetermined", choices=("skip", "interpolate", "error"), default="skip",
                   help="frames whose visible markers do not determine the pose: leave them out "
                        "(default), interpolate short gaps, or refuse")
    p.add_argument("--max-gap", type=int, default=10, metavar="FRAMES",
                   help="the longest gap --undetermined interpolate fills (default 10 frames)")
    p.add_argument("--status", default=None,
                   help="per-frame status table (TSV: time, status, markers seen, marker error "
                        "RMS and max in m); default OUT with .status.tsv for .mot")
    p.add_argument("--errors", default=None,
                   help="also write per-frame marker errors (RMS, max; m) to this .sto")
    p.add_argument("--device", default=None, help="torch device, e.g. cuda")
    p.set_defaults(run=run)


def _time_range(args, setup):
    if args.time_range:
        from .common import float_list
        return tuple(float_list(args.time_range, "--time-range", 2))
    if setup is not None and np.all(np.isfinite(setup.time_range)):
        return setup.time_range
    return None


def run(args) -> int:
    from ..model.model import load_model
    setup = None
    if args.setup:
        from ..io.ik_setup import read_ik_setup
        setup = read_ik_setup(args.setup)
    model_file = args.model or (setup.model_file if setup else None)
    if not model_file:
        raise ConfigError("torchmsk ik: give --model (or a --setup whose model_file names one)")
    model = load_model(model_file, skip=args.skip, device=args.device)
    if args.scale_set or args.marker_set:
        from ..io.ik_setup import read_marker_set, read_scale_set
        from ..optim.scale import scale_model
        markers = read_marker_set(args.marker_set, model.body_names) if args.marker_set else None
        factors = read_scale_set(args.scale_set) if args.scale_set else {}
        model = scale_model(model, factors, markers=markers)
    options = {"smoothness": args.smoothness, "max_iterations": args.iterations,
               "undetermined": args.undetermined, "max_gap": args.max_gap}
    if args.bvh:
        if not args.map:
            raise ConfigError("torchmsk ik --bvh needs --map (a YAML file or a name in "
                              "configs/bvh_maps/, e.g. cmu_poser_to_gait2392)")
        from ..io.bvh import read_bvh, read_bvh_map
        from ..optim.ik import run_bvh_ik
        bvh = read_bvh(args.bvh)
        tr = _time_range(args, setup)
        if tr is not None:
            keep = (bvh.time >= tr[0] - 1e-9) & (bvh.time <= tr[1] + 1e-9)
            first = int(np.argmax(keep))
            bvh.motion = bvh.motion[keep]
            start = first * bvh.frame_time
        else:
            start = 0.0
        result = run_bvh_ik(model, bvh, read_bvh_map(args.map), bounds=args.bounds or "all",
                            **options)
        result.time = result.time + start
    else:
        marker_file = args.markers or (setup.marker_file if setup else None)
        if not marker_file:
            raise ConfigError("torchmsk ik: give --markers FILE.trc|.c3d or --bvh FILE.bvh (or a "
                              "--setup whose marker_file names one)")
        from ..io.ik_setup import check_against_model
        from ..optim.ik import run_ik
        data = read_markers(marker_file, units=args.units, up=args.up)
        weights, tasks, coords = None, [], None
        if setup is not None:
            check_against_model(setup, model)
            weights, tasks = setup.marker_weights, setup.coordinate_tasks
            if setup.coordinate_file:
                from ..io.motion import read_motion
                coords = read_motion(setup.coordinate_file)
        result = run_ik(model, data, weights, tasks, coordinate_data=coords,
                        time_range=_time_range(args, setup), bounds=args.bounds or "clamped",
                        **options)
    return _write(args, model, result)


def _status_path(args) -> str:
    if args.status:
        return args.status
    stem = args.out[:-4] if args.out.lower().endswith((".mot", ".sto")) else args.out
    return stem + ".status.tsv"


def write_status(path: str, result) -> None:
    """The per-frame status table of an :class:`~torchmsk.optim.ik.IKResult` (TSV)."""
    rms, mx = result.rms.cpu().numpy(), result.max.cpu().numpy()
    seen = result.seen.cpu().numpy()
    lines = ["time\tstatus\tmarkers_seen\tmarker_error_RMS\tmarker_error_max"]
    lines += [f"{t:.6f}\t{s}\t{int(n)}\t{e:.6g}\t{m:.6g}"
              for t, s, n, e, m in zip(result.time, result.status, seen, rms, mx)]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def _write(args, model, result) -> int:
    import torch

    from ..errors import MotionError
    from ..io.motion import write_motion
    from ..io.storage import write_storage
    from ..optim.ik.determinacy import describe_frames
    keep = np.isfinite(result.q.cpu().numpy()).all(-1)
    if not keep.any():
        raise MotionError(f"torchmsk ik: no frame of {len(keep)} could be solved (too few visible "
                          f"markers in every frame); see the warnings above")
    time = np.asarray(result.time, float)
    write_motion(args.out, model, time[keep], result.q[torch.as_tensor(keep, device=result.q.device)],
                 in_degrees=True, name=os.path.splitext(os.path.basename(args.out))[0])
    if args.errors:
        write_storage(args.errors, time[keep], ["marker_error_RMS", "marker_error_max"],
                      np.stack([result.rms.cpu().numpy(), result.max.cpu().numpy()], 1)[keep],
                      name="Model Marker Errors from IK")
    status_file = _status_path(args)
    write_status(status_file, result)
    s = result.summary()
    counts = ", ".join(f"{s[k]} {k}" for k in ("solved", "interpolated", "undetermined", "suspect",
                                               "not_converged") if s[k])
    print(f"wrote {int(keep.sum())} of {len(keep)} frames to {args.out}; {counts}; marker error "
          f"over the {s['solved']} solved frames: RMS {1000 * s['rms_mean']:.1f} mm mean, max "
          f"{1000 * s['max']:.1f} mm; statuses in {status_file}")
    left = np.nonzero(~keep)[0]
    if len(left):
        print(f"  left out (undetermined): {describe_frames(left, time)}")
    flagged = np.nonzero(np.isin(result.status, ("suspect", "not_converged", "interpolated")))[0]
    if len(flagged):
        print(f"  written but flagged (interpolated / suspect / not converged): "
              f"{describe_frames(flagged, time)}")
    return 0
