"""Loading annotation pickles without running code from them.

A pickle can call any importable function while it loads (``os.system`` included), so tapkit
unpickles only files the user named, and even then through :class:`RestrictedUnpickler`, which
rebuilds numpy arrays and builtin containers and refuses every other global with a
:class:`~tapkit.errors.DataError` that points to the ``.npz`` alternative (docs/formats.md).
"""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.data.files import read_file
from tapkit.errors import DataError

__all__ = ["ALLOWED_GLOBALS", "RestrictedUnpickler", "safe_load_pickle"]

_NUMPY_SAFE = {
    # numpy 1.x module names; numpy 2 keeps them as aliases of numpy._core.
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}
# numpy 2 pickles dtypes as instances of their DType classes (numpy.dtypes.Float32DType ...).
_NUMPY_DTYPE_MODULE = "numpy.dtypes"

_BUILTINS_SAFE = {
    ("builtins", name)
    for name in (
        "dict",
        "list",
        "tuple",
        "set",
        "frozenset",
        "bytearray",
        "bytes",
        "str",
        "int",
        "float",
        "complex",
        "bool",
        "slice",
        "range",
    )
}
# Protocol-2 pickles made by Python 3 spell bytes as _codecs.encode(text, "latin1").
_OTHER_SAFE = {("_codecs", "encode"), ("collections", "OrderedDict")}

#: Every (module, name) the restricted unpickler resolves.
ALLOWED_GLOBALS = frozenset(_NUMPY_SAFE | _BUILTINS_SAFE | _OTHER_SAFE)


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only :data:`ALLOWED_GLOBALS` (numpy arrays, containers).

    Args:
        file: a binary file object.
        source: the file's path, for error messages.
    """

    def __init__(self, file: io.BufferedIOBase, source: str | os.PathLike = "<pickle>") -> None:
        super().__init__(file)
        self.source = str(source)

    def find_class(self, module: str, name: str) -> Any:
        allowed = (module, name) in ALLOWED_GLOBALS or (
            module == _NUMPY_DTYPE_MODULE and name.endswith("DType")
        )
        if not allowed:
            raise DataError(
                f"refusing to load {self.source}: the pickle asks for {module}.{name}, which is "
                "not a numpy array or a builtin container (loading it could run code)",
                hint="convert the annotation to .npz (docs/formats.md shows the keys), or check "
                "where the file came from",
            )
        if module.startswith("numpy.core") and hasattr(np, "_core"):
            # numpy 2 warns on numpy.core; resolve the same object through numpy._core.
            module = "numpy._core" + module[len("numpy.core") :]
        if module == _NUMPY_DTYPE_MODULE:
            import numpy.dtypes as dtypes

            if not isinstance(getattr(dtypes, name, None), type):
                raise DataError(f"refusing to load {self.source}: unknown {module}.{name}")
        return super().find_class(module, name)

    def persistent_load(self, pid: Any) -> Any:
        raise DataError(
            f"refusing to load {self.source}: it uses persistent references (not a plain "
            "annotation pickle)",
            hint="convert the annotation to .npz (docs/formats.md)",
        )


def safe_load_pickle(path: str | os.PathLike) -> Any:
    """Load a pickle of numpy arrays and builtin containers.

    Args:
        path: a ``.pkl`` file the user named (or found under a dataset root the user named).

    Returns:
        The unpickled object.

    Raises:
        DataError: naming the file, if it is missing, damaged, or refers to anything but numpy
            arrays and containers.
    """
    path = Path(path)
    data = read_file(path, "annotation", hint="check the path")
    try:
        return RestrictedUnpickler(io.BytesIO(data), source=path).load()
    except DataError:
        raise
    except Exception as exc:  # any decode failure of a damaged or foreign file
        raise DataError(
            f"cannot unpickle {path}: {type(exc).__name__}: {exc}",
            hint="the file may be truncated or not a pickle; re-download it or convert it "
            "to .npz (docs/formats.md)",
        ) from exc


def load_npz_arrays(path: str | os.PathLike, what: str, hint: str) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` (read without unpickling), as a plain dict.

    Args:
        path: the file.
        what: what the file is, for the error ("TAP-Vid file", "annotation file").
        hint: what to do when it cannot be read.

    Raises:
        DataError: naming the file, when numpy cannot read it (truncated, not an npz, or
            holding object arrays, which would need pickle).
    """
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    except Exception as exc:
        raise DataError(f"cannot read {what} {path}: {type(exc).__name__}: {exc}",
                        hint=hint) from exc
