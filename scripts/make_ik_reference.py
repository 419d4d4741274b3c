"""OpenSim 4.6 inverse-kinematics references for torchmsk's IK tests (tests/test_ik.py).

What: runs OpenSim's InverseKinematicsTool on two shared trials and writes compact results to
``tests/data/ik/``:

1. ``subject01_walk1_ik_osim46.csv`` — gait2392 ``subject01_simbody.osim`` (OutputReference),
   ``subject01_walk1.trc`` with ``subject01_Setup_IK.xml`` (0.5–2.5 s): the coordinates (degrees /
   metres as OpenSim writes them) and per-frame marker error RMS / max (m).
2. ``rajagopal_walk_ik_osim46.csv`` — Rajagopal2016 scaled the way the Rajagopal pipeline did it:
   the generic ``Models/Rajagopal/Rajagopal2016.osim`` scaled by ``Scale/scaleSet_applied_walk.xml``
   (``Model::scale``, preserve_mass_distribution false as in ``scale_setup_walk.xml``) with its
   markers replaced by the placed ones of ``Scale/subject_scaled_walk_markerset.xml`` (the IK setup
   ``IK/ik_setup_walk.xml`` expects ``../Scale/subject_scaled_walk.osim``, which opensim-models does
   not ship; this reproduces it), then IK on ``ExpData/motion_capture_walk.trc`` with that setup.
3. ``rajagopal_scaled_geometry.json`` — of that scaled model, for torchmsk's own scaling
   (``torchmsk.optim.scale``): every body's mass and mass centre, every joint's parent/child frame
   translation in its body, and every marker's position in ground at the default pose.
4. ``gait2392_subject01_scale.json`` — OpenSim's ScaleTool (ModelScaler only, MarkerPlacer off)
   with ``subject01_Setup_Scale.xml`` on the generic ``gait2392_thelen2003muscle.osim`` and
   ``gait2392_Scale_MarkerSet.xml``: the applied scale factors per body (measurements from
   ``subject01_static.trc`` 1–2 s, then the setup's manual scales) and the scaled body masses
   (mass distribution preserved, 72.6 kg).

How to run (the OpenSim venv; deterministic; needs the shared data):

    /work/osimenv/bin/python scripts/make_ik_reference.py [DATA_ROOT]

DATA_ROOT defaults to $TORCHMSK_DATA or ../shared/data.
"""
from __future__ import annotations

import csv
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import opensim as osim

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "tests" / "data" / "ik"


def _root() -> Path:
    if len(sys.argv) > 1:
        return Path(sys.argv[1])
    return Path(os.environ.get("TORCHMSK_DATA", REPO.parent / "shared" / "data"))


def _read_sto(path: Path) -> tuple[list[str], list[list[float]]]:
    lines = path.read_text().splitlines()
    end = next(i for i, l in enumerate(lines) if l.strip().lower() == "endheader")
    labels = [l for l in lines[end + 1].split("\t") if l.strip()]
    rows = [[float(x) for x in l.split()] for l in lines[end + 2:] if l.strip()]
    return [l.strip() for l in labels], rows


def _run_ik(setup: Path, model: osim.Model, trc: Path, work: Path) -> tuple[float, int]:
    tool = osim.InverseKinematicsTool(str(setup))
    tool.setModel(model)
    tool.setMarkerDataFileName(str(trc))
    tool.setResultsDir(str(work))
    tool.setOutputMotionFileName(str(work / "ik.mot"))
    t = time.perf_counter()
    tool.run()
    return time.perf_counter() - t, 0


def _write(name: str, work: Path, trial: str) -> None:
    labels, rows = _read_sto(work / "ik.mot")
    elabels, erows = _read_sto(work / f"{trial}_ik_marker_errors.sto")
    ri, mi = elabels.index("marker_error_RMS"), elabels.index("marker_error_max")
    with open(OUT / name, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(labels + ["marker_error_RMS", "marker_error_max"])
        for r, e in zip(rows, erows):
            w.writerow([f"{v:.8g}" for v in r] + [f"{e[ri]:.6g}", f"{e[mi]:.6g}"])


def subject01(root: Path, work: Path) -> None:
    d = root / "opensim-models/Pipelines/Gait2392_Simbody"
    model = osim.Model(str(d / "OutputReference/subject01_simbody.osim"))
    _run_ik(d / "subject01_Setup_IK.xml", model, d / "subject01_walk1.trc", work)
    _write("subject01_walk1_ik_osim46.csv", work, "subject01")


def rajagopal_scaled(root: Path) -> osim.Model:
    d = root / "opensim-models/Pipelines/Rajagopal"
    model = osim.Model(str(root / "opensim-models/Models/Rajagopal/Rajagopal2016.osim"))
    state = model.initSystem()
    scale_set = osim.ScaleSet(str(d / "Scale/scaleSet_applied_walk.xml"))
    model.scale(state, scale_set, False, -1.0)
    markers = osim.MarkerSet(str(d / "Scale/subject_scaled_walk_markerset.xml"))
    model.updateMarkerSet(markers)
    model.finalizeConnections()
    model.initSystem()
    return model


def rajagopal_geometry(model: osim.Model) -> dict:
    state = model.initSystem()
    out = {"bodies": {}, "joints": {}, "markers": {}}
    for b in model.getBodySet():
        c = b.getMassCenter()
        out["bodies"][b.getName()] = {"mass": b.getMass(), "mass_center": [c[0], c[1], c[2]]}
    for j in model.getJointSet():
        pf = j.getParentFrame().findTransformInBaseFrame().p()
        cf = j.getChildFrame().findTransformInBaseFrame().p()
        out["joints"][j.getName()] = {"parent": [pf[0], pf[1], pf[2]],
                                      "child": [cf[0], cf[1], cf[2]]}
    for m in model.getMarkerSet():
        p = m.getLocationInGround(state)
        out["markers"][m.getName()] = [p[0], p[1], p[2]]
    return out


def rajagopal(root: Path, work: Path) -> None:
    d = root / "opensim-models/Pipelines/Rajagopal"
    model = rajagopal_scaled(root)
    geometry = rajagopal_geometry(model)
    with open(OUT / "rajagopal_scaled_geometry.json", "w") as f:
        json.dump(geometry, f, indent=0, sort_keys=True)
    _run_ik(d / "IK/ik_setup_walk.xml", model, d / "ExpData/motion_capture_walk.trc", work)
    _write("rajagopal_walk_ik_osim46.csv", work, "walk")


def gait2392_scale(root: Path, work: Path) -> None:
    d = root / "opensim-models/Pipelines/Gait2392_Simbody"
    tool = osim.ScaleTool(str(d / "subject01_Setup_Scale.xml"))
    model = osim.Model(str(root / "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim"))
    model.updMarkerSet().clearAndDestroy()
    model.updateMarkerSet(osim.MarkerSet(str(d / "gait2392_Scale_MarkerSet.xml")))
    model.initSystem()
    scaler = tool.getModelScaler()
    scaler.setMarkerFileName(str(d / "subject01_static.trc"))
    scaler.setOutputScaleFileName(str(work / "scales.xml"))
    scaler.setOutputModelFileName(str(work / "scaled.osim"))
    scaler.processModel(model, "", tool.getSubjectMass())
    scales = {}
    for s in osim.ScaleSet(str(work / "scales.xml")):
        v = s.getScaleFactors()
        scales[s.getSegmentName()] = [v[0], v[1], v[2]]
    scaled = osim.Model(str(work / "scaled.osim"))
    masses = {b.getName(): b.getMass() for b in scaled.getBodySet()}
    with open(OUT / "gait2392_subject01_scale.json", "w") as f:
        json.dump({"scales": scales, "masses": masses, "mass": tool.getSubjectMass()}, f,
                  indent=0, sort_keys=True)


def main() -> None:
    osim.Logger.setLevelString("error")
    root = _root()
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        subject01(root, Path(tmp))
    with tempfile.TemporaryDirectory() as tmp:
        rajagopal(root, Path(tmp))
    with tempfile.TemporaryDirectory() as tmp:
        gait2392_scale(root, Path(tmp))
    for p in sorted(OUT.iterdir()):
        print(p.relative_to(REPO), p.stat().st_size, "bytes")


if __name__ == "__main__":
    main()
