"""The working resolution: the frame size a run computes at, and the exact map to input pixels.

With the origin at the centre of the top-left pixel, a pixel of an input frame ``W`` wide
covers ``[x - 0.5, x + 0.5]``, so the frame spans ``[-0.5, W - 0.5]``. Resizing to ``w``
stretches that span onto ``[-0.5, w - 0.5]``::

    x' = (x + 0.5) * w / W - 0.5        x = (x' + 0.5) * W / w - 0.5

and the same for y with ``H`` and ``h``. This is the map OpenCV's ``cv2.resize`` uses (and
``align_corners=False`` in torch), so a point on a feature stays on it after resizing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from tapkit.errors import DataError
from tapkit.types import Clip, GroundTruth, Queries, Tracks

__all__ = ["WorkingResolution", "parse_work_size"]


def parse_work_size(
    resolution: Sequence[int] | None, input_size: tuple[int, int]
) -> tuple[int, int]:
    """The working ``(w, h)`` asked for by a ``resolution`` setting.

    Args:
        resolution: None (the input size), or ``[w, h]``; one of them may be -1 to keep the
            input aspect ratio (rounded to the nearest pixel).
        input_size: ``(W, H)``.

    Raises:
        DataError: for a malformed or non-positive size.

    Example:
        >>> parse_work_size([320, -1], (1920, 1080))
        (320, 180)
    """
    if resolution is None:
        return (int(input_size[0]), int(input_size[1]))
    try:
        w, h = (int(v) for v in resolution)
    except (TypeError, ValueError) as exc:
        raise DataError(
            f"resolution must be [width, height] or null, got {resolution!r}",
            hint="e.g. data.resolution=[320,256] (or [320,-1] to keep the aspect ratio)",
        ) from exc
    width, height = input_size
    if w == -1 and h > 0:
        w = max(1, round(h * width / height))
    elif h == -1 and w > 0:
        h = max(1, round(w * height / width))
    if w <= 0 or h <= 0:
        raise DataError(
            f"resolution must be positive [width, height], got {list(resolution)}",
            hint="e.g. data.resolution=[320,256] (or [320,-1] to keep the aspect ratio)",
        )
    return (w, h)


@dataclasses.dataclass(frozen=True)
class WorkingResolution:
    """The map between input-frame pixels and working-frame pixels (module doc).

    Args:
        input_size: ``(W, H)`` of the frames the user gave.
        work_size: ``(w, h)`` of the frames the run computes with.

    Example:
        >>> res = WorkingResolution(input_size=(640, 480), work_size=(320, 240))
        >>> res.to_work(np.array([[0.0, 0.0], [639.0, 479.0]])).tolist()
        [[-0.25, -0.25], [319.25, 239.25]]
        >>> res.to_input(res.to_work(np.array([[10.0, 20.0]]))).tolist()
        [[10.0, 20.0]]
    """

    input_size: tuple[int, int]
    work_size: tuple[int, int]

    def __post_init__(self) -> None:
        for name in ("input_size", "work_size"):
            value = tuple(int(v) for v in getattr(self, name))
            if len(value) != 2 or min(value) <= 0:
                raise DataError(f"{name} must be a positive (width, height), got {value}")
            object.__setattr__(self, name, value)

    @classmethod
    def for_clip(cls, clip: Clip, resolution: Sequence[int] | None = None) -> WorkingResolution:
        """The working resolution of ``clip`` for a ``resolution`` setting (see
        :func:`parse_work_size`)."""
        size = (clip.width, clip.height)
        return cls(input_size=size, work_size=parse_work_size(resolution, size))

    @classmethod
    def from_config(cls, resolution: Sequence[int] | None, clip: Clip) -> WorkingResolution:
        """As :meth:`for_clip`, arguments in config order: ``data.resolution``, then the clip."""
        return cls.for_clip(clip, resolution)

    @property
    def is_identity(self) -> bool:
        """True when the working size is the input size (every map is then exact identity)."""
        return self.input_size == self.work_size

    @property
    def scale(self) -> tuple[float, float]:
        """``(w / W, h / H)``."""
        return (self.work_size[0] / self.input_size[0], self.work_size[1] / self.input_size[1])

    def _map(self, xy: np.ndarray, src: tuple[int, int], dst: tuple[int, int]) -> np.ndarray:
        xy = np.asarray(xy)
        out_dtype = xy.dtype if np.issubdtype(xy.dtype, np.floating) else np.float64
        if src == dst:
            return xy.astype(out_dtype, copy=True)
        # float64 inside so that the round trip is exact to ~1e-12 before the final cast.
        ratio = np.asarray(dst, dtype=np.float64) / np.asarray(src, dtype=np.float64)
        mapped = (xy.astype(np.float64) + 0.5) * ratio - 0.5
        return mapped.astype(out_dtype)

    def to_work(self, xy: np.ndarray) -> np.ndarray:
        """Input pixels -> working pixels. ``xy`` ``[..., 2]`` (x, y); NaN stays NaN."""
        return self._map(xy, self.input_size, self.work_size)

    def to_input(self, xy: np.ndarray) -> np.ndarray:
        """Working pixels -> input pixels. ``xy`` ``[..., 2]`` (x, y); NaN stays NaN."""
        return self._map(xy, self.work_size, self.input_size)

    # Arrays ------------------------------------------------------------------------------

    def resize_frames(self, frames: np.ndarray) -> np.ndarray:
        """uint8 ``[T, H, W, 3]`` -> ``[T, h, w, 3]``: area averaging down, bilinear up.

        ``frames`` may be :class:`~tapkit.data.stream.LazyFrames`: they are then decoded one
        at a time, so only the result is held (at the identity size, the decoded frames)."""
        import cv2

        from tapkit.data.stream import is_lazy

        lazy = is_lazy(frames)
        if not lazy:
            frames = np.asarray(frames)
        self._check_size(frames.shape[2], frames.shape[1], "frames")
        if self.is_identity:
            return np.asarray(frames) if lazy else frames
        w, h = self.work_size
        shrink = w <= self.input_size[0] and h <= self.input_size[1]
        interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        out = np.empty((frames.shape[0], h, w, *frames.shape[3:]), dtype=frames.dtype)
        for i, frame in enumerate(frames):
            out[i] = cv2.resize(frame, (w, h), interpolation=interpolation).reshape(out.shape[1:])
        return out

    def resize_masks(self, masks: np.ndarray) -> np.ndarray:
        """bool ``[T, H, W]`` -> ``[T, h, w]``, nearest neighbour (pixel-centre exact)."""
        import cv2

        from tapkit.data.stream import is_lazy

        lazy = is_lazy(masks)  # streamed masks: read one at a time, only the result held
        if not lazy:
            masks = np.asarray(masks, dtype=bool)
        self._check_size(masks.shape[2], masks.shape[1], "masks")
        if self.is_identity:
            return np.asarray(masks) if lazy else masks
        w, h = self.work_size
        # INTER_NEAREST_EXACT samples at pixel centres (INTER_NEAREST is off by up to a
        # pixel); it exists in OpenCV >= 4.5.
        nearest = getattr(cv2, "INTER_NEAREST_EXACT", cv2.INTER_NEAREST)
        out = np.empty((masks.shape[0], h, w), dtype=bool)
        for i, mask in enumerate(masks):
            out[i] = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=nearest) > 0
        return out

    def _check_size(self, width: int, height: int, what: str) -> None:
        if (width, height) != self.input_size:
            raise ValueError(
                f"{what} are {width}x{height}, not the input size "
                f"{self.input_size[0]}x{self.input_size[1]} of this WorkingResolution"
            )

    # Data types ------------------------------------------------------------------------------

    def queries_to_work(self, queries: Queries) -> Queries:
        """Queries in input pixels -> working pixels (same t and group)."""
        return Queries(queries.t.copy(), self.to_work(queries.xy), queries.group.copy())

    def queries_to_input(self, queries: Queries) -> Queries:
        """Queries in working pixels -> input pixels."""
        return Queries(queries.t.copy(), self.to_input(queries.xy), queries.group.copy())

    def tracks_to_work(self, tracks: Tracks) -> Tracks:
        """Tracks in input pixels -> working pixels (occlusion unchanged)."""
        return Tracks(
            self.to_work(tracks.xy), tracks.occluded.copy(), tracks.occlusion_score.copy()
        )

    def tracks_to_input(self, tracks: Tracks) -> Tracks:
        """Tracks in working pixels -> input pixels (occlusion unchanged)."""
        return Tracks(
            self.to_input(tracks.xy), tracks.occluded.copy(), tracks.occlusion_score.copy()
        )

    def truth_to_work(self, truth: GroundTruth) -> GroundTruth:
        """Ground truth in input pixels -> working pixels (NaN positions stay NaN)."""
        return GroundTruth(
            queries=self.queries_to_work(truth.queries),
            tracks=self.tracks_to_work(truth.tracks),
            labelled=truth.labelled.copy(),
        )

    def clip_to_work(self, clip: Clip) -> Clip:
        """The clip at the working resolution: frames, masks, queries and truth mapped.

        The identity resolution returns ``clip`` itself (with its frames decoded when they
        are streamed, :mod:`tapkit.data.stream`: the run works on arrays).
        """
        from tapkit.data.stream import is_lazy

        if self.is_identity:
            if is_lazy(clip.frames) or is_lazy(clip.masks):
                return dataclasses.replace(
                    clip, frames=np.asarray(clip.frames),
                    masks=None if clip.masks is None else np.asarray(clip.masks))
            return clip
        return dataclasses.replace(
            clip,
            frames=self.resize_frames(clip.frames),
            masks=self.resize_masks(clip.masks) if clip.masks is not None else None,
            queries=self.queries_to_work(clip.queries) if clip.queries is not None else None,
            truth=self.truth_to_work(clip.truth) if clip.truth is not None else None,
        )
