"""Offscreen rendering speed: frames per second at 640x480 with the bone meshes and 92 muscles.

Fixed workload: gait2392 scaled to subject01 (12 bodies with meshes, 92 muscles), OpenSim's IK of
walk 1 from 0.5 s (60 Hz), every frame: move the bodies by forward kinematics (computed for all
frames up front, as ``torchmsk render`` does), rebuild the 92 muscle tubes along their paths,
render, read the pixels back. Cases, measured in the same run:

  full-640       one body at 640x480, every bone triangle (37k, no decimation), 92 muscles
  video-2x320    ``torchmsk render``'s default: two bodies side by side (two 320x480 panels),
                 meshes decimated to 3000 triangles per body, 4x MSAA
  video-noaa     the same without multisampling (``--samples 0``)
  stock-640      the peer: full-640 drawn by pyrender's own pipeline (per-pixel PBR shading,
                 two directional lights, 4x MSAA, colour + depth read back)

Printed per case: frames/s (wall), CPU seconds per frame (this process, llvmpipe's threads
included) and the speed-up over the peer. The machine's load average is printed too: on shared
cores the wall-clock rate drops with the load, CPU time per frame much less.

Run (the goal is >= 10 frames/s at 640x480 on the CPU, EGL + llvmpipe):

    TORCHMSK_DATA=/work/shared/data .venv/bin/python scripts/bench_render.py [--frames 120]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

import torchmsk
from torchmsk.render.meshes import MeshSettings, body_meshes
from torchmsk.render.camera import Camera, follow, look_at
from torchmsk.render.geometry import activation_colors
from torchmsk.render.gl import check_gl
from torchmsk.render.scene import ModelScene

MODEL = "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
MOTION = "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot"


def workload(frames: int):
    model = torchmsk.load_model(MODEL)
    motion = torchmsk.read_motion(MOTION).window(0.5, None)
    q = torchmsk.motion_coordinates(motion, model)[:frames]
    with torch.no_grad():
        kin = model.kinematics(q)
        pts, active = model.paths.points(kin.q, kin.R, kin.p)
    rng = np.random.default_rng(0)
    colors = activation_colors(rng.uniform(0, 1, (len(q), len(model.muscle_names))))
    return model, kin.R.numpy(), kin.p.numpy(), pts.numpy(), active.numpy(), colors


def stock(scene: ModelScene):
    """Swap in pyrender's untouched renderer and lights (the peer)."""
    pr = scene._pr
    scene.renderer.delete()
    scene.renderer = pr.OffscreenRenderer(*scene.viewport)
    light = pr.DirectionalLight(color=np.ones(3), intensity=3.0)
    scene.head_light = scene.scene.add(light, pose=np.eye(4))
    above = look_at([0.3, 5.0, 0.3], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    scene.scene.add(pr.DirectionalLight(color=np.ones(3), intensity=1.5), pose=above)
    scene.scene.ambient_light = np.full(3, 0.3)

    def render(visible, pose, **_):
        scene._show(visible)
        scene.scene.set_pose(scene.camera_node, pose)
        scene.scene.set_pose(scene.head_light, pose)
        return scene.renderer.render(scene.scene)[0]
    scene.render = render
    return scene


def run_case(name: str, data, *, panels: int, max_faces, samples: int, peer: bool = False,
             width: int = 640, height: int = 480) -> dict:
    model, R, p, pts, active, colors = data
    meshes = body_meshes(model, MeshSettings(max_faces=max_faces))
    n_faces = sum(m.n_faces for m in meshes.values())
    pelvis = p[:, model.body_index["pelvis"]]
    targets = follow(pelvis, np.array([0.0, 1.0, 0.0]), 60.0)
    scene = ModelScene(model, meshes, instances=panels, viewport=(width // panels, height),
                       ground_center=pelvis.mean(0), samples=samples)
    if peer:
        stock(scene)
    camera = Camera()

    def frame(i: int) -> np.ndarray:
        for k in range(panels):
            scene.set_pose(k, R[i], p[i])
            scene.set_muscles(k, pts[i], active[i], colors[i])
        pose = camera.pose(targets[i])
        return np.concatenate([scene.render([k], pose) for k in range(panels)], axis=1)

    frame(0)                                         # compile shaders, upload meshes
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(len(R)):
        image = frame(i)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    scene.close()
    assert image.shape == (height, width, 3)
    return {"case": name, "fps": len(R) / wall, "cpu_ms": 1000 * cpu / len(R), "faces": n_faces}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    args = ap.parse_args()
    renderer = check_gl()
    data = workload(args.frames)
    print(f"renderer: {renderer}; {os.cpu_count()} CPUs; load average before: "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}; {len(data[1])} frames, "
          f"{len(data[0].muscle_names)} muscles")
    cases = [
        run_case("full-640", data, panels=1, max_faces=None, samples=4),
        run_case("video-2x320", data, panels=2, max_faces=3000, samples=4),
        run_case("video-noaa", data, panels=2, max_faces=3000, samples=0),
        run_case("stock-640", data, panels=1, max_faces=None, samples=4, peer=True),
    ]
    peer = cases[-1]["fps"]
    print(f"{'case':<13}{'frames/s':>10}{'CPU ms/frame':>14}{'triangles':>11}{'vs stock':>10}")
    for c in cases:
        print(f"{c['case']:<13}{c['fps']:>10.1f}{c['cpu_ms']:>14.1f}{c['faces']:>11d}{c['fps'] / peer:>9.2f}x")
    print(f"load average after: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
