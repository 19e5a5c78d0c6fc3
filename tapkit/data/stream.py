"""Frames decoded when they are used, not held: a long clip read at a working resolution
smaller than its files never has all its input-size frames in memory.

A 2,000-frame 1920x1080 video is 12.4 GB as uint8 RGB; tracked at 480x270 it needs 0.8 GB.
With ``data.stream`` (``auto`` by default for ``data=video``, :func:`stream_wanted`) the
clip's ``frames`` are a :class:`LazyFrames`: read-only, shaped and typed like the array
(uint8 ``[T, H, W, 3]`` RGB), decoding a frame on ``frames[t]`` and streaming on
iteration. The run reads them three times, each a frame at a time: once to count them
(when opened), once to resize them to the working resolution
(:meth:`~tapkit.data.resolution.WorkingResolution.resize_frames`), and once to draw the
overlay at the input size; everything else works on the working-size clip, which is an
ordinary array. The frames are the eager readers' to the bit (the same decoder, the same
conversions), so a streamed run gives the same tracks.

``np.asarray(frames)`` still works (it decodes them all: the memory streaming avoids).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.errors import DataError

__all__ = [
    "LazyFrames",
    "is_lazy",
    "open_frame_files",
    "open_mask_files",
    "open_video",
    "probe_frames",
    "stream_setting",
    "stream_wanted",
]

logger = logging.getLogger(__name__)


def is_lazy(frames: Any) -> bool:
    """True for frames that are decoded on access (:class:`LazyFrames`)."""
    return isinstance(frames, LazyFrames)


class LazyFrames:
    """uint8 ``[T, H, W, 3]`` RGB frames (or bool ``[T, H, W]`` masks) decoded on access
    (see the module doc).

    Indexing: ``frames[t]`` (negative ``t`` too) is one frame ``[H, W, 3]``; a slice or a
    sequence of indices is a stacked array. Iteration decodes in order, which is the fast
    way through a video file. Subclasses implement :meth:`_read` (one frame by index) and may
    override :meth:`__iter__`.

    Attributes:
        shape: ``(T, H, W, 3)`` (``(T, H, W)`` for masks).
        dtype: uint8 (bool for masks).
        source: the file or folder, for messages.
    """

    def __init__(self, shape: tuple[int, ...], source: str, dtype: Any = np.uint8) -> None:
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self.source = source

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def nbytes(self) -> int:
        """Bytes the frames would take decoded (what streaming does not hold)."""
        return int(np.prod(self.shape)) * self.dtype.itemsize

    @property
    def size(self) -> int:
        """Elements, as ``ndarray.size``."""
        return int(np.prod(self.shape))

    def __repr__(self) -> str:
        t, h, w = self.shape[:3]
        return f"{type(self).__name__}({t} frames of {w}x{h} from {self.source})"

    def _read(self, index: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _checked(self, index: int, frame: np.ndarray, what: str) -> np.ndarray:
        if frame.shape != self.shape[1:]:
            raise DataError(
                f"{what} is {frame.shape[1]}x{frame.shape[0]} but the clip's first frame is "
                f"{self.shape[2]}x{self.shape[1]} (width x height)",
                hint="give frames of one size (re-encode the video, or resize the odd frame)",
            )
        return frame

    def __getitem__(self, index: Any) -> np.ndarray:
        if isinstance(index, (int, np.integer)):
            t = int(index)
            if t < 0:
                t += len(self)
            if not 0 <= t < len(self):
                raise IndexError(f"frame {index} is outside the clip (0..{len(self) - 1})")
            return self._read(t)
        if isinstance(index, slice):
            picks = range(*index.indices(len(self)))
        elif isinstance(index, tuple) and index and isinstance(index[0], (int, np.integer)):
            return self[index[0]][index[1:]]
        else:
            picks = np.asarray(index).reshape(-1).tolist()
        out = np.empty((len(picks), *self.shape[1:]), dtype=self.dtype)
        for k, t in enumerate(picks):
            out[k] = self[int(t)]
        return out

    def __iter__(self) -> Iterator[np.ndarray]:
        for t in range(len(self)):
            yield self._read(t)

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        logger.info("%s: decoding all %d frames into memory (%.0f MB)", self.source, len(self),
                    self.nbytes / 2**20)
        out = np.empty(self.shape, dtype=self.dtype)
        for t, frame in enumerate(self):
            out[t] = frame
        return out if dtype is None else out.astype(dtype, copy=False)


class _VideoFrames(LazyFrames):
    """The kept frames of a video file, decoded through one OpenCV capture: reading frame t
    after frame t - 1 costs one decode; going back reopens the file."""

    def __init__(self, path: Path, stride: int, kept: int, first: np.ndarray) -> None:
        super().__init__((kept, *first.shape), str(path))
        self.path = path
        self.stride = stride
        self._capture: Any = None
        self._raw = 0  # the raw frame index the capture's next read returns
        self._last: tuple[int, np.ndarray] | None = None

    def _open(self) -> None:
        import cv2

        self.close()
        self._capture = cv2.VideoCapture(str(self.path))
        self._raw = 0
        if not self._capture.isOpened():
            raise DataError(f"cannot reopen video file {self.path} to read its frames",
                            hint="the file was moved or damaged after the run started")

    def close(self) -> None:
        """Release the capture (reopened on the next read)."""
        if self._capture is not None:
            self._capture.release()
        self._capture = None

    def _read(self, index: int) -> np.ndarray:
        import cv2

        if self._last is not None and self._last[0] == index:
            return self._last[1]
        target = index * self.stride
        if self._capture is None or target < self._raw:
            self._open()
        while self._raw < target:  # skip without decoding to RGB
            if not self._capture.grab():
                break
            self._raw += 1
        ok, frame = self._capture.read() if self._raw == target else (False, None)
        if not ok:
            raise DataError(
                f"video file {self.path} ended before frame {index} (raw frame {target}) "
                "that it gave when it was opened",
                hint="the file changed during the run; run again",
            )
        self._raw += 1
        rgb = self._checked(index, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB),
                            f"frame {index} of video file {self.path}")
        rgb.setflags(write=False)
        self._last = (index, rgb)
        return rgb

    def __del__(self) -> None:  # release the decoder with the object
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


class _FolderFrames(LazyFrames):
    """Frames of a frame folder, one file decoded per access."""

    def __init__(self, files: Sequence[Path], source: str, first: np.ndarray) -> None:
        super().__init__((len(files), *first.shape), source)
        self.files = list(files)
        self._notes: set[str] = set()

    def _read(self, index: int) -> np.ndarray:
        from tapkit.data.frames import decode_image, to_rgb8

        path = self.files[index]
        frame = to_rgb8(decode_image(path, "frame"), path, self._notes)
        if frame.shape != self.shape[1:]:
            raise DataError(
                f"frames of different sizes in {self.source}: {self.files[0].name} is "
                f"{self.shape[2]}x{self.shape[1]} but {path.name} is "
                f"{frame.shape[1]}x{frame.shape[0]} (width x height)",
                hint="resize all frames to one size, or remove the odd one",
            )
        frame.setflags(write=False)
        return frame


class _FolderMasks(LazyFrames):
    """Tool masks of a mask folder, bool ``[T, H, W]``, one file read per access."""

    def __init__(self, files: Sequence[Path], source: str, threshold: float,
                 size: tuple[int, int]) -> None:
        super().__init__((len(files), size[1], size[0]), source, dtype=bool)
        self.files = list(files)
        self.threshold = threshold

    def _read(self, index: int) -> np.ndarray:
        from tapkit.data.masks import read_mask

        path = self.files[index]
        mask = read_mask(path, self.threshold)
        if mask.shape != self.shape[1:]:
            raise DataError(
                f"mask {path} is {mask.shape[1]}x{mask.shape[0]}, but the frames are "
                f"{self.shape[2]}x{self.shape[1]}",
                hint="give masks at the size of the frames",
            )
        mask.setflags(write=False)
        return mask


def open_mask_files(files: Sequence[Path], source: Path | str, threshold: float,
                    size: tuple[int, int]) -> LazyFrames:
    """Mask files as lazy bool ``[T, H, W]`` masks at the frames' ``size`` ``(W, H)``; the
    first is read now, so that a folder at the wrong size is named at once."""
    masks = _FolderMasks(files, str(source), threshold, size)
    if len(masks):
        masks[0]
    return masks


def open_video(path: str | os.PathLike, max_frames: int | None = None, stride: int = 1,
               min_frames: int = 2) -> tuple[LazyFrames, float]:
    """A video file's kept frames as :class:`LazyFrames`, and their frame rate.

    Opening counts the kept frames (one pass of ``grab``, no colour conversion) so that the
    shape is exact; the checks and messages are :func:`tapkit.data.video.read_video`'s.

    Returns:
        (frames, fps), fps as :func:`~tapkit.data.video.read_video` gives it.
    """
    import cv2

    from tapkit.data.video import check_frame_count, container_fps, open_selected

    path, stride, capture, fps = open_selected(path, max_frames, stride)
    try:
        ok, first = capture.read()
        raw, kept = 1, int(ok)
        while ok and (max_frames is None or kept < int(max_frames)):
            if not capture.grab():
                break
            if raw % stride == 0:
                kept += 1
            raw += 1
    finally:
        capture.release()
    check_frame_count(path, kept, min_frames)
    rgb = cv2.cvtColor(first, cv2.COLOR_BGR2RGB)
    return _VideoFrames(path, stride, kept, rgb), container_fps(path, fps) / stride


def open_frame_files(files: Sequence[Path], source: Path | str = "",
                     min_frames: int = 2) -> LazyFrames:
    """Image files as :class:`LazyFrames` (the checks of
    :func:`tapkit.data.frames.read_frame_files`; a frame of another size is an error when it
    is read)."""
    from tapkit.data.frames import check_frame_files, decode_image, to_rgb8

    check_frame_files(files, source, min_frames)
    notes: set[str] = set()
    first = to_rgb8(decode_image(files[0], "frame"), files[0], notes)
    for note in sorted(notes):
        logger.info("%s: %s", source or files[0].parent, note)
    return _FolderFrames(files, str(source or files[0].parent), first)


def probe_frames(path: str | os.PathLike, max_frames: int | None = None,
                 stride: int = 1) -> tuple[int | None, tuple[int, int]]:
    """How many frames a video file or frame folder gives after selection, and their
    ``(W, H)``, without decoding the clip: a folder's file count and first image; a video's
    container header (its frame count can be missing or approximate: None when the container
    gives none).

    Raises:
        DataError: as the readers, for a missing or unreadable path.
    """
    import cv2

    from tapkit.data.frames import decode_image, list_frame_folder, select_indices
    from tapkit.data.video import check_video_path

    path = Path(path)
    if path.is_dir():
        files = list_frame_folder(path)
        picks = select_indices(len(files), max_frames, stride)
        first = decode_image(files[int(picks[0])] if len(picks) else files[0], "frame")
        return len(picks), (int(first.shape[1]), int(first.shape[0]))
    check_video_path(path)
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            return None, (0, 0)  # the reader that follows says why
        raw = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH) or 0),
                int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0))
    finally:
        capture.release()
    if raw <= 0 or min(size) <= 0:
        return None, size
    kept = -(-raw // max(int(stride or 1), 1))
    return (kept if max_frames is None else min(kept, int(max_frames))), size


def stream_setting(value: Any) -> bool | str:
    """``data.stream`` as True, False or ``"auto"`` (``"true"`` / ``"false"`` strings too).

    Raises:
        DataError: for a value that is none of those.
    """
    if isinstance(value, str) and value.lower() in ("true", "false", "auto"):
        value = value.lower()
        return value if value == "auto" else value == "true"
    if value is True or value is False:
        return value
    raise DataError(f"data.stream must be auto, true or false, got {value!r}",
                    hint="data.stream=auto streams long clips read at a smaller size")


def stream_wanted(setting: Any, input_bytes: int, input_size: tuple[int, int],
                  work_size: tuple[int, int], above_mb: float) -> bool:
    """Whether to stream a clip's frames (``data.stream``).

    Args:
        setting: ``"auto"``, True or False (``data.stream``).
        input_bytes: the decoded frames' size at the input resolution.
        input_size, work_size: ``(W, H)`` of the files and of the run.
        above_mb: ``auto`` streams past this many MiB of decoded frames
            (``data.stream_above_mb``).

    ``auto`` streams only where it saves memory: when the working size has fewer pixels than
    the input and the decoded frames pass ``above_mb``. True streams whatever the sizes
    (at the input size the working clip is the decoded frames, so it saves nothing).

    Raises:
        DataError: for a value that is none of those.
    """
    setting = stream_setting(setting)
    if setting != "auto":
        return bool(setting)
    smaller = work_size[0] * work_size[1] < input_size[0] * input_size[1]
    return smaller and input_bytes > float(above_mb) * 2**20
