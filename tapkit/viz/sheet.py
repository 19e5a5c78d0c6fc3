"""Contact sheets: a few frames of a clip in a row, tracks drawn, each labelled with its index.

The figure style of tracking papers: evenly spaced frames from first to last, trails showing
where each point came from, a legend strip underneath saying what the colours and markers mean.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from tapkit.data.atomic import atomic_write_bytes
from tapkit.errors import TapkitError
from tapkit.types import TISSUE, TOOL, UNKNOWN, Tracks
from tapkit.viz.overlay import (
    check_tracks,
    draw_label,
    draw_text,
    draw_tracks,
    group_colour,
    marker_sizes,
    text_size,
    track_colours,
)

log = logging.getLogger(__name__)

_WHITE = (255, 255, 255)
_INK = (30, 30, 30)


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an RGB image as PNG, atomically (temporary sibling, then rename).

    Args:
        path: the PNG to write; its folder is created.
        image: uint8 [H, W, 3] RGB.

    Returns:
        ``path`` as a Path.
    """
    path = Path(path)
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise TapkitError(f"could not encode {path.name} as PNG")
    atomic_write_bytes(path, encoded.tobytes())
    return path


def sheet_frame_indices(num_frames: int, count: int) -> list[int]:
    """``count`` frame indices spread evenly from the first frame to the last.

    >>> sheet_frame_indices(50, 4)
    [0, 16, 33, 49]
    """
    count = max(1, min(int(count), num_frames))
    if count == 1:
        return [0]
    return [int(round(i * (num_frames - 1) / (count - 1))) for i in range(count)]


def legend_strip(width: int, groups: Sequence[int], size: int, occluded: bool = True) -> np.ndarray:
    """A white strip naming each group's colour and the two marker kinds.

    Args:
        width: strip width in pixels.
        groups: the groups present (1 tool, 0 tissue, -1 unknown).
        size: text height in pixels.
        occluded: also explain the "+" marker.

    Returns:
        uint8 [h, width, 3] RGB.
    """
    names = {TOOL: "tool point", TISSUE: "tissue point", UNKNOWN: "point"}
    height = int(2.2 * size)
    strip = np.full((height, width, 3), 255, np.uint8)
    radius = max(3, size // 3)
    x, cy = size, height // 2
    entries = [(g, names[g]) for g in (TOOL, TISSUE, UNKNOWN) if g in set(int(v) for v in groups)]
    for value, name in entries:
        colour = group_colour(value) if value != UNKNOWN else (150, 150, 170)
        cv2.circle(strip, (x + radius, cy), radius + 1, _INK, -1, cv2.LINE_AA)
        cv2.circle(strip, (x + radius, cy), radius, colour, -1, cv2.LINE_AA)
        x += 2 * radius + size // 2
        draw_text(strip, name, (x, cy - size // 2), size, _INK)
        x += text_size(name, size)[0] + size
    if occluded:
        arm = radius + 1
        cx = x + arm
        for thickness, paint in ((4, _INK), (2, (150, 150, 150))):
            cv2.line(strip, (cx - arm, cy), (cx + arm, cy), paint, thickness, cv2.LINE_AA)
            cv2.line(strip, (cx, cy - arm), (cx, cy + arm), paint, thickness, cv2.LINE_AA)
        x += 2 * arm + size // 2
        draw_text(strip, "occluded (estimated position)", (x, cy - size // 2), size, _INK)
    return strip


def render_contact_sheet(
    frames: np.ndarray,
    tracks: Tracks,
    group: np.ndarray,
    num_frames: int = 4,
    trail: int = 10,
    indices: Sequence[int] | None = None,
    title: str | None = None,
) -> np.ndarray:
    """The contact sheet as an image (see :func:`contact_sheet`).

    Returns:
        uint8 [H', W', 3] RGB.
    """
    group = check_tracks(frames, tracks, group)
    chosen = list(indices) if indices is not None else sheet_frame_indices(len(frames), num_frames)
    for t in chosen:
        if not 0 <= t < len(frames):
            raise TapkitError(
                f"contact sheet frame {t} is outside the video (0..{len(frames) - 1})"
            )
    height, width = frames.shape[1:3]
    colours = track_colours(group)
    sizes = marker_sizes(height, width)
    label_size = max(12, round(min(height, width) / 16))
    gap = max(4, width // 64)
    panels = []
    for t in chosen:
        panel = draw_tracks(frames[t], tracks, t, colours, trail, sizes)
        draw_label(panel, f"frame {t}", (gap, gap), label_size)
        panels.append(panel)
    row_width = len(panels) * width + (len(panels) + 1) * gap
    row = np.full((height + 2 * gap, row_width, 3), 255, np.uint8)
    for index, panel in enumerate(panels):
        x = gap + index * (width + gap)
        row[gap : gap + height, x : x + width] = panel
    parts = []
    if title:
        bar = np.full((int(2.0 * label_size), row_width, 3), 255, np.uint8)
        draw_text(bar, title, (gap, label_size // 2), label_size, _INK)
        parts.append(bar)
    parts.append(row)
    parts.append(
        legend_strip(
            row_width, np.unique(group), label_size, occluded=bool(tracks.occluded[:, chosen].any())
        )
    )
    return np.concatenate(parts, axis=0)


def contact_sheet(
    path_png: str | os.PathLike,
    frames: np.ndarray,
    tracks: Tracks,
    group: np.ndarray,
    num_frames: int = 4,
    trail: int = 10,
    title: str | None = None,
) -> Path:
    """Write a PNG of a few frames with the tracks drawn, each labelled with its frame index.

    Args:
        path_png: the PNG to write, atomically.
        frames: uint8 [T, H, W, 3] RGB.
        tracks: N tracks over the same T frames, in the frames' pixels.
        group: int [N], 1 tool, 0 tissue, -1 unknown.
        num_frames: how many frames, spread evenly from first to last.
        trail: trail length in frames.
        title: optional line above the frames (e.g. the method and clip).

    Returns:
        The PNG path.
    """
    image = render_contact_sheet(frames, tracks, group, num_frames, trail, title=title)
    path = write_png(path_png, image)
    log.info("contact sheet written: %s", path)
    return path
