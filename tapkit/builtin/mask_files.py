"""Tool masks from files: the clip's own masks, or a folder of one image per frame.

``mask=files`` is the provider for datasets that ship masks (the SurgicalMotion layout's
``mask/`` folder, read with the data) and for masks made elsewhere (``mask.path=<folder>``).
A folder is read in sorted file-name order, one mask per frame; a pixel is a tool where its
value exceeds ``threshold`` (RGB masks are summed over channels first, as FORMATS.md says).

The folder is read with :func:`tapkit.data.masks.read_masks` (masks matched to frames by
name, else in sorted order; a wrong count or size is a :class:`~tapkit.errors.DataError`). A
small private cv2 reader remains as a fallback for an install without :mod:`tapkit.data`.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tapkit.builtin.config import FileMasksConfig
from tapkit.components.mask import MaskProvider
from tapkit.errors import DataError
from tapkit.types import Clip

log = logging.getLogger(__name__)

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_NO_MASKS_HINT = (
    "pass data.masks=<folder> (one mask image per frame), or use mask=color / mask=none"
)


def _mask_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)


def _read_folder(
    folder: Path, threshold: int, num_frames: int, size: tuple[int, int]
) -> np.ndarray:
    """Private cv2 reader: bool [T, H, W] from a folder of mask images.

    Args:
        folder: the mask folder, one image per frame in sorted name order.
        threshold: a pixel (summed over channels) above this is a tool.
        num_frames: T, the clip's frame count; the folder must hold exactly this many.
        size: (H, W) of the frames; masks of another size are resized (nearest).
    """
    files = _mask_files(folder)
    if len(files) != num_frames:
        raise DataError(
            f"mask folder {folder} holds {len(files)} mask images but the clip has "
            f"{num_frames} frames",
            hint="give one mask per frame, named so that they sort in frame order",
        )
    height, width = size
    masks = np.zeros((num_frames, height, width), bool)
    for t, path in enumerate(files):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise DataError(f"cannot read mask image {path}", hint="is it a valid image file?")
        value = image.astype(np.int64)
        if value.ndim == 3:
            value = value[..., :3].sum(-1)
        tool = value > threshold
        if tool.shape != (height, width):
            tool = cv2.resize(
                tool.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST
            ).astype(bool)
        masks[t] = tool
    return masks


def _folder_fingerprint(folder: Path) -> str:
    """Names, sizes and modification times of the mask files: changes when the masks do."""
    digest = hashlib.sha256()
    if folder.is_dir():
        for path in _mask_files(folder):
            stat = path.stat()
            digest.update(f"{path.name}:{stat.st_size}:{stat.st_mtime_ns};".encode())
    return digest.hexdigest()[:16]


class FileMasks(MaskProvider):
    """Masks given with the data, or read from ``config.path``.

    Args:
        config: :class:`~tapkit.builtin.config.FileMasksConfig`.
        device: unused; kept for the common signature.
    """

    def __init__(self, config: FileMasksConfig, device: str = "cpu") -> None:
        super().__init__(config, device)

    def __call__(self, clip: Clip) -> np.ndarray:
        """Tool masks of every frame.

        Args:
            clip: the clip; ``clip.masks`` (bool [T, H, W]) is used when ``config.path`` is
                unset.

        Returns:
            bool [T, H, W], True on instruments.

        Raises:
            DataError: no masks at all (no ``config.path`` and no ``clip.masks``), a missing
                folder, a wrong number of mask files, or clip masks of the wrong shape.
        """
        shape = clip.frames.shape[:3]
        if self.config.path is not None:
            folder = Path(self.config.path).expanduser()
            if not folder.is_dir():
                raise DataError(f"mask=files: mask folder {folder} does not exist", _NO_MASKS_HINT)
            masks = self._read(folder, clip)
        elif clip.masks is not None:
            masks = np.asarray(clip.masks)
            if masks.dtype != bool:
                masks = masks > self.config.threshold
        else:
            raise DataError(
                f"mask=files: the clip {clip.name!r} ({clip.source or 'no source'}) has no "
                "tool masks and mask.path is not set",
                _NO_MASKS_HINT,
            )
        if masks.shape != shape:
            raise DataError(
                f"mask=files: masks have shape {masks.shape} but the frames are {shape}",
                hint="give one mask per frame at the frame size",
            )
        return masks.astype(bool, copy=False)

    def _read(self, folder: Path, clip: Clip) -> np.ndarray:
        try:  # the shared reader of tapkit.data (stem matching, clear errors)
            from tapkit.data.masks import read_masks
        except ImportError:  # pragma: no cover - only before tapkit.data existed
            return _read_folder(
                folder, self.config.threshold, clip.num_frames, clip.frames.shape[1:3]
            )
        return read_masks(
            folder,
            num_frames=clip.num_frames,
            size=(clip.width, clip.height),
            threshold=self.config.threshold,
        )

    def describe(self) -> dict[str, Any]:
        info: dict[str, Any] = {"name": self.config.name, "threshold": self.config.threshold,
                                "checkpoint": "none"}
        if self.config.path is not None:
            folder = Path(self.config.path).expanduser()
            info["path"] = str(folder)
            # Part of the preprocessing cache key: edited mask files must invalidate it.
            info["fingerprint"] = _folder_fingerprint(folder)
        else:
            info["source"] = "clip"
        return info
