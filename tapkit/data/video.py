"""Video files (mp4, avi, mov, mkv) read with OpenCV, and the frame-folder-or-video switch."""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.data.frames import list_frame_folder, read_frames, select_indices
from tapkit.errors import DataError

__all__ = [
    "DEFAULT_FPS",
    "VIDEO_SUFFIXES",
    "check_frame_count",
    "check_video_file",
    "check_video_path",
    "container_fps",
    "open_capture",
    "open_selected",
    "read_frames_or_video",
    "read_video",
]

logger = logging.getLogger(__name__)

#: File suffixes read as videos (lower case; matching ignores case).
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v")
#: Frame rate assumed when a container does not say (and for frame folders).
DEFAULT_FPS = 10.0


def check_video_file(path: str | os.PathLike) -> Path:
    """``path`` as a Path, if it is an existing file.

    Raises:
        DataError: naming it, if it is missing or not a file.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(
            f"video file {path} does not exist" if not path.exists() else f"{path} is not a file",
            hint="give the path of an mp4 / avi / mov file, or a folder of frames",
        )
    return path


def read_video(
    path: str | os.PathLike,
    max_frames: int | None = None,
    stride: int = 1,
    min_frames: int = 2,
) -> tuple[np.ndarray, float]:
    """Decode a video file.

    Args:
        path: an mp4 / avi / mov / mkv file OpenCV's backend can open.
        max_frames: keep at most this many frames (after ``stride``); decoding stops there.
        stride: keep every ``stride``-th frame, starting at the first.
        min_frames: fewer frames than this is an error.

    Returns:
        frames uint8 ``[T, H, W, 3]`` RGB, and the frame rate of the frames returned (the
        container's rate divided by ``stride``; :data:`DEFAULT_FPS` if the container has none).

    Raises:
        DataError: naming the file, if it is missing, cannot be opened, yields no frame or
            too few frames.

    Example:
        >>> import tempfile, cv2
        >>> path = tempfile.mkdtemp() + "/clip.mp4"
        >>> writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (32, 16))
        >>> for i in range(4):
        ...     _ = writer.write(np.full((16, 32, 3), 60 * i, np.uint8))
        >>> writer.release()
        >>> frames, fps = read_video(path)
        >>> frames.shape, fps
        ((4, 16, 32, 3), 5.0)
    """
    import cv2

    path, stride, capture, fps = open_selected(path, max_frames, stride)
    try:
        frames = _FrameStack(_kept_count_hint(capture, max_frames, stride))
        index = 0
        while max_frames is None or len(frames) < int(max_frames):
            if index % stride == 0:
                ok, frame = capture.read()
            else:
                ok = capture.grab()  # skip without decoding to RGB
                frame = None
            if not ok:
                break
            if frame is not None:
                if frames and frame.shape != frames[0].shape:
                    raise DataError(
                        f"video file {path} changes frame size at frame {index}: "
                        f"{frame.shape[1]}x{frame.shape[0]} after "
                        f"{frames[0].shape[1]}x{frames[0].shape[0]}",
                        hint="re-encode it at one size",
                    )
                frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
            index += 1
    finally:
        capture.release()
    check_frame_count(path, len(frames), min_frames)
    return frames.array(), container_fps(path, fps) / stride


def open_selected(path: str | os.PathLike, max_frames: int | None,
                  stride: int) -> tuple[Path, int, Any, float]:
    """Check a video file and its frame selection and open it: ``(path, stride, capture,
    the container's frame rate or 0)``; the caller releases the capture.

    Raises:
        DataError: naming the file (missing, not openable) or the selection's bad value.
    """
    import cv2

    path = check_video_file(path)
    # Validates stride and max_frames with the same messages as frame folders.
    select_indices(1, max_frames, stride)
    capture = open_capture(path)
    return path, int(stride or 1), capture, float(capture.get(cv2.CAP_PROP_FPS) or 0.0)


def open_capture(path: Path) -> Any:
    """An opened ``cv2.VideoCapture`` of ``path`` (the caller releases it).

    Raises:
        DataError: naming the file, if OpenCV cannot open it.
    """
    import cv2

    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise DataError(
            f"cannot open video file {path}: OpenCV has no decoder for it or it is damaged",
            hint="re-encode it as H.264 mp4 (ffmpeg -i in -c:v libx264 out.mp4) or extract "
            "its frames to a folder",
        )
    return capture


def check_frame_count(path: Path, count: int, min_frames: int) -> None:
    """Raise the :class:`DataError` naming ``path`` for a video that gave no frame or fewer
    than ``min_frames`` after selection."""
    if count == 0:
        raise DataError(
            f"video file {path} opened but yielded no frame",
            hint="the file may be empty or damaged; re-encode it or extract its frames",
        )
    if count < min_frames:
        raise DataError(
            f"video file {path} gives {count} frame(s) after selection; at least "
            f"{min_frames} are needed to track points",
            hint="check max_frames and stride",
        )


def container_fps(path: Path, fps: float) -> float:
    """The container's frame rate, or :data:`DEFAULT_FPS` (logged) when it gives none."""
    if not math.isfinite(fps) or fps <= 0:
        logger.info("%s: no frame rate in the container; assuming %.1f fps", path, DEFAULT_FPS)
        return DEFAULT_FPS
    return fps


def _kept_count_hint(capture: Any, max_frames: int | None, stride: int) -> int:
    """The container's frame count after selection (0 when it gives none); a hint only."""
    import cv2

    raw = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    kept = -(-raw // stride) if raw > 0 else 0
    return kept if max_frames is None else min(kept, int(max_frames))


class _FrameStack:
    """Frames appended into one preallocated [T, H, W, 3] buffer sized from the container's
    count, so that a clip is not held twice (a list, then its stack) while it is read: a
    600-frame 1080p clip is 3.7 GB. A count that is wrong costs a copy, not a wrong clip."""

    def __init__(self, hint: int) -> None:
        self.hint = max(int(hint), 0)
        self.buffer: np.ndarray | None = None
        self.extra: list[np.ndarray] = []
        self.count = 0

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> np.ndarray:  # only frames[0] is asked for
        return self.buffer[index] if self.buffer is not None else self.extra[index]

    def __bool__(self) -> bool:
        return self.count > 0

    def append(self, frame: np.ndarray) -> None:
        if self.buffer is None and self.hint > 0:
            self.buffer = np.empty((self.hint, *frame.shape), dtype=frame.dtype)
        if self.buffer is not None and self.count < len(self.buffer):
            self.buffer[self.count] = frame
        else:
            self.extra.append(frame)
        self.count += 1

    def array(self) -> np.ndarray:
        if self.buffer is None:
            return np.stack(self.extra)
        if self.extra:
            return np.concatenate([self.buffer, np.stack(self.extra)])
        return self.buffer if self.count == len(self.buffer) else self.buffer[: self.count].copy()


def read_frames_or_video(
    path: str | os.PathLike,
    max_frames: int | None = None,
    stride: int = 1,
    lazy: bool = False,
) -> tuple[np.ndarray, float]:
    """Read a video file or a folder of frames, whichever ``path`` is.

    Args:
        path: a video file or a frame folder.
        max_frames, stride: the frame selection (see :func:`read_video`).
        lazy: return :class:`~tapkit.data.stream.LazyFrames` (decoded when used) instead of
            an array.

    Returns:
        frames uint8 ``[T, H, W, 3]`` RGB and a frame rate (:data:`DEFAULT_FPS` / ``stride``
        for folders).

    Raises:
        DataError: if ``path`` is missing, is a file without a video suffix, or cannot be read.
    """
    path = Path(path)
    if path.is_dir():
        if lazy:
            from tapkit.data.stream import open_frame_files

            files = list_frame_folder(path)
            frames = open_frame_files(
                [files[i] for i in select_indices(len(files), max_frames, stride)], source=path)
        else:
            frames = read_frames(path, max_frames=max_frames, stride=stride)
        return frames, DEFAULT_FPS / int(stride or 1)
    check_video_path(path)
    if lazy:
        from tapkit.data.stream import open_video

        return open_video(path, max_frames=max_frames, stride=stride)
    return read_video(path, max_frames=max_frames, stride=stride)


def check_video_path(path: Path) -> None:
    """Raise a :class:`DataError` naming ``path`` unless it is an existing file with a video
    suffix (:data:`VIDEO_SUFFIXES`)."""
    if not path.exists():
        raise DataError(
            f"video or frame folder {path} does not exist",
            hint="give an mp4 / avi / mov file or a folder of frames (relative paths are taken "
            "from the directory you started in)",
        )
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise DataError(
            f"{path} is neither a frame folder nor a video ({', '.join(VIDEO_SUFFIXES)})",
            hint="give a video file or the folder that holds the frames",
        )
