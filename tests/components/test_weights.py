"""Missing and unreadable weights: what :func:`find_checkpoint` and :func:`load_checkpoint`
report, and the substitution :meth:`ComponentBuilder.build` makes (only for a missing
``checkpoint: auto`` file, only with a ``fallback``), recorded for metrics.json."""

from __future__ import annotations

import logging

import pytest
import torch

from tapkit.components.weights import MissingWeights, find_checkpoint, load_checkpoint
from tapkit.errors import WeightsError
from tapkit.pipeline.components import ComponentBuilder


@pytest.fixture
def registry():
    """The built-ins plus the test-only weighted flow of tests/custom_components.py."""
    from tapkit.plugins import create_host

    return create_host(autoload=False, extra=("custom_components",)).registry


def make_builder(registry, flow=None, **nodes):
    """The run's component builder for these nodes (validated as a run validates them), for a
    clip without masks, on the CPU."""
    nodes = {"flow": {"name": "weighted_test", **(flow or {})}, "matcher": {"name": "sift"},
             "mask": {"name": "none"}, **nodes}
    configs = {kind: registry.config_of(kind, node) for kind, node in nodes.items()}
    return ComponentBuilder(registry, configs, device="cpu", clip_has_masks=False)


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
        builder = make_builder(registry)
        with caplog.at_level(logging.WARNING, logger="tapkit.pipeline.components"):
            flow = builder.build("flow")
        assert type(flow).__name__ == "DISFlow"
        record = builder.record.ran["flow"]
        assert record["name"] == "dis" and record["checkpoint"] == "none"
        assert record["requested"] == "weighted_test"
        assert "/nonexistent/tapkit-test-cache/weighted_test.pth" in record["reason"]
        reason = record["reason"].removeprefix("flow=weighted_test: ")
        assert reason.startswith("no checkpoint at ")
        assert builder.record.substitutions() == [
            f"flow=dis ran instead of flow=weighted_test: {reason}"]
        warning = "\n".join(r.getMessage() for r in caplog.records)
        assert warning.count("flow=weighted_test:") == 1  # the prefix once
        assert "download it from https://example.org/weighted_test.pth" in warning  # the hint
        assert "put it at /nonexistent/tapkit-test-cache/weighted_test.pth" in warning
        assert "flow.fallback=null" in warning

    def test_fallback_null_is_an_error(self, registry, tmp_path):
        builder = make_builder(registry, flow={"fallback": None})
        with pytest.raises(MissingWeights, match="weighted_test.pth"):
            builder.build("flow")
        assert "flow" not in builder.record.ran

    def test_an_explicit_missing_path_is_an_error_despite_the_fallback(self, registry,
                                                                        tmp_path):
        given = tmp_path / "my-weights.pth"
        # fallback stays at its default, "dis"
        builder = make_builder(registry, flow={"checkpoint": str(given)})
        with pytest.raises(MissingWeights) as info:
            builder.build("flow")
        assert str(given) in str(info.value) and "example.org" in str(info.value)
        assert "flow" not in builder.record.ran

    def test_weight_free_components_record_checkpoint_none(self, registry, tmp_path):
        builder = make_builder(registry, flow={"name": "dis"})
        builder.build("flow")
        builder.build("matcher")
        builder.build("mask")
        ran = builder.record.ran
        assert ran["flow"]["checkpoint"] == ran["matcher"]["checkpoint"] == "none"
        assert ran["mask"] == {"name": "none", "checkpoint": "none"}
        for name in ("farneback",):
            other = make_builder(registry, flow={"name": name})
            other.build("flow")
            assert other.record.ran["flow"]["checkpoint"] == "none"
        for name in ("color", "files"):
            masks = make_builder(registry, mask={"name": name})
            masks.build("mask")
            assert masks.record.ran["mask"]["checkpoint"] == "none"
