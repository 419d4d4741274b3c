"""OpenSim 4.6's own coordinate filtering and spline derivatives, as its InverseDynamicsTool does them.

What: InverseDynamicsTool::run() (OpenSim/Tools/InverseDynamicsTool.cpp) prepares the coordinates
of a .mot file in this order, all in the file's units (degrees for rotations):

    Storage::pad(getSize()/2)          reflect-and-negate padding of times and every column
    Storage::lowpassIIR(cutoff)        resamples the padded storage at its smallest time step with a
                                       quintic GCV spline when the step is not uniform, then runs
                                       Signal::LowpassIIR (3rd-order Butterworth, forward + backward)
    convertDegreesToRadians            only now (a linear scaling: it commutes with the above)
    GCVSplineSet(5, storage)           interpolating natural quintic splines (error variance 0) whose
                                       value / 1st / 2nd derivative give q, qdot, qddot

This script repeats those calls with OpenSim's Python API and records the results for
``tests/test_filtering.py``:

* ``gait2392_walk1``: opensim-models ``Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot`` (211
  frames, time stamps printed to 8 decimals, so not exactly uniform and OpenSim resamples), 6 Hz,
  a subset of columns (pelvis, hips, knees, ankles): the filtered padded storage exactly as ID holds
  it (its resampled time grid and values), and the GCVSplineSet(5) of it evaluated at the file's
  own sample times (value, 1st, 2nd derivative).
* ``gait2392_walk1_unfiltered``: GCVSplineSet(5) of the raw storage (what ID does with the filter
  off), a few columns, at the sample times.
* ``uniform_synthetic``: a deterministic two-column signal on an exactly uniform grid (dt = 1/64 s,
  a binary fraction, so OpenSim does not resample): pad + lowpassIIR at 6 Hz and at 10 Hz, plus the
  spline derivatives at the sample times. Its inputs are stored too.

How to run (deterministic; writes tests/data/filter_reference.json, ~0.2 MB):

    /work/osimenv/bin/python scripts/make_filter_reference.py [--data /work/shared/data]
"""
from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import opensim as osim

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "tests" / "data" / "filter_reference.json"
IK_KEY = "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot"
COLUMNS = ["pelvis_tilt", "pelvis_tx", "pelvis_ty", "hip_flexion_r", "hip_adduction_r",
           "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l"]
UNFILTERED_COLUMNS = ["pelvis_ty", "knee_angle_r", "ankle_angle_l"]
SIG = 13  # significant digits kept: far below the tests' tolerances, keeps the file small


def rounded(values):
    return [float(f"{v:.{SIG}g}") for v in values]


def time_column(storage: osim.Storage) -> list[float]:
    t = osim.ArrayDouble()
    storage.getTimeColumn(t)
    return [t.get(i) for i in range(t.getSize())]


def column_index(storage: osim.Storage, name: str) -> int:
    """State index of a column (labels include "time", the states do not)."""
    labels = storage.getColumnLabels()
    return [labels.get(i) for i in range(labels.getSize())].index(name) - 1


def data_column(storage: osim.Storage, name: str) -> list[float]:
    # By index: getDataColumn(name, ...) starts at time 0 by default and would drop the
    # negative-time padding.
    c = osim.ArrayDouble()
    storage.getDataColumn(column_index(storage, name), c)
    return [c.get(i) for i in range(c.getSize())]


def spline_samples(storage: osim.Storage, columns, times) -> dict:
    """GCVSplineSet(5, storage) as InverseDynamicsTool builds it, at `times`: q, qd, qdd per column."""
    splines = osim.GCVSplineSet(5, storage)
    out = {"q": {}, "qd": {}, "qdd": {}}
    for name in columns:
        index = column_index(storage, name)  # the spline set follows the data columns
        assert splines.get(index).getName() == name, name
        for key, order in (("q", 0), ("qd", 1), ("qdd", 2)):
            out[key][name] = rounded(splines.evaluate(index, order, t) for t in times)
    return out


def filtered_storage(storage: osim.Storage, cutoff_hz: float, columns) -> dict:
    """Pad + lowpassIIR exactly as InverseDynamicsTool::run() does, in place."""
    pad = storage.getSize() // 2
    storage.pad(pad)
    storage.lowpassIIR(cutoff_hz)
    return {
        "cutoff_hz": cutoff_hz,
        "pad": pad,
        "time": [float(repr(t)) for t in time_column(storage)],  # full precision: it is the grid
        "values": {name: rounded(data_column(storage, name)) for name in columns},
    }


def gait_cases(data_root: Path) -> dict:
    path = str(data_root / IK_KEY)
    raw = osim.Storage(path)
    sample_times = time_column(raw)
    unfiltered = {
        "columns": UNFILTERED_COLUMNS,
        "time": sample_times,
        **spline_samples(raw, UNFILTERED_COLUMNS, sample_times),
    }
    storage = osim.Storage(path)
    filtered = filtered_storage(storage, 6.0, COLUMNS)
    filtered["spline_at_sample_times"] = {"time": sample_times,
                                          **spline_samples(storage, COLUMNS, sample_times)}
    filtered.update({"source": IK_KEY, "in_degrees": bool(raw.isInDegrees()), "columns": COLUMNS,
                     "n_frames": raw.getSize()})
    return {"gait2392_walk1": filtered, "gait2392_walk1_unfiltered": unfiltered}


def synthetic_signal(n: int = 160, dt: float = 1.0 / 64.0):
    """Two columns: slow sines (pass) + fast components (stop) + a quadratic trend."""
    times = [k * dt for k in range(n)]
    a = [30.0 * math.sin(2 * math.pi * 1.3 * t) + 5.0 * math.sin(2 * math.pi * 14.0 * t + 0.3)
         + 2.0 * t * t for t in times]
    b = [0.8 + 0.1 * math.cos(2 * math.pi * 0.7 * t) + 0.02 * math.sin(2 * math.pi * 21.0 * t)
         + 0.01 * math.sin(1.7 * k * k) for k, t in enumerate(times)]
    return times, {"a": a, "b": b}


def make_storage(times, columns: dict) -> osim.Storage:
    storage = osim.Storage()
    labels = osim.ArrayStr()
    labels.append("time")
    for name in columns:
        labels.append(name)
    storage.setColumnLabels(labels)
    for k, t in enumerate(times):
        row = osim.Vector(len(columns), 0.0)
        for j, name in enumerate(columns):
            row[j] = columns[name][k]
        storage.append(t, row)
    return storage


def synthetic_case() -> dict:
    times, columns = synthetic_signal()
    case = {"time": times, "values": columns, "filtered": []}
    for cutoff in (6.0, 10.0):
        storage = make_storage(times, columns)
        result = filtered_storage(storage, cutoff, list(columns))
        result["spline_at_sample_times"] = spline_samples(storage, list(columns), times)
        case["filtered"].append(result)
    return case


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=os.environ.get("TORCHMSK_DATA", "/work/shared/data"),
                        help="data root holding opensim-models/ (default: $TORCHMSK_DATA)")
    args = parser.parse_args()
    osim.Logger.setLevelString("error")
    reference = {
        "opensim_version": osim.GetVersion(),
        "what": "InverseDynamicsTool coordinate preparation: Storage::pad(size/2), "
                "Storage::lowpassIIR(cutoff), GCVSplineSet(5) value/1st/2nd derivative",
        "significant_digits": SIG,
        **gait_cases(Path(args.data)),
        "uniform_synthetic": synthetic_case(),
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(reference, separators=(",", ":")) + "\n", encoding="utf-8")
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
