"""Tests of matcher=loftr: the matcher contract with random weights, checkpoints from disk
only, and matches mapped back to the pixels of the frames given."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tapkit_loftr._core import (
    LoFTRMatcher,
    auto_checkpoint,
    network_size,
    to_frame_pixels,
)
from tapkit_loftr.config import LoFTRConfig

from tapkit.components.weights import MissingWeights
from tapkit.errors import ConfigError, WeightsError
from tapkit.plugins import create_host
from tapkit.testing import MatcherContract, textured_pair
from tapkit.types import Matches


@pytest.fixture(autouse=True)
def offline(monkeypatch, tmp_path):
    """No test may reach the network or the developer's torch cache."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))

    def refuse(*args, **kwargs):
        raise AssertionError(f"a download was attempted: {args!r}")

    import kornia.core.download as kornia_download
    import kornia.feature.loftr.loftr as kornia_loftr

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", refuse)
    monkeypatch.setattr(torch.hub, "download_url_to_file", refuse)
    monkeypatch.setattr(kornia_download, "load_state_dict_from_url", refuse)
    monkeypatch.setattr(kornia_loftr, "load_state_dict_from_url", refuse)
    torch.manual_seed(0)


def make_matcher(**overrides) -> LoFTRMatcher:
    # random weights give no match above LoFTR's default coarse threshold (MEASURED.md)
    options = {"checkpoint": None, "coarse_threshold": 0.0, "confidence_threshold": 0.0}
    options.update(overrides)
    return LoFTRMatcher(LoFTRConfig(**options), device="cpu")


class FakeLoFTR:
    """Stands in for the network: returns given keypoints (LoFTR's resized-image frame) and
    records what it was fed."""

    def __init__(self, keypoints0, keypoints1, confidence):
        self.out = {
            "keypoints0": torch.tensor(keypoints0, dtype=torch.float32).reshape(-1, 2),
            "keypoints1": torch.tensor(keypoints1, dtype=torch.float32).reshape(-1, 2),
            "confidence": torch.tensor(confidence, dtype=torch.float32).reshape(-1),
        }
        self.out["batch_indexes"] = torch.zeros(len(self.out["confidence"]), dtype=torch.long)
        self.inputs = None

    def __call__(self, data):
        self.inputs = data
        return self.out


class TestLoFTRContract(MatcherContract):
    def make_component(self):
        return make_matcher()


class TestRandomWeights:
    def test_real_keypoints_are_mapped_back(self):
        # 90 x 100 is matched at 88 x 96; image-0 keypoints sit on LoFTR's 8-px lattice of the
        # resized frame, so in the frame given they are 8 * cell * scale - 0.5
        a, b, _ = textured_pair(height=90, width=100)
        matches = make_matcher()(a, b)
        assert len(matches) > 0  # coarse threshold 0: random weights do match
        assert (np.diff(matches.score) <= 0).all()  # most confident first
        scale = np.array([100 / 96, 90 / 88])
        cells = (matches.xy_i + 0.5) / scale / 8
        np.testing.assert_allclose(cells, np.round(cells), atol=1e-4)

    def test_coarse_threshold_reaches_the_model(self):
        matcher = make_matcher(coarse_threshold=0.35)
        assert matcher.model.coarse_matching.thr == pytest.approx(0.35)
        assert not matcher.model.training


class TestCoordinates:
    def test_network_size(self):
        assert network_size(90, 100, None) == (88, 96)  # the reference's floor to x8
        assert network_size(480, 640, None) == (480, 640)
        assert network_size(480, 640, 320) == (240, 320)
        assert network_size(90, 100, 64) == (56, 64)
        assert network_size(5, 7, None) == (8, 8)

    def test_corners_and_centre_map_onto_the_frame(self):
        # corner-origin keypoints: (0, 0) is the top-left pixel's outer corner, (W_r, H_r)
        # the bottom-right one, (W_r / 2, H_r / 2) the centre, whatever the scale
        scale = (100 / 96, 90 / 88)
        xy = to_frame_pixels(np.array([[0, 0], [96, 88], [48, 44]], np.float32), scale)
        np.testing.assert_allclose(xy, [[-0.5, -0.5], [99.5, 89.5], [49.5, 44.5]], atol=1e-5)

    @pytest.mark.parametrize("resize_to", [None, 64, 160])
    def test_fake_network_matches_come_back_in_frame_pixels(self, resize_to):
        height, width = 90, 100  # not multiples of 8
        h_r, w_r = network_size(height, width, resize_to)
        matcher = make_matcher(resize_to=resize_to)
        # a point seen at the same relative position in both resized images, and the
        # resized-image pixel centres of two more
        relative = np.array([[0.25, 0.75], [0.5, 0.5], [0.8, 0.1]])
        keypoints = relative * [w_r, h_r]
        fake = FakeLoFTR(keypoints, keypoints + [[8.0, 0.0]] * 3, [0.9, 0.8, 0.7])
        matcher.model = fake
        a, b, _ = textured_pair(height=height, width=width)
        matches = matcher(a, b)
        # fed grayscale [1, 1, h_r, w_r] in [0, 1]
        image0 = fake.inputs["image0"]
        assert image0.shape == (1, 1, h_r, w_r) and image0.dtype == torch.float32
        assert 0.0 <= image0.min() and image0.max() <= 1.0
        assert h_r % 8 == 0 and w_r % 8 == 0
        # relative positions are kept in the frame given (pixel-centre frame: -0.5 at edges)
        expected_i = relative * [width, height] - 0.5
        np.testing.assert_allclose(matches.xy_i, expected_i, atol=1e-4)
        shift = 8.0 * width / w_r
        np.testing.assert_allclose(matches.xy_j - matches.xy_i, [[shift, 0.0]] * 3, atol=1e-4)

    def test_out_of_frame_matches_are_dropped(self):
        matcher = make_matcher()
        matcher.model = FakeLoFTR([[10, 10], [20, 20]], [[97, 10], [20, 20]], [0.9, 0.9])
        a, b, _ = textured_pair(height=64, width=80)
        matches = matcher(a, b)  # 64 x 80 is matched as is; x = 97 - 0.5 is outside
        np.testing.assert_allclose(matches.xy_i, [[19.5, 19.5]])


class TestFiltering:
    def test_confidence_threshold_and_order(self):
        matcher = make_matcher(confidence_threshold=0.5)
        keypoints = [[16, 16], [24, 16], [32, 16], [40, 16]]
        matcher.model = FakeLoFTR(keypoints, keypoints, [0.9, 0.6, 0.4, 0.75])
        matches = matcher(*textured_pair(height=64, width=80)[:2])
        np.testing.assert_allclose(matches.score, [0.9, 0.75, 0.6])
        np.testing.assert_allclose(matches.xy_i[:, 0], [15.5, 39.5, 23.5])

    def test_max_matches_keeps_the_most_confident(self):
        matcher = make_matcher(max_matches=2)
        keypoints = [[16, 16], [24, 16], [32, 16]]
        matcher.model = FakeLoFTR(keypoints, keypoints, [0.2, 0.9, 0.5])
        matches = matcher(*textured_pair(height=64, width=80)[:2])
        np.testing.assert_allclose(matches.score, [0.9, 0.5])

    def test_no_matches_is_empty_not_none(self):
        matcher = make_matcher()
        matcher.model = FakeLoFTR(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        matches = matcher(*textured_pair(height=64, width=80)[:2])
        assert isinstance(matches, Matches) and len(matches) == 0

    def test_size_mismatch_is_an_error(self):
        a, _, _ = textured_pair(height=64, width=80)
        with pytest.raises(ValueError, match="same size"):
            make_matcher()(a, a[:32])


class TestCheckpoints:
    def test_auto_missing_names_kornias_cache_file(self, tmp_path):
        with pytest.raises(MissingWeights) as info:
            make_matcher(checkpoint="auto")
        expected = tmp_path / "torch_home" / "hub" / "checkpoints" / "loftr_outdoor.ckpt"
        assert info.value.path == expected
        assert info.value.fallback == "sift"
        assert str(expected) in str(info.value)
        assert "https://huggingface.co/kornia/loftr/resolve/main/loftr_outdoor.ckpt" in str(
            info.value
        )

    def test_auto_path_per_variant(self, tmp_path):
        checkpoints = tmp_path / "torch_home" / "hub" / "checkpoints"
        assert auto_checkpoint("indoor") == checkpoints / "loftr_indoor.ckpt"
        assert auto_checkpoint("indoor_new") == checkpoints / "loftr_indoor_ds_new.ckpt"
        with pytest.raises(ConfigError, match="outdoor"):
            auto_checkpoint("underwater")

    def test_explicit_missing_path(self, tmp_path):
        missing = tmp_path / "weights" / "outdoor_ds.ckpt"
        with pytest.raises(MissingWeights) as info:
            make_matcher(checkpoint=str(missing))
        assert info.value.path == missing and str(missing) in str(info.value)

    @pytest.mark.parametrize("layout", ["kornia", "lightning", "bare"])
    def test_round_trip_through_a_file(self, tmp_path, layout):
        source = make_matcher()
        state_dict = source.model.state_dict()
        if layout == "kornia":  # what kornia's hosted files hold
            saved = {"state_dict": state_dict}
        elif layout == "lightning":  # zju3dv's outdoor_ds.ckpt: keys under "matcher."
            saved = {"state_dict": {f"matcher.{k}": v for k, v in state_dict.items()}, "epoch": 29}
        else:
            saved = state_dict
        path = tmp_path / "loftr.ckpt"
        torch.save(saved, path)
        loaded = make_matcher(checkpoint=str(path))
        for name, tensor in state_dict.items():
            assert torch.equal(tensor, loaded.model.state_dict()[name]), name
        if layout == "kornia":
            a, b, _ = textured_pair(height=64, width=80)
            ours, theirs = source(a, b), loaded(a, b)
            assert len(ours) > 0
            np.testing.assert_array_equal(ours.xy_i, theirs.xy_i)
            np.testing.assert_array_equal(ours.xy_j, theirs.xy_j)
            np.testing.assert_array_equal(ours.score, theirs.score)
            assert loaded.describe()["checkpoint"] == str(path)

    def test_auto_loads_the_cached_file(self):
        source = make_matcher()
        cached = auto_checkpoint("outdoor")
        cached.parent.mkdir(parents=True)
        torch.save({"state_dict": source.model.state_dict()}, cached)
        assert make_matcher(checkpoint="auto").checkpoint == cached

    def test_wrong_file_is_a_clear_error(self, tmp_path):
        path = tmp_path / "other.ckpt"
        torch.save({"state_dict": {"conv.weight": torch.zeros(3)}}, path)
        with pytest.raises(WeightsError, match="does not fit"):
            make_matcher(checkpoint=str(path))

    def test_indoor_new_uses_the_fixed_positional_encoding(self):
        matcher = make_matcher(variant="indoor_new")
        assert matcher.model.config["coarse"]["temp_bug_fix"] is True
        assert make_matcher().model.config["coarse"]["temp_bug_fix"] is False


class TestPlugin:
    def test_registers_through_the_hook(self):
        host = create_host(autoload=False, extra=("tapkit_loftr.plugin",))
        assert "loftr" in host.registry.names("matcher")
        spec = host.registry.get("matcher", "loftr")
        assert spec.config is LoFTRConfig and spec.target == "tapkit_loftr._core.LoFTRMatcher"
        assert not host.failures

    def test_builds_from_a_config_node(self):
        host = create_host(autoload=False, extra=("tapkit_loftr.plugin",))
        matcher = host.registry.build(
            "matcher", {"name": "loftr", "checkpoint": None, "resize_to": 320}, device="cpu"
        )
        assert isinstance(matcher, LoFTRMatcher)
        assert matcher.describe() == {
            "name": "loftr",
            "variant": "outdoor",
            "checkpoint": "random",
            "resize_to": 320,
        }

    def test_plugin_module_imports_no_torch(self):
        code = "import sys, tapkit_loftr.plugin; print('torch' in sys.modules)"
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        )
        assert out.stdout.strip() == "False"

    def test_readme_names_the_default_file(self):
        readme = (Path(__file__).parents[1] / "README.md").read_text()
        assert "loftr_outdoor.ckpt" in readme


def test_every_config_field_is_commented():
    import dataclasses
    import inspect

    import tapkit_loftr.config as module

    lines = inspect.getsource(module).splitlines()
    for field in dataclasses.fields(LoFTRConfig):
        line = next(line for line in lines if line.strip().startswith(f"{field.name}:"))
        assert "#" in line or field.name == "name", field.name
