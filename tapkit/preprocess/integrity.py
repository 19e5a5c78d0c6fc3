"""A damaged preprocessing cache heals instead of crashing every rerun.

Cache files are written atomically, but a power cut (files are not fsync'ed), a full disk
under another program or a bad copy can still leave one truncated or altered. Two lines of
defence:

- before a stage skips a file because it exists, :func:`usable` checks its structure (an npz's
  zip directory and that every member lies inside the file; an npy's header against its size:
  cheap, no data read). A damaged file is deleted with a warning naming it, and the stage
  computes it again in the same run;
- every read of a cache file goes through :func:`reading`: damage the structure check cannot
  see (a flipped byte fails the zip CRC when the member is read) deletes the file and stops
  the run with a :class:`~tapkit.errors.DataError` naming it; the rerun recomputes it.
"""

from __future__ import annotations

import contextlib
import logging
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from tapkit.errors import DataError

log = logging.getLogger(__name__)

#: What reading a damaged npz / npy raises.
READ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zipfile.LargeZipFile)


def damage(path: Path) -> str | None:
    """Why the cache file at ``path`` is damaged, or None when its structure is whole."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size == 0:
            return "empty file"
        if path.suffix == ".npy":
            return _npy_damage(path, size)
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            if not members:
                return "no arrays in it"
            for info in members:
                # The local header (30 bytes + name + extra) and the data must lie in the file.
                end = info.header_offset + 30 + len(info.filename) + info.compress_size
                if end > size:
                    return f"{info.filename} runs past the end of the file"
    except READ_ERRORS as error:
        return f"{type(error).__name__}: {error}"
    return None


def _npy_damage(path: Path, size: int) -> str | None:
    with open(path, "rb") as handle:
        version = np.lib.format.read_magic(handle)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, _, dtype = read_header(handle)
        expected = handle.tell() + int(np.prod(shape)) * dtype.itemsize
    if size < expected:
        return f"{size} bytes, the header says {expected}"
    return None


def usable(path: Path) -> bool:
    """Whether ``path`` exists and is whole; a damaged file is deleted (with a warning naming
    it), so the caller computes it again."""
    path = Path(path)
    if not path.is_file():
        return False
    reason = damage(path)
    if reason is None:
        return True
    log.warning("damaged preprocessing cache file %s (%s): recomputing it", path, reason)
    with contextlib.suppress(OSError):
        path.unlink()
    return False


@contextlib.contextmanager
def reading(path: Path) -> Iterator[None]:
    """Turn a failed read of the cache file ``path`` into a DataError naming it, after
    deleting the file so that the rerun recomputes it."""
    try:
        yield
    except READ_ERRORS as error:
        if isinstance(error, OSError) and not Path(path).is_file():
            raise  # missing, not damaged: a bug in the caller, not the cache
        with contextlib.suppress(OSError):
            Path(path).unlink()
        raise DataError(
            f"the preprocessing cache file {path} is damaged ({type(error).__name__}: "
            f"{error}); it was deleted",
            hint="rerun the same command: the missing entry is computed again",
        ) from None
