"""Data resolution: explicit path, TORCHMSK_DATA, pinned download with SHA-256 (file:// URLs stand
in for GitHub here), and the error that names all three."""
from __future__ import annotations

import hashlib

import pytest

import torchmsk
from torchmsk import data
from torchmsk.errors import DataNotFoundError

KEY = "opensim-models/Models/Arm26/arm26.osim"


def test_explicit_path_and_root(tmp_path, monkeypatch):
    monkeypatch.delenv("TORCHMSK_DATA", raising=False)
    f = tmp_path / "opensim-models" / "x.osim"
    f.parent.mkdir()
    f.write_text("x")
    assert torchmsk.resolve(f) == f
    assert torchmsk.resolve("opensim-models/x.osim", root=tmp_path) == f


def test_env_var(tmp_path, monkeypatch):
    (tmp_path / "opensim-models").mkdir()
    (tmp_path / "opensim-models" / "y.mot").write_text("y")
    monkeypatch.setenv("TORCHMSK_DATA", str(tmp_path))
    assert torchmsk.resolve("opensim-models/y.mot") == tmp_path / "opensim-models" / "y.mot"


def test_missing_names_all_three_mechanisms(tmp_path, monkeypatch):
    monkeypatch.delenv("TORCHMSK_DATA", raising=False)
    monkeypatch.setenv("TORCHMSK_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("TORCHMSK_DOWNLOAD", raising=False)
    with pytest.raises(DataNotFoundError) as e:
        torchmsk.resolve(KEY)
    msg = str(e.value)
    assert "existing path" in msg and "TORCHMSK_DATA" in msg and "download" in msg


def test_pinned_download_checks_sha(tmp_path, monkeypatch):
    """A pinned file is fetched into the cache only when its SHA-256 matches the manifest."""
    monkeypatch.delenv("TORCHMSK_DATA", raising=False)
    monkeypatch.setenv("TORCHMSK_CACHE", str(tmp_path / "cache"))
    src = tmp_path / "mirror" / "Models" / "Arm26"
    src.mkdir(parents=True)
    payload = b"<OpenSimDocument/>"
    (src / "arm26.osim").write_bytes(payload)
    manifest = {"opensim-models": {"url": (tmp_path / "mirror").as_uri() + "/{path}",
                                   "files": {"Models/Arm26/arm26.osim": hashlib.sha256(payload).hexdigest()}}}
    monkeypatch.setattr(data, "_manifest", lambda: manifest)
    got = torchmsk.resolve(KEY, download=True)
    assert got == tmp_path / "cache" / KEY and got.read_bytes() == payload
    assert torchmsk.resolve(KEY) == got                      # cached: no download flag needed
    got.unlink()
    manifest["opensim-models"]["files"]["Models/Arm26/arm26.osim"] = "0" * 64
    with pytest.raises(DataNotFoundError, match="SHA-256"):
        torchmsk.resolve(KEY, download=True)
    assert not got.exists()                                  # nothing partial left behind


def test_manifest_matches_shared_data(data_root):
    """The pinned checksums are those of the opensim-models files the project was given."""
    files = data._manifest()["opensim-models"]["files"]
    for rel in ["Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim", "Geometry/femur_r.vtp"]:
        path = data_root / "opensim-models" / rel
        assert hashlib.sha256(path.read_bytes()).hexdigest() == files[rel]
