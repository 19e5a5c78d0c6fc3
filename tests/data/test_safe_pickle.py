"""The restricted unpickler: numpy arrays and containers load; anything else is refused."""

from __future__ import annotations

import builtins
import os
import pickle

import numpy as np
import pytest

from tapkit.data.safe_pickle import safe_load_pickle
from tapkit.errors import DataError


class _RunsAShellCommand:
    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


class _CallsEval:
    def __reduce__(self):
        return (builtins.eval, ("1 + 1",))


class TestRestrictedUnpickler:
    @pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
    def test_numpy_and_containers_load(self, tmp_path, protocol):
        obj = {
            "video": np.arange(24, dtype=np.uint8).reshape(1, 2, 2, 2, 3),
            "tools": {"occluded": np.zeros((1, 2, 3), bool), "n": np.int64(2)},
            "names": ["a", ("b", 1.5)],
            "raw": b"\xff\xd8",
        }
        path = tmp_path / "ok.pkl"
        path.write_bytes(pickle.dumps(obj, protocol=protocol))
        out = safe_load_pickle(path)
        np.testing.assert_array_equal(out["video"], obj["video"])
        assert out["tools"]["n"] == 2 and out["names"] == ["a", ("b", 1.5)]
        assert out["raw"] == b"\xff\xd8"

    def test_refuses_os_system_and_runs_nothing(self, tmp_path):
        marker = tmp_path / "pwned"
        path = tmp_path / "evil.pkl"
        path.write_bytes(pickle.dumps({"video": _RunsAShellCommand(f"touch {marker}")}))
        with pytest.raises(DataError) as info:
            safe_load_pickle(path)
        message = str(info.value)
        assert "evil.pkl" in message and "system" in message and ".npz" in message
        assert not marker.exists()

    def test_refuses_builtin_eval(self, tmp_path):
        path = tmp_path / "evil.pkl"
        path.write_bytes(pickle.dumps([_CallsEval()]))
        with pytest.raises(DataError, match="builtins.eval"):
            safe_load_pickle(path)

    def test_refuses_arbitrary_class(self, tmp_path):
        path = tmp_path / "obj.pkl"
        path.write_bytes(pickle.dumps(_CallsEval.__new__(_CallsEval), protocol=2))
        with pytest.raises(DataError, match="obj.pkl"):
            safe_load_pickle(path)

    def test_damaged_and_missing(self, tmp_path):
        path = tmp_path / "cut.pkl"
        path.write_bytes(pickle.dumps({"a": np.zeros(100)})[:50])
        with pytest.raises(DataError, match="cannot unpickle .*cut.pkl"):
            safe_load_pickle(path)
        with pytest.raises(DataError, match="cannot read .*none.pkl"):
            safe_load_pickle(tmp_path / "none.pkl")
