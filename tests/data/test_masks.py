"""Mask folders: binarisation, stem matching, and the error paths."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tapkit.data.masks import binarize_mask, match_masks_to_frames, read_masks
from tapkit.errors import DataError


def _masks(t=3, h=6, w=8):
    masks = np.zeros((t, h, w), dtype=bool)
    for i in range(t):
        masks[i, i : i + 2, : 3 + i] = True
    return masks


class TestReadMasks:
    def test_round_trip(self, tmp_path, helpers):
        masks = _masks()
        helpers.write_masks(tmp_path / "m", masks)
        out = read_masks(tmp_path / "m", num_frames=3, size=(8, 6))
        assert out.dtype == bool
        np.testing.assert_array_equal(out, masks)

    def test_rgb_summed_and_threshold(self, tmp_path):
        folder = tmp_path / "m"
        folder.mkdir()
        image = np.zeros((4, 4, 3), np.uint8)
        image[0, 0] = (50, 50, 50)  # sum 150 > 127
        image[1, 1] = (0, 0, 100)  # sum 100
        for i in range(2):
            cv2.imwrite(str(folder / f"{i}.png"), image)
        out = read_masks(folder)
        assert out[0, 0, 0] and not out[0, 1, 1]
        assert read_masks(folder, threshold=50)[0, 1, 1]

    def test_binarize_ignores_alpha(self):
        rgba = np.zeros((1, 2, 4), np.uint8)
        rgba[0, 0, 3] = 255
        assert binarize_mask(rgba).tolist() == [[False, False]]

    def test_match_by_stem_with_other_suffix(self, tmp_path, helpers):
        frames = helpers.write_frame_folder(
            tmp_path / "color", helpers.random_frames(3, 6, 8), ".jpg"
        )
        masks = _masks()
        # Written in reverse order with an extra mask: stems decide, not order or count.
        helpers.write_masks(
            tmp_path / "mask", masks[::-1].copy(), names=["00002.png", "00001.png", "00000.png"]
        )
        helpers.write_masks(tmp_path / "mask", masks[:1], names=["00003.png"])
        out = read_masks(tmp_path / "mask", frame_files=frames, num_frames=3, size=(8, 6))
        np.testing.assert_array_equal(out, masks)
        out = read_masks(tmp_path / "mask", frame_files=frames, stride=2, num_frames=2)
        np.testing.assert_array_equal(out, masks[[0, 2]])

    def test_sorted_order_when_no_stem_matches(self, tmp_path, helpers):
        frames = helpers.write_frame_folder(tmp_path / "color", helpers.random_frames(3, 6, 8))
        helpers.write_masks(tmp_path / "mask", _masks(), names=["m0.png", "m1.png", "m2.png"])
        out = read_masks(tmp_path / "mask", frame_files=frames)
        np.testing.assert_array_equal(out, _masks())


class TestMaskErrors:
    def test_missing_folder(self, tmp_path):
        with pytest.raises(DataError, match="mask folder .* does not exist"):
            read_masks(tmp_path / "nope")

    def test_empty_folder(self, tmp_path):
        (tmp_path / "m").mkdir()
        with pytest.raises(DataError, match="holds no images"):
            read_masks(tmp_path / "m")

    def test_wrong_count(self, tmp_path, helpers):
        helpers.write_masks(tmp_path / "m", _masks(t=2))
        with pytest.raises(DataError, match="2 masks for 3 frames") as info:
            read_masks(tmp_path / "m", num_frames=3)
        assert str(tmp_path / "m") in str(info.value)

    def test_wrong_size(self, tmp_path, helpers):
        helpers.write_masks(tmp_path / "m", _masks())
        with pytest.raises(DataError, match="is 8x6 but the frames are 9x6") as info:
            read_masks(tmp_path / "m", size=(9, 6))
        assert "00000.png" in str(info.value)

    def test_some_stems_missing(self, tmp_path, helpers):
        frames = helpers.write_frame_folder(tmp_path / "color", helpers.random_frames(3, 6, 8))
        helpers.write_masks(tmp_path / "mask", _masks(t=2))
        with pytest.raises(DataError, match="no mask for frame") as info:
            read_masks(tmp_path / "mask", frame_files=frames)
        assert "00002" in str(info.value)

    def test_unmatched_names_and_counts(self, tmp_path, helpers):
        frames = helpers.write_frame_folder(tmp_path / "color", helpers.random_frames(3, 6, 8))
        helpers.write_masks(tmp_path / "mask", _masks(t=2), names=["a.png", "b.png"])
        with pytest.raises(DataError, match="2 masks for 3 frames"):
            match_masks_to_frames(sorted((tmp_path / "mask").iterdir()), frames, "mask")
