"""Atomic file writes: a reader never sees half a file, and a failed write leaves nothing.

Each write goes to a temporary file in the destination's own folder (so that the final
``os.replace`` is a rename on one file system, which POSIX makes atomic), is flushed and
fsync'ed (unless ``durable=False``), and only then replaces the destination. On any failure the temporary file is removed
and the destination is left as it was (absent, or its previous content). The destination gets
the permissions of a newly created file (``0o666`` less the umask), not the owner-only ``0600``
that :func:`tempfile.mkstemp` gives the temporary file.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from tapkit.errors import DataError

__all__ = ["atomic_open", "atomic_path", "atomic_write_bytes", "atomic_write_text"]

# Errors that mean "no room", where the hint should say so.
_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG}


def _write_error(path: Path, exc: OSError) -> DataError:
    if exc.errno in _DISK_FULL:
        return DataError(
            f"could not write {path}: {exc.strerror or exc} (the disk may be full)",
            hint=f"free space on the disk holding {path.parent} or write the run elsewhere "
            "(hydra.run.dir=...)",
        )
    return DataError(
        f"could not write {path}: {exc.strerror or exc} (the disk may be full or the folder "
        "not writable)",
        hint=f"check that {path.parent} exists, is writable and has free space",
    )


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, durable: bool = True) -> Iterator[Path]:
    """A temporary file name that replaces ``path`` when the ``with`` block succeeds.

    For writers that take a file name rather than a handle (OpenCV's ``VideoWriter``, an
    ``ffmpeg`` process): the temporary file, already created and empty, lies in ``path``'s folder
    and ends with ``path``'s suffix (OpenCV picks the container by it), as
    ``.<stem>.tmp-<random><suffix>``.

    Args:
        path: the destination; its folder is created if missing.
        durable: fsync the file and its folder (the default). ``False`` for many small files
            whose torn copies are found and recomputed after a power cut anyway (the
            preprocessing cache): the rename stays atomic, only the fsyncs are skipped.

    Yields:
        The temporary file's path.

    Raises:
        DataError: on any OSError (disk full, permission, missing folder), naming ``path``.
            No temporary file is left and ``path`` is untouched.
    """
    path = Path(path)
    with _replacing(path, f".{path.stem}.tmp-", path.suffix, durable) as tmp:
        yield tmp


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", *, durable: bool = True) -> Iterator[IO]:
    """Open a temporary file that replaces ``path`` when the ``with`` block succeeds.

    Args:
        path: the destination; its folder is created if missing.
        mode: ``"wb"`` or ``"w"`` (text, UTF-8).
        durable: as in :func:`atomic_path`.

    Yields:
        The open temporary file.

    Raises:
        DataError: on any OSError (disk full, permission, missing folder), naming ``path``.
            No temporary file is left and ``path`` is untouched.

    Example:
        >>> import tempfile, pathlib
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "note.txt"
        >>> with atomic_open(target, "w") as f:
        ...     _ = f.write("hello")
        >>> target.read_text()
        'hello'
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open supports mode 'wb' or 'w', got {mode!r}")
    path = Path(path)
    encoding = None if "b" in mode else "utf-8"
    with _replacing(path, f".{path.name}.", ".tmp", durable) as tmp, open(
        tmp, mode, encoding=encoding
    ) as handle:
        yield handle


@contextlib.contextmanager
def _replacing(path: Path, prefix: str, suffix: str, durable: bool) -> Iterator[Path]:
    """The one write-then-rename behind :func:`atomic_path` and :func:`atomic_open`.

    Yields the name of a new empty temporary file ``<prefix><random><suffix>`` in ``path``'s
    folder; after the block, gives it the normal new-file mode, fsyncs it (``durable``) and
    renames it over ``path``. Any OSError becomes a DataError; on any failure the temporary
    file is removed.
    """
    tmp: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=path.parent)
        os.close(fd)
        tmp = Path(name)
        yield tmp
        os.chmod(tmp, _new_file_mode())
        if durable:
            fd = os.open(tmp, os.O_WRONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
        tmp = None
        if durable:
            _fsync_folder(path.parent)
    except OSError as exc:
        raise _write_error(path, exc) from exc
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def _new_file_mode() -> int:
    """``0o666`` less the process umask: what ``open(path, "w")`` would create."""
    return 0o666 & ~_current_umask()


def _current_umask() -> int:
    # Linux reports the umask without changing it; elsewhere it can only be read by setting
    # it, which is set straight back (a brief window in which another thread could create a
    # file with the placeholder mask).
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0o077)
    os.umask(umask)
    return umask


def _fsync_folder(folder: Path) -> None:
    # Makes the rename itself durable; not possible on every platform, so best effort.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, durable: bool = True) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, "wb", durable=durable) as handle:
        handle.write(data)


def atomic_write_text(path: str | os.PathLike, text: str, *, durable: bool = True) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, "w", durable=durable) as handle:
        handle.write(text)
