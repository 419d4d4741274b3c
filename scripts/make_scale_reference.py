"""OpenSim 4.6 ScaleTool references for ``torchmsk scale`` (tests/test_scale_tool.py).

What: runs OpenSim's whole ScaleTool (GenericModelMaker, ModelScaler, MarkerPlacer) on
``Pipelines/Gait2392_Simbody/subject01_Setup_Scale.xml`` with ``subject01_static.trc``. The setup
names ``gait2392_simbody.osim``, which opensim-models does not ship beside it; the generic
``Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim`` is copied under that name into a
scratch copy of the pipeline folder (the same thing ``torchmsk scale --model`` does). It writes
``tests/data/opensim/subject01_scale_tool.json``: the applied scale factors per body, and of the
scaled model every body's mass, mass centre and inertia, every joint frame's translation in its
base body, every marker's body and location, every muscle's optimal fibre and tendon slack length,
every wrap object's translation and size, and the static pose the MarkerPlacer's IK found.

It also writes ``tests/data/opensim/rajagopal_scale_tool.json`` (and ``hamner_scale_tool.json``:
made-up non-uniform factors on FullBodyModel_Hamner2010_v2_0's pelvis, femur, torso and arm, the
mass distribution preserved at 80 kg): ScaleTool with a manual
``ScaleSet`` (``<ScaleSet file="scaleSet_applied_walk.xml"/>``, the Rajagopal pipeline's applied
factors: non-uniform on the pelvis and feet, which carry wrap cylinders and ellipsoids),
``preserve_mass_distribution`` false, no subject mass, no MarkerPlacer, on the generic
``Models/Rajagopal/Rajagopal2016.osim`` — the same description of the scaled model.

Note what it shows about ``OutputReference/subject01_simbody.osim``: OpenSim 4.6 scales optimal
fibre and tendon slack lengths (``Muscle::postScale``), the shipped reference (written by an older
OpenSim) keeps the generic values.

``--check FILE.osim [--case rajagopal]`` (a model written by ``torchmsk scale``): loads it with
OpenSim 4.6 (``Model`` + ``initSystem``) and writes ``tests/data/opensim/<case>_scale_tool_check.json``:
that it loaded, its OpenSim version and the largest differences from OpenSim's own ScaleTool
output (masses, marker locations, muscle lengths, joint frames, path lengths at the default pose).

How to run (the OpenSim venv; deterministic; needs the shared data):

    /work/osim-venv/bin/python scripts/make_scale_reference.py [--data DATA_ROOT] [--check FILE.osim]

DATA_ROOT defaults to $TORCHMSK_DATA or ../shared/data.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import opensim as osim

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "tests" / "data" / "opensim"
PIPE = "opensim-models/Pipelines/Gait2392_Simbody"
GENERIC = "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim"


def _v(v) -> list[float]:
    return [round(float(v[i]), 12) for i in range(3)]


def run_scale_tool(root: Path, work: Path) -> Path:
    """OpenSim's ScaleTool on a scratch copy of the pipeline; returns the placed model's path."""
    src = root / PIPE
    for name in ("subject01_Setup_Scale.xml", "gait2392_Scale_MarkerSet.xml", "subject01_static.trc"):
        shutil.copy(src / name, work / name)
    shutil.copy(root / GENERIC, work / "gait2392_simbody.osim")
    tool = osim.ScaleTool(str(work / "subject01_Setup_Scale.xml"))
    if not tool.run():
        raise SystemExit("OpenSim's ScaleTool failed")
    return work / "subject01_simbody.osim"


RAJAGOPAL_SETUP = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><ScaleTool name="rajagopal_manual">
  <mass>-1</mass>
  <GenericModelMaker><model_file>Rajagopal2016.osim</model_file></GenericModelMaker>
  <ModelScaler>
    <scaling_order> manualScale </scaling_order>
    <ScaleSet file="scaleSet_applied_walk.xml"/>
    <preserve_mass_distribution>false</preserve_mass_distribution>
    <output_model_file>scaled.osim</output_model_file>
  </ModelScaler>
</ScaleTool></OpenSimDocument>
"""


HAMNER_SETUP = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><ScaleTool name="hamner_manual">
  <mass>80</mass>
  <GenericModelMaker><model_file>FullBodyModel_Hamner2010_v2_0.osim</model_file></GenericModelMaker>
  <ModelScaler>
    <scaling_order> manualScale </scaling_order>
    <ScaleSet><objects>
      <Scale><scales>1.1 0.9 1.2</scales><segment>pelvis</segment><apply>true</apply></Scale>
      <Scale><scales>1.05 1.05 1.05</scales><segment>femur_r</segment><apply>true</apply></Scale>
      <Scale><scales>0.95 1.1 1.0</scales><segment>torso</segment><apply>true</apply></Scale>
      <Scale><scales>1.1 1.1 1.1</scales><segment>humerus_r</segment><apply>true</apply></Scale>
    </objects></ScaleSet>
    <preserve_mass_distribution>true</preserve_mass_distribution>
    <output_model_file>scaled.osim</output_model_file>
  </ModelScaler>
</ScaleTool></OpenSimDocument>
"""

#: ModelScaler-only cases: the setup, and the files it names (data keys), copied beside it
MANUAL_CASES = {
    "rajagopal": (RAJAGOPAL_SETUP, {"generic_model": "opensim-models/Models/Rajagopal/Rajagopal2016.osim",
                                    "scale_set": "opensim-models/Pipelines/Rajagopal/Scale/scaleSet_applied_walk.xml"}),
    "hamner": (HAMNER_SETUP, {"generic_model": "opensim-models/Models/Hamner/FullBodyModel_Hamner2010_v2_0.osim"}),
}


def manual_case(root: Path, work: Path, case: str) -> dict:
    """ScaleTool with a manual ScaleSet only (``MANUAL_CASES``)."""
    setup, files = MANUAL_CASES[case]
    for key in files.values():
        shutil.copy(root / key, work / Path(key).name)
    (work / "setup.xml").write_text(setup)
    if not osim.ScaleTool(str(work / "setup.xml")).run():
        raise SystemExit(f"OpenSim's ScaleTool failed on the {case} setup")
    return {"generator": "scripts/make_scale_reference.py", "opensim_version": osim.GetVersionAndDate(),
            "setup": setup, **files, "placed": describe(work / "scaled.osim")}


def rajagopal_placer(root: Path, work: Path) -> dict:
    """The Rajagopal pipeline's own marker placement (``Scale/scale_setup_walk.xml``, shipped
    unrunnable) made runnable as ``torchmsk scale --model --static`` does: its input model is
    Rajagopal2016 scaled by the applied ScaleSet with ``markerset_walk_preScale.xml`` (a first
    ScaleTool run, ``RAJAGOPAL_SETUP`` plus that marker set), its static trial the shipped
    ``static_walk_1.trc`` (it names ``static_walk_2.trc``, which is not shipped)."""
    d = root / "opensim-models/Pipelines/Rajagopal"
    for name in ("Rajagopal2016.osim",):
        shutil.copy(root / "opensim-models/Models/Rajagopal" / name, work / name)
    for name in ("scaleSet_applied_walk.xml", "markerset_walk_preScale.xml", "scale_setup_walk.xml"):
        shutil.copy(d / "Scale" / name, work / name)
    first = RAJAGOPAL_SETUP.replace("<model_file>Rajagopal2016.osim</model_file>",
                                    "<model_file>Rajagopal2016.osim</model_file>"
                                    "<marker_set_file>markerset_walk_preScale.xml</marker_set_file>")
    (work / "first.xml").write_text(first)
    if not osim.ScaleTool(str(work / "first.xml")).run():
        raise SystemExit("OpenSim's ScaleTool failed on the first Rajagopal step")
    tool = osim.ScaleTool(str(work / "scale_setup_walk.xml"))
    tool.getGenericModelMaker().setModelFileName(str(work / "scaled.osim"))
    # the placer reads and writes "path to subject" + name: relative names
    tool.getMarkerPlacer().setStaticPoseFileName(os.path.relpath(d / "ExpData/static_walk_1.trc", work))
    tool.getMarkerPlacer().setOutputMotionFileName("static_pose.mot")
    if not tool.run():
        raise SystemExit("OpenSim's ScaleTool failed on the Rajagopal marker placement")
    return {"generator": "scripts/make_scale_reference.py", "opensim_version": osim.GetVersionAndDate(),
            "first_setup": first, "setup": "opensim-models/Pipelines/Rajagopal/Scale/scale_setup_walk.xml",
            "static": "opensim-models/Pipelines/Rajagopal/ExpData/static_walk_1.trc",
            "marker_set": "opensim-models/Pipelines/Rajagopal/Scale/markerset_walk_preScale.xml",
            "placed": describe(work / "subject_scaled_walk.osim"),
            "static_pose": _static_pose(work / "static_pose.mot")}


def describe(path: Path) -> dict:
    """What the tests compare, of a scaled model file (OpenSim's reading of it)."""
    model = osim.Model(str(path))
    state = model.initSystem()
    out: dict = {"bodies": {}, "joints": {}, "markers": {}, "muscles": {}, "wrap_objects": {}}
    for b in model.getBodySet():
        I = b.getInertia()
        m, p = I.getMoments(), I.getProducts()
        out["bodies"][b.getName()] = {"mass": round(b.getMass(), 12), "mass_center": _v(b.getMassCenter()),
                                      "inertia": _v(m) + _v(p)}
        for w in b.getWrapObjectSet():
            entry = {"body": b.getName(), "type": w.getConcreteClassName(),
                     "translation": _v(w.get_translation())}
            kind = w.getConcreteClassName()
            typed = getattr(osim, kind).safeDownCast(w)       # toString() keeps 6 digits only
            if kind in ("WrapCylinder", "WrapSphere"):
                entry["radius"] = [round(typed.get_radius(), 12)]
            if kind == "WrapCylinder":
                entry["length"] = [round(typed.get_length(), 12)]
            if kind == "WrapEllipsoid":
                entry["dimensions"] = _v(typed.get_dimensions())
            out["wrap_objects"][w.getName()] = entry
    for j in model.getJointSet():
        out["joints"][j.getName()] = {
            "parent": _v(j.getParentFrame().findTransformInBaseFrame().p()),
            "child": _v(j.getChildFrame().findTransformInBaseFrame().p())}
    for mk in model.getMarkerSet():
        out["markers"][mk.getName()] = {"body": mk.getParentFrame().findBaseFrame().getName(),
                                        "location": _v(mk.get_location()),
                                        "fixed": bool(mk.get_fixed())}
    model.realizePosition(state)
    for i in range(model.getMuscles().getSize()):
        mu = model.getMuscles().get(i)
        out["muscles"][mu.getName()] = {"optimal_fiber_length": round(mu.getOptimalFiberLength(), 12),
                                        "tendon_slack_length": round(mu.getTendonSlackLength(), 12),
                                        "length_default_pose": round(mu.getLength(state), 12)}
    return out


def _static_pose(mot: Path) -> dict:
    lines = mot.read_text().splitlines()
    end = next(i for i, line in enumerate(lines) if line.strip().lower() == "endheader")
    labels = [x.strip() for x in lines[end + 1].split("\t")]
    values = [float(x) for x in lines[end + 2].split()]
    if any(line.strip().lower() == "indegrees=yes" for line in lines[:end]):
        raise SystemExit(f"{mot}: expected the states in radians")
    return {k.split("/")[-2]: round(v, 12) for k, v in zip(labels, values)
            if k.startswith("/jointset/") and k.endswith("/value")}


def make_reference(root: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        placed = run_scale_tool(root, work)
        scales = {}
        for s in osim.ScaleSet(str(work / "subject01_scaleSet_applied.xml")):
            scales[s.getSegmentName()] = _v(s.getScaleFactors())
        ref = {"generator": "scripts/make_scale_reference.py",
               "opensim_version": osim.GetVersionAndDate(),
               "setup": f"{PIPE}/subject01_Setup_Scale.xml",
               "generic_model": GENERIC,
               "scales": scales,
               "scaled_only": describe(work / "subject01_scaledOnly.osim"),
               "placed": describe(placed),
               "static_pose": _static_pose(work / "subject01_static_output.mot")}
    with open(OUT / "subject01_scale_tool.json", "w") as f:
        json.dump(ref, f, indent=0, sort_keys=True)
    return ref


def check(root: Path, written: Path, case: str) -> None:
    """OpenSim 4.6 loads torchmsk's file; its numbers against OpenSim's own ScaleTool output."""
    ref = json.load(open(OUT / f"{case}_scale_tool.json"))["placed"]
    got = describe(written)

    def worst(section, key, relative=False):
        diffs = []
        for name, r in ref[section].items():
            a, b = got[section][name][key], r[key]
            a, b = (a, b) if isinstance(a, list) else ([a], [b])
            diffs += [abs(x - y) / (abs(y) if relative else 1.0) for x, y in zip(a, b)]
        return max(diffs, default=0.0)

    report = {"file": written.name, "opensim_version": osim.GetVersionAndDate(), "loaded": True,
              "n_bodies": len(got["bodies"]), "n_markers": len(got["markers"]),
              "n_muscles": len(got["muscles"]),
              "max_rel_mass": worst("bodies", "mass", True),
              "max_abs_mass_center_m": worst("bodies", "mass_center"),
              "max_abs_inertia": worst("bodies", "inertia"),
              "max_abs_joint_parent_m": worst("joints", "parent"),
              "max_abs_joint_child_m": worst("joints", "child"),
              "max_abs_marker_location_m": worst("markers", "location"),
              "max_rel_optimal_fiber_length": worst("muscles", "optimal_fiber_length", True),
              "max_rel_tendon_slack_length": worst("muscles", "tendon_slack_length", True),
              "max_abs_length_default_pose_m": worst("muscles", "length_default_pose"),
              "max_abs_wrap_translation_m": worst("wrap_objects", "translation")}
    assert all(math.isfinite(v) for v in report.values() if isinstance(v, float))
    with open(OUT / f"{case}_scale_tool_check.json", "w") as f:
        json.dump(report, f, indent=1, sort_keys=True)
    print(json.dumps(report, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("TORCHMSK_DATA", REPO.parent / "shared" / "data")))
    parser.add_argument("--check", type=Path, help="a model written by torchmsk scale")
    parser.add_argument("--case", choices=("subject01", *MANUAL_CASES), default="subject01")
    args = parser.parse_args()
    osim.Logger.setLevelString("error")
    OUT.mkdir(parents=True, exist_ok=True)
    if args.check:
        check(args.data, args.check.resolve(), args.case)
    else:
        ref = make_reference(args.data)
        print("wrote", OUT / "subject01_scale_tool.json", len(ref["placed"]["markers"]), "markers")
        with tempfile.TemporaryDirectory() as tmp:
            ref = rajagopal_placer(args.data, Path(tmp))
        with open(OUT / "rajagopal_placer_scale_tool.json", "w") as f:
            json.dump(ref, f, indent=0, sort_keys=True)
        print("wrote", OUT / "rajagopal_placer_scale_tool.json", len(ref["placed"]["markers"]), "markers")
        for case in MANUAL_CASES:
            with tempfile.TemporaryDirectory() as tmp:
                ref = manual_case(args.data, Path(tmp), case)
            with open(OUT / f"{case}_scale_tool.json", "w") as f:
                json.dump(ref, f, indent=0, sort_keys=True)
            print("wrote", OUT / f"{case}_scale_tool.json", len(ref["placed"]["wrap_objects"]), "wrap objects")


if __name__ == "__main__":
    main()
