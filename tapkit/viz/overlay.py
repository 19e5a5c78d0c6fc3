"""Tracks drawn on frames: fading trails, filled dots where visible, "+" where occluded.

Colour says what a point is on: instrument points in a warm family (orange to yellow),
tissue points in a cool one (green to cyan), unknown points in white-to-lavender. Inside a
family each point has its own hue, spread by the golden ratio so neighbours in the list
differ. Occluded points are drawn as a "+" at the tracker's estimated position, as in the
SurgMotion paper's figures. Everything is antialiased and drawn with sub-pixel precision;
marker sizes grow with the frame so a 1280-wide video looks like a 256-wide one.

Coordinates follow :mod:`tapkit.types`: (x, y) pixels, origin at the top-left pixel centre,
which is also where OpenCV puts pixel centres, so positions are drawn as given.
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from tapkit.errors import TapkitError
from tapkit.types import TISSUE, TOOL, Tracks
from tapkit.viz.video import VideoInfo, write_video

log = logging.getLogger(__name__)

_SHIFT = 4  # OpenCV fixed-point bits: positions drawn to 1/16 px
_ONE = 1 << _SHIFT
_GOLDEN = 0.6180339887498949
_OUTLINE = (20, 20, 20)

#: (hue range in degrees, saturation, value) of each group's colour family.
FAMILIES = {
    # Tissue is red and pink, so tool colours stay clear of red: orange .. yellow.
    TOOL: ((22.0, 60.0), 0.95, 1.0),
    TISSUE: ((120.0, 195.0), 0.85, 1.0),  # green .. cyan .. sky blue
}
#: Unknown points: near-white with a faint hue so they stay distinguishable.
UNKNOWN_FAMILY = ((200.0, 300.0), 0.18, 1.0)


def _hsv_to_rgb(hue_deg: np.ndarray, saturation: float, value: float) -> np.ndarray:
    """uint8 [N, 3] RGB from hues in degrees (OpenCV's float HSV: H in [0, 360), S, V in [0, 1])."""
    hsv = np.zeros((1, len(hue_deg), 3), np.float32)
    hsv[0, :, 0] = np.asarray(hue_deg, np.float32) % 360.0
    hsv[0, :, 1] = saturation
    hsv[0, :, 2] = value
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]
    return np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8)


def group_colour(group: int) -> tuple[int, int, int]:
    """The representative RGB colour of a group (the middle of its family), for legends."""
    if int(group) not in FAMILIES:
        return (235, 235, 245)
    (low, high), saturation, value = FAMILIES[int(group)]
    return tuple(int(v) for v in _hsv_to_rgb(np.array([(low + high) / 2]), saturation, value)[0])


def track_colours(group: np.ndarray) -> np.ndarray:
    """One RGB colour per point, from its group's family.

    Args:
        group: int [N], :data:`~tapkit.types.TOOL`, :data:`~tapkit.types.TISSUE` or
            :data:`~tapkit.types.UNKNOWN`.

    Returns:
        uint8 [N, 3] RGB. The k-th point of a group gets hue ``low + frac(k * 0.618) *
        (high - low)`` of the family's range, so consecutive points differ.

    >>> track_colours(np.array([1, 0, -1])).shape
    (3, 3)
    """
    group = np.asarray(group).reshape(-1)
    colours = np.zeros((len(group), 3), np.uint8)
    for key in np.unique(group):
        members = np.flatnonzero(group == key)
        (low, high), saturation, value = FAMILIES.get(int(key), UNKNOWN_FAMILY)
        spread = (np.arange(len(members)) * _GOLDEN) % 1.0
        colours[members] = _hsv_to_rgb(low + spread * (high - low), saturation, value)
    return colours


@functools.lru_cache(maxsize=16)
def _font(size: int):  # -> PIL.ImageFont.FreeTypeFont | None
    """DejaVu Sans (has Greek, e.g. δ) if the system has it, else Pillow's own font, else None."""
    try:
        from PIL import ImageFont
    except ImportError:  # no Pillow: Hershey text instead
        return None
    try:
        return ImageFont.truetype("DejaVuSans.ttf", size)
    except OSError:
        pass
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, ImportError, OSError):  # old Pillow or no FreeType
        return None


def _printable(text: str, size: int) -> str:
    # Fonts without Greek (Pillow's Aileron, Hershey) get the letter's name instead.
    font = _font(size)
    if font is not None and "DejaVu" in font.getname()[0]:
        return text
    return text.replace("δ", "delta")


def text_size(text: str, size: int) -> tuple[int, int]:
    """(width, height) in pixels of ``text`` drawn by :func:`draw_text` at ``size``."""
    font = _font(size)
    text = _printable(text, size)
    if font is not None:
        left, _, right, _ = font.getbbox(text)
        return int(right - left), int(size)
    scale = size / 30.0
    (width, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, max(1, size // 15))
    return width, size


def draw_text(
    image: np.ndarray,
    text: str,
    origin: tuple[int, int],
    size: int,
    colour: Sequence[int] = (255, 255, 255),
) -> np.ndarray:
    """Draw antialiased text in place, its top-left corner at ``origin``.

    Uses Pillow's built-in FreeType font where Pillow is installed (it comes with
    torchvision), else OpenCV's Hershey font.

    Args:
        image: uint8 [H, W, 3] RGB, modified in place.
        text: one line.
        origin: (x, y) of the top-left corner, pixels.
        size: text height in pixels (cap height plus descenders, roughly).
        colour: RGB.

    Returns:
        ``image``.
    """
    font = _font(size)
    text = _printable(text, size)
    x, y = int(origin[0]), int(origin[1])
    if font is not None:
        from PIL import Image, ImageDraw

        width, height = text_size(text, size)
        x0, y0 = max(x, 0), max(y, 0)
        x1, y1 = min(x + width + size, image.shape[1]), min(y + int(1.4 * size), image.shape[0])
        if x1 <= x0 or y1 <= y0:
            return image
        patch = Image.fromarray(np.ascontiguousarray(image[y0:y1, x0:x1]))
        ImageDraw.Draw(patch).text(
            (x - x0, y - y0 - font.getbbox("H")[1] + size * 0.1),
            text,
            font=font,
            fill=tuple(int(c) for c in colour),
        )
        image[y0:y1, x0:x1] = np.asarray(patch)
        return image
    scale = size / 30.0
    cv2.putText(
        image,
        text,
        (x, y + int(0.75 * size)),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        tuple(int(c) for c in colour),
        max(1, size // 15),
        cv2.LINE_AA,
    )
    return image


def draw_label(
    image: np.ndarray,
    text: str,
    origin: tuple[int, int],
    size: int,
    colour: Sequence[int] = (255, 255, 255),
    background: Sequence[int] = (0, 0, 0),
    alpha: float = 0.6,
) -> np.ndarray:
    """Text on a translucent box (readable on any frame), drawn in place; returns ``image``."""
    width, height = text_size(text, size)
    pad = max(2, size // 4)
    x0, y0 = int(origin[0]), int(origin[1])
    x1, y1 = min(x0 + width + 2 * pad, image.shape[1]), min(y0 + height + 2 * pad, image.shape[0])
    if x1 > x0 and y1 > y0:
        box = image[y0:y1, x0:x1].astype(np.float32)
        box = box * (1 - alpha) + np.asarray(background, np.float32) * alpha
        image[y0:y1, x0:x1] = np.clip(box, 0, 255).astype(np.uint8)
    return draw_text(image, text, (x0 + pad, y0 + pad), size, colour)


def marker_sizes(height: int, width: int) -> dict[str, int]:
    """Marker geometry for a frame size, in pixels.

    A 256-pixel frame gets dots of radius 3 and trails 1 px wide; everything grows linearly
    with the shorter side.
    """
    scale = min(height, width) / 256.0
    return {
        "radius": max(2, round(3.0 * scale)),
        "cross": max(3, round(4.0 * scale)),
        "line": max(1, round(1.2 * scale)),
        "trail": max(1, round(1.0 * scale)),
        "outline": max(1, round(0.8 * scale)),
    }


def _fixed(xy: np.ndarray) -> list[tuple[int, int]]:
    """float [N, 2] pixels -> OpenCV fixed-point ``(x, y)`` tuples, rounded half to even as
    ``round`` does (non-finite rows give (0, 0); they are never drawn). One numpy pass, not
    a Python ``round`` per coordinate: a dense grid's trails are ~10^4 segments a frame."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    fixed = np.rint(np.where(np.isfinite(xy), xy, 0.0) * _ONE).astype(np.int64)
    return [tuple(p) for p in fixed.tolist()]


def _blend_segments(
    canvas: np.ndarray,
    starts: list[tuple[int, int]],
    ends: list[tuple[int, int]],
    colours: list[tuple[int, int, int]],
    thickness: int,
    points: np.ndarray,
    opacity: float,
) -> None:
    """Draw the segments ``starts[n]`` -> ``ends[n]`` (fixed-point, :func:`_fixed`) of
    ``points`` on a copy of ``canvas`` and blend it back in place with ``opacity``.

    Only the segments' bounding box is copied and blended: outside it the layer equals the
    canvas, and blending a pixel with itself gives it back exactly."""
    if len(points) == 0:
        return
    xs = [starts[n][0] for n in points] + [ends[n][0] for n in points]
    ys = [starts[n][1] for n in points] + [ends[n][1] for n in points]
    pad = thickness + 2  # anti-aliased half-width and round caps
    height, width = canvas.shape[:2]
    x0, x1 = max(min(xs) // _ONE - pad, 0), min(max(xs) // _ONE + pad + 1, width)
    y0, y1 = max(min(ys) // _ONE - pad, 0), min(max(ys) // _ONE + pad + 1, height)
    if x1 <= x0 or y1 <= y0:
        return
    region = canvas[y0:y1, x0:x1]
    layer = region.copy()
    shift = (x0 * _ONE, y0 * _ONE)
    for n in points:
        a, b = starts[n], ends[n]
        cv2.line(layer, (a[0] - shift[0], a[1] - shift[1]), (b[0] - shift[0], b[1] - shift[1]),
                 colours[n], thickness, cv2.LINE_AA, _SHIFT)
    cv2.addWeighted(layer, opacity, region, 1.0 - opacity, 0.0, dst=region)


def _drawable(xy: np.ndarray, height: int, width: int, margin: float) -> np.ndarray:
    """bool [...]: finite and within ``margin`` px of the frame (far-off points are skipped)."""
    finite = np.isfinite(xy).all(-1)
    safe = np.where(finite[..., None], xy, 0.0)
    inside = (
        (safe[..., 0] > -margin)
        & (safe[..., 0] < width - 1 + margin)
        & (safe[..., 1] > -margin)
        & (safe[..., 1] < height - 1 + margin)
    )
    return finite & inside


def check_tracks(frames: np.ndarray, tracks: Tracks, group: np.ndarray) -> np.ndarray:
    """Validate frames, tracks and group against each other; return group as int [N].

    Raises:
        TapkitError: shapes that do not agree, naming both.
    """
    from tapkit.data.stream import is_lazy

    if not is_lazy(frames):  # streamed frames are checked by their shape, not decoded
        frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise TapkitError(
            f"frames must be uint8 [T, H, W, 3] RGB, got {frames.dtype} {frames.shape}"
        )
    if tracks.num_frames != frames.shape[0]:
        raise TapkitError(
            f"tracks cover {tracks.num_frames} frames but the video has {frames.shape[0]}"
        )
    group = np.asarray(group).reshape(-1).astype(np.int64)
    if len(group) != tracks.num_points:
        raise TapkitError(
            f"group has {len(group)} entries but tracks have {tracks.num_points} points"
        )
    return group


def draw_tracks(
    frame: np.ndarray,
    tracks: Tracks,
    t: int,
    colours: np.ndarray,
    trail: int = 10,
    sizes: dict[str, int] | None = None,
) -> np.ndarray:
    """Draw the tracks as they are at frame ``t`` onto a copy of ``frame``.

    Args:
        frame: uint8 [H, W, 3] RGB, frame ``t`` of the video (or a resized copy of it, with
            ``tracks`` in its pixels).
        tracks: N tracks over T frames.
        t: the frame index.
        colours: uint8 [N, 3] RGB, e.g. from :func:`track_colours`.
        trail: how many past frames each trail covers (0: no trail). Older segments fade out;
            segments ending at an occluded position are fainter still.
        sizes: marker geometry; default :func:`marker_sizes` of the frame.

    Returns:
        uint8 [H, W, 3] RGB, a new image.
    """
    height, width = frame.shape[:2]
    sizes = sizes or marker_sizes(height, width)
    margin = 4.0 * sizes["cross"]
    xy = tracks.xy
    occluded = tracks.occluded
    canvas = np.ascontiguousarray(frame).copy()
    paints = [tuple(c) for c in np.asarray(colours).astype(np.int64).tolist()]
    fixed: dict[int, list[tuple[int, int]]] = {}  # frame -> fixed-point positions

    def at(frame_index: int) -> list[tuple[int, int]]:
        if frame_index not in fixed:
            fixed[frame_index] = _fixed(xy[:, frame_index])
        return fixed[frame_index]

    # Trails: one layer per age, blended oldest first, so a segment's opacity falls with age.
    trail = max(0, min(int(trail), t))
    for age in range(trail, 0, -1):
        start, end = t - age, t - age + 1
        ok = _drawable(xy[:, start], height, width, margin) & _drawable(
            xy[:, end], height, width, margin
        )
        if not ok.any():
            continue
        alpha = 0.85 * (1.0 - (age - 1) / trail)
        drawn = np.flatnonzero(ok)
        hidden = occluded[drawn, end]
        segments = (at(start), at(end), paints, sizes["trail"])
        _blend_segments(canvas, *segments, drawn[~hidden], alpha)
        if hidden.any():  # segments ending at an occluded position: fainter
            _blend_segments(canvas, *segments, drawn[hidden], 0.35 * alpha)

    # Markers: a dark rim under each so they read on bright, specular tissue too.
    here = _drawable(xy[:, t], height, width, margin)
    radius, cross, line, rim = sizes["radius"], sizes["cross"], sizes["line"], sizes["outline"]
    for n in np.flatnonzero(here & occluded[:, t]):
        cx, cy = at(t)[n]
        colour = paints[n]
        arm = cross * _ONE
        for thickness, paint in ((line + 2 * rim, _OUTLINE), (line, colour)):
            cv2.line(canvas, (cx - arm, cy), (cx + arm, cy), paint, thickness, cv2.LINE_AA, _SHIFT)
            cv2.line(canvas, (cx, cy - arm), (cx, cy + arm), paint, thickness, cv2.LINE_AA, _SHIFT)
    for n in np.flatnonzero(here & ~occluded[:, t]):
        centre = at(t)[n]
        colour = paints[n]
        cv2.circle(canvas, centre, (radius + rim) * _ONE, _OUTLINE, -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(canvas, centre, radius * _ONE, colour, -1, cv2.LINE_AA, _SHIFT)
    return canvas


def overlay_frames(
    frames: np.ndarray, tracks: Tracks, group: np.ndarray, trail: int = 10
) -> Iterator[np.ndarray]:
    """Yield each frame with the tracks drawn (see :func:`draw_tracks`).

    Args:
        frames: uint8 [T, H, W, 3] RGB.
        tracks: N tracks over the same T frames, in the frames' pixels.
        group: int [N], 1 tool, 0 tissue, -1 unknown.
        trail: trail length in frames.

    Yields:
        uint8 [H, W, 3] RGB, one per frame.
    """
    group = check_tracks(frames, tracks, group)
    colours = track_colours(group)
    sizes = marker_sizes(frames.shape[1], frames.shape[2])
    for t in range(frames.shape[0]):
        yield draw_tracks(frames[t], tracks, t, colours, trail, sizes)


def write_overlay(
    path: str | os.PathLike,
    frames: np.ndarray,
    tracks: Tracks,
    group: np.ndarray,
    fps: float,
    trail: int = 10,
    codec: str = "auto",
    progress: bool = False,
) -> VideoInfo:
    """Write the video with every track drawn on it (a run's ``overlay.mp4``).

    Frames are drawn and encoded one at a time (a generator into the encoder), so memory
    stays at one frame besides the clip and the tracks, whatever the length.

    Args:
        path: the mp4 to write, atomically.
        frames: uint8 [T, H, W, 3] RGB.
        tracks: N tracks over the same T frames, (x, y) pixels of ``frames``.
        group: int [N], 1 tool, 0 tissue, -1 unknown (the colour family of each track).
        fps: frames per second.
        trail: trail length in frames (0: none).
        codec: ``"auto"``, ``"h264"`` or ``"mp4v"`` (see :func:`tapkit.viz.video.write_video`).
        progress: report the frames written, with an ETA (:class:`tapkit.progress.Progress`).

    Returns:
        The path, codec, encoder, frame count and size written.
    """
    from tapkit.progress import Progress

    def counted(drawn: Iterator[np.ndarray], bar: Progress) -> Iterator[np.ndarray]:
        for frame in drawn:
            yield frame
            bar.update(1)

    with Progress(int(np.shape(frames)[0]), "overlay", "frame", progress) as bar:
        info = write_video(Path(path), counted(overlay_frames(frames, tracks, group, trail), bar),
                           fps, codec)
    log.info("overlay written: %s (%d frames, %s)", info.path, info.frames, info.encoder)
    return info
