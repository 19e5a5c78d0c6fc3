"""Video files: a small mp4 written here, the real 20-frame clip, and the error paths."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from tapkit.data.video import DEFAULT_FPS, read_frames_or_video, read_video
from tapkit.errors import DataError


def write_mp4(path: Path, num_frames: int = 8, size=(64, 48), fps: float = 12.0) -> np.ndarray:
    """Write flat grey frames of increasing brightness; returns their levels."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write mp4v")
    levels = np.linspace(20, 230, num_frames).astype(np.uint8)
    for level in levels:
        writer.write(np.full((size[1], size[0], 3), level, np.uint8))
    writer.release()
    return levels


class TestReadVideo:
    def test_written_mp4(self, tmp_path):
        levels = write_mp4(tmp_path / "clip.mp4")
        frames, fps = read_video(tmp_path / "clip.mp4")
        assert frames.shape == (8, 48, 64, 3) and frames.dtype == np.uint8
        assert fps == pytest.approx(12.0)
        assert np.abs(frames.mean(axis=(1, 2, 3)) - levels).max() < 4

    def test_max_frames_and_stride(self, tmp_path):
        levels = write_mp4(tmp_path / "clip.mp4", num_frames=10)
        frames, fps = read_video(tmp_path / "clip.mp4", max_frames=3, stride=3)
        assert len(frames) == 3
        assert np.abs(frames.mean(axis=(1, 2, 3)) - levels[[0, 3, 6]]).max() < 4
        assert fps == pytest.approx(4.0)  # the rate of the frames returned

    def test_dispatch_file_and_folder(self, tmp_path, helpers):
        write_mp4(tmp_path / "clip.MP4")
        assert read_frames_or_video(tmp_path / "clip.MP4")[0].shape[0] == 8
        helpers.write_frame_folder(tmp_path / "f", helpers.random_frames(3))
        frames, fps = read_frames_or_video(tmp_path / "f")
        assert frames.shape[0] == 3 and fps == DEFAULT_FPS

    def test_real_short_source(self, real_data):
        path = real_data / "surgery-frame" / "short_source.mp4"
        if not path.is_file():
            pytest.skip(f"{path} not present")
        frames, fps = read_video(path)
        assert frames.shape == (20, 1080, 1920, 3)
        assert fps == pytest.approx(10.0)


class TestVideoErrors:
    def test_missing(self, tmp_path):
        with pytest.raises(DataError, match="does not exist") as info:
            read_video(tmp_path / "nope.mp4")
        assert "nope.mp4" in str(info.value)

    def test_unopenable(self, tmp_path):
        path = tmp_path / "broken.mp4"
        path.write_bytes(b"\x00" * 1000)
        with pytest.raises(DataError) as info:
            read_video(path)
        assert "broken.mp4" in str(info.value)

    def test_not_a_video_suffix(self, tmp_path):
        path = tmp_path / "clip.txt"
        path.write_text("x")
        with pytest.raises(DataError, match="neither a frame folder nor a video"):
            read_frames_or_video(path)

    def test_missing_path_of_either_kind(self, tmp_path):
        with pytest.raises(DataError, match="does not exist") as info:
            read_frames_or_video(tmp_path / "clip")
        assert "clip" in str(info.value)

    def test_too_few_frames(self, tmp_path):
        write_mp4(tmp_path / "clip.mp4", num_frames=3)
        with pytest.raises(DataError, match="at least 2") as info:
            read_video(tmp_path / "clip.mp4", stride=5)
        assert "clip.mp4" in str(info.value)


@pytest.mark.parametrize("hint", [0, 3, 5, 9])
def test_the_frame_buffer_holds_every_frame_whatever_the_container_counts(hint):
    """read_video fills one buffer sized from the container's frame count (a hint: it can be
    missing or wrong), so a clip is not held twice while it is read."""
    from tapkit.data.video import _FrameStack

    frames = [np.full((4, 6, 3), i, np.uint8) for i in range(5)]
    stack = _FrameStack(hint)
    for frame in frames:
        stack.append(frame)
    assert len(stack) == 5 and np.array_equal(stack[0], frames[0])
    np.testing.assert_array_equal(stack.array(), np.stack(frames))
