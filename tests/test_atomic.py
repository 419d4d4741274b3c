"""torchmsk.atomic: a write either replaces the target whole or leaves it untouched."""
from __future__ import annotations

import os
import stat

import pytest

from torchmsk.atomic import atomic_path, atomic_write_bytes


def test_success_replaces_target_with_ordinary_permissions(tmp_path):
    target = tmp_path / "sub" / "out.mp4"
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp.suffix == ".mp4" and tmp != target
        tmp.write_bytes(b"new")
        assert not target.exists()          # nothing visible until the block ends
    assert target.read_bytes() == b"new"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.mp4"]


def test_failure_keeps_old_target_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "report.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="encoder died"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("encoder died")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]


def test_write_bytes_without_suffix(tmp_path):
    atomic_write_bytes(tmp_path / "checkpoint", b"\x00\x01")
    assert (tmp_path / "checkpoint").read_bytes() == b"\x00\x01"
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint"]
