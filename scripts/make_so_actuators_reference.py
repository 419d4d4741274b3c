"""OpenSim 4.6 static optimisation with the pipeline's own residual file (tests/test_so_actuators.py).

What: OpenSim's AnalyzeTool + StaticOptimization on the gait2392 subject01 walk, set up exactly as
the shared reference (``../shared/reference/opensim-4.6/gait2392-subject01-walk1/SO``, made by its
``scripts/run_so.py`` variant ``ik_reserves``) but with ``gait2392_SO_weak_Residual_Actuators.xml``
as the ONLY added force set — no coordinate reserves (that is ``run_so.py``'s variant ``ik``, whose
output is not shipped in the shared reference): model ``OutputReference/subject01_simbody.osim``,
coordinates ``subject01_walk1_ik.mot`` low-pass 6 Hz (the tool's filter), loads
``subject01_walk1_grf.xml``, 0.5–2.5 s (every IK frame, 60 Hz), activation exponent 2, muscle
physiology on. Writes ``tests/data/opensim/so_weak_residuals_walk1.csv``: per frame ``time``, the
92 muscle activations and the residual forces FX FY FZ (N) and MX MY MZ (N·m) (controls × optimal
force 1), rounded to 5 decimals; and ``so_weak_residuals_walk1.json``: the run's settings, the
frames whose optimizer "could not find a solution" (from OpenSim's log) and per-actuator mean |force|.

How to run (the OpenSim venv; deterministic; about 20 s):

    python3 -m venv /work/osim-venv && /work/osim-venv/bin/pip install opensim==4.6 numpy
    /work/osim-venv/bin/python scripts/make_so_actuators_reference.py [DATA_ROOT]

DATA_ROOT defaults to $TORCHMSK_DATA or ../shared/data.
"""
from __future__ import annotations

import csv
import json
import os
import re
import sys
import tempfile
from pathlib import Path

import opensim as osim

osim.Logger.removeFileSink()   # OpenSim would open opensim.log in whatever folder is current

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "tests" / "data" / "opensim"
NAME = "so_weak_residuals_walk1"


def _root() -> Path:
    if len(sys.argv) > 1:
        return Path(sys.argv[1])
    return Path(os.environ.get("TORCHMSK_DATA", REPO.parent / "shared" / "data"))


def _read_sto(path: Path) -> tuple[list[str], list[list[float]]]:
    lines = path.read_text().splitlines()
    end = next(i for i, l in enumerate(lines) if l.strip().lower() == "endheader")
    labels = [l.strip() for l in lines[end + 1].split("\t") if l.strip()]
    rows = [[float(x) for x in l.split()] for l in lines[end + 2:] if l.strip()]
    return labels, rows


def run_so(pipe: Path, work: Path, t0: float = 0.5, t1: float = 2.5, lowpass: float = 6.0) -> dict:
    residuals = pipe / "gait2392_SO_weak_Residual_Actuators.xml"
    tool = osim.AnalyzeTool(str(pipe / "setup_static_optimization.xml"), False)
    tool.setName("walk")
    tool.setModelFilename(str(pipe / "OutputReference" / "subject01_simbody.osim"))
    files = osim.ArrayStr()
    files.append(str(residuals))
    tool.setForceSetFiles(files)
    tool.setReplaceForceSet(False)
    tool.setExternalLoadsFileName(str(pipe / "subject01_walk1_grf.xml"))
    tool.setCoordinatesFileName(str(pipe / "subject01_walk1_ik.mot"))
    tool.setLowpassCutoffFrequency(lowpass)
    tool.setInitialTime(t0)
    tool.setFinalTime(t1)
    tool.setResultsDir(str(work))
    so = osim.StaticOptimization.safeDownCast(tool.getAnalysisSet().get("StaticOptimization"))
    so.setStartTime(t0)
    so.setEndTime(t1)
    so.setStepInterval(1)
    setup = work / "setup_SO_used.xml"
    tool.printToXML(str(setup))
    log = work / "opensim_log.txt"
    osim.Logger.addFileSink(str(log))
    try:
        assert osim.AnalyzeTool(str(setup)).run(), "AnalyzeTool.run() returned False"
    finally:
        osim.Logger.removeFileSink()
    text = log.read_text()
    failed = [float(m.group(1)) for m in
              re.finditer(r"could not find a solution at time = ([-+0-9.eE]*[0-9])", text)]
    n_fail_lines = text.count("could not find a solution")
    labels, act = _read_sto(work / "walk_StaticOptimization_activation.sto")
    labels_f, force = _read_sto(work / "walk_StaticOptimization_force.sto")
    missing = set(labels) - set(labels_f)     # the force file adds the external loads' columns
    assert not missing, f"force file lacks {sorted(missing)}"
    idx = [labels_f.index(l) for l in labels]
    force = [[row[i] for i in idx] for row in force]
    return dict(labels=labels, act=act, force=force, failed=failed, n_fail_lines=n_fail_lines,
                settings=dict(model="Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim",
                              coordinates="Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot",
                              external_loads="Pipelines/Gait2392_Simbody/subject01_walk1_grf.xml",
                              force_set_files=["Pipelines/Gait2392_Simbody/" + residuals.name],
                              lowpass_cutoff_hz=lowpass, time_range=[t0, t1], step_interval=1,
                              activation_exponent=so.getActivationExponent(),
                              use_muscle_physiology=so.getUseMusclePhysiology()))


def main() -> None:
    pipe = _root() / "opensim-models" / "Pipelines" / "Gait2392_Simbody"
    with tempfile.TemporaryDirectory() as tmp:
        r = run_so(pipe, Path(tmp))
    labels, act, force = r["labels"], r["act"], r["force"]
    actuators = ["FX", "FY", "FZ", "MX", "MY", "MZ"]
    muscles = [l for l in labels[1:] if l not in actuators]
    col = {l: i for i, l in enumerate(labels)}
    OUT.mkdir(parents=True, exist_ok=True)
    with open(OUT / f"{NAME}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time"] + muscles + actuators)
        for ra, rf in zip(act, force):
            w.writerow([f"{ra[0]:.6f}"] + [f"{ra[col[m]]:.5f}" for m in muscles]
                       + [f"{rf[col[a]]:.5f}" for a in actuators])
    mean_abs = {a: sum(abs(row[col[a]]) for row in force) / len(force) for a in actuators}
    meta = dict(opensim_version=osim.GetVersion(), **r["settings"], frames=len(act),
                failed_frame_times=r["failed"], failed_log_lines=r["n_fail_lines"],
                residual_mean_abs_force=mean_abs,
                note="muscle activations in [0.01, 1]; FX..MZ are forces (N) and moments (N m); "
                     "frames listed in failed_frame_times are OpenSim's last iterate there")
    (OUT / f"{NAME}.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps(meta, indent=2))


if __name__ == "__main__":
    main()
