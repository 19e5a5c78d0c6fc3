"""Tests of flow=raft: the flow contract with random weights, checkpoints from disk only."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tapkit_raft._core import (
    RAFTFlow,
    auto_checkpoint,
    from_princeton,
    is_princeton_state_dict,
    pad_for_raft,
)
from tapkit_raft.config import RAFTConfig

from tapkit.components.weights import MissingWeights
from tapkit.errors import ConfigError, WeightsError
from tapkit.plugins import create_host
from tapkit.testing import FlowContract, textured_pair

LARGE_FILE = "raft_large_C_T_SKHT_V2-ff5fadd5.pth"
SMALL_FILE = "raft_small_C_T_V2-01064c6d.pth"


@pytest.fixture(autouse=True)
def offline(monkeypatch, tmp_path):
    """No test may reach the network or the developer's torch cache."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))

    def refuse(*args, **kwargs):
        raise AssertionError(f"a download was attempted: {args!r}")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", refuse)
    monkeypatch.setattr(torch.hub, "download_url_to_file", refuse)
    import torchvision.models._api as tv_api

    monkeypatch.setattr(tv_api, "load_state_dict_from_url", refuse)
    torch.manual_seed(0)


def make_flow(**overrides) -> RAFTFlow:
    options = {"checkpoint": None, "model": "small", "iters": 3}
    options.update(overrides)
    return RAFTFlow(RAFTConfig(**options), device="cpu")


def pair(height: int = 64, width: int = 80, batch: int = 1):
    a, b, _ = textured_pair(height=height, width=width)
    return (
        torch.from_numpy(np.stack([a] * batch)),
        torch.from_numpy(np.stack([b] * batch)),
    )


class TestRAFTSmallContract(FlowContract):
    def make_component(self):
        return make_flow(model="small")


class TestRAFTLargeContract(FlowContract):
    def make_component(self):
        return make_flow(model="large", iters=2)


class TestPadding:
    def test_multiple_of_8_and_centred(self):
        images = torch.arange(2 * 3 * 130 * 141, dtype=torch.float32).reshape(2, 3, 130, 141)
        padded, (left, right, top, bottom) = pad_for_raft(images)
        assert padded.shape[-2:] == (136, 144)
        assert (left, right, top, bottom) == (1, 2, 3, 3)
        torch.testing.assert_close(padded[..., top : top + 130, left : left + 141], images)
        # replicate padding: the border rows repeat the edge
        torch.testing.assert_close(padded[..., 0, left : left + 141], images[..., 0, :])

    def test_small_frames_padded_to_the_pyramid_minimum(self):
        padded, pads = pad_for_raft(torch.zeros(1, 3, 61, 77))
        assert padded.shape[-2:] == (128, 128)
        assert pads == (25, 26, 33, 34)

    def test_no_padding_when_not_needed(self):
        images = torch.zeros(1, 3, 128, 136)
        padded, pads = pad_for_raft(images)
        assert padded is images and pads == (0, 0, 0, 0)


class TestRAFTFlow:
    def test_batch_size_splits_give_the_same_flow(self):
        images_i, images_j = pair(batch=3)
        whole = make_flow(batch_size=4)
        split = make_flow(batch_size=1)
        split.model.load_state_dict(whole.model.state_dict())
        torch.testing.assert_close(
            whole(images_i, images_j), split(images_i, images_j), atol=1e-4, rtol=1e-4
        )

    def test_iters_changes_the_result(self):
        images_i, images_j = pair()
        short = make_flow(iters=1)
        long = make_flow(iters=4)
        long.model.load_state_dict(short.model.state_dict())
        assert not torch.equal(short(images_i, images_j), long(images_i, images_j))

    def test_no_gradient_is_recorded(self):
        images_i, images_j = pair()
        out = make_flow()(images_i, images_j)
        assert not out.requires_grad

    def test_empty_batch(self):
        images = torch.zeros(0, 64, 80, 3, dtype=torch.uint8)
        assert make_flow()(images, images).shape == (0, 64, 80, 2)

    def test_shape_mismatch_is_an_error(self):
        images_i, _ = pair()
        with pytest.raises(ValueError, match="same shape"):
            make_flow()(images_i, images_i[:, :32])

    def test_describe(self):
        info = make_flow(model="large", iters=2).describe()
        assert info == {"name": "raft", "model": "large", "iters": 2, "checkpoint": "random"}

    def test_bad_options(self):
        with pytest.raises(ConfigError, match="unknown model"):
            make_flow(model="huge")
        with pytest.raises(ConfigError, match="C_T_V1"):
            make_flow(checkpoint="auto", weights="NOPE")
        with pytest.raises(ConfigError, match="iters"):
            make_flow(iters=0)


class TestCheckpoints:
    def test_auto_missing_names_the_torchvision_cache_file(self, tmp_path):
        with pytest.raises(MissingWeights) as info:
            make_flow(model="large", checkpoint="auto")
        expected = tmp_path / "torch_home" / "hub" / "checkpoints" / LARGE_FILE
        assert info.value.path == expected
        assert info.value.fallback == "dis"
        message = str(info.value)
        assert str(expected) in message
        assert f"https://download.pytorch.org/models/{LARGE_FILE}" in message

    def test_auto_path_follows_model_and_weights(self, tmp_path):
        checkpoints = tmp_path / "torch_home" / "hub" / "checkpoints"
        assert auto_checkpoint(RAFTConfig(model="small")) == checkpoints / SMALL_FILE
        assert (
            auto_checkpoint(RAFTConfig(weights="C_T_V1")).name == "raft_large_C_T_V1-22a6c225.pth"
        )

    def test_explicit_missing_path(self, tmp_path):
        missing = tmp_path / "nowhere" / "raft-things.pth"
        with pytest.raises(MissingWeights) as info:
            make_flow(checkpoint=str(missing), fallback=None)
        assert info.value.path == missing
        assert info.value.fallback is None
        assert str(missing) in str(info.value)

    def test_round_trip_through_a_file(self, tmp_path):
        source = make_flow(model="small")
        path = tmp_path / "raft_small.pth"
        torch.save(source.model.state_dict(), path)
        loaded = make_flow(model="small", checkpoint=str(path))
        images_i, images_j = pair()
        assert torch.equal(source(images_i, images_j), loaded(images_i, images_j))
        assert loaded.describe()["checkpoint"] == str(path)
        assert loaded.checkpoint_format == "torchvision"

    def test_auto_loads_the_cached_file(self, tmp_path):
        source = make_flow(model="small")
        cached = auto_checkpoint(RAFTConfig(model="small"))
        cached.parent.mkdir(parents=True)
        torch.save(source.model.state_dict(), cached)
        loaded = make_flow(model="small", checkpoint="auto")
        assert loaded.checkpoint == cached
        for name, tensor in source.model.state_dict().items():
            assert torch.equal(tensor, loaded.model.state_dict()[name]), name

    def test_wrong_model_is_a_clear_error(self, tmp_path):
        path = tmp_path / "small.pth"
        torch.save(make_flow(model="small").model.state_dict(), path)
        with pytest.raises(WeightsError, match="flow.model=small"):
            make_flow(model="large", checkpoint=str(path))

    def test_unreadable_file_is_a_clear_error(self, tmp_path):
        path = tmp_path / "broken.pth"
        path.write_bytes(b"not a checkpoint")
        with pytest.raises(WeightsError, match="cannot read the checkpoint"):
            make_flow(checkpoint=str(path))


def to_princeton(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """torchvision -> princeton-vl key names, written independently of the plugin's mapping
    (from the module names of princeton-vl/RAFT core/extractor.py and core/update.py)."""
    import re

    out = {}
    for key, value in state_dict.items():
        k = key.replace("feature_encoder.", "fnet.").replace("context_encoder.", "cnet.")
        k = re.sub(r"^(fnet|cnet)\.convnormrelu\.0\.", r"\1.conv1.", k)
        k = re.sub(r"^(fnet|cnet)\.convnormrelu\.1\.", r"\1.norm1.", k)
        k = re.sub(r"^(fnet|cnet)\.conv\.", r"\1.conv2.", k)
        k = re.sub(r"\.convnormrelu(\d)\.0\.", r".conv\1.", k)
        k = re.sub(r"\.convnormrelu(\d)\.1\.", r".norm\1.", k)
        k = k.replace("update_block.motion_encoder.convcorr1.0.", "update_block.encoder.convc1.")
        k = k.replace("update_block.motion_encoder.convcorr2.0.", "update_block.encoder.convc2.")
        k = k.replace("update_block.motion_encoder.convflow1.0.", "update_block.encoder.convf1.")
        k = k.replace("update_block.motion_encoder.convflow2.0.", "update_block.encoder.convf2.")
        k = k.replace("update_block.motion_encoder.conv.0.", "update_block.encoder.conv.")
        k = re.sub(
            r"update_block\.recurrent_block\.convgru(\d)\.conv(\w)\.",
            r"update_block.gru.conv\2\1.",
            k,
        )
        k = k.replace("mask_predictor.convrelu.0.", "update_block.mask.0.")
        k = k.replace("mask_predictor.conv.", "update_block.mask.2.")
        out["module." + k] = value
        down = re.match(r"^(fnet|cnet)\.(layer\d\.\d)\.downsample\.1\.(.+)$", k)
        if down:  # the original also saves the downsampling norm under its own name
            convs = 3 if any(".conv3." in n for n in out) else 2
            out[f"module.{down[1]}.{down[2]}.norm{convs + 1}.{down[3]}"] = value
    return out


class TestPrincetonCheckpoint:
    @pytest.mark.parametrize("model", ["large", "small"])
    def test_loads_and_matches(self, tmp_path, model):
        source = make_flow(model=model, iters=2)
        # single-GRU small model: the original names it gru.convz (no index)
        princeton = {
            k.replace("gru.convz1.", "gru.convz.")
            .replace("gru.convr1.", "gru.convr.")
            .replace("gru.convq1.", "gru.convq.")
            if model == "small"
            else k: v
            for k, v in to_princeton(source.model.state_dict()).items()
        }
        assert is_princeton_state_dict(princeton)
        if model == "large":
            assert "module.cnet.layer2.0.norm3.running_mean" in princeton
            assert "module.update_block.gru.convz2.weight" in princeton
        assert from_princeton(princeton).keys() == source.model.state_dict().keys()
        path = tmp_path / f"raft-{model}.pth"
        torch.save(princeton, path)
        loaded = make_flow(model=model, iters=2, checkpoint=str(path))
        assert loaded.checkpoint_format == "princeton-vl"
        images_i, images_j = pair()
        assert torch.equal(source(images_i, images_j), loaded(images_i, images_j))

    def test_known_names(self):
        value = torch.zeros(1)
        renamed = from_princeton(
            {
                "module.fnet.conv1.weight": value,
                "module.cnet.norm1.running_var": value,
                "module.cnet.layer2.0.conv1.weight": value,
                "module.cnet.layer2.0.norm1.weight": value,
                "module.cnet.layer2.0.conv2.weight": value,
                "module.cnet.layer2.0.norm3.weight": value,
                "module.cnet.layer2.0.downsample.1.weight": value,
                "module.update_block.encoder.convc1.bias": value,
                "module.update_block.gru.convq2.weight": value,
                "module.update_block.flow_head.conv2.weight": value,
                "module.update_block.mask.2.bias": value,
            }
        )
        assert sorted(renamed) == sorted(
            [
                "feature_encoder.convnormrelu.0.weight",
                "context_encoder.convnormrelu.1.running_var",
                "context_encoder.layer2.0.convnormrelu1.0.weight",
                "context_encoder.layer2.0.convnormrelu1.1.weight",
                "context_encoder.layer2.0.convnormrelu2.0.weight",
                "context_encoder.layer2.0.downsample.1.weight",
                "update_block.motion_encoder.convcorr1.0.bias",
                "update_block.recurrent_block.convgru2.convq.weight",
                "update_block.flow_head.conv2.weight",
                "mask_predictor.conv.bias",
            ]
        )


class TestPlugin:
    def test_registers_through_the_hook(self):
        host = create_host(autoload=False, extra=("tapkit_raft.plugin",))
        assert "raft" in host.registry.names("flow")
        spec = host.registry.get("flow", "raft")
        assert spec.config is RAFTConfig and spec.target == "tapkit_raft._core.RAFTFlow"
        assert not host.failures
        assert any(p.module == "tapkit_raft.plugin" and p.version != "?" for p in host.plugins)

    def test_builds_from_a_config_node(self):
        host = create_host(autoload=False, extra=("tapkit_raft.plugin",))
        flow = host.registry.build(
            "flow",
            {"name": "raft", "model": "small", "checkpoint": None, "iters": 1},
            device="cpu",
        )
        assert isinstance(flow, RAFTFlow)
        assert flow.config.fallback == "dis"

    def test_plugin_module_imports_no_torch(self):
        code = "import sys, tapkit_raft.plugin; print('torch' in sys.modules)"
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        )
        assert out.stdout.strip() == "False"

    def test_every_config_field_is_commented(self):
        import dataclasses
        import inspect

        import tapkit_raft.config as module

        source = inspect.getsource(module)
        for field in dataclasses.fields(RAFTConfig):
            line = next(
                line for line in source.splitlines() if line.strip().startswith(f"{field.name}:")
            )
            assert "#" in line or field.name == "name", field.name


def test_readme_names_the_default_file():
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    assert LARGE_FILE in readme and SMALL_FILE in readme
