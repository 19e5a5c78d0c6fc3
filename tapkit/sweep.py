"""A whole dataset as one Hydra sweep: ``data.sequence=all`` (and ``data.video=all``).

``python -m tapkit -m +method=surgmotion data=surgicalmotion data.root=DIR data.sequence=all``
runs every sequence of the dataset as one multirun: before Hydra parses the command line,
``data.sequence=all`` is rewritten into the explicit sweep ``data.sequence=seq01,seq02,...``
(the sequences with a ``color`` folder under ``DIR/data``, sorted), which every launcher (basic,
joblib, submitit, ray) then spreads over its workers. Hydra's basic sweeper has no notion of
"every value the data source has", and a generated sweep keeps each job's recorded overrides
(``.hydra/overrides.yaml``) naming its sequence, which is what ``tapkit.bench`` matches runs by.
TAP-Vid pickles work the same way with ``data=tapvid data.path=FILE data.video=all``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

from tapkit.errors import ConfigError

__all__ = ["ALL", "expand_all"]

log = logging.getLogger("tapkit")

#: The value that means "every sequence / video of the dataset".
ALL = "all"

#: key to expand -> (the key that locates the dataset, what lists its members).
_EXPANDABLE: dict[str, tuple[str, str]] = {
    "data.sequence": ("data.root", "surgicalmotion"),
    "data.video": ("data.path", "tapvid"),
}


def _lister(kind: str) -> Callable[[str], list[str]]:
    from tapkit.data.load import resolve_path

    if kind == "surgicalmotion":
        from tapkit.data.surgicalmotion import list_sequences

        return lambda where: list_sequences(resolve_path(where))
    from tapkit.data.tapvid import list_tapvid_videos

    return lambda where: [str(v) for v in list_tapvid_videos(resolve_path(where))]


def _value_of(argv: Sequence[str], key: str) -> str | None:
    """The last ``key=value`` (with or without ``+`` / ``++``) on the command line, unquoted."""
    found = None
    for arg in argv:
        name, sep, value = arg.partition("=")
        if sep and name.lstrip("+") == key:
            found = value.strip("'\"")
    return found


def expand_all(argv: Sequence[str]) -> list[str]:
    """``argv`` with ``data.sequence=all`` / ``data.video=all`` replaced by the explicit list.

    Raises:
        ConfigError: ``all`` without ``-m`` (it is a sweep), or without the dataset's location
            on the command line (``data.root=DIR`` / ``data.path=FILE``).
        DataError: the dataset folder or file cannot be listed (naming it), or holds nothing.
    """
    from tapkit.bench.suite import quote_value

    argv = list(argv)
    multirun = any(a in ("-m", "--multirun") for a in argv)
    for index, arg in enumerate(argv):
        name, sep, value = arg.partition("=")
        key = name.lstrip("+")
        if not sep or key not in _EXPANDABLE or value.strip("'\"") != ALL:
            continue
        where_key, kind = _EXPANDABLE[key]
        if not multirun:
            raise ConfigError(
                f"{arg} runs every {key.split('.')[1]} of the dataset: that is a sweep",
                hint=f"add -m (python -m tapkit -m ... {arg}), or name one {key.split('.')[1]}",
            )
        where = _value_of(argv, where_key)
        if not where:
            raise ConfigError(
                f"{arg} needs the dataset's location on the command line",
                hint=f"add {where_key}=... (data={kind} {where_key}=...)",
            )
        names = _lister(kind)(where)
        if not names:
            from tapkit.errors import DataError

            raise DataError(f"{where} holds no {key.split('.')[1]} to sweep over",
                            hint="docs/formats.md describes the dataset layout")
        log.info("%s: %d jobs (%s)", arg, len(names), ", ".join(names[:5]) +
                 (" ..." if len(names) > 5 else ""))
        argv[index] = f"{name}={','.join(quote_value(n) for n in names)}"
    return argv
