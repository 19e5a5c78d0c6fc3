"""Streamed frames (tapkit.data.stream): decoded when used, the eager readers' frames to the
bit, and a run that streams them gives the same tracks and overlay as one that holds them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tapkit.data import load_clip
from tapkit.data.frames import read_frames
from tapkit.data.resolution import WorkingResolution
from tapkit.data.stream import (
    is_lazy,
    open_frame_files,
    open_video,
    probe_frames,
    stream_wanted,
)
from tapkit.data.video import read_frames_or_video, read_video
from tapkit.errors import DataError


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 2)
    return (255 * (image - image.min()) / np.ptp(image)).astype(np.uint8)


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    """A 23-frame 96x64 mp4 of a texture moving 2 px right a frame."""
    import cv2

    path = tmp_path_factory.mktemp("stream") / "clip.mp4"
    texture = _texture(64, 160)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 12.0, (96, 64))
    for t in range(23):
        writer.write(np.ascontiguousarray(texture[:, 50 - 2 * t: 146 - 2 * t]))
    writer.release()
    return path


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    import cv2

    path = tmp_path_factory.mktemp("frames")
    texture = _texture(50, 90, seed=1)
    for t in range(9):
        cv2.imwrite(str(path / f"{t:04d}.png"), np.roll(texture, t, axis=1))
    return path


class TestLazyFrames:
    @pytest.mark.parametrize("stride,max_frames", [(1, None), (3, None), (2, 7), (1, 5)])
    def test_a_video_streams_the_eager_readers_frames(self, video, stride, max_frames):
        eager, fps = read_video(video, max_frames=max_frames, stride=stride)
        lazy, lazy_fps = open_video(video, max_frames=max_frames, stride=stride)
        assert is_lazy(lazy) and not is_lazy(eager)
        assert lazy.shape == eager.shape and len(lazy) == len(eager) and lazy_fps == fps
        assert lazy.dtype == np.uint8 and lazy.ndim == 4 and lazy.nbytes == eager.nbytes
        np.testing.assert_array_equal(np.asarray(lazy), eager)
        # Any order: forward reads decode on, a step back reopens the file.
        for t in [len(eager) - 1, 0, 2, 1, -1, 1]:
            np.testing.assert_array_equal(lazy[t], eager[t])
        np.testing.assert_array_equal(lazy[1:4], eager[1:4])
        np.testing.assert_array_equal(lazy[[3, 0]], eager[[3, 0]])
        assert lazy[0, 5, 7].tolist() == eager[0, 5, 7].tolist()

    def test_frames_are_read_only_and_the_index_is_checked(self, video):
        lazy, _ = open_video(video)
        with pytest.raises(ValueError):
            lazy[0][0, 0, 0] = 1  # a decoded frame may be cached: not to be changed
        with pytest.raises(IndexError, match="outside the clip"):
            lazy[len(lazy)]

    def test_a_frame_folder_streams_as_read_frames_reads_it(self, folder):
        eager = read_frames(folder, stride=2)
        lazy, fps = read_frames_or_video(folder, stride=2, lazy=True)
        assert is_lazy(lazy) and lazy.shape == eager.shape and fps == 5.0
        np.testing.assert_array_equal(np.asarray(lazy), eager)
        np.testing.assert_array_equal(lazy[3], eager[3])

    def test_a_frame_of_another_size_is_named_when_it_is_read(self, tmp_path, folder):
        import cv2

        files = sorted(folder.glob("*.png"))
        odd = tmp_path / "odd.png"
        cv2.imwrite(str(odd), np.zeros((20, 30, 3), np.uint8))
        lazy = open_frame_files([*files[:2], odd], source=tmp_path)
        np.testing.assert_array_equal(lazy[1], read_frames(folder)[1])
        with pytest.raises(DataError, match=r"0000.png is 90x50 but odd.png is 30x20"):
            lazy[2]

    def test_bad_videos_get_the_readers_errors(self, tmp_path, video):
        with pytest.raises(DataError, match="does not exist"):
            open_video(tmp_path / "missing.mp4")
        broken = tmp_path / "broken.mp4"
        broken.write_bytes(b"not a video at all")
        with pytest.raises(DataError, match="broken.mp4"):
            open_video(broken)
        with pytest.raises(DataError, match=r"gives 1 frame\(s\) after selection"):
            open_video(video, stride=40)


class TestWhenToStream:
    def test_auto_streams_only_where_it_saves_memory(self):
        big, mb = 3 * 2**30, 1024
        assert stream_wanted("auto", big, (1920, 1080), (480, 270), mb)
        assert not stream_wanted("auto", big, (1920, 1080), (1920, 1080), mb)  # identity
        assert not stream_wanted("auto", big, (320, 240), (640, 480), mb)  # upscaled
        assert not stream_wanted("auto", 2**20, (1920, 1080), (480, 270), mb)  # small clip
        assert stream_wanted(True, 0, (8, 8), (8, 8), mb)
        assert stream_wanted("true", 0, (8, 8), (8, 8), mb)
        assert not stream_wanted(False, big, (1920, 1080), (480, 270), mb)
        with pytest.raises(DataError, match="data.stream must be auto, true or false"):
            stream_wanted("sometimes", big, (1920, 1080), (480, 270), mb)

    def test_probe_counts_the_kept_frames_and_their_size(self, video, folder):
        assert probe_frames(folder, stride=2) == (5, (90, 50))
        count, size = probe_frames(video, max_frames=6, stride=2)
        assert size == (96, 64) and count == 6
        assert probe_frames(video)[0] == 23

    @pytest.mark.parametrize("stream,above,resolution,lazy", [
        ("auto", 1024, [48, 32], False),  # a small clip is read whole
        ("auto", 0, [48, 32], True),      # past the threshold and smaller: streamed
        ("auto", 0, None, False),         # at the input size streaming saves nothing
        (True, 1024, None, True),
        (False, 0, [48, 32], False),
    ])
    def test_load_clip_follows_data_stream(self, video, stream, above, resolution, lazy):
        data = {"kind": "video", "path": str(video), "stream": stream,
                "stream_above_mb": above, "resolution": resolution, "grid_step": 16}
        clip = load_clip(data, cache_dir=video.parent)
        assert is_lazy(clip.frames) is lazy
        eager, _ = read_video(video)
        np.testing.assert_array_equal(np.asarray(clip.frames), eager)
        work = WorkingResolution.for_clip(clip, resolution).clip_to_work(clip)
        assert not is_lazy(work.frames)  # the run itself always works on arrays
        held = WorkingResolution.for_clip(clip, resolution).resize_frames(eager)
        np.testing.assert_array_equal(work.frames, held)


def test_a_mask_folder_streams_with_the_frames(tmp_path, video):
    import cv2

    folder = tmp_path / "masks"
    folder.mkdir()
    for t in range(23):
        mask = np.zeros((64, 96), np.uint8)
        mask[10:30, 5 + 2 * t: 25 + 2 * t] = 255
        cv2.imwrite(str(folder / f"{t:03d}.png"), mask)
    clips = {}
    for stream in (True, False):
        data = {"kind": "video", "path": str(video), "masks": str(folder), "stream": stream,
                "resolution": [48, 32], "grid_step": 8}
        clip = load_clip(data, cache_dir=tmp_path)
        clips[stream] = (clip, WorkingResolution.for_clip(clip, [48, 32]).clip_to_work(clip))
    (lazy, lazy_work), (held, held_work) = clips[True], clips[False]
    assert is_lazy(lazy.masks) and lazy.masks.dtype == bool and lazy.masks.shape == (23, 64, 96)
    assert not is_lazy(held.masks) and not is_lazy(lazy_work.masks)
    np.testing.assert_array_equal(np.asarray(lazy.masks), held.masks)
    np.testing.assert_array_equal(lazy_work.masks, held_work.masks)
    np.testing.assert_array_equal(lazy.queries.group, held.queries.group)  # grid on the masks
    assert (held.queries.group == 1).any()
    # A mask of the wrong size is named when the folder is opened.
    cv2.imwrite(str(folder / "000.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(DataError, match=r"000.png is 10x10, but the frames are 96x64"):
        load_clip({"kind": "video", "path": str(video), "masks": str(folder), "stream": True},
                  cache_dir=tmp_path)


def _tapkit(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1")
    return subprocess.run([sys.executable, "-m", "tapkit", *args], capture_output=True,
                          text=True, env=env, timeout=300)


def test_a_streamed_run_gives_the_tracks_and_overlay_of_a_held_one(tmp_path, video):
    runs = {}
    for stream in ("true", "false"):
        run_dir = tmp_path / stream
        done = _tapkit("+method=flow_chain", "data=video", f"data.path={video}",
                       "data.resolution=[48,32]", f"data.stream={stream}", "data.grid_step=24",
                       f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'cache'}",
                       "progress=false")
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        runs[stream] = run_dir
    streamed, held = (np.load(runs[s] / "tracks.npz") for s in ("true", "false"))
    for key in held.files:
        np.testing.assert_array_equal(streamed[key], held[key])
    # The overlay is drawn on the input frames, decoded a second time: the same video.
    assert (runs["true"] / "overlay.mp4").read_bytes() == (runs["false"] / "overlay.mp4"
                                                           ).read_bytes()
    assert json.loads((runs["true"] / "metrics.json").read_text())["frames_streamed"] is True
    assert json.loads((runs["false"] / "metrics.json").read_text())["frames_streamed"] is False
    # The texture moves 2 px right a frame in input pixels, whatever the working size.
    xy = streamed["tracks"]
    assert np.median(np.diff(xy[:, :, 0], axis=1)) == pytest.approx(2.0, abs=0.5)
