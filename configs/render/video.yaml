# render=video: at the end of a run, render the comparison video (and figures) into the run
# directory with torchmsk.render.video.render_from_config(run_dir, cfg.render).
# Every key but enabled/out/figures is a field of torchmsk.render.video.VideoSettings.
enabled: true
out: comparison.mp4          # relative to the run directory
figures: true                # also RUN_DIR/figures/*.png
layout: side-by-side         # side-by-side | overlay | repetitions
width: 640
height: 480
fps: 30
ghost: false                 # side-by-side: the original also as a ghost in the converted panel
muscles: true
color_by: activation         # activation | fatigue | none
overlays: true               # contacts, support polygon, ZMP, GRF arrows (ground.json)
repetitions: [1, 20, 50]     # layout=repetitions: the panels
time: real                   # real | normalized
labels: true
max_faces: 3000              # bone triangles per body after decimation (null: all)
samples: 4                   # MSAA samples (0: off, faster on a CPU)
camera_distance: 3.6
camera_azimuth: 0.0
camera_elevation: 8.0
yfov: 40.0
crf: 20
