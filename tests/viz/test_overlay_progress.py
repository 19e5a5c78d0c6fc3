"""The overlay video reports its progress frame by frame (stage ``overlay``, with an ETA) and
draws from a generator, one frame at a time."""

from __future__ import annotations

import numpy as np

from tapkit.progress import listening
from tapkit.types import Tracks
from tapkit.viz import write_overlay


def test_the_overlay_reports_every_frame_with_an_eta(tmp_path):
    t, n = 7, 3
    frames = np.full((t, 32, 48, 3), 90, np.uint8)
    xy = np.stack([np.linspace([5, 5], [40, 25], t)] * n).astype(np.float32)
    tracks = Tracks(xy=xy, occluded=np.zeros((n, t), bool),
                    occlusion_score=np.zeros((n, t), np.float32))
    seen = []
    with listening(lambda stage, done, total, eta: seen.append((stage, done, total, eta))):
        info = write_overlay(tmp_path / "o.mp4", frames, tracks, np.zeros(n, np.int64), fps=5,
                             progress=True)
    assert info.frames == t and (tmp_path / "o.mp4").is_file()
    overlay = [s for s in seen if s[0] == "overlay"]
    assert [s[1] for s in overlay] == list(range(1, t + 1))
    assert all(s[2] == t for s in overlay)
    assert overlay[-1][3] == 0.0  # nothing left at the end
