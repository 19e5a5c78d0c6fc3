"""FileMasks: the mask contract, folders, the clip's masks, and the error without masks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tapkit.builtin.config import FileMasksConfig
from tapkit.builtin.mask_files import FileMasks
from tapkit.errors import DataError
from tapkit.testing import MaskContract
from tapkit.types import Clip


class TestFileMasksContract(MaskContract):
    def make_component(self):
        return FileMasks(FileMasksConfig())


def write_masks(folder, masks, rgb: bool = False):
    folder.mkdir(parents=True, exist_ok=True)
    for t, mask in enumerate(masks):
        image = mask.astype(np.uint8) * 255
        if rgb:
            image = np.stack([image] * 3, -1)
        cv2.imwrite(str(folder / f"{t:05d}.png"), image)


def small_clip(masks=None) -> Clip:
    frames = np.zeros((3, 24, 32, 3), np.uint8)
    return Clip(name="tiny", frames=frames, masks=masks)


def example_masks() -> np.ndarray:
    masks = np.zeros((3, 24, 32), bool)
    for t in range(3):
        masks[t, 4:12, 3 + 5 * t : 13 + 5 * t] = True
    return masks


class TestFileMasks:
    def test_uses_the_clips_masks(self):
        masks = example_masks()
        out = FileMasks(FileMasksConfig())(small_clip(masks))
        assert out.dtype == bool and np.array_equal(out, masks)

    def test_reads_a_folder(self, tmp_path):
        masks = example_masks()
        write_masks(tmp_path / "mask", masks)
        out = FileMasks(FileMasksConfig(path=str(tmp_path / "mask")))(small_clip())
        assert np.array_equal(out, masks)

    def test_rgb_masks_are_summed(self, tmp_path):
        masks = example_masks()
        write_masks(tmp_path / "mask", masks, rgb=True)
        out = FileMasks(FileMasksConfig(path=str(tmp_path / "mask")))(small_clip())
        assert np.array_equal(out, masks)

    def test_no_masks_at_all_is_a_clear_error(self):
        with pytest.raises(DataError) as info:
            FileMasks(FileMasksConfig())(small_clip())
        text = str(info.value)
        assert "data.masks=<folder>" in text and "mask=color" in text and "mask=none" in text

    def test_missing_folder(self, tmp_path):
        with pytest.raises(DataError, match="does not exist"):
            FileMasks(FileMasksConfig(path=str(tmp_path / "nope")))(small_clip())

    def test_wrong_count(self, tmp_path):
        write_masks(tmp_path / "mask", example_masks()[:2])
        with pytest.raises(DataError):
            FileMasks(FileMasksConfig(path=str(tmp_path / "mask")))(small_clip())

    def test_fingerprint_follows_the_files(self, tmp_path):
        masks = example_masks()
        write_masks(tmp_path / "mask", masks)
        provider = FileMasks(FileMasksConfig(path=str(tmp_path / "mask")))
        before = provider.describe()["fingerprint"]
        write_masks(tmp_path / "mask", ~masks)
        import os

        path = tmp_path / "mask" / "00000.png"
        os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 10**9))
        assert provider.describe()["fingerprint"] != before
