"""Query sources: a file, a regular grid, or a clip's annotation.

Query files are in pixels of the *input* frames, TAP-Vid order: ``[N, 3]`` rows of
``(t, y, x)``, or ``[N, 4]`` with a 4th column ``group`` (1 tool, 0 tissue, -1 unknown);
``.npy``, or ``.txt`` / ``.csv`` with whitespace- or comma-separated columns (``#`` starts a
comment). A query must lie inside the frame -- ``x`` in ``[-0.5, W - 0.5]`` and ``y`` in
``[-0.5, H - 0.5]``, the frame's extent with the origin at the top-left pixel centre -- and at
a frame ``t`` in ``[0, T)``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tapkit.data.grid import point_grid
from tapkit.errors import DataError
from tapkit.types import TISSUE, TOOL, UNKNOWN, Clip, Queries

__all__ = [
    "annotation_queries",
    "grid_queries",
    "read_queries",
    "validate_queries",
]

_GROUPS = (TOOL, TISSUE, UNKNOWN)


def validate_queries(
    queries: Queries,
    num_frames: int,
    size: tuple[int, int],
    source: str = "queries",
    hint: str | None = None,
) -> Queries:
    """Check that every query is at a frame of the clip and inside the frame.

    Args:
        queries: the queries, in pixels of the frames of size ``size``.
        num_frames: T.
        size: ``(W, H)``.
        source: where they came from, for the message.
        hint: what to do about a query outside the frame, if the query-file advice does not
            fit the source.

    Returns:
        ``queries`` unchanged.

    Raises:
        DataError: naming ``source``, the first bad index and its value.

    Example:
        >>> q = Queries(t=[0, 9], xy=[[1.0, 2.0], [3.0, 4.0]])
        >>> validate_queries(q, num_frames=5, size=(8, 8))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        tapkit.errors.DataError: queries: query 1 is at frame t=9, outside [0, 5) ...
    """
    width, height = size
    if len(queries) == 0:
        raise DataError(f"{source}: no query points", hint="give at least one point to track")
    bad_t = np.flatnonzero((queries.t < 0) | (queries.t >= num_frames))
    if bad_t.size:
        i = int(bad_t[0])
        raise DataError(
            f"{source}: query {i} is at frame t={int(queries.t[i])}, outside [0, {num_frames}) "
            f"({bad_t.size} such queries)",
            hint="query frames count from 0; with max_frames or stride, count the kept frames",
        )
    x, y = queries.xy[:, 0], queries.xy[:, 1]
    inside = (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)
    bad_xy = np.flatnonzero(~inside)  # NaN fails every comparison: reported here too
    if bad_xy.size:
        i = int(bad_xy[0])
        raise DataError(
            f"{source}: query {i} at (x={float(x[i]):.6g}, y={float(y[i]):.6g}) is outside the "
            f"{width}x{height} frame ({bad_xy.size} such queries)",
            hint=hint
            or "query files are (t, y, x) in pixels of the input frames; check the column "
            "order and the resolution they were made at",
        )
    bad_group = np.flatnonzero(~np.isin(queries.group, _GROUPS))
    if bad_group.size:
        i = int(bad_group[0])
        raise DataError(
            f"{source}: query {i} has group {int(queries.group[i])}; expected 1 (tool), "
            "0 (tissue) or -1 (unknown)",
            hint="the 4th column of a query file is the group",
        )
    return queries


def _load_npy(path: Path) -> np.ndarray:
    """``np.load`` of a query ``.npy``, any failure on damaged bytes as a DataError naming it."""
    try:
        return np.load(path, allow_pickle=False)
    except OSError:
        raise
    except Exception as exc:
        # A damaged header is parsed as a Python literal: besides ValueError it can raise
        # tokenize.TokenError, SyntaxError, MemoryError, RecursionError, EOFError, ...
        raise DataError(
            f"cannot read query file {path}: not a valid .npy file ({type(exc).__name__}: {exc})",
            hint="re-save it with numpy.save, or give a text file of (t, y, x) rows",
        ) from exc


def read_queries(
    path: str | os.PathLike,
    num_frames: int | None = None,
    size: tuple[int, int] | None = None,
) -> Queries:
    """Read a query file (module doc) and validate it against the clip.

    Args:
        path: ``.npy``, ``.txt`` or ``.csv`` with ``[N, 3]`` (t, y, x) or ``[N, 4]`` (+ group).
        num_frames: T of the clip (validation skipped if None, with ``size``).
        size: ``(W, H)`` of the input frames.

    Returns:
        The queries.

    Raises:
        DataError: naming the file: missing, unreadable, wrong shape, non-integer ``t``,
            out-of-range values (naming the index and value).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(
            f"query file {path} does not exist",
            hint="give a .npy of (t, y, x) rows, or leave data.queries=null for a grid",
        )
    try:
        if path.suffix.lower() == ".npy":
            array = _load_npy(path)
        else:
            rows = []
            for line in path.read_text().splitlines():
                line = line.split("#", 1)[0].replace(",", " ").strip()
                if line:
                    rows.append([float(v) for v in line.split()])
            lengths = {len(r) for r in rows}
            if len(lengths) > 1:
                raise ValueError(f"rows have different numbers of columns: {sorted(lengths)}")
            array = np.asarray(rows, dtype=np.float64).reshape(-1, lengths.pop() if rows else 3)
    except (OSError, ValueError) as exc:
        raise DataError(
            f"cannot read query file {path}: {exc}",
            hint="a query file is a .npy or text file of (t, y, x) rows",
        ) from exc
    array = np.asarray(array)
    if array.ndim != 2 or array.shape[1] not in (3, 4) or array.dtype.kind not in "iuf":
        raise DataError(
            f"query file {path} holds an array of shape {array.shape} ({array.dtype}); "
            "expected [N, 3] (t, y, x) or [N, 4] (t, y, x, group)",
            hint="stack the points as rows of (t, y, x)",
        )
    array = array.astype(np.float64)
    t = array[:, 0]
    # Beyond 2**31 a "frame index" is not one (and would wrap around in int64).
    bad = np.flatnonzero(~np.isfinite(t) | (np.abs(t - np.rint(t)) > 1e-6) | (np.abs(t) > 2**31))
    if bad.size:
        i = int(bad[0])
        raise DataError(
            f"query file {path}: query {i} has frame t={float(t[i]):g}, not an integer frame index",
            hint="the first column is the frame index (t, y, x order)",
        )
    group = None
    if array.shape[1] == 4:
        g = array[:, 3]
        bad = np.flatnonzero(~np.isin(g, _GROUPS))
        if bad.size:
            i = int(bad[0])
            raise DataError(
                f"query file {path}: query {i} has group {float(g[i]):g}; expected 1, 0 or -1",
                hint="the 4th column is the group: 1 tool, 0 tissue, -1 unknown",
            )
        group = g.astype(np.int8)
    with np.errstate(over="ignore"):  # beyond float32: inf, refused as outside the frame
        queries = Queries.from_tyx(array[:, :3], group=group)
    if num_frames is not None and size is not None:
        validate_queries(queries, num_frames, size, source=f"query file {path}")
    return queries


def _grid_line(length: int, step: float, margin: float) -> np.ndarray:
    """Grid positions along one axis of ``length`` pixels, centred (module doc of grid)."""
    last = length - 1 - margin
    positions = np.arange(margin, last + 1e-9, step, dtype=np.float64)
    if positions.size:
        positions += np.floor((last - positions[-1]) / 2.0)
    return positions


def grid_queries(
    size: tuple[int, int] | Clip,
    step: float = 16,
    t: int = 0,
    margin: float | None = None,
    masks: np.ndarray | None = None,
) -> Queries:
    """A regular grid of queries at frame ``t``.

    Args:
        size: ``(W, H)`` of the frames, or a :class:`~tapkit.types.Clip` (its size, and its
            masks unless ``masks`` is given).
        step: grid spacing in pixels.
        t: the query frame.
        margin: least distance of a grid point from the first and last pixel centres; None:
            ``step / 2``. The grid is then centred (by a whole number of pixels) so that both
            borders keep about the same margin.
        masks: optional bool ``[T, H, W]`` tool masks; if given, each point's group is tool
            where ``masks[t]`` is True at its (nearest) pixel and tissue elsewhere; if None,
            unknown.

    Returns:
        Queries, row-major (y, then x).

    Raises:
        DataError: if ``step`` is not positive or the grid has no point.

    Example:
        >>> q = grid_queries((32, 16), step=8)
        >>> len(q), q.xy[0].tolist(), q.xy[-1].tolist()
        (3, [7.0, 7.0], [23.0, 7.0])
    """
    if isinstance(size, Clip):
        if masks is None:
            masks = size.masks
        size = (size.width, size.height)
    width, height = size
    if not step or step <= 0:
        raise DataError(f"grid step must be positive, got {step}", hint="e.g. data.grid_step=16")
    if margin is None:
        margin = step / 2.0
    xs = _grid_line(width, step, margin)
    ys = _grid_line(height, step, margin)
    if xs.size == 0 or ys.size == 0:
        raise DataError(
            f"a grid with step {step} and margin {margin} has no point in a {width}x{height} frame",
            hint="use a smaller data.grid_step or margin",
        )
    xy = point_grid(xs, ys).reshape(-1, 2)
    group = None
    if masks is not None:
        if not 0 <= t < len(masks):
            raise DataError(f"grid frame t={t} is outside [0, {len(masks)})")
        col = np.clip(np.rint(xy[:, 0]).astype(int), 0, width - 1)
        row = np.clip(np.rint(xy[:, 1]).astype(int), 0, height - 1)
        group = np.where(masks[t][row, col], TOOL, TISSUE).astype(np.int8)
    return Queries(t=np.full(len(xy), int(t)), xy=xy, group=group)


def annotation_queries(clip: Clip) -> Queries:
    """The queries of a clip's ground truth.

    Raises:
        DataError: if the clip has no ground truth.
    """
    if clip.truth is None:
        raise DataError(
            f"clip {clip.name} ({clip.source}) has no annotation to take queries from",
            hint="give data.queries=<file.npy> or use a grid",
        )
    return clip.truth.queries
