"""Safe loading: every checkpoint tapkit or its plugins read is loaded with
``torch.load(weights_only=True)``, so a file whose pickle would run code is refused before
anything runs."""

from __future__ import annotations

import ast
import os
from pathlib import Path

import pytest
import torch

from tapkit.components.weights import load_checkpoint
from tapkit.engine.checkpoint import check_checkpoint
from tapkit.errors import ConfigError, WeightsError

REPO = Path(__file__).resolve().parents[1]


class _RunsCode:
    """Unpickling this calls os.mkdir(marker): the side effect a malicious file would have."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.mkdir, (str(self.marker),)


@pytest.fixture
def booby_trapped(tmp_path):
    """(checkpoint, marker): a Lightning-like checkpoint with a code-running object inside."""
    marker = tmp_path / "code-ran"
    path = tmp_path / "checkpoints" / "last.ckpt"
    path.parent.mkdir()
    torch.save({"state_dict": {"w": torch.zeros(2)}, "tapkit": {"fingerprint": "x"},
                "payload": _RunsCode(marker)}, path)
    return path, marker


def test_the_trap_works_without_weights_only(booby_trapped):
    path, marker = booby_trapped
    torch.load(path, weights_only=False)
    assert marker.is_dir()


def test_the_trackers_resume_check_refuses_it(booby_trapped):
    path, marker = booby_trapped
    with pytest.raises(ConfigError, match="cannot read the checkpoint .*posix.mkdir") as info:
        check_checkpoint(path, "x")
    assert "weights_only=True" in info.value.message
    assert not marker.exists()


def test_the_plugins_loading_helper_refuses_it(booby_trapped):
    path, marker = booby_trapped
    with pytest.raises(WeightsError, match=r"flow=raft: cannot read the checkpoint .*mkdir"):
        load_checkpoint(path, component="flow=raft", hint="a RAFT state dict")
    assert not marker.exists()


def _sources() -> list[Path]:
    files = sorted((REPO / "tapkit").rglob("*.py"))
    for plugin in sorted((REPO / "plugins").glob("*/tapkit_*")):
        files += sorted(plugin.rglob("*.py"))
    return files


def _keyword(call: ast.Call, name: str) -> ast.expr | None:
    return next((k.value for k in call.keywords if k.arg == name), None)


def test_every_checkpoint_load_in_the_sources_is_weights_only():
    """torch.load(...) anywhere in tapkit or a first-party plugin, and Lightning's
    ``trainer.fit(..., ckpt_path=...)`` (which loads the resume checkpoint), pass
    ``weights_only=True`` literally."""
    loads, unsafe = 0, []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Attribute):
                continue
            is_torch_load = node.func.attr == "load" and getattr(node.func.value, "id", "") == "torch"
            is_resume = node.func.attr == "fit" and _keyword(node, "ckpt_path") is not None
            if not (is_torch_load or is_resume):
                continue
            loads += 1
            flag = _keyword(node, "weights_only")
            if not (isinstance(flag, ast.Constant) and flag.value is True):
                unsafe.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert loads >= 3  # the resume check, Lightning's resume, the plugins' helper at least
    assert not unsafe, f"checkpoint loads without weights_only=True: {unsafe}"
