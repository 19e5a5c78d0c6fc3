"""Frame folders: one image per frame, sorted by name in natural numeric order.

Every frame comes out as uint8 RGB ``[H, W, 3]``: grayscale is replicated to three channels,
an alpha channel is dropped, 16-bit images are scaled to 8 bits (``round(x / 257)``, so 65535
maps to 255), float images in [0, 1] are scaled by 255. Each conversion is logged once per
folder at INFO. A file that cannot be decoded, or that is cut short (a JPEG without its end
marker, a PNG without its IEND chunk: decoders may return a partial image with only a warning),
is a :class:`~tapkit.errors.DataError` naming the file; so is a link named like a frame that
points to nothing, and a gap in the numbering of the frame files (:func:`check_frame_numbering`).
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tapkit.data.files import read_file, stack_images
from tapkit.errors import DataError

__all__ = [
    "FRAME_SUFFIXES",
    "check_frame_files",
    "check_frame_numbering",
    "decode_image",
    "list_frame_files",
    "list_frame_folder",
    "natural_key",
    "read_frame_files",
    "read_frames",
    "read_image",
    "select_indices",
    "to_rgb8",
]

logger = logging.getLogger(__name__)

#: File suffixes read as frames (lower case; matching ignores case).
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"
# <prefix><frame number><non-digit tail>: the last run of digits in a stem is the frame number.
_NUMBERED_STEM = re.compile(r"^(.*?)(\d+)(\D*)$")


def natural_key(name: str) -> tuple:
    """Sort key that orders ``frame2`` before ``frame10`` (numbers compared as numbers).

    Example:
        >>> sorted(["f10.png", "f2.png", "f1.png"], key=natural_key)
        ['f1.png', 'f2.png', 'f10.png']
    """
    parts = re.split(r"(\d+)", name)
    return tuple((0, int(p), p) if p.isdigit() else (1, 0, p.lower()) for p in parts if p)


def list_frame_files(
    folder: str | os.PathLike,
    suffixes: Sequence[str] = FRAME_SUFFIXES,
    what: str = "frame",
) -> list[Path]:
    """The image files of a folder, in natural name order.

    Args:
        folder: the folder to list.
        suffixes: accepted suffixes (case-insensitive).
        what: what the files are, for error messages ("frame", "mask").

    Returns:
        The files, possibly empty (callers decide how many they need). Hidden files (names
        starting with ".") are skipped.

    Raises:
        DataError: if ``folder`` does not exist, is not a folder or cannot be listed, or if an
            entry named like an image is a link to nothing (naming it).
    """
    folder = Path(folder)
    if not folder.exists():
        raise DataError(
            f"{what} folder {folder} does not exist",
            hint=f"give the folder that holds the {what} images (or a video file)",
        )
    if not folder.is_dir():
        raise DataError(
            f"{folder} is not a folder of {what} images",
            hint="give a folder of images, or a video file with a video suffix (.mp4, .avi, .mov)",
        )
    accepted = {s.lower() for s in suffixes}
    try:
        # Hidden files are skipped: macOS copies leave "._00000.jpg" resource forks beside frames.
        entries = [
            p
            for p in folder.iterdir()
            if p.suffix.lower() in accepted and not p.name.startswith(".")
        ]
    except OSError as exc:
        raise DataError(
            f"cannot list {what} folder {folder}: {exc.strerror or exc}",
            hint="check that the folder is readable",
        ) from exc
    files = []
    for path in entries:
        if path.is_file():
            files.append(path)
        elif path.is_symlink() and not path.exists():
            # Skipping it would join the frames on either side as if they were neighbours.
            raise DataError(
                f"{what} file {path} is a link to {os.readlink(path)}, which does not exist",
                hint="restore the file the link points to, or replace the link by the image",
            )
    return sorted(files, key=lambda p: natural_key(p.name))


def check_frame_numbering(files: Sequence[Path], source: Path | str = "") -> None:
    """Refuse frame files whose numbers have a gap (``000.png, 001.png, 003.png``).

    Consecutive files are taken as equally spaced in time, so a lost file would silently make
    two frames that are not neighbours look like neighbours. Numbers with one constant step
    (every 5th frame exported: ``00000, 00005, ...``) are a complete sequence. Names that do not
    all follow one ``<prefix><number><tail>`` pattern are not checked.

    Args:
        files: the frame files of one folder, in natural name order.
        source: the folder, for the message.

    Raises:
        DataError: naming the first missing frame number and the files on either side.

    Example:
        >>> check_frame_numbering([Path("000.png"), Path("001.png"), Path("003.png")], "f")
        Traceback (most recent call last):
        ...
        tapkit.errors.DataError: frame folder f: frame number 2 is missing ...
    """
    matches = [_NUMBERED_STEM.match(p.stem) for p in files]
    if len(files) < 3 or not all(matches):
        return
    if len({(m.group(1), m.group(3)) for m in matches}) != 1:  # type: ignore[union-attr]
        return
    by_number: dict[int, Path] = {}
    for path, match in zip(files, matches):
        by_number.setdefault(int(match.group(2)), path)  # type: ignore[union-attr]
    numbers = sorted(by_number)
    steps = [b - a for a, b in zip(numbers, numbers[1:])]
    if len(steps) < 2:
        return
    step = math.gcd(*steps)
    if all(s == step for s in steps):
        return
    i = next(i for i, s in enumerate(steps) if s != step)
    missing = sum(s // step - 1 for s in steps)
    raise DataError(
        f"frame folder {source or files[0].parent}: frame number {numbers[i] + step} is "
        f"missing ({by_number[numbers[i]].name} is followed by {by_number[numbers[i + 1]].name}; "
        f"{missing} frame number(s) missing in all)",
        hint="restore the missing frames; if they were removed on purpose, renumber the files "
        "without gaps (consecutive files are taken as equally spaced in time)",
    )


def select_indices(count: int, max_frames: int | None = None, stride: int = 1) -> np.ndarray:
    """Indices of the frames kept: every ``stride``-th from 0, at most ``max_frames`` of them.

    Example:
        >>> select_indices(10, max_frames=3, stride=2).tolist()
        [0, 2, 4]
    """
    if stride is None:
        stride = 1
    if int(stride) < 1:
        raise DataError(f"stride must be a positive integer, got {stride}", hint="use stride=1")
    if max_frames is not None and int(max_frames) < 1:
        raise DataError(
            f"max_frames must be a positive integer or null, got {max_frames}",
            hint="use max_frames=null for every frame",
        )
    index = np.arange(0, count, int(stride))
    if max_frames is not None:
        index = index[: int(max_frames)]
    return index


def _jpeg_scan_start(data: bytes) -> int:
    """Offset of the first start-of-scan marker, walking the header segments (0 if unsure).

    The header may hold an EXIF thumbnail with its own end marker, so the end marker must be
    looked for after the scan starts; in the entropy-coded data FF is always stuffed (FF 00)
    or a restart marker, so FF D9 there can only be the real end.
    """
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return 0
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0xDA:
            return pos
        if 0xD0 <= marker <= 0xD9 or marker == 0x01:  # markers without a length
            pos += 2
            continue
        pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
    return len(data)


def _check_complete(path: Path, data: bytes) -> None:
    """Refuse JPEG and PNG files that end early (a partial decode would pass otherwise)."""
    if data.startswith(_JPEG_SOI):
        if _JPEG_EOI not in data[_jpeg_scan_start(data) :]:
            raise DataError(
                f"JPEG file {path} is truncated (no end-of-image marker FF D9; {len(data)} bytes)",
                hint="re-export or re-copy the file; an interrupted copy leaves such files",
            )
    elif data.startswith(_PNG_SIGNATURE):
        # IEND is the last chunk; allow a little trailing padding after it.
        if _PNG_IEND not in data[-64:]:
            raise DataError(
                f"PNG file {path} is truncated (no IEND chunk; {len(data)} bytes)",
                hint="re-export or re-copy the file; an interrupted copy leaves such files",
            )


def decode_image(path: str | os.PathLike, what: str = "frame") -> np.ndarray:
    """Decode one image file as stored: no channel or depth conversion.

    Args:
        path: the image file.
        what: what it is, for error messages.

    Returns:
        ``[H, W]`` or ``[H, W, C]`` array in OpenCV's channel order (BGR / BGRA), of the
        file's dtype (uint8, uint16 or float32).

    Raises:
        DataError: if the file is missing, empty, truncated or not a decodable image.
    """
    import cv2

    path = Path(path)
    data = read_file(path, what)
    if not data:
        raise DataError(f"{what} file {path} is empty (0 bytes)", hint="re-export the file")
    _check_complete(path, data)
    # imdecode from bytes rather than imread(path): imread fails silently on non-ASCII paths
    # on some platforms, and we already hold the bytes for the truncation check.
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise DataError(
            f"cannot decode {what} file {path} ({len(data)} bytes): not an image OpenCV can "
            "read, or a damaged file",
            hint="convert it to PNG or JPEG",
        )
    return image


def to_rgb8(image: np.ndarray, path: Path | str = "", notes: set[str] | None = None) -> np.ndarray:
    """Convert a decoded image (OpenCV order) to uint8 RGB ``[H, W, 3]``.

    Args:
        image: ``[H, W]`` or ``[H, W, C]`` (C in 1, 3, 4), uint8 / uint16 / float.
        path: the file it came from, for error messages.
        notes: if given, a description of each conversion made is added to it (for logging
            once per folder).

    Returns:
        uint8 ``[H, W, 3]`` RGB.
    """
    import cv2

    if notes is None:
        notes = set()
    if image.dtype == np.uint16:
        notes.add("16-bit images scaled to 8 bits (x / 257)")
        image = np.rint(image.astype(np.float32) / 257.0).astype(np.uint8)
    elif image.dtype in (np.float32, np.float64):
        finite = image[np.isfinite(image)]
        if finite.size and (finite.min() < 0.0 or finite.max() > 1.0):
            raise DataError(
                f"floating-point image {path} has values outside [0, 1] "
                f"({finite.min():.3g} .. {finite.max():.3g})",
                hint="save frames as 8-bit or 16-bit images",
            )
        notes.add("floating-point images in [0, 1] scaled to 8 bits (x * 255)")
        image = np.rint(np.nan_to_num(image) * 255.0).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise DataError(
            f"image {path} has unsupported pixel type {image.dtype}",
            hint="save frames as 8-bit or 16-bit images",
        )

    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        notes.add("grayscale images converted to RGB")
        return np.ascontiguousarray(np.repeat(image[..., None], 3, axis=2))
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise DataError(
            f"image {path} has shape {image.shape}; expected [H, W], [H, W, 3] or [H, W, 4]",
            hint="save frames as grayscale, RGB or RGBA images",
        )
    if image.shape[2] == 4:
        notes.add("alpha channel dropped")
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_image(path: str | os.PathLike, what: str = "frame") -> np.ndarray:
    """Read one image file as uint8 RGB ``[H, W, 3]`` (conversions as in the module doc).

    Raises:
        DataError: naming the file, if it is missing, truncated or not an image.
    """
    notes: set[str] = set()
    image = to_rgb8(decode_image(path, what), path, notes)
    for note in sorted(notes):
        logger.info("%s: %s", path, note)
    return image


def list_frame_folder(folder: Path) -> list[Path]:
    """A frame folder's image files in frame order, checked (:func:`check_frame_numbering`).

    Raises:
        DataError: naming the folder when it holds no image or its numbering has a gap.
    """
    files = list_frame_files(folder)
    if not files:
        raise DataError(
            f"frame folder {folder} holds no images ({', '.join(FRAME_SUFFIXES)})",
            hint="point at the folder that holds the frames themselves",
        )
    check_frame_numbering(files, folder)
    return files


def read_frames(
    folder: str | os.PathLike,
    max_frames: int | None = None,
    stride: int = 1,
    min_frames: int = 2,
) -> np.ndarray:
    """Read a folder of frames.

    Args:
        folder: a folder of png / jpg / jpeg / bmp / tif images, one per frame, ordered by
            name (natural numeric order: ``2.png`` before ``10.png``).
        max_frames: keep at most this many frames (after ``stride``); None: all.
        stride: keep every ``stride``-th frame, starting at the first.
        min_frames: fewer frames than this (after selection) is an error; tracking needs 2.

    Returns:
        uint8 ``[T, H, W, 3]`` RGB.

    Raises:
        DataError: naming the folder or file, for a missing or empty folder, an unreadable or
            truncated file, a gap in the frame numbers (:func:`check_frame_numbering`), frames
            of different sizes (naming two files and their sizes), or fewer than
            ``min_frames`` frames.

    Example:
        >>> import tempfile, cv2
        >>> folder = tempfile.mkdtemp()
        >>> for i in range(3):
        ...     _ = cv2.imwrite(f"{folder}/{i}.png", np.full((4, 5), 10 * i, np.uint8))
        >>> read_frames(folder).shape
        (3, 4, 5, 3)
    """
    folder = Path(folder)
    files = list_frame_folder(folder)
    return read_frame_files(
        [files[i] for i in select_indices(len(files), max_frames, stride)],
        source=folder,
        min_frames=min_frames,
    )


def check_frame_files(files: Sequence[Path], source: Path | str, min_frames: int) -> None:
    """Raise the :class:`DataError` for fewer than ``min_frames`` frame files after
    selection, naming ``source``."""
    if len(files) < min_frames:
        raise DataError(
            f"{source or 'the frame list'} gives {len(files)} frame(s) after selection; "
            f"at least {min_frames} are needed to track points",
            hint="check the folder, max_frames and stride",
        )


def read_frame_files(
    files: Sequence[Path], source: Path | str = "", min_frames: int = 2
) -> np.ndarray:
    """Read the given image files as frames of one clip (see :func:`read_frames`).

    Args:
        files: the image files, in frame order.
        source: the folder they came from, for error messages.
        min_frames: fewer files than this is an error.

    Returns:
        uint8 ``[T, H, W, 3]`` RGB.
    """
    check_frame_files(files, source, min_frames)
    notes: set[str] = set()
    frames = stack_images(
        ((path, to_rgb8(decode_image(path, "frame"), path, notes)) for path in files),
        len(files),
        np.uint8,
        "frames",
        source or files[0].parent,
        hint="resize all frames to one size, or remove the odd one",
    )
    for note in sorted(notes):
        logger.info("%s: %s", source or files[0].parent, note)
    return frames
