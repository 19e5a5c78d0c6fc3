"""Fixtures of the built-in component tests: one small synthetic scene with exact flow."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tapkit import synthetic

#: The shared real data (never copied into the repository; tests skip without it).
REAL_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def scene():
    """A 16-frame 256x256 synthetic surgical scene (seed 0, medium difficulty), about 2 s."""
    return synthetic.generate_scene(
        synthetic.SceneConfig(seed=0, num_frames=16, width=256, height=256)
    )


@pytest.fixture(scope="session")
def surgery_frame():
    """The real da Vinci frame and its tool mask (union of both instruments' part masks)."""
    cv2 = pytest.importorskip("cv2")
    folder = REAL_DATA / "surgery-frame"
    if not (folder / "frame.png").is_file():
        pytest.skip(f"real data not found at {folder}")
    frame = cv2.cvtColor(cv2.imread(str(folder / "frame.png")), cv2.COLOR_BGR2RGB)
    parts = [
        cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED)
        for name in ("left_frame.png", "right_frame.png")
    ]
    tool = np.zeros(frame.shape[:2], bool)
    for part in parts:
        tool |= part > 0  # 10 shaft, 20 wrist, 30 clasper: all instrument
    return frame, tool
