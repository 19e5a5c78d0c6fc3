"""The cache key covers a component's checkpoint file contents, not only its path."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pytest

from tapkit.components.base import WeightedConfig
from tapkit.preprocess import PreprocessConfig, preprocess
from tapkit.preprocess import cache as c

CONFIG = PreprocessConfig(schedule="all", batch_pairs=8, max_interval=2)
MIB = 1 << 20


@dataclass
class FakeWeightedConfig(WeightedConfig):
    name: str = "weighted"


@pytest.fixture
def make_weighted(make_flow):
    class WeightedTranslationFlow(make_flow):
        """The exact translation flow, reporting a checkpoint like the weighted plugins do."""

        def __init__(self, frames, checkpoint):
            super().__init__(frames)
            self.config = FakeWeightedConfig(checkpoint=str(checkpoint))
            self.checkpoint = checkpoint

        def describe(self):
            return {"name": "weighted", "checkpoint": str(self.checkpoint)}

    return WeightedTranslationFlow


def run(clip, flow, root):
    return preprocess(clip, flow, None, None, CONFIG, root, progress=False)


def write_keeping_mtime(path, data, like):
    """Replace ``path``'s contents, then give it ``like``'s times: only the contents differ."""
    stat = os.stat(like)
    path.write_bytes(data)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))


class TestCheckpointKey:
    def test_new_file_at_the_same_path_recomputes(self, clip, make_weighted, tmp_path):
        checkpoint = tmp_path / "weights.pth"
        checkpoint.write_bytes(b"A" * 1000)
        first = run(clip, make_weighted(clip.frames, checkpoint), tmp_path / "cache")
        assert first.computed["flow_pairs"] > 0
        again = run(clip, make_weighted(clip.frames, checkpoint), tmp_path / "cache")
        assert again.computed["flow_pairs"] == 0

        # Same path, same size, same modification time: only the bytes differ.
        write_keeping_mtime(checkpoint, b"B" * 1000, like=checkpoint)
        replaced = run(clip, make_weighted(clip.frames, checkpoint), tmp_path / "cache")
        assert replaced.computed["flow_pairs"] == first.computed["flow_pairs"]
        assert replaced.cache_dir != first.cache_dir

    def test_touch_or_copy_keeps_the_cache(self, clip, make_weighted, tmp_path):
        checkpoint = tmp_path / "weights.pth"
        checkpoint.write_bytes(b"A" * 1000)
        first = run(clip, make_weighted(clip.frames, checkpoint), tmp_path / "cache")
        os.utime(checkpoint)  # a new mtime, the same contents
        again = run(clip, make_weighted(clip.frames, checkpoint), tmp_path / "cache")
        assert again.computed["flow_pairs"] == 0
        assert again.cache_dir == first.cache_dir

    def test_a_change_in_the_last_mib_of_a_large_file_changes_the_key(self, tmp_path):
        data = bytearray(np.random.default_rng(0).integers(0, 256, 5 * MIB, np.uint8).tobytes())
        path = tmp_path / "big.pth"
        path.write_bytes(bytes(data))
        before = c.file_fingerprint(path)
        data[-10] ^= 0xFF  # where a torch zip keeps its CRC-32 directory
        write_keeping_mtime(path, bytes(data), like=path)
        assert c.file_fingerprint(path) != before
        assert c.file_fingerprint(path)["size"] == 5 * MIB

    @pytest.mark.parametrize("value", ["random", "none", "auto", None])
    def test_no_file_no_checkpoint_entry(self, clip, make_flow, value):
        flow = make_flow(clip.frames)
        flow.config = FakeWeightedConfig(checkpoint=value)
        flow.describe = lambda: {"name": "weighted", "checkpoint": value or "random"}
        assert c.checkpoint_fingerprint(flow) is None
        assert "checkpoint_file" not in c.component_fingerprint(flow)

    def test_mask_and_match_keys_cover_the_checkpoint(self, clip, make_weighted, tmp_path):
        checkpoint = tmp_path / "weights.pth"
        checkpoint.write_bytes(b"A" * 100)
        component = make_weighted(clip.frames, checkpoint)
        mask_key = c.key_of(c.mask_key_document(component, None))
        match_key = c.key_of(c.match_key_document(component, CONFIG))
        checkpoint.write_bytes(b"C" * 100)
        assert c.key_of(c.mask_key_document(component, None)) != mask_key
        assert c.key_of(c.match_key_document(component, CONFIG)) != match_key
