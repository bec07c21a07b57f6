"""protocol.atomicfile: the one writer that replaces a file in one step (summary.json,
scenario.json, sweep records and tables, the cached Wireshark dissector)."""
from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

from protocol.atomicfile import atomic_path, write_atomic, write_json


def test_json_replaces_the_file_with_numpy_values_as_numbers_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text("old")
    write_json(path, {"rms": np.float32(0.5), "n": np.int64(4), "p": np.array([1.0, 2.0]), "x": 1.25})
    assert path.read_text() == json.dumps({"rms": 0.5, "n": 4, "p": [1.0, 2.0], "x": 1.25}, indent=2) + "\n"
    assert os.listdir(tmp_path) == ["summary.json"]
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        write_json(path, {"bad": object()})
    assert json.loads(path.read_text())["n"] == 4  # the failed write left the old file whole
    assert os.listdir(tmp_path) == ["summary.json"]


def test_a_block_that_fails_leaves_the_target_as_it_was(tmp_path):
    path = tmp_path / "table.csv"
    write_atomic(path, "a,b\n")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            assert tmp.parent == tmp_path and tmp.name.startswith(".table.csv.") and tmp.suffix == ".tmp"
            tmp.write_text("half")
            raise RuntimeError("tool failed")
    assert path.read_text() == "a,b\n" and os.listdir(tmp_path) == ["table.csv"]
    with atomic_path(path, suffix=".lua") as tmp:
        assert tmp.suffix == ".lua"
        tmp.write_bytes(b"-- new\n")
    assert path.read_bytes() == b"-- new\n"


def test_the_new_file_gets_the_mode_open_would_give_it(tmp_path):
    old = os.umask(0o027)
    try:
        write_atomic(tmp_path / "a.json", b"{}\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o640  # not mkstemp's 0600
