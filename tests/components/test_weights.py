"""Missing and unreadable weights: what :func:`find_checkpoint` and :func:`load_checkpoint`
report, and the substitution :meth:`RunContext.build` makes (only for a missing
``checkpoint: auto`` file, only with a ``fallback``), recorded for metrics.json."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from tapkit.components.weights import MissingWeights, find_checkpoint, load_checkpoint
from tapkit.errors import WeightsError
from tapkit.run import RunContext
from tapkit.types import Clip


@pytest.fixture
def registry():
    """The built-ins plus the test-only weighted flow of tests/custom_components.py."""
    from tapkit.plugins import create_host

    return create_host(autoload=False, extra=("custom_components",)).registry


def make_context(registry, tmp_path, flow=None, **nodes):
    cfg = OmegaConf.create({"flow": {"name": "weighted_test", **(flow or {})},
                            "matcher": {"name": "sift"}, "mask": {"name": "none"}, **nodes})
    clip = Clip(name="tiny", frames=np.zeros((2, 16, 16, 3), np.uint8))
    return RunContext(cfg=cfg, clip=clip, registry=registry, run_dir=tmp_path,
                      cache_dir=tmp_path / "cache", device="cpu")


class TestFindCheckpoint:
    def find(self, checkpoint, tmp_path, fallback="dis"):
        return find_checkpoint(checkpoint, component="flow=thing", auto_path=tmp_path / "a.pth",
                               source="https://example.org/a.pth", fallback=fallback)

    def test_missing_auto_file_offers_the_fallback(self, tmp_path):
        with pytest.raises(MissingWeights) as info:
            self.find("auto", tmp_path)
        assert info.value.auto and info.value.fallback == "dis"
        assert info.value.path == tmp_path / "a.pth"
        assert "https://example.org/a.pth" in info.value.hint
        assert f"put it at {tmp_path / 'a.pth'}" in info.value.hint

    def test_a_missing_path_the_user_gave_never_falls_back(self, tmp_path):
        given = tmp_path / "mine.pth"
        with pytest.raises(MissingWeights) as info:
            self.find(str(given), tmp_path)
        assert not info.value.auto and info.value.fallback is None
        assert str(given) in info.value.message and "flow.checkpoint" in info.value.message

    def test_found_and_random(self, tmp_path):
        (tmp_path / "a.pth").write_bytes(b"x")
        assert self.find("auto", tmp_path) == tmp_path / "a.pth"
        assert self.find(None, tmp_path) is None


class TestLoadCheckpoint:
    @pytest.mark.parametrize("content", [b"not a checkpoint", b"", b"PK\x03\x04truncated"])
    def test_garbage_is_one_short_line_naming_the_file(self, tmp_path, content):
        path = tmp_path / "garbage.pth"
        path.write_bytes(content)
        with pytest.raises(WeightsError) as info:
            load_checkpoint(path, component="flow=thing", hint="give a thing state dict")
        message = info.value.message
        assert message.startswith(f"flow=thing: cannot read the checkpoint {path}: ")
        assert "\n" not in message and len(message) < 200 + len(str(path)), message
        assert "weights_only` argument" not in message  # torch's paragraph stays out
        assert info.value.hint == "give a thing state dict"

    def test_a_state_dict_loads(self, tmp_path):
        path = tmp_path / "ok.pth"
        torch.save({"w": torch.ones(3)}, path)
        assert torch.equal(load_checkpoint(path, component="flow=thing", hint="")["w"],
                           torch.ones(3))


class TestBuildSubstitution:
    def test_missing_auto_checkpoint_runs_the_fallback_and_records_it(self, registry, tmp_path,
                                                                     caplog):
        context = make_context(registry, tmp_path)
        with caplog.at_level(logging.WARNING, logger="tapkit.run"):
            flow = context.build("flow")
        assert type(flow).__name__ == "DISFlow"
        record = context.components.ran["flow"]
        assert record["name"] == "dis" and record["checkpoint"] == "none"
        assert record["requested"] == "weighted_test"
        assert "/nonexistent/tapkit-test-cache/weighted_test.pth" in record["reason"]
        reason = record["reason"].removeprefix("flow=weighted_test: ")
        assert reason.startswith("no checkpoint at ")
        assert context.components.substitutions() == [
            f"flow=dis ran instead of flow=weighted_test: {reason}"]
        warning = "\n".join(r.getMessage() for r in caplog.records)
        assert warning.count("flow=weighted_test:") == 1  # the prefix once
        assert "download it from https://example.org/weighted_test.pth" in warning  # the hint
        assert "put it at /nonexistent/tapkit-test-cache/weighted_test.pth" in warning
        assert "flow.fallback=null" in warning

    def test_fallback_null_is_an_error(self, registry, tmp_path):
        context = make_context(registry, tmp_path, flow={"fallback": None})
        with pytest.raises(MissingWeights, match="weighted_test.pth"):
            context.build("flow")
        assert "flow" not in context.components.ran

    def test_an_explicit_missing_path_is_an_error_despite_the_fallback(self, registry,
                                                                        tmp_path):
        given = tmp_path / "my-weights.pth"
        # fallback stays at its default, "dis"
        context = make_context(registry, tmp_path, flow={"checkpoint": str(given)})
        with pytest.raises(MissingWeights) as info:
            context.build("flow")
        assert str(given) in str(info.value) and "example.org" in str(info.value)
        assert "flow" not in context.components.ran

    def test_weight_free_components_record_checkpoint_none(self, registry, tmp_path):
        context = make_context(registry, tmp_path, flow={"name": "dis"})
        context.build("flow")
        context.build("matcher")
        context.build("mask")
        ran = context.components.ran
        assert ran["flow"]["checkpoint"] == ran["matcher"]["checkpoint"] == "none"
        assert ran["mask"] == {"name": "none", "checkpoint": "none"}
        for name in ("farneback",):
            other = make_context(registry, tmp_path, flow={"name": name})
            other.build("flow")
            assert other.components.ran["flow"]["checkpoint"] == "none"
        for name in ("color", "files"):
            masks = make_context(registry, tmp_path, mask={"name": name})
            masks.build("mask")
            assert masks.components.ran["mask"]["checkpoint"] == "none"
