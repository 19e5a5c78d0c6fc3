"""Fingerprints: the one way tapkit turns a config, a document or an array into a short key.

Cache folders, generated-data stamps and checkpoints are named by these digests, so their
values are part of the on-disk format: changing how a value is hashed recomputes every cache
built from it.

>>> digest({"b": 1, "a": [1, 2]})
'3813f9409eb0095b'
>>> array_hash(np.zeros((2, 3), np.uint8))[:16]
'86c97e2d05831a1c'
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["array_hash", "digest", "file_fingerprint"]

#: Bytes read at each end of a file for its fingerprint.
_FILE_END_BYTES = 1 << 20


def digest(value: Any, length: int = 16, *, separators: tuple[str, str] | None = None) -> str:
    """SHA-256 hex digest of ``json.dumps(value, sort_keys=True, default=str)``, truncated.

    Args:
        value: anything JSON can hold; other objects are hashed by their ``str``.
        length: hex digits kept (64 for the whole digest).
        separators: passed to ``json.dumps``; the preprocessing cache hashes its key documents
            compactly (``(",", ":")``), and its keys must keep their values.

    Returns:
        ``length`` lowercase hex digits.
    """
    text = json.dumps(value, sort_keys=True, default=str, separators=separators)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def array_hash(array: np.ndarray | None) -> str | None:
    """SHA-256 hex digest (64 digits) of an array's shape, dtype and bytes; None for None.

    Two arrays hash alike exactly when they have the same shape, dtype and values in C order
    (a strided view hashes like its contiguous copy).
    """
    if array is None:
        return None
    array = np.ascontiguousarray(array)
    hasher = hashlib.sha256(f"{array.shape}|{array.dtype}|".encode())
    hasher.update(memoryview(array.reshape(-1).view(np.uint8)))
    return hasher.hexdigest()


def file_fingerprint(path: Path) -> dict[str, Any]:
    """Size and SHA-256 of the first and last MiB of a file (the whole file if under 2 MiB).

    Cheap on multi-GB checkpoints and content-based, so a copy or ``touch`` keeps the cache
    while a different file at the same path does not. A torch checkpoint is a zip whose
    directory, at the end of the file, holds a CRC-32 of every tensor: the last MiB changes
    whenever any weight does.
    """
    size = path.stat().st_size
    hasher = hashlib.sha256(f"{size}|".encode())
    with path.open("rb") as handle:
        hasher.update(handle.read(_FILE_END_BYTES))
        if size > _FILE_END_BYTES:
            handle.seek(max(_FILE_END_BYTES, size - _FILE_END_BYTES))
            hasher.update(handle.read())
    return {"size": size, "sha256_ends": hasher.hexdigest()}
