"""The checks every reader shares, each failing with a DataError that names the file.

Reading a whole file (:func:`read_file`), stacking per-file images of one size into a clip
array (:func:`stack_images`) and checking an array against the frame size
(:func:`check_frame_size`).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from numpy.typing import DTypeLike

from tapkit.errors import DataError

__all__ = ["check_frame_size", "read_file", "stack_images"]


def read_file(
    path: str | os.PathLike, what: str, hint: str = "check that the file exists and is readable"
) -> bytes:
    """The bytes of a ``what`` file (``"frame"``, ``"annotation"``) the user named.

    Raises:
        DataError: ``cannot read <what> file <path>: <reason>`` when the OS refuses.
    """
    path = Path(path)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise DataError(
            f"cannot read {what} file {path}: {exc.strerror or exc}", hint=hint
        ) from exc


def stack_images(
    images: Iterable[tuple[Path, np.ndarray]],
    count: int,
    dtype: DTypeLike,
    what: str,
    where: Path | str,
    hint: str,
) -> np.ndarray:
    """Stack ``count`` images of one size, read one at a time, into one array.

    Args:
        images: ``(file, image [H, W, ...])`` in frame order; consumed lazily, so a clip's
            frames are never all held twice.
        count: how many ``images`` yields (at least 1).
        dtype: of the result.
        what: the images' plural name for the error (``"frames"``, ``"masks"``).
        where: the folder, for the error.
        hint: the error's hint.

    Returns:
        ``dtype`` [count, H, W, ...].

    Raises:
        DataError: naming the first file and the first one of another size.
    """
    stack: np.ndarray | None = None
    first = Path()
    for index, (path, image) in enumerate(images):
        if stack is None:
            stack = np.empty((count, *image.shape), dtype=dtype)
            first = path
        elif image.shape != stack.shape[1:]:
            raise DataError(
                f"{what} of different sizes in {where}: {first.name} is "
                f"{stack.shape[2]}x{stack.shape[1]} but {path.name} is "
                f"{image.shape[1]}x{image.shape[0]} (width x height)",
                hint=hint,
            )
        stack[index] = image
    assert stack is not None
    return stack


def check_frame_size(
    subject: str, width: int, height: int, size: tuple[int, int] | None, hint: str
) -> None:
    """Raise unless ``width x height`` is the frames' ``size`` ``(W, H)`` (None: not known).

    Raises:
        DataError: ``<subject> is WxH but the frames are WxH (width x height)``.
    """
    if size is not None and (width, height) != tuple(size):
        raise DataError(
            f"{subject} is {width}x{height} but the frames are {size[0]}x{size[1]} "
            "(width x height)",
            hint=hint,
        )
