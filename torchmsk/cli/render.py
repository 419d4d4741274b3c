"""``torchmsk render``: a run directory's comparison video (MP4 or GIF), a still (PNG) and/or its
figures, offscreen (EGL; Mesa's llvmpipe without a GPU).

    torchmsk render --run RUN_DIR --out comparison.mp4 [--layout side-by-side|overlay|repetitions]
    torchmsk render --run RUN_DIR --still frame.png --time 1.2
    torchmsk render --run RUN_DIR --figures RUN_DIR/figures

The run directory's contract is in ``torchmsk.io.rundir``. Without a working offscreen
OpenGL it stops with a message that says what to install (before loading anything else)."""
from __future__ import annotations

from ..errors import ConfigError


def add_parser(sub) -> None:
    from ..render.video import LAYOUTS, VideoSettings
    d = VideoSettings()
    p = sub.add_parser("render", help="comparison videos, stills and figures of a run directory",
                       description=__doc__)
    # dest is not "run": main() dispatches on args.run (the tool's function)
    p.add_argument("--run", dest="run_dir", required=True, metavar="RUN_DIR", help="the run directory")
    p.add_argument("--out", default=None, metavar="FILE.mp4", help="write the video here (.mp4 or .gif)")
    p.add_argument("--still", default=None, metavar="FILE.png", help="write one frame as PNG")
    p.add_argument("--time", type=float, default=None,
                   help="the still's time on the video clock, s (default: the middle)")
    p.add_argument("--figures", default=None, metavar="DIR", help="write the figures (PNG) here")
    p.add_argument("--layout", choices=LAYOUTS, default=d.layout)
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--fps", type=float, default=d.fps)
    p.add_argument("--ghost", action="store_true", help="side-by-side: the original as a ghost "
                   "in the converted panel too")
    p.add_argument("--no-muscles", dest="muscles", action="store_false")
    p.add_argument("--no-overlays", dest="overlays", action="store_false",
                   help="leave out contacts, support polygon, ZMP and GRF arrows")
    p.add_argument("--no-labels", dest="labels", action="store_false")
    p.add_argument("--color-by", choices=("activation", "fatigue", "none"), default=d.color_by)
    p.add_argument("--reps", default=",".join(map(str, d.repetitions)),
                   help="layout=repetitions: comma-separated repetition numbers (default 1,20,50)")
    p.add_argument("--time-mode", dest="time_mode", choices=("real", "normalized"), default=d.time,
                   help="each motion on its own clock, or all stretched to the same length")
    p.add_argument("--max-faces", type=int, default=d.max_faces,
                   help="bone mesh triangles per body after decimation (0: keep all)")
    p.add_argument("--samples", type=int, default=d.samples, help="MSAA samples (0: off, faster)")
    p.add_argument("--distance", type=float, default=d.camera_distance, help="camera distance, m")
    p.add_argument("--azimuth", type=float, default=d.camera_azimuth,
                   help="camera angle about the vertical, degrees (0: from the right side)")
    p.add_argument("--elevation", type=float, default=d.camera_elevation, help="degrees")
    p.set_defaults(run=run)


def _settings(args):
    from ..render.video import VideoSettings
    try:
        reps = tuple(int(x) for x in args.reps.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--reps: expected comma-separated integers, got {args.reps!r}") from None
    s = VideoSettings(layout=args.layout, width=args.width, height=args.height, fps=args.fps,
                      ghost=args.ghost, muscles=args.muscles, color_by=args.color_by,
                      overlays=args.overlays, repetitions=reps, time=args.time_mode,
                      labels=args.labels, max_faces=args.max_faces or None, samples=args.samples,
                      camera_distance=args.distance, camera_azimuth=args.azimuth,
                      camera_elevation=args.elevation)
    s.validate()
    return s


def run(args) -> int:
    if not (args.out or args.still or args.figures):
        raise ConfigError("nothing to do: give --out FILE.mp4, --still FILE.png and/or --figures DIR")
    settings = _settings(args)
    if args.out or args.still:
        from ..render.gl import check_gl
        renderer = check_gl()           # fails here, with what to install, if GL cannot work
        print(f"offscreen OpenGL: {renderer}")
    from ..io.rundir import read_run_dir
    run_dir = read_run_dir(args.run_dir)
    if args.out:
        from ..render.video import render_video
        out = render_video(run_dir, args.out, settings, progress=True)
        print(f"wrote {out}")
    if args.still:
        from ..render.video import render_still
        out = render_still(run_dir, args.still, settings, time=args.time)
        print(f"wrote {out}")
    if args.figures:
        from ..render.figures import make_figures
        for path in make_figures(run_dir, args.figures):
            print(f"wrote {path}")
    return 0
