"""Several methods' tracks on the same clip, side by side (or in a grid), one title bar each."""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator, Mapping
from pathlib import Path

import cv2
import numpy as np

from tapkit.errors import TapkitError
from tapkit.types import Tracks
from tapkit.viz import overlay
from tapkit.viz.video import VideoInfo, write_video

log = logging.getLogger(__name__)

_TITLE_BACKGROUND = (24, 24, 28)


def grid_shape(count: int, columns: int | None = None) -> tuple[int, int]:
    """(rows, columns) for ``count`` tiles: one row up to three, then a near-square grid.

    >>> grid_shape(3), grid_shape(4), grid_shape(5)
    ((1, 3), (2, 2), (2, 3))
    """
    if columns is None:
        columns = count if count <= 3 else math.ceil(math.sqrt(count))
    columns = max(1, min(int(columns), count))
    return math.ceil(count / columns), columns


def _scaled_tracks(tracks: Tracks, scale: float) -> Tracks:
    # Pixel-centre convention: the centre of pixel 0 stays the centre of pixel 0.
    if scale == 1.0:
        return tracks
    return Tracks((tracks.xy + 0.5) * scale - 0.5, tracks.occluded, tracks.occlusion_score)


def side_by_side_frames(
    frames: np.ndarray,
    tracks_by_method: Mapping[str, Tracks],
    group: np.ndarray,
    trail: int = 10,
    columns: int | None = None,
    max_width: int = 1920,
) -> Iterator[np.ndarray]:
    """Yield grid frames: each method's tracks on its own copy of the frame, titled.

    Args:
        frames: uint8 [T, H, W, 3] RGB.
        tracks_by_method: method name -> its N tracks over the T frames (same points for all).
        group: int [N], 1 tool, 0 tissue, -1 unknown.
        trail: trail length in frames.
        columns: tiles per row (default: one row up to three methods, then a square grid).
        max_width: tiles are scaled down (frame and tracks together) so that the grid is at
            most this wide.

    Yields:
        uint8 [H', W', 3] RGB, one per frame.
    """
    if not tracks_by_method:
        raise TapkitError("side-by-side video: no methods given")
    names = list(tracks_by_method)
    checked = [overlay.check_tracks(frames, tracks_by_method[name], group) for name in names]
    group = checked[0]
    rows, cols = grid_shape(len(names), columns)
    height, width = frames.shape[1:3]
    scale = min(1.0, max_width / float(cols * width))
    tile_w, tile_h = max(2, round(width * scale)), max(2, round(height * scale))
    scaled = {name: _scaled_tracks(tracks_by_method[name], tile_w / width) for name in names}
    colours = overlay.track_colours(group)
    sizes = overlay.marker_sizes(tile_h, tile_w)
    title_size = max(12, round(min(tile_h, tile_w) / 18))
    title_h = int(2.0 * title_size)
    grid = np.full((rows * (tile_h + title_h), cols * tile_w, 3), 0, np.uint8)
    for t in range(frames.shape[0]):
        frame = frames[t]
        if scale != 1.0:
            frame = cv2.resize(frame, (tile_w, tile_h), interpolation=cv2.INTER_AREA)
        grid[:] = 0
        for index, name in enumerate(names):
            row, col = divmod(index, cols)
            x, y = col * tile_w, row * (tile_h + title_h)
            grid[y : y + title_h, x : x + tile_w] = _TITLE_BACKGROUND
            text_w, _ = overlay.text_size(name, title_size)
            overlay.draw_text(
                grid, name, (x + max(4, (tile_w - text_w) // 2), y + title_size // 2), title_size
            )
            grid[y + title_h : y + title_h + tile_h, x : x + tile_w] = overlay.draw_tracks(
                frame, scaled[name], t, colours, trail, sizes
            )
            if col > 0:  # a thin separator between tiles
                grid[y : y + title_h + tile_h, x] = 0
        yield grid.copy()


def write_side_by_side(
    path: str | os.PathLike,
    frames: np.ndarray,
    tracks_by_method: Mapping[str, Tracks],
    group: np.ndarray,
    fps: float,
    trail: int = 10,
    columns: int | None = None,
    max_width: int = 1920,
    codec: str = "auto",
) -> VideoInfo:
    """Write a video comparing methods on one clip, each in its own titled tile.

    Args:
        path: the mp4 to write, atomically.
        frames: uint8 [T, H, W, 3] RGB.
        tracks_by_method: method name -> its tracks (the same N points and T frames for all).
        group: int [N], 1 tool, 0 tissue, -1 unknown.
        fps: frames per second.
        trail: trail length in frames.
        columns: tiles per row (default: one row up to three methods, then a square grid).
        max_width: the grid is scaled down to at most this width.
        codec: ``"auto"``, ``"h264"`` or ``"mp4v"`` (see :func:`tapkit.viz.video.write_video`).

    Returns:
        The path, codec, encoder, frame count and size written.
    """
    info = write_video(
        Path(path),
        side_by_side_frames(frames, tracks_by_method, group, trail, columns, max_width),
        fps,
        codec,
    )
    log.info("comparison written: %s (%s)", info.path, ", ".join(tracks_by_method))
    return info
