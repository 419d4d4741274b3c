"""Property-based fuzzing of the readers (issue #15): whatever a damaged file holds, a reader either
returns or raises one of torchmsk's documented errors (a :class:`~torchmsk.errors.TorchmskError`
subclass naming the file) — never an IndexError, ValueError from numpy, UnicodeError, ...

Small real files (the shared data, cut to a few frames) are read into memory, mutated by
hypothesis — truncations, byte flips, NaN / garbage cells, shuffled or duplicated columns and
lines, emptied files — written to a temporary folder and read back. Examples are bounded and
derandomised, so the whole module runs in well under a minute and the same cases run in CI.
"""
from __future__ import annotations

import math
import os
import re
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import torchmsk
from torchmsk.errors import TorchmskError
from torchmsk.io.bvh import read_bvh
from torchmsk.io.external_loads import read_external_loads
from torchmsk.io.ik_setup import read_ik_setup, read_marker_set, read_measurements, read_scale_set
from torchmsk.io.storage import read_storage
from torchmsk.io.trc import read_trc
from torchmsk.io.vtp import read_vtp
from torchmsk.model.osim import read_osim

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"
# TORCHMSK_FUZZ_EXAMPLES=2000 TORCHMSK_FUZZ_RANDOM=1 explores further (not in CI)
EXAMPLES = int(os.environ.get("TORCHMSK_FUZZ_EXAMPLES", "200"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=not os.environ.get("TORCHMSK_FUZZ_RANDOM"),
                database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])
CELLS = ["nan", "NaN", "inf", "-inf", "", "x", "1e400", "-0", "1,5", "0x10", "\t", " ", "é", "\x00"]


# ---- small real files --------------------------------------------------------------------------
def _head(path: Path, keep_after: str, n: int) -> str:
    """The file up to the line holding ``keep_after`` plus ``n`` more lines."""
    lines = path.read_text().splitlines()
    k = next(i for i, l in enumerate(lines) if keep_after in l)
    return "\n".join(lines[:k + 1 + n]) + "\n"


class _Texts(dict):
    def __repr__(self) -> str:          # hypothesis prints the arguments of a failing example
        return f"<the small source files {list(self)}>"


@pytest.fixture(scope="module")
def sources(data_root) -> dict[str, str]:
    bvh = _head(data_root / "cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh", "Frame Time", 6)
    bvh = re.sub(r"Frames:\s*\d+", "Frames: 6", bvh)
    return _Texts({
        "mot": _head(data_root / PIPE / "subject01_walk1_ik.mot", "endheader", 12),
        "trc": _head(data_root / PIPE / "subject01_walk1.trc", "X1\tY1", 10),
        "bvh": bvh,
        "osim": (data_root / "opensim-models/Models/Arm26/arm26.osim").read_text(),
        "grf_xml": (data_root / PIPE / "subject01_walk1_grf.xml").read_text(),
        "grf_mot": _head(data_root / PIPE / "subject01_walk1_grf.mot", "endheader", 12),
        "ik_setup": (data_root / PIPE / "subject01_Setup_IK.xml").read_text(),
        "marker_set": (data_root / PIPE / "gait2392_Scale_MarkerSet.xml").read_text(),
        "scale_setup": (data_root / PIPE / "subject01_Setup_Scale.xml").read_text(),
        "scale_set": (data_root / "opensim-models/Pipelines/Rajagopal/Scale/scaleSet_applied_walk.xml").read_text(),
    })


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


# ---- mutations ---------------------------------------------------------------------------------
@st.composite
def mutated(draw, text: str, table: bool) -> bytes:
    """``text`` after 1-3 mutations; ``table``: tab/space separated rows (column mutations apply)."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "cell", "drop_line", "dup_line", "swap_lines",
                                   "empty"] + (["shuffle_cols", "dup_col", "drop_col"] if table else
                                               ["xml_text", "xml_drop", "xml_dup"])))
        if not lines:
            break
        if op == "truncate":
            cut = draw(st.integers(0, len("\n".join(lines))))
            lines = "\n".join(lines)[:cut].splitlines()
        elif op == "flip":
            blob = bytearray("\n".join(lines).encode("utf-8", "surrogateescape"))
            for _ in range(draw(st.integers(1, 8))):
                if blob:
                    blob[draw(st.integers(0, len(blob) - 1))] = draw(st.integers(0, 255))
            lines = blob.decode("utf-8", "surrogateescape").splitlines()
        elif op == "cell":
            k = draw(st.integers(0, len(lines) - 1))
            cells = re.split(r"(\s+)", lines[k])
            nums = [i for i, c in enumerate(cells) if re.fullmatch(r"[-+0-9.eE]+", c)]
            if nums:
                cells[draw(st.sampled_from(nums))] = draw(st.sampled_from(CELLS))
                lines[k] = "".join(cells)
        elif op == "drop_line":
            del lines[draw(st.integers(0, len(lines) - 1))]
        elif op == "dup_line":
            k = draw(st.integers(0, len(lines) - 1))
            lines.insert(k, lines[k])
        elif op == "swap_lines":
            a, b = draw(st.integers(0, len(lines) - 1)), draw(st.integers(0, len(lines) - 1))
            lines[a], lines[b] = lines[b], lines[a]
        elif op == "empty":
            lines = draw(st.sampled_from([[], [""], ["\t\t"], lines[:1]]))
        elif op in ("shuffle_cols", "dup_col", "drop_col"):
            width = max(len(l.split("\t")) for l in lines)
            order = list(range(width))
            if op == "shuffle_cols":
                order = draw(st.permutations(order))
            elif op == "dup_col":
                order.insert(draw(st.integers(0, width)), draw(st.integers(0, width - 1)))
            else:
                del order[draw(st.integers(0, width - 1))]
            first = draw(st.integers(0, len(lines) - 1))           # header lines may stay as they were
            lines = lines[:first] + ["\t".join((l.split("\t") + [""] * width)[i] for i in order)
                                     for l in lines[first:]]
        elif op == "xml_text":
            blob = "\n".join(lines)
            spans = [m.span(1) for m in re.finditer(r">([^<>]+)<", blob)]
            if spans:
                a, b = draw(st.sampled_from(spans))
                blob = blob[:a] + draw(st.sampled_from(CELLS + ["-1", "0", "1 2", "/bodyset/nowhere", "true"])) + blob[b:]
            lines = blob.splitlines()
        elif op in ("xml_drop", "xml_dup"):
            blob = "\n".join(lines)
            elems = [m.span() for m in re.finditer(r"<(\w+)[^<>]*>[^<>]*</\1>", blob)]
            if elems:
                a, b = draw(st.sampled_from(elems))
                blob = blob[:a] + (blob[a:b] * 2 if op == "xml_dup" else "") + blob[b:]
            lines = blob.splitlines()
    blob = bytearray(("\n".join(lines) + ("\n" if lines else "")).encode("utf-8", errors="surrogateescape"))
    for _ in range(draw(st.integers(0, 2))):          # raw bytes too: invalid UTF-8, NUL, ...
        if blob:
            blob[draw(st.integers(0, len(blob) - 1))] = draw(st.integers(0, 255))
    return bytes(blob)


def _only_documented_errors(read, path: Path, data: bytes) -> None:
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            read(path)
        except TorchmskError as e:
            assert str(e), "an error without a message"


# ---- the readers -------------------------------------------------------------------------------
@FUZZ
@given(data=st.data())
def test_fuzz_mot(sources, folder, data):
    def read(path):
        motion = torchmsk.read_motion(path)
        read_storage(path)
        assert motion.values.shape == (len(motion.time), len(motion.labels))
    _only_documented_errors(read, folder / "walk.mot", data.draw(mutated(sources["mot"], table=True)))


@pytest.fixture(scope="module")
def subject01(data_root):
    return torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim")


@settings(FUZZ, max_examples=max(1, EXAMPLES * 2 // 3))
@given(data=st.data())
def test_fuzz_mot_to_model(sources, folder, subject01, data):
    """Past the reader: the columns mapped onto the model, the guards, a window and a resample."""
    def read(path):
        motion = torchmsk.read_motion(path)
        q = torchmsk.motion_coordinates(motion, subject01, missing="default", unknown="ignore")
        assert q.shape == (motion.n_frames, subject01.n_q)
        motion.window(0.5, 0.6)
        motion.nearest_frames([0.55])
        torchmsk.resample_motion(motion, 120.0)
    _only_documented_errors(read, folder / "walk_model.mot", data.draw(mutated(sources["mot"], table=True)))


@FUZZ
@given(data=st.data(), detect=st.booleans())
def test_fuzz_trc(sources, folder, data, detect):
    def read(path):
        markers = read_trc(path, up=None if detect else "y")
        assert markers.xyz.shape == (len(markers.time), len(markers.names), 3)
    _only_documented_errors(read, folder / "walk.trc", data.draw(mutated(sources["trc"], table=True)))


@FUZZ
@given(data=st.data())
def test_fuzz_bvh(sources, folder, data):
    def read(path):
        bvh = read_bvh(path)
        assert bvh.motion.shape[1] == sum(len(j.channels) for j in bvh.joints)
        assert math.isfinite(bvh.frame_time)
    _only_documented_errors(read, folder / "kick.bvh", data.draw(mutated(sources["bvh"], table=True)))


@FUZZ
@given(data=st.data())
def test_fuzz_osim(sources, folder, data):
    _only_documented_errors(read_osim, folder / "arm26.osim", data.draw(mutated(sources["osim"], table=False)))


@settings(FUZZ, max_examples=max(1, EXAMPLES // 2))
@given(data=st.data())
def test_fuzz_load_model(sources, folder, data):
    """Past the parser: the Model built from the damaged file (joint tree, paths, buffers)."""
    _only_documented_errors(torchmsk.load_model, folder / "arm26_model.osim",
                            data.draw(mutated(sources["osim"], table=False)))


@FUZZ
@given(data=st.data(), which=st.sampled_from(["xml", "mot"]))
def test_fuzz_external_loads(sources, folder, data, which):
    xml, mot = sources["grf_xml"], sources["grf_mot"]
    if which == "xml":
        xml = data.draw(mutated(xml, table=False))
    else:
        mot = data.draw(mutated(mot, table=True))
    (folder / "subject01_walk1_grf.mot").write_bytes(mot.encode() if isinstance(mot, str) else mot)

    def read(path):
        loads = read_external_loads(path)
        for f in loads.forces:
            loads.sample(f.force_columns, [float(loads.data.time[0])])
    _only_documented_errors(read, folder / "grf.xml", xml.encode() if isinstance(xml, str) else xml)


@FUZZ
@given(data=st.data())
def test_fuzz_ik_setup(sources, folder, data):
    _only_documented_errors(read_ik_setup, folder / "setup_ik.xml", data.draw(mutated(sources["ik_setup"], table=False)))


GAIT_BODIES = ["ground", "pelvis", "femur_r", "tibia_r", "talus_r", "calcn_r", "toes_r", "femur_l", "tibia_l",
               "talus_l", "calcn_l", "toes_l", "torso"]


@FUZZ
@given(data=st.data(), which=st.sampled_from(["marker_set", "scale_set", "scale_setup"]))
def test_fuzz_scale_files(sources, folder, data, which):
    read = {"marker_set": lambda p: read_marker_set(p, GAIT_BODIES), "scale_set": read_scale_set,
            "scale_setup": read_measurements}[which]
    _only_documented_errors(read, folder / f"{which}.xml", data.draw(mutated(sources[which], table=False)))


# VTK-written meshes in every encoding torchmsk reads (tests/data/vtp: ascii, binary, zlib,
# lzma, appended raw / base64), bytes kept as they are (surrogate escapes round-trip them)
VTP = {p.name: p.read_bytes().decode("utf-8", "surrogateescape")
       for p in sorted((Path(__file__).parent / "data" / "vtp").glob("*.vtp"))}


@FUZZ
@given(data=st.data(), which=st.sampled_from(sorted(VTP)))
def test_fuzz_vtp(tmp_path_factory, data, which):
    def read(path):
        mesh = read_vtp(path)
        assert mesh.points.ndim == 2 and mesh.points.shape[-1] == 3
    path = tmp_path_factory.getbasetemp() / "fuzz_bone.vtp"
    _only_documented_errors(read, path, data.draw(mutated(VTP[which], table=False)))


def test_trc_without_seen_markers_cannot_detect_up(tmp_path):
    """up=None on a file where no marker is ever seen: torchmsk's error, not numpy's All-NaN ValueError."""
    path = tmp_path / "blank.trc"
    path.write_text("PathFileType\t4\t(X/Y/Z)\tblank.trc\nDataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\n"
                    "60\t60\t2\t2\tmm\nFrame#\tTime\tA\t\t\tB\t\t\n\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n\n"
                    "1\t0.0\t\t\t\t\t\t\n2\t0.0167\t\t\t\t\t\t\n")
    assert read_trc(path).xyz.shape == (2, 2, 3)
    with pytest.raises(TorchmskError, match="vertical axis.*--up"):
        read_trc(path, up=None)
