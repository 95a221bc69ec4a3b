"""Atomic writes: the target holds the old content or the new one, never a part, and no temp stays."""

from __future__ import annotations

import json

import pytest

from vo_data import atomic


def test_write_text_json_yaml_round_trip(tmp_path):
    p = atomic.write_text(tmp_path / "a" / "b.txt", "héllo\n")
    assert p.read_bytes() == "héllo\n".encode()
    j = atomic.write_json(tmp_path / "c.json", {"b": 1, "a": [1.5]}, sort_keys=True)
    assert j.read_text() == '{"a": [1.5], "b": 1}'
    y = atomic.write_yaml(tmp_path / "d.yaml", {"z": 1, "a": 2})
    assert y.read_text() == "z: 1\na: 2\n"                    # insertion order kept
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a", "c.json", "d.yaml"]


def test_failure_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    target = tmp_path / "r.json"
    target.write_text(json.dumps({"old": True}))
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(target) as tmp:
            tmp.write_text('{"new": tr')                       # half written, then the writer dies
            raise RuntimeError("killed")
    assert json.loads(target.read_text()) == {"old": True}
    assert [x.name for x in tmp_path.iterdir()] == ["r.json"]


def test_temporary_keeps_the_suffix_and_folder(tmp_path):
    seen = []
    with atomic.atomic_path(tmp_path / "plot.png") as tmp:
        seen.append(tmp)
        tmp.write_bytes(b"\x89PNG")
    assert seen[0].parent == tmp_path and seen[0].suffix == ".png" and seen[0].name != "plot.png"
    assert (tmp_path / "plot.png").read_bytes() == b"\x89PNG"
