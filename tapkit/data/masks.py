"""Tool-mask folders: one image per frame, True where an instrument is.

A mask pixel is a tool when its value, summed over the channels of an RGB mask, exceeds a
threshold (127 by default, for the usual 0 / 255 masks). Masks are matched to frames by file
stem when the names correspond (``color/00000.jpg`` with ``mask/00000.png``: the SurgMotion
reference required identical file names, suffix included, and so failed on its own dataset),
and by sorted order otherwise.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tapkit.data.files import check_frame_size, stack_images
from tapkit.data.frames import FRAME_SUFFIXES, decode_image, list_frame_files, select_indices
from tapkit.errors import DataError

__all__ = [
    "DEFAULT_MASK_THRESHOLD",
    "binarize_mask",
    "list_mask_files",
    "match_masks_to_frames",
    "read_mask",
    "read_masks",
]

logger = logging.getLogger(__name__)

#: A mask pixel above this (after summing RGB channels) is a tool.
DEFAULT_MASK_THRESHOLD = 127


def list_mask_files(folder: str | os.PathLike) -> list[Path]:
    """The image files of a mask folder, in natural name order.

    Raises:
        DataError: if the folder is missing or holds no image.
    """
    files = list_frame_files(folder, FRAME_SUFFIXES, what="mask")
    if not files:
        raise DataError(
            f"mask folder {folder} holds no images",
            hint="give a folder with one PNG mask per frame (0 background, 255 tool)",
        )
    return files


def binarize_mask(image: np.ndarray, threshold: float = DEFAULT_MASK_THRESHOLD) -> np.ndarray:
    """``[H, W]`` or ``[H, W, C]`` mask image -> bool ``[H, W]``: sum over channels > threshold.

    Alpha is ignored (a 4th channel is dropped before summing).

    Example:
        >>> binarize_mask(np.array([[0, 255], [100, 128]], np.uint8)).tolist()
        [[False, True], [False, True]]
    """
    if image.ndim == 3:
        channels = image[..., :3] if image.shape[2] == 4 else image
        image = channels.astype(np.float64).sum(axis=2)
    return np.asarray(image) > threshold


def read_mask(path: str | os.PathLike, threshold: float = DEFAULT_MASK_THRESHOLD) -> np.ndarray:
    """Read one mask image as bool ``[H, W]`` (see :func:`binarize_mask`).

    Raises:
        DataError: naming the file, if it is missing, truncated or not an image.
    """
    return binarize_mask(decode_image(path, what="mask"), threshold)


def match_masks_to_frames(
    mask_files: Sequence[Path], frame_files: Sequence[Path], mask_folder: Path | str = ""
) -> list[Path]:
    """Pair each frame file with its mask file.

    By stem when every frame has a mask of the same stem (extra masks are ignored); by sorted
    order when no stem matches and the counts are equal.

    Args:
        mask_files: the mask folder's files, sorted.
        frame_files: the frame files, in frame order.
        mask_folder: for error messages.

    Returns:
        One mask file per frame file, in frame order.

    Raises:
        DataError: if some but not all frame stems have a mask (naming the first frame without
            one), or no stem matches and the counts differ.
    """
    by_stem: dict[str, Path] = {}
    for path in mask_files:
        by_stem.setdefault(path.stem, path)
    matched = [by_stem.get(f.stem) for f in frame_files]
    if all(m is not None for m in matched):
        return matched  # type: ignore[return-value]
    if any(m is not None for m in matched):
        missing = next(f for f, m in zip(frame_files, matched) if m is None)
        raise DataError(
            f"mask folder {mask_folder} has no mask for frame {missing} (expected "
            f"{missing.stem}.png; masks are matched to frames by file name stem)",
            hint="give one mask per frame, named like the frames",
        )
    if len(mask_files) != len(frame_files):
        raise DataError(
            f"mask folder {mask_folder} holds {len(mask_files)} masks for {len(frame_files)} "
            "frames, and their names do not match the frames'",
            hint="give one mask per frame (same stem as the frame, or the same count in order)",
        )
    logger.info(
        "%s: mask names do not match the frame names; pairing them in sorted order", mask_folder
    )
    return list(mask_files)


def read_masks(
    folder: str | os.PathLike,
    *,
    frame_files: Sequence[Path] | None = None,
    num_frames: int | None = None,
    size: tuple[int, int] | None = None,
    threshold: float = DEFAULT_MASK_THRESHOLD,
    max_frames: int | None = None,
    stride: int = 1,
    lazy: bool = False,
) -> np.ndarray:
    """Read a mask folder as bool ``[T, H, W]``.

    Args:
        folder: one mask image per frame (PNG, 0 / 255; RGB masks are summed over channels).
        frame_files: the clip's frame files *before* ``max_frames`` / ``stride`` selection;
            masks are matched to them by stem (see :func:`match_masks_to_frames`). None (e.g.
            for a video file): masks are taken in sorted order.
        num_frames: the number of frames of the clip after selection; a different number of
            masks is an error.
        size: ``(W, H)`` of the frames; a mask of another size is an error.
        threshold: a pixel whose channel sum exceeds this is a tool.
        max_frames: the selection applied to the frames, applied to the masks the same way.
        stride: as ``max_frames``.
        lazy: return :class:`~tapkit.data.stream.LazyFrames` masks, read when used (with
            streamed frames, :mod:`tapkit.data.stream`; needs ``size``).

    Returns:
        bool ``[T, H, W]``, True on instruments.

    Raises:
        DataError: naming the folder or file: missing or empty folder, wrong count, wrong size,
            unreadable file.
    """
    folder = Path(folder)
    files = list_mask_files(folder)
    if frame_files is not None:
        files = match_masks_to_frames(files, frame_files, folder)
    files = [files[i] for i in select_indices(len(files), max_frames, stride)]
    if num_frames is not None and len(files) != num_frames:
        raise DataError(
            f"mask folder {folder} gives {len(files)} masks for {num_frames} frames"
            + (f" (max_frames={max_frames}, stride={stride})" if max_frames or stride != 1 else ""),
            hint="give one mask per frame",
        )

    if lazy and files:
        from tapkit.data.stream import open_mask_files

        if size is None:
            raise ValueError("read_masks(lazy=True) needs the frames' size")
        return open_mask_files(files, folder, threshold, size)

    def sized(path: Path) -> tuple[Path, np.ndarray]:
        mask = read_mask(path, threshold)
        check_frame_size(
            f"mask {path}",
            mask.shape[1],
            mask.shape[0],
            size,
            "give masks at the size of the frames",
        )
        return path, mask

    return stack_images(
        (sized(path) for path in files),
        len(files),
        bool,
        "masks",
        folder,
        hint="give all masks at the size of the frames",
    )
