"""Tests of mask=sam: the mask contract with a tiny random SAM, checkpoints from disk only,
each variant's preprocessing, and box prompts carried through a video."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tapkit_sam._core import (
    SAMBoxPredictor,
    SAMMasks,
    auto_checkpoint,
    build_sam,
)
from tapkit_sam.carry import (
    CarryOptions,
    box_iou,
    boxes_from_mask,
    carry_boxes,
    drop_duplicates,
    object_box,
    widen,
)
from tapkit_sam.config import SAMConfig

from tapkit.components.weights import MissingWeights
from tapkit.errors import ConfigError, DataError, WeightsError
from tapkit.plugins import create_host
from tapkit.testing import MaskContract
from tapkit.types import Clip

TISSUE = (170, 60, 50)  # red: not a tool to the colour segmenter
METAL = (150, 150, 158)  # grey: a tool


@pytest.fixture(autouse=True)
def offline(monkeypatch, tmp_path):
    """No test may reach the network or the developer's torch cache."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))

    def refuse(*args, **kwargs):
        raise AssertionError(f"a download was attempted: {args!r}")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", refuse)
    monkeypatch.setattr(torch.hub, "download_url_to_file", refuse)
    torch.manual_seed(0)


def make_masks(**overrides) -> SAMMasks:
    options = {"checkpoint": None, "encoder": "tiny", "image_size": 64}
    options.update(overrides)
    return SAMMasks(SAMConfig(**options), device="cpu")


def moving_rectangle(num_frames=6, height=48, width=64, step=(3, 1), size=(14, 10), start=(6, 8)):
    """A grey rectangle sliding over red tissue; returns the clip and its true masks."""
    frames = np.empty((num_frames, height, width, 3), np.uint8)
    frames[:] = TISSUE
    truth = np.zeros((num_frames, height, width), bool)
    for t in range(num_frames):
        x0, y0 = start[0] + step[0] * t, start[1] + step[1] * t
        truth[t, y0 : y0 + size[1], x0 : x0 + size[0]] = True
        frames[t][truth[t]] = METAL
    return Clip(name="rectangle", frames=frames, masks=truth.copy()), truth


def bbox(mask: np.ndarray) -> list[float]:
    ys, xs = np.nonzero(mask)
    return [xs.min(), ys.min(), xs.max(), ys.max()]


class OraclePredictor:
    """A perfect box-prompted segmenter: the true objects, cut to the prompt box."""

    def __init__(self, truth: np.ndarray) -> None:
        self.truth = truth
        self.t = -1
        self.calls: list[np.ndarray] = []

    def set_image(self, image: np.ndarray) -> None:
        self.t += 1

    def predict(self, boxes: np.ndarray) -> np.ndarray:
        self.calls.append(np.asarray(boxes))
        out = np.zeros((len(boxes),) + self.truth.shape[1:], bool)
        for k, (x0, y0, x1, y1) in enumerate(np.asarray(boxes).astype(int)):
            out[k, y0 : y1 + 1, x0 : x1 + 1] = self.truth[self.t, y0 : y1 + 1, x0 : x1 + 1]
        return out


# The carrying logic, with a fake predictor -------------------------------------------------


class TestCarryBoxes:
    def test_prompts_follow_the_object(self):
        clip, truth = moving_rectangle(num_frames=8)
        result = carry_boxes(
            clip.frames, [bbox(truth[0])], OraclePredictor(truth), None, CarryOptions(margin=6)
        )
        np.testing.assert_array_equal(result.masks, truth)
        np.testing.assert_allclose(result.prompts[0], [bbox(truth[0])])
        for t in range(1, 8):
            expected = widen(np.array([bbox(truth[t - 1])]), 6, 48, 64)
            np.testing.assert_allclose(result.prompts[t], expected)
            x0, y0, x1, y1 = result.prompts[t][0]
            bx0, by0, bx1, by1 = bbox(truth[t])
            assert x0 <= bx0 and y0 <= by0 and x1 >= bx1 and y1 >= by1  # the box still covers it
        assert result.reseeded == [0] * 8

    def test_a_lost_object_is_reseeded(self):
        clip, truth = moving_rectangle(num_frames=6)
        truth[3] = False  # hidden (smoke) ...
        truth[4:] = False
        truth[4:, 30:40, 40:60] = True  # ... and back far away, outside any carried box
        seen = []

        def seed(t):
            seen.append(t)
            return truth[t]

        result = carry_boxes(
            clip.frames, [bbox(truth[0])], OraclePredictor(truth), seed, CarryOptions()
        )
        np.testing.assert_array_equal(result.masks, truth)
        assert result.reseeded == [0, 0, 0, 0, 1, 0]
        assert seen == [3, 4]  # asked only on the loss, and while nothing was carried
        np.testing.assert_allclose(result.prompts[4], [bbox(truth[4])])

    def test_reseeding_adds_only_new_objects(self):
        clip, truth = moving_rectangle(num_frames=3)
        other = np.zeros_like(truth)
        other[:, 30:44, 40:60] = True
        both = truth | other
        predictor = OraclePredictor(both)
        # frame 1: a spurious prompt finds nothing (lost), so the frame is re-seeded; the seed
        # of the carried rectangle overlaps its box and is not added twice
        first = np.array([bbox(truth[0]), [50, 2, 60, 6]], np.float32)
        result = carry_boxes(clip.frames, first, predictor, lambda t: both[t], CarryOptions())
        assert result.reseeded[0] == 1
        np.testing.assert_allclose(result.prompts[0][2], bbox(other[0]))
        np.testing.assert_array_equal(result.masks, both)
        assert len(result.prompts[1]) == 2 and result.reseeded[1:] == [0, 0]

    def test_no_reseed_when_disabled(self):
        clip, truth = moving_rectangle(num_frames=3)
        truth[1:] = False

        def seed(t):
            raise AssertionError("re-seeding is off")

        result = carry_boxes(
            clip.frames, [bbox(truth[0])], OraclePredictor(truth), seed, CarryOptions(reseed=False)
        )
        assert result.masks[1:].sum() == 0 and len(result.prompts[2]) == 0

    def test_periodic_reseed_finds_an_entering_object(self):
        clip, truth = moving_rectangle(num_frames=5)
        entering = np.zeros_like(truth)
        entering[2:, 34:46, 44:62] = True
        both = truth | entering
        options = CarryOptions(reseed_every=2)
        result = carry_boxes(
            clip.frames, [bbox(truth[0])], OraclePredictor(both), lambda t: both[t], options
        )
        assert result.reseeded == [0, 0, 1, 0, 0]
        np.testing.assert_array_equal(result.masks[2:], both[2:])

    def test_max_objects(self):
        clip, _ = moving_rectangle(num_frames=2)
        many = np.zeros((2, 48, 64), bool)
        for k in range(4):
            many[:, 2 + 11 * k : 8 + 11 * k, 2:10] = True
        result = carry_boxes(
            clip.frames,
            np.zeros((0, 4)),
            OraclePredictor(many),
            lambda t: many[t],
            CarryOptions(max_objects=2),
        )
        assert len(result.prompts[0]) == 2 and len(result.prompts[1]) == 2


class TestBoxes:
    def test_boxes_from_mask_largest_first_and_min_area(self):
        mask = np.zeros((20, 30), bool)
        mask[2:4, 2:4] = True  # 4 px
        mask[10:18, 5:25] = True  # 160 px
        np.testing.assert_allclose(boxes_from_mask(mask, 1), [[5, 10, 24, 17], [2, 2, 3, 3]])
        np.testing.assert_allclose(boxes_from_mask(mask, 5), [[5, 10, 24, 17]])
        assert boxes_from_mask(np.zeros((4, 4), bool), 1).shape == (0, 4)

    def test_object_box_spans_its_pieces(self):
        mask = np.zeros((20, 30), bool)
        mask[2:6, 2:6] = True
        mask[10:12, 20:28] = True
        np.testing.assert_allclose(object_box(mask, 1), [2, 2, 27, 11])
        assert object_box(mask, 100) is None

    def test_widen_clips_to_the_frame(self):
        np.testing.assert_allclose(widen([[2, 3, 20, 10]], 5, 12, 24), [[0, 0, 23, 11]])

    def test_iou_and_duplicates(self):
        assert box_iou([0, 0, 9, 9], [0, 0, 9, 9])[0, 0] == pytest.approx(1.0)
        assert box_iou([0, 0, 9, 9], [10, 10, 19, 19])[0, 0] == 0.0
        assert box_iou([0, 0, 9, 9], [5, 0, 14, 9])[0, 0] == pytest.approx(50 / 150)
        kept = drop_duplicates(np.array([[0, 0, 9, 9], [0, 0, 9, 10], [20, 20, 30, 30]]))
        np.testing.assert_allclose(kept, [[0, 0, 9, 9], [20, 20, 30, 30]])


# The component, with a tiny random SAM ----------------------------------------------------


class TestSAMContract(MaskContract):
    def make_component(self):
        return make_masks()


class TestMedSAMContract(MaskContract):
    def make_component(self):
        return make_masks(variant="medsam", prompt="boxes", boxes=[[20, 10, 39, 29]])


class TestSAMMasks:
    @pytest.mark.parametrize("variant", ["sam", "medsam"])
    def test_carries_through_a_moving_rectangle(self, variant):
        clip, truth = moving_rectangle()
        provider = make_masks(variant=variant, reseed=False, box_margin=4)
        masks = provider(clip)
        assert masks.shape == truth.shape and masks.dtype == bool
        result = provider.last_result
        np.testing.assert_allclose(result.prompts[0], [bbox(truth[0])])
        # random weights segment anything at all, but each frame is prompted with the widened
        # box of what was found on the frame before
        for t in range(1, len(truth)):
            previous = object_box(masks[t - 1], provider._min_area(clip))
            if previous is None:
                assert len(result.prompts[t]) == 0
            else:
                np.testing.assert_allclose(result.prompts[t], widen(previous[None], 4, 48, 64))

    def test_colour_prompt_uses_the_colour_segmenter(self):
        clip, truth = moving_rectangle(num_frames=2)
        clip.masks = None
        provider = make_masks(prompt="auto")  # no masks: colour
        provider(clip)
        np.testing.assert_allclose(provider.last_result.prompts[0], [bbox(truth[0])])

    def test_colour_options_reach_the_segmenter(self):
        clip, _ = moving_rectangle(num_frames=2)
        provider = make_masks(prompt="color", color={"max_saturation": 0.0})
        assert provider.colour_masks(clip).sum() == 0  # nothing is that unsaturated

    def test_boxes_prompt(self):
        clip, _ = moving_rectangle(num_frames=2)
        provider = make_masks(prompt="boxes", boxes=[[1, 2, 30, 40]])
        provider(clip)
        np.testing.assert_allclose(provider.last_result.prompts[0], [[1, 2, 30, 40]])

    def test_mask_prompt_needs_masks(self):
        clip, _ = moving_rectangle(num_frames=2)
        clip.masks = None
        with pytest.raises(DataError, match="prompt=color"):
            make_masks(prompt="mask")(clip)

    def test_empty_clip(self):
        clip = Clip(name="empty", frames=np.zeros((0, 8, 8, 3), np.uint8))
        assert make_masks()(clip).shape == (0, 8, 8)

    def test_bad_options(self):
        with pytest.raises(ConfigError, match="vit_b"):
            make_masks(variant="medsam", model_type="vit_l")
        with pytest.raises(ConfigError, match="prompt"):
            make_masks(prompt="guess")
        with pytest.raises(ConfigError, match="boxes"):
            make_masks(prompt="boxes")
        with pytest.raises(ConfigError, match="boxes"):
            make_masks(prompt="boxes", boxes=[[10, 10, 5, 20]])
        with pytest.raises(ConfigError, match="image_size"):
            make_masks(image_size=100)

    def test_describe(self):
        info = make_masks(variant="medsam").describe()
        assert info == {
            "name": "sam",
            "variant": "medsam",
            "model_type": "tiny",
            "checkpoint": "random",
            "prompt": "auto",
            "image_size": 64,
        }


class TestPreprocessing:
    def frame(self, height=40, width=80):
        rng = np.random.default_rng(0)
        return rng.integers(30, 200, (height, width, 3), dtype=np.uint8)

    def test_medsam_input_is_min_max_normalised_square(self):
        predictor = SAMBoxPredictor(build_sam("vit_b", 64, tiny=True), "medsam")
        x = predictor._medsam_input(self.frame())
        assert x.shape == (1, 3, 64, 64)
        assert x.min().item() == 0.0 and x.max().item() == 1.0

    def test_medsam_boxes_scale_per_axis(self):
        predictor = SAMBoxPredictor(build_sam("vit_b", 64, tiny=True), "medsam")
        predictor.set_image(self.frame(40, 80))
        boxes = predictor._model_boxes(np.array([[10, 10, 40, 20]]))
        torch.testing.assert_close(boxes, torch.tensor([[8.0, 16.0, 32.0, 32.0]]))

    def test_sam_boxes_scale_by_the_longest_side(self):
        predictor = SAMBoxPredictor(build_sam("vit_b", 64, tiny=True), "sam")
        predictor.set_image(self.frame(40, 80))
        assert predictor._input_size == (32, 64)
        boxes = predictor._model_boxes(np.array([[10, 10, 40, 20]]))
        torch.testing.assert_close(boxes, torch.tensor([[8.0, 8.0, 32.0, 16.0]]))

    @pytest.mark.parametrize("variant", ["sam", "medsam"])
    def test_masks_come_back_at_frame_size(self, variant):
        predictor = SAMBoxPredictor(build_sam("vit_b", 64, tiny=True), variant)
        predictor.set_image(self.frame(40, 80))
        masks = predictor.predict(np.array([[10, 10, 40, 20], [0, 0, 79, 39]]))
        assert masks.shape == (2, 40, 80) and masks.dtype == bool


class TestCheckpoints:
    def test_auto_missing_names_the_medsam_file(self, tmp_path):
        with pytest.raises(MissingWeights) as info:
            make_masks(checkpoint="auto", variant="medsam")
        expected = tmp_path / "torch_home" / "hub" / "checkpoints" / "medsam_vit_b.pth"
        assert info.value.path == expected and info.value.fallback == "files,color"
        assert str(expected) in str(info.value)
        assert "bowang-lab/MedSAM" in str(info.value)

    def test_auto_missing_names_the_sam_file(self, tmp_path):
        with pytest.raises(MissingWeights) as info:
            make_masks(checkpoint="auto", variant="sam", model_type="vit_l")
        expected = tmp_path / "torch_home" / "hub" / "checkpoints" / "sam_vit_l_0b3195.pth"
        assert info.value.path == expected
        assert "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_l_0b3195.pth" in str(
            info.value
        )

    def test_default_auto_path(self, tmp_path):
        checkpoints = tmp_path / "torch_home" / "hub" / "checkpoints"
        assert auto_checkpoint(SAMConfig()) == checkpoints / "medsam_vit_b.pth"
        assert auto_checkpoint(SAMConfig(variant="sam")) == checkpoints / "sam_vit_b_01ec64.pth"

    def test_explicit_missing_path(self, tmp_path):
        missing = tmp_path / "weights" / "medsam_vit_b.pth"
        with pytest.raises(MissingWeights) as info:
            make_masks(checkpoint=str(missing))
        assert info.value.path == missing and str(missing) in str(info.value)

    @pytest.mark.parametrize("wrapped", [False, True])
    def test_round_trip_through_a_file(self, tmp_path, wrapped):
        clip, _ = moving_rectangle(num_frames=3)
        source = make_masks(variant="medsam", reseed=False)
        state_dict = source.sam.state_dict()
        path = tmp_path / "medsam_tiny.pth"
        torch.save({"model": state_dict, "epoch": 3} if wrapped else state_dict, path)
        loaded = make_masks(variant="medsam", reseed=False, checkpoint=str(path))
        for name, tensor in state_dict.items():
            assert torch.equal(tensor, loaded.sam.state_dict()[name]), name
        np.testing.assert_array_equal(source(clip), loaded(clip))
        assert loaded.describe()["checkpoint"] == str(path)

    def test_position_embeddings_follow_image_size(self, tmp_path):
        path = tmp_path / "tiny64.pth"
        torch.save(make_masks(image_size=64).sam.state_dict(), path)
        loaded = make_masks(image_size=128, checkpoint=str(path))
        assert loaded.sam.image_encoder.pos_embed.shape[1:3] == (8, 8)
        clip, _ = moving_rectangle(num_frames=2)
        assert loaded(clip).shape == (2, 48, 64)

    def test_wrong_file_is_a_clear_error(self, tmp_path):
        state_dict = make_masks().sam.state_dict()
        state_dict.pop("mask_decoder.iou_token.weight")
        path = tmp_path / "broken.pth"
        torch.save(state_dict, path)
        with pytest.raises(WeightsError, match="does not fit a SAM"):
            make_masks(checkpoint=str(path))


class TestPlugin:
    def test_registers_through_the_hook(self):
        host = create_host(autoload=False, extra=("tapkit_sam.plugin",))
        assert "sam" in host.registry.names("mask")
        spec = host.registry.get("mask", "sam")
        assert spec.config is SAMConfig and spec.target == "tapkit_sam._core.SAMMasks"
        assert not host.failures

    def test_builds_from_a_config_node(self):
        host = create_host(autoload=False, extra=("tapkit_sam.plugin",))
        provider = host.registry.build(
            "mask",
            {
                "name": "sam",
                "checkpoint": None,
                "encoder": "tiny",
                "image_size": 64,
                "prompt": "boxes",
                "boxes": [[1, 2, 30, 40]],
                "color": {"max_saturation": 0.2},
            },
            device="cpu",
        )
        assert isinstance(provider, SAMMasks) and provider.config.fallback == "files,color"

    def test_plugin_module_imports_no_torch(self):
        code = "import sys, tapkit_sam.plugin; print('torch' in sys.modules)"
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        )
        assert out.stdout.strip() == "False"

    def test_readme_names_the_default_files(self):
        readme = (Path(__file__).parents[1] / "README.md").read_text()
        assert "medsam_vit_b.pth" in readme and "sam_vit_b_01ec64.pth" in readme


def test_every_config_field_is_commented():
    import dataclasses
    import inspect

    import tapkit_sam.config as module

    lines = inspect.getsource(module).splitlines()
    for field in dataclasses.fields(SAMConfig):
        line = next(line for line in lines if line.strip().startswith(f"{field.name}:"))
        assert "#" in line or field.name == "name", field.name
