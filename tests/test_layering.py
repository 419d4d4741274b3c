"""Imports only point down the layers of GUIDE.md / ARCHITECTURE.md (issue #14):

    errors, data < io < model, muscle < dynamics < optim, effects < render < pipeline, loss < cli

``io`` reads and writes files into plain records and imports no torch; the numeric layers import
no ``cli``, ``pipeline`` or ``render``. Every module of ``torchmsk`` is parsed with ``ast`` (imports
inside functions count: they are arrows too), each import resolved to the module it names.
There are no exceptions.
"""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import torchmsk

PACKAGE = Path(torchmsk.__file__).parent

# rank of each top-level part of torchmsk; an import may point to the same rank or lower
LAYERS = {
    "errors": 0, "data": 0, "atomic": 0, "shapes": 0,
    "io": 1,
    "model": 2, "muscle": 2, "compiling": 2,
    "dynamics": 3,
    "optim": 4, "effects": 4, "adapters": 4,
    "render": 5,
    "pipeline": 6, "loss": 6, "metrics": 6, "sweep": 6,
    "cli": 7, "__main__": 7, "__init__": 7,
}
NO_TORCH = {"errors", "data", "atomic", "io"}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out[".".join(("torchmsk",) + parts)] = path
    return out


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """(module imported, line) for every import statement of the module ``name``."""
    is_package = path.name == "__init__.py"
    base = name.split(".") if is_package else name.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = base[:len(base) - node.level + 1]
                target = ".".join(pkg + ([node.module] if node.module else []))
            else:
                target = node.module
            found.append((target, node.lineno))
            # `from .. import pipeline`: the names may be submodules
            found += [(f"{target}.{a.name}", node.lineno) for a in node.names]
    return found


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _violations() -> list[str]:
    modules = _modules()
    out = []
    for name, path in modules.items():
        src = _layer(name)
        if src not in LAYERS:
            out.append(f"{name}: top-level part {src!r} has no layer; add it to LAYERS in {__file__}")
            continue
        for target, line in _imports(name, path):
            if target.split(".")[0] == "torch" and src in NO_TORCH:
                out.append(f"{path}:{line}: {name} ({src}) imports {target}; {src} must not import torch")
            if target.split(".")[0] != "torchmsk" or target not in modules:
                continue                     # third-party, or a name imported from a module
            dst = _layer(target)
            if LAYERS.get(dst, -1) > LAYERS[src]:
                out.append(f"{path}:{line}: {name} ({src}, layer {LAYERS[src]}) imports {target} "
                           f"({dst}, layer {LAYERS[dst]}): an arrow up the layers")
    return out


def test_no_import_points_up_the_layers():
    bad = _violations()
    assert not bad, "\n".join(bad)


def test_the_checker_sees_an_upward_import(tmp_path, monkeypatch):
    """The walk finds a planted upward import (io importing the converter) and a torch import in io."""
    fake = tmp_path / "torchmsk"
    (fake / "io").mkdir(parents=True)
    (fake / "optim").mkdir()
    for f in ("__init__.py", "io/__init__.py", "optim/__init__.py", "optim/converter.py"):
        (fake / f).write_text("")
    (fake / "io" / "reader.py").write_text("import torch\n\ndef f():\n    from ..optim.converter import x\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
    bad = _violations()
    assert len(bad) == 2
    assert any("reader.py:1" in b and "must not import torch" in b for b in bad)
    assert any("reader.py:4" in b and "torchmsk.optim.converter" in b for b in bad)


IO_MODULES = sorted(n for n in _modules() if _layer(n) in NO_TORCH)


def test_io_imports_without_torch():
    """Each file-format module imports in a fresh interpreter where ``import torch`` fails."""
    code = ("import sys; sys.modules['torch'] = None\n"
            + "".join(f"import {m}\n" for m in IO_MODULES)
            + "assert 'torch' not in [m.split('.')[0] for m in sys.modules if sys.modules[m] is not None]\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "torchmsk.io.motion" in IO_MODULES and "torchmsk.io.trc" in IO_MODULES


def test_the_shim_really_blocks_torch():
    r = subprocess.run([sys.executable, "-c", "import sys; sys.modules['torch'] = None\nimport torchmsk.loss"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "torch" in r.stderr


def test_readers_read_without_torch(tmp_path):
    """Reading a motion, its loads and a marker set works without torch (only converting to tensors
    needs it)."""
    mot = tmp_path / "m.mot"
    mot.write_text("m\nendheader\ntime\tf_vx\tf_vy\tf_vz\n" + "".join(f"{t}\t1\t2\t3\n" for t in range(5)))
    xml = tmp_path / "loads.xml"
    xml.write_text("<OpenSimDocument><ExternalLoads><objects><ExternalForce name='f'>"
                   "<applied_to_body>calcn_r</applied_to_body><force_identifier>f_v</force_identifier>"
                   "</ExternalForce></objects><datafile>m.mot</datafile></ExternalLoads></OpenSimDocument>")
    markers = tmp_path / "markers.xml"
    markers.write_text("<OpenSimDocument><MarkerSet><objects><Marker name='RASI'><socket_parent_frame>"
                       "/bodyset/pelvis</socket_parent_frame><location>0.01 0.02 0.13</location>"
                       "</Marker></objects></MarkerSet></OpenSimDocument>")
    code = ("import sys; sys.modules['torch'] = None\n"
            f"from torchmsk.io.motion import read_motion\nfrom torchmsk.io.external_loads import read_external_loads\n"
            f"from torchmsk.io.ik_setup import MarkerRecord, read_marker_set\n"
            f"m = read_motion({str(mot)!r}); assert m.values.shape == (5, 3)\n"
            f"l = read_external_loads({str(xml)!r}); assert l.sample(l.forces[0].force_columns, [1.5]).tolist() == [[1, 2, 3]]\n"
            f"assert read_marker_set({str(markers)!r}, ['ground', 'pelvis']) == "
            f"[MarkerRecord('RASI', 'pelvis', (0.01, 0.02, 0.13), False)]\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_a_motion_is_a_plain_record():
    """The numeric work left the record (issue #14): its old methods name the calls that replace them."""
    from torchmsk.io.motion import Motion
    m = Motion(np.arange(3.0), ["a"], np.zeros((3, 1)), False)
    for old, new in (("to_model", "torchmsk.motion_coordinates"), ("resample", "torchmsk.resample_motion"),
                     ("lowpass", "torchmsk.lowpass_motion")):
        with pytest.raises(AttributeError, match=re.escape(new)):
            getattr(m, old)
    with pytest.raises(AttributeError, match="no attribute 'velocity'"):
        m.velocity


def test_data_tests_are_marked(request):
    """Every collected test that uses the shared data (directly or through a fixture) carries the
    ``data`` mark, so ``pytest -m "not data"`` is meaningful; with ``-m "not data"`` none is left."""
    uses = [i for i in request.session.items if {"data_root", "shared_reference"} & set(getattr(i, "fixturenames", ()))]
    unmarked = [i.nodeid for i in uses if i.get_closest_marker("data") is None]
    assert not unmarked, unmarked
