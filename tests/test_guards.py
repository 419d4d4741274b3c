"""Nothing wrong passes silently (issue #15): plausibility guards on coordinates, CLI time options,
chunked inverse dynamics, the CLI's last-resort handler, every unknown model element at once.

Each probe of the issue is one test; the messages must name the file / option / coordinate / row.
Expected values come from the files themselves (the model's ranges in the .osim, the motion's
own rows and time stamps), never from the code under test.
"""
from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk.cli.main import main
from torchmsk.dynamics.tool import prepare_motion, run_inverse_dynamics
from torchmsk.errors import ModelError, MotionError
from torchmsk.io.external_loads import read_external_loads
from torchmsk.model.guards import check_coordinates

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"
SUBJECT = PIPE + "OutputReference/subject01_simbody.osim"
WALK = PIPE + "subject01_walk1_ik.mot"


@pytest.fixture(scope="module")
def model(data_root):
    return torchmsk.load_model(data_root / SUBJECT)


def _rows(path) -> tuple[list[str], list[str], list[list[float]]]:
    """Header lines, labels and numbers of a .mot, parsed here independently of the reader."""
    lines = path.read_text().splitlines()
    end = next(i for i, l in enumerate(lines) if l.strip() == "endheader")
    labels = lines[end + 1].split()
    return lines[:end + 1], labels, [[float(x) for x in l.split()] for l in lines[end + 2:] if l.strip()]


def _write(path, header, labels, rows):
    header = [f"nRows={len(rows)}" if l.startswith("nRows=") else l for l in header]
    path.write_text("\n".join(header + ["\t".join(labels)] + ["\t".join(f"{v:.10g}" for v in r) for r in rows]) + "\n")
    return path


@pytest.fixture
def degrees_as_radians(data_root, tmp_path):
    """The shipped walk (degrees) with its header claiming radians: the issue's probe."""
    header, labels, rows = _rows(data_root / WALK)
    header = [("inDegrees=no" if l.strip().startswith("inDegrees") else l) for l in header]
    return _write(tmp_path / "walk_claims_radians.mot", header, labels, rows[:40]), labels, rows[:40]


def test_degrees_declared_radians_is_refused_with_the_flag(model, degrees_as_radians):
    path, labels, rows = degrees_as_radians
    with pytest.raises(MotionError) as e:
        torchmsk.motion_coordinates(torchmsk.read_motion(path), model)
    msg = str(e.value)
    # the first frame where a coordinate is implausible, found here from the file and the .osim ranges
    spec = {c.name: c for c in model.spec.coordinates}
    first = None
    for k, row in enumerate(rows):
        for label, v in zip(labels[1:], row[1:]):
            c = spec[label]
            lo, hi = c.range
            out = max(v - hi, lo - v, 0.0)
            if c.motion_type == "rotational" and out > 0 and (out > 3 * (hi - lo) or abs(v) > 2 * math.pi):
                first = first or (k, label, v)
    k, label, v = first
    assert "walk_claims_radians.mot" in msg and "inDegrees=yes" in msg
    assert f"{label!r} is {v:.4g} rad" in msg and f"t={rows[k][0]:g} s (row {k + 1})" in msg
    assert "knee_angle_r" in msg      # the knee at −70 rad is among those listed


def test_id_cli_refuses_degrees_declared_radians(model, degrees_as_radians, data_root, tmp_path, capsys):
    path, _, _ = degrees_as_radians
    rc = main(["id", "--model", str(data_root / SUBJECT), "--motion", str(path), "--out", str(tmp_path / "id.sto")])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("torchmsk id: error:") and "inDegrees=yes" in err
    assert not (tmp_path / "id.sto").exists()


@pytest.mark.parametrize("tool,out", [("muscles", ["--out", "m.csv"]), ("so", ["--out-dir", "so"])])
def test_muscles_and_so_cli_refuse_degrees_declared_radians(degrees_as_radians, data_root, tmp_path, capsys,
                                                            tool, out):
    path, _, _ = degrees_as_radians
    rc = main([tool, "--model", str(data_root / SUBJECT), "--motion", str(path), out[0], str(tmp_path / out[1])])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith(f"torchmsk {tool}: error:") and "inDegrees=yes" in err
    assert not (tmp_path / out[1]).exists()


def test_out_of_range_warns_with_counts(model, data_root, tmp_path):
    """Knee 0.3 rad beyond its upper limit in 7 frames: one warning naming the knee and 7 frames;
    the shipped motion inside its ranges draws none."""
    header, labels, rows = _rows(data_root / WALK)
    rows = [list(r) for r in rows[:30]]
    j = labels.index("knee_angle_r")
    hi_deg = math.degrees(dict((c.name, c.range) for c in model.spec.coordinates)["knee_angle_r"][1])
    for r in rows[3:10]:
        r[j] = hi_deg + math.degrees(0.3)
    path = _write(tmp_path / "overbent.mot", header, labels, rows)
    with pytest.warns(UserWarning) as record:
        q = torchmsk.motion_coordinates(torchmsk.read_motion(path), model)
    assert len(record) == 1
    msg = str(record[0].message)
    assert "overbent.mot" in msg and re.search(r"knee_angle_r 7 frames \(up to 0\.3 rad\)", msg)
    assert q.shape == (30, model.n_q)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torchmsk.motion_coordinates(torchmsk.read_motion(data_root / WALK), model)
        torchmsk.motion_coordinates(torchmsk.read_motion(path), model, check=False)


def test_tensor_guard_names_sample_and_frame(model):
    q = model.default_pose().expand(2, 5, model.n_q).clone()
    i = model.coordinate_index["hip_flexion_l"]
    q[1, 3, i] = 40.0                          # 40° as radians
    with pytest.raises(MotionError, match=r"my q: coordinate 'hip_flexion_l' is 40 rad at frame 1, 3.*convert degrees"):
        check_coordinates(model, q, where="my q")
    q[1, 3, i] = 200.0                         # 200° is outside hip flexion's ±120° too: no hint
    with pytest.raises(MotionError) as e:
        check_coordinates(model, q, where="my q")
    assert "degrees" not in str(e.value)
    check_coordinates(model, q[:1], where="my q")                 # the good sample passes


def test_tensor_guard_without_a_model_range(data_root):
    """A rotational coordinate the model gives no range: beyond a full turn is refused, below is not."""
    m = torchmsk.load_model(data_root / SUBJECT)
    i = m.coordinate_index["lumbar_rotation"]
    m.range_lo[i], m.range_hi[i] = -math.inf, math.inf
    q = m.default_pose().expand(3, m.n_q).clone()
    q[1, i] = 6.0
    check_coordinates(m, q, where="open range")
    q[2, i] = -6.5
    with pytest.raises(MotionError, match=r"'lumbar_rotation' is -6\.5 rad at frame 2, beyond a full turn"):
        check_coordinates(m, q, where="open range")


def test_tensor_guard_is_silent_under_torch_compile(model):
    """No host sync inside a graph: fullgraph compilation (a graph break would raise) of a function
    calling the guard succeeds, and the compiled function does not check."""
    def f(q):
        check_coordinates(model, q, where="compiled q")
        return q * 2
    q = model.default_pose().expand(4, model.n_q).clone()
    q[2, model.coordinate_index["knee_angle_r"]] = -70.0
    out = torch.compile(f, backend="eager", fullgraph=True)(q)
    assert torch.equal(out, 2 * q)
    with pytest.raises(MotionError, match="knee_angle_r"):
        f(q)


def test_id_time_range_nan_names_the_option(data_root, tmp_path, capsys):
    rc = main(["id", "--model", str(data_root / SUBJECT), "--motion", str(data_root / WALK),
               "--time-range", "nan,nan", "--out", str(tmp_path / "id.sto")])
    err = capsys.readouterr().err
    assert rc == 1 and "--time-range" in err and "nan,nan" in err


def test_id_time_range_outside_the_motion_says_what_it_covers(data_root, tmp_path, capsys):
    _, _, rows = _rows(data_root / WALK)
    rc = main(["id", "--model", str(data_root / SUBJECT), "--motion", str(data_root / WALK),
               "--time-range", "3.5,6", "--out", str(tmp_path / "id.sto")])
    err = capsys.readouterr().err
    assert rc == 1 and "--time-range 3.5,6" in err and f"covers {rows[0][0]:g}..{rows[-1][0]:g} s" in err
    assert not (tmp_path / "id.sto").exists()


def test_prepare_motion_refuses_a_range_outside(model, data_root):
    motion = torchmsk.read_motion(data_root / WALK)
    with pytest.raises(MotionError, match=r"reaches outside the motion, which covers 0\.5\.\.4 s"):
        prepare_motion(model, motion, time_range=(3.5, 6.0))
    with pytest.raises(MotionError, match="finite"):
        prepare_motion(model, motion, time_range=(float("nan"), 1.0))


def test_muscles_times_outside_the_motion(data_root, tmp_path, capsys):
    _, _, rows = _rows(data_root / WALK)
    rc = main(["muscles", "--model", str(data_root / SUBJECT), "--motion", str(data_root / WALK),
               "--times", "1.0,50", "--out", str(tmp_path / "m.csv")])
    err = capsys.readouterr().err
    assert rc == 1 and "--times 1.0,50" in err and "[50.0]" in err
    assert f"covers {rows[0][0]:g}..{rows[-1][0]:g} s" in err and not (tmp_path / "m.csv").exists()


@pytest.mark.parametrize("measured", [False, True])
def test_chunked_inverse_dynamics_equals_one_solve(model, data_root, measured):
    """Frames solved 7 at a time give what one solve of all of them gives (estimated ground
    reactions: phases over the whole motion; measured loads: OpenSim's GRF file)."""
    motion = torchmsk.read_motion(data_root / WALK)
    prepared = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.6, 1.2))
    loads = read_external_loads(data_root / PIPE / "subject01_walk1_grf.xml") if measured else None
    with torch.no_grad():
        whole = run_inverse_dynamics(model, prepared, external_loads=loads, chunk=10_000)
        parts = run_inverse_dynamics(model, prepared, external_loads=loads, chunk=7)
    assert len(prepared.time) > 3 * 7
    torch.testing.assert_close(parts.tau, whole.tau, rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(parts.loads.force, whole.loads.force, rtol=1e-12, atol=1e-9)
    if not measured:
        assert torch.equal(parts.balance.contact, whole.balance.contact)
        torch.testing.assert_close(parts.balance.zmp, whole.balance.zmp, rtol=1e-12, atol=1e-9)


def test_last_resort_handler_one_line_and_log(monkeypatch, tmp_path, capsys):
    from torchmsk.cli import inspect_model

    def broken(args):
        raise ZeroDivisionError("boom in the tool")
    monkeypatch.setattr(inspect_model, "run", broken)
    monkeypatch.setenv("TORCHMSK_LOG_DIR", str(tmp_path))
    assert main(["inspect", "whatever.osim"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    m = re.fullmatch(r"torchmsk inspect: internal error: ZeroDivisionError: boom in the tool "
                     r"\(full traceback in (.+)\)", err)
    assert m, err
    log = open(m.group(1)).read()
    assert "Traceback (most recent call last)" in log and "in broken" in log and "boom in the tool" in log


def test_last_resort_handler_covers_convert(monkeypatch, tmp_path, capsys):
    """A bug inside a conversion: the same one line and log (Hydra's own handler printed its
    report of the exception instead)."""
    from torchmsk import pipeline

    def broken(cfg, run_dir):
        raise ZeroDivisionError("boom in the pipeline")
    monkeypatch.setattr(pipeline, "run", broken)
    monkeypatch.setenv("TORCHMSK_LOG_DIR", str(tmp_path))
    assert main(["convert", f"hydra.run.dir={tmp_path / 'run'}"]) == 1
    err = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert len(err) == 1, err
    m = re.fullmatch(r"torchmsk convert: internal error: ZeroDivisionError: boom in the pipeline "
                     r"\(full traceback in (.+)\)", err[0])
    assert m, err
    assert "in broken" in open(m.group(1)).read()


def test_keyboard_interrupt_exits_130_quietly(monkeypatch, capsys):
    from torchmsk.cli import inspect_model

    def interrupted(args):
        raise KeyboardInterrupt
    monkeypatch.setattr(inspect_model, "run", interrupted)
    assert main(["inspect", "whatever.osim"]) == 130
    assert capsys.readouterr().err == ""


def test_every_unknown_element_type_at_once(data_root, tmp_path, capsys):
    """arm26 with its shoulder an EllipticJoint and two forces of an unknown type: inspect and
    load_model name all three elements, both tags and their lines, in one error."""
    text = (data_root / "opensim-models/Models/Arm26/arm26.osim").read_text()
    text = text.replace('<CustomJoint name="r_shoulder">', '<EllipticJoint name="r_shoulder">', 1)
    text = text.replace("</CustomJoint>", "</EllipticJoint>", 1)
    forces = ('<FancyForce name="fancy_a"><x>1</x></FancyForce>\n'
              '<FancyForce name="fancy_b"><x>2</x></FancyForce>\n')
    k = text.index("<objects>", text.index("<ForceSet")) + len("<objects>")
    text = text[:k] + "\n" + forces + text[k:]
    path = tmp_path / "arm26_unknowns.osim"
    path.write_text(text)
    lines = text.splitlines()

    def line_of(s):
        return next(i + 1 for i, l in enumerate(lines) if s in l)
    with pytest.raises(ModelError) as e:
        torchmsk.load_model(path)
    msg = str(e.value)
    for tag, name, s in (("EllipticJoint", "r_shoulder", '<EllipticJoint name="r_shoulder">'),
                         ("FancyForce", "fancy_a", 'name="fancy_a"'), ("FancyForce", "fancy_b", 'name="fancy_b"')):
        assert f"<{tag}>" in msg and f"{name} at line {line_of(s)}" in msg
    assert "--skip EllipticJoint --skip FancyForce" in msg
    assert main(["inspect", str(path)]) == 1
    err = capsys.readouterr().err
    assert "EllipticJoint" in err and "FancyForce" in err and "fancy_b" in err
    spec = torchmsk.model.read_osim(path, skip=["EllipticJoint", "FancyForce"])
    assert sum("FancyForce" in s for s in spec.skipped) == 2


def test_loss_refuses_degrees_unless_check_false(data_root):
    """The issue's loss of 2.96e240: degrees given to PhysiologicalLoss as radians stop with the
    sample and frame; check=False lets them through (documented opt-out)."""
    arm = torchmsk.load_model(data_root / "opensim-models/Models/Arm26/arm26.osim")
    q = torch.zeros(2, 6, arm.n_q, dtype=arm.dtype)
    q[..., arm.coordinate_index["r_elbow_flex"]] = 0.8
    q[1, 4, arm.coordinate_index["r_elbow_flex"]] = 95.0               # degrees
    with pytest.raises(MotionError, match=r"PhysiologicalLoss q: coordinate 'r_elbow_flex' is 95 rad at frame 1, 4"):
        torchmsk.PhysiologicalLoss(arm)(q, fps=60.0)
    out = torchmsk.PhysiologicalLoss(arm, check=False)(q, fps=60.0)
    assert out.shape == (2,)
