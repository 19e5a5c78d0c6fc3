"""Writing mp4 files that a browser can play, and saying which codec was used.

Browsers play H.264 in mp4; OpenCV's pip wheels usually cannot encode it (no licensed
encoder), so the writer tries, in order:

1. OpenCV's FFmpeg backend with fourcc ``avc1`` then ``H264``, kept only if a frame written
   with it reads back;
2. an ``ffmpeg`` binary with libx264, fed raw RGB frames through a pipe (``libx264``,
   ``yuv420p``, ``+faststart`` so playback starts before the whole file is loaded): the one
   on ``PATH``, else the static one of the ``imageio-ffmpeg`` wheel if that is installed;
3. OpenCV with ``mp4v`` (MPEG-4 Part 2): plays in VLC and most desktop players, not in most
   browsers. One warning per process says so and how to get H.264.

The probe runs once per process. Every file is written under a temporary name in the target
folder and renamed into place, so a reader never sees half a video.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tapkit.data.atomic import atomic_path
from tapkit.errors import TapkitError

log = logging.getLogger(__name__)

#: Codec choices of :func:`write_video`: ``auto`` (H.264 where possible, else ``mp4v``),
#: ``h264`` (H.264 or an error) and ``mp4v`` (MPEG-4 Part 2, always available).
CODECS = ("auto", "h264", "mp4v")

_H264_FOURCCS = ("avc1", "H264")
#: libx264's speed preset for overlays. ``veryfast`` encodes 1080p several times faster than
#: ``medium`` at the same ``-crf 18`` quality target (the file is a few per cent larger): the
#: encoder, not the drawing, bounded a long HD clip's overlay.
X264_PRESET = "veryfast"
_FALLBACK_WARNED = False


@dataclass(frozen=True)
class VideoInfo:
    """What :func:`write_video` wrote.

    Attributes:
        path: the mp4 file.
        codec: ``"h264"`` or ``"mpeg4"`` (MPEG-4 Part 2).
        encoder: who encoded it: ``"opencv:avc1"``, ``"opencv:H264"``, ``"ffmpeg:libx264"``
            or ``"opencv:mp4v"``.
        frames: number of frames written.
        width: frame width in pixels. Odd sizes are padded to even ones by repeating the last
            column/row: yuv420p needs it, and OpenCV's mp4v decoder would otherwise crop.
        height: frame height in pixels.
        fps: frames per second.
    """

    path: Path
    codec: str
    encoder: str
    frames: int
    width: int
    height: int
    fps: float

    @property
    def browser_playable(self) -> bool:
        """True for H.264, which every major browser plays in mp4."""
        return self.codec == "h264"

    def to_dict(self) -> dict:
        """A JSON-ready description (for metrics.json)."""
        return {
            "path": str(self.path),
            "codec": self.codec,
            "encoder": self.encoder,
            "browser_playable": self.browser_playable,
            "frames": self.frames,
            "width": self.width,
            "height": self.height,
            "fps": self.fps,
        }


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """Silence file descriptor 2 while OpenCV probes encoders.

    FFmpeg inside OpenCV prints its failure to open an encoder (e.g. ``h264_v4l2m2m``) straight
    to fd 2, which would look like an error to a user although the fallback is deliberate.
    """
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 (e.g. some embedded interpreters): nothing to silence
        yield
        return
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _opencv_fourcc_works(fourcc: str) -> bool:
    """Whether OpenCV can write an mp4 with ``fourcc`` that reads back."""
    with tempfile.TemporaryDirectory(prefix="tapkit-codec-") as folder:
        probe = os.path.join(folder, "probe.mp4")
        frame = np.zeros((16, 16, 3), np.uint8)
        with _quiet_stderr():
            writer = cv2.VideoWriter(probe, cv2.VideoWriter_fourcc(*fourcc), 10.0, (16, 16))
            try:
                if not writer.isOpened():
                    return False
                for _ in range(2):
                    writer.write(frame)
            finally:
                writer.release()
            capture = cv2.VideoCapture(probe)
            try:
                ok, _ = capture.read()
            finally:
                capture.release()
        return bool(ok)


def _ffmpeg_has_libx264(binary: str) -> bool:
    try:
        result = subprocess.run(
            [binary, "-hide_banner", "-encoders"],
            capture_output=True,
            text=True,
            timeout=20,
        )
    except (OSError, subprocess.SubprocessError):
        return False
    return result.returncode == 0 and "libx264" in result.stdout


@functools.lru_cache(maxsize=1)
def h264_encoder() -> str | None:
    """The first working H.264 encoder here, or None.

    Returns:
        ``"opencv:avc1"``, ``"opencv:H264"``, ``"ffmpeg:<path to ffmpeg>"`` or None. Cached for
        the process; call ``h264_encoder.cache_clear()`` after installing ffmpeg.
    """
    for fourcc in _H264_FOURCCS:
        if _opencv_fourcc_works(fourcc):
            return f"opencv:{fourcc}"
    for binary in (shutil.which("ffmpeg"), _imageio_ffmpeg()):
        if binary and _ffmpeg_has_libx264(binary):
            return f"ffmpeg:{binary}"
    return None


def _imageio_ffmpeg() -> str | None:
    """The ffmpeg binary shipped in the ``imageio-ffmpeg`` wheel, if that is installed."""
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # installed without its binary (e.g. a source build)
        return None


def _warn_fallback_once() -> None:
    global _FALLBACK_WARNED
    if _FALLBACK_WARNED:
        return
    _FALLBACK_WARNED = True
    log.warning(
        "no H.264 encoder found (OpenCV has no 'avc1'/'H264' encoder and there is no ffmpeg "
        "with libx264 on PATH): writing mp4 with 'mp4v' (MPEG-4 Part 2), which plays in VLC "
        "but not in most browsers. For browser-playable H.264 install ffmpeg "
        "(`apt-get install ffmpeg`, `conda install ffmpeg`, `brew install ffmpeg`) or "
        "`pip install imageio-ffmpeg` (a static ffmpeg tapkit finds by itself)."
    )


def _even_padded(frame: np.ndarray) -> np.ndarray:
    """Pad to even width and height by repeating the last column/row.

    yuv420p (H.264) needs even sizes, and an odd-sized mp4v file reads back cropped.
    """
    height, width = frame.shape[:2]
    pad_y, pad_x = height % 2, width % 2
    if not (pad_x or pad_y):
        return frame
    return np.pad(frame, ((0, pad_y), (0, pad_x), (0, 0)), mode="edge")


def _check_frame(frame: np.ndarray, index: int, shape: tuple[int, ...] | None) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise TapkitError(
            f"video frame {index}: expected uint8 [H, W, 3] RGB, got {frame.dtype} {frame.shape}"
        )
    if shape is not None and frame.shape != shape:
        raise TapkitError(f"video frame {index}: shape {frame.shape} differs from {shape}")
    return frame


def _write_opencv(
    temp: Path, frames: Iterator[np.ndarray], first: np.ndarray, fps: float, fourcc: str
) -> tuple[int, int, int]:
    first = _even_padded(first)
    height, width = first.shape[:2]
    with _quiet_stderr():
        writer = cv2.VideoWriter(str(temp), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    if not writer.isOpened():
        raise TapkitError(f"OpenCV could not open a {fourcc!r} video writer for {temp}")
    count = 0
    try:
        frame = first
        while frame is not None:
            writer.write(np.ascontiguousarray(frame[..., ::-1]))  # RGB -> BGR
            count += 1
            frame = next(frames, None)
            if frame is not None:
                frame = _even_padded(_check_frame(frame, count, None))
                if frame.shape != first.shape:
                    raise TapkitError(f"video frame {count}: shape {frame.shape} != {first.shape}")
    finally:
        writer.release()
    return count, width, height


def _write_ffmpeg(
    temp: Path, frames: Iterator[np.ndarray], first: np.ndarray, fps: float, binary: str
) -> tuple[int, int, int]:
    first = _even_padded(first)
    height, width = first.shape[:2]
    command = [
        binary,
        "-hide_banner",
        "-loglevel",
        "error",
        "-y",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{width}x{height}",
        "-r",
        f"{fps:g}",
        "-i",
        "-",
        "-an",
        "-c:v",
        "libx264",
        "-pix_fmt",
        "yuv420p",
        "-crf",
        "18",
        "-preset",
        X264_PRESET,
        "-movflags",
        "+faststart",
        "-f",
        "mp4",
        str(temp),
    ]
    # stderr goes to a file, not a pipe: a pipe nobody reads while frames are written could
    # fill up and block ffmpeg, and with it this writer.
    with tempfile.TemporaryFile() as log_file:
        process = subprocess.Popen(command, stdin=subprocess.PIPE, stderr=log_file)
        count = 0
        try:
            frame = first
            while frame is not None:
                process.stdin.write(np.ascontiguousarray(frame).tobytes())  # type: ignore[union-attr]
                count += 1
                frame = next(frames, None)
                if frame is not None:
                    frame = _even_padded(_check_frame(frame, count, None))
                    if frame.shape != first.shape:
                        raise TapkitError(
                            f"video frame {count}: shape {frame.shape} != {first.shape}"
                        )
            process.stdin.close()  # type: ignore[union-attr]
        except BrokenPipeError:
            pass  # ffmpeg died; its message is read below
        except BaseException:
            process.kill()
            process.wait()
            raise
        status = process.wait()
        log_file.seek(0)
        message = log_file.read().decode(errors="replace").strip()
    if status != 0:
        raise TapkitError(f"ffmpeg failed writing {temp.name}: {message[-2000:]}")
    return count, width, height


def write_video(
    path: str | os.PathLike,
    frames: Iterable[np.ndarray],
    fps: float,
    codec: str = "auto",
) -> VideoInfo:
    """Write RGB frames to an mp4 file, atomically.

    Args:
        path: the mp4 to write (its folder is created); replaced if it exists.
        frames: uint8 [T, H, W, 3] RGB, or any iterable of uint8 [H, W, 3] RGB frames of one
            size (frames are consumed one at a time, so a generator keeps memory flat).
        fps: frames per second.
        codec: ``"auto"`` (H.264 if an encoder exists here, else ``mp4v`` with one warning),
            ``"h264"`` (an error if no H.264 encoder exists) or ``"mp4v"``.

    Returns:
        What was written, including the codec actually used.

    Raises:
        TapkitError: no frames, bad frames, an unknown codec, or ``codec="h264"`` without an
            H.264 encoder.
    """
    if codec not in CODECS:
        raise TapkitError(f"unknown video codec {codec!r}", hint=f"use one of {', '.join(CODECS)}")
    fps = float(fps)
    if not fps > 0:
        raise TapkitError(f"video fps must be positive, got {fps}")
    path = Path(path)
    iterator = iter(frames)
    first = next(iterator, None)
    if first is None:
        raise TapkitError(f"no frames to write to {path}")
    first = _check_frame(first, 0, None)

    encoder = h264_encoder() if codec in ("auto", "h264") else None
    if codec == "h264" and encoder is None:
        raise TapkitError(
            "codec=h264 was asked for, but no H.264 encoder is available (OpenCV has no "
            "'avc1'/'H264' encoder and there is no ffmpeg with libx264 on PATH)",
            hint="install ffmpeg (apt-get install ffmpeg, conda install ffmpeg) or "
            "`pip install imageio-ffmpeg`, or use codec=mp4v",
        )
    if encoder is None:
        if codec == "auto":
            _warn_fallback_once()
        encoder = "opencv:mp4v"

    backend, _, detail = encoder.partition(":")
    with atomic_path(path) as temp:
        if backend == "ffmpeg":
            count, width, height = _write_ffmpeg(temp, iterator, first, fps, detail)
            encoder = "ffmpeg:libx264"
        else:
            count, width, height = _write_opencv(temp, iterator, first, fps, detail)
    info = VideoInfo(
        path=path,
        codec="mpeg4" if encoder == "opencv:mp4v" else "h264",
        encoder=encoder,
        frames=count,
        width=width,
        height=height,
        fps=fps,
    )
    log.debug("wrote %s: %d frames %dx%d, %s", path, count, width, height, encoder)
    return info


def read_video(path: str | os.PathLike) -> np.ndarray:
    """Read an mp4 back as uint8 [T, H, W, 3] RGB (for tests and previews).

    Raises:
        TapkitError: the file cannot be opened or holds no frame OpenCV can decode.
    """
    capture = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(frame[..., ::-1])
    finally:
        capture.release()
    if not frames:
        raise TapkitError(f"{path}: no frame could be decoded (missing file or unknown codec)")
    return np.stack(frames)
