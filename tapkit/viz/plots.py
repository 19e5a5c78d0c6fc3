"""Per-video metric plots, drawn with OpenCV.

matplotlib is not a tapkit dependency (and is not in the project's environment); a grouped
bar chart needs only axes, bars, a legend and text, which OpenCV and :func:`draw_text` give,
so plots render the same wherever tapkit installs.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from tapkit.errors import TapkitError
from tapkit.viz.overlay import draw_text, text_size
from tapkit.viz.sheet import write_png

log = logging.getLogger(__name__)

#: Tableau 10, RGB: one colour per method, in the order methods first appear.
METHOD_PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
#: How metrics are named on axes (the paper's names).
METRIC_LABELS = {
    "average_jaccard": "AJ",
    "average_pts_within_thresh": "δ_avg",
    "occlusion_accuracy": "OA",
}
_GROUP_ORDER = ("tools", "tissue", "all")
_INK = (40, 40, 40)
_GRID = (225, 225, 225)


def metric_label(metric: str) -> str:
    """The paper's short name of a TAP-Vid metric (``average_jaccard`` -> ``AJ``)."""
    if metric in METRIC_LABELS:
        return METRIC_LABELS[metric]
    for prefix, short in (("jaccard_", "J"), ("pts_within_", "δ")):
        if metric.startswith(prefix):
            return f"{short}<{metric[len(prefix) :]}"
    return metric


def _video_of(row: dict) -> str:
    for key in ("sequence", "video"):
        if key in row:
            return str(row[key])
    raise TapkitError(f"metric row without 'sequence' (or 'video'): {sorted(row)}")


def _ordered(values: Sequence[str]) -> list[str]:
    seen: dict[str, None] = {}
    for value in values:
        seen.setdefault(value, None)
    return list(seen)


def render_per_video_metrics(
    rows: Sequence[dict],
    metric: str = "average_jaccard",
    groups: Sequence[str] | None = None,
    threshold: float | None = None,
    title: str | None = None,
) -> np.ndarray:
    """The plot of :func:`plot_per_video_metrics` as an RGB image.

    Returns:
        uint8 [H, W, 3] RGB.
    """
    rows = [row for row in rows if metric in row]
    if not rows:
        raise TapkitError(f"no row has the metric {metric!r} to plot")
    present = _ordered([str(row.get("group", "all")) for row in rows])
    groups = (
        list(groups)
        if groups is not None
        else (
            [g for g in _GROUP_ORDER if g in present]
            + [g for g in present if g not in _GROUP_ORDER]
        )
    )
    methods = _ordered([str(row["method"]) for row in rows])
    videos = _ordered([_video_of(row) for row in rows])  # as given: a suite keeps its order
    values = {
        (str(row.get("group", "all")), str(row["method"]), _video_of(row)): float(row[metric])
        for row in rows
    }

    font, small = 15, 13
    bar = 14 if len(methods) <= 4 else 10
    slot = len(methods) * bar + 18
    labels = videos + ["mean"]
    label_w = max(text_size(label, small)[0] for label in labels)
    rotate = label_w > slot - 6
    label_h = label_w + 10 if rotate else small + 10
    left, right, top = 64, 24, 12
    plot_h = 220
    width = left + right + slot * len(labels) + slot // 2
    legend_w = sum(text_size(m, font)[0] + 40 for m in methods)
    title_w = text_size(title, font)[0] if title else 0
    width = max(width, legend_w + left + right, title_w + left + right)
    title_h = 2 * font if title else 0
    legend_h = 2 * font
    panel_h = top + font + 8 + plot_h + label_h + 8
    image = np.full((title_h + legend_h + panel_h * len(groups), width, 3), 255, np.uint8)
    if title:
        draw_text(image, title, (left, font // 2), font, _INK)

    x = left
    for index, method in enumerate(methods):
        colour = METHOD_PALETTE[index % len(METHOD_PALETTE)]
        y = title_h + legend_h // 2
        cv2.rectangle(image, (x, y - 6), (x + 14, y + 6), colour, -1)
        draw_text(image, method, (x + 20, y - font // 2 - 1), font, _INK)
        x += text_size(method, font)[0] + 40

    for panel, group in enumerate(groups):
        y0 = title_h + legend_h + panel * panel_h + top
        draw_text(image, f"{metric_label(metric)} — {group}", (left, y0), font, _INK)
        axis_top = y0 + font + 8
        axis_bottom = axis_top + plot_h
        axis_right = left + slot * len(labels) + slot // 2

        def y_of(fraction: float, top_: int = axis_top, bottom_: int = axis_bottom) -> int:
            return int(round(bottom_ - np.clip(fraction, 0.0, 1.0) * (bottom_ - top_)))

        for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
            y = y_of(tick)
            cv2.line(image, (left, y), (axis_right, y), _GRID if tick > 0 else _INK, 1)
            label = f"{int(tick * 100)}%"
            draw_text(
                image,
                label,
                (left - 8 - text_size(label, small)[0], y - small // 2 - 1),
                small,
                _INK,
            )
        cv2.line(image, (left, axis_top), (left, axis_bottom), _INK, 1)
        if threshold is not None:
            y = y_of(threshold)
            for xs in range(left, axis_right, 10):
                cv2.line(image, (xs, y), (min(xs + 5, axis_right), y), (200, 40, 40), 1)

        for slot_index, label in enumerate(labels):
            x0 = left + slot // 2 + slot_index * slot
            for index, method in enumerate(methods):
                if label == "mean":
                    column = [values[k] for k in values if k[0] == group and k[1] == method]
                    column = [v for v in column if math.isfinite(v)]
                    value = float(np.mean(column)) if column else math.nan
                else:
                    value = values.get((group, method, label), math.nan)
                if not math.isfinite(value):
                    continue
                colour = METHOD_PALETTE[index % len(METHOD_PALETTE)]
                xb = x0 + index * bar
                cv2.rectangle(image, (xb, y_of(value)), (xb + bar - 2, axis_bottom), colour, -1)
            # the video's label, centred under its bars (rotated when the names are long)
            centre = x0 + (len(methods) * bar) // 2
            if rotate:
                text_w, _ = text_size(label, small)
                patch = np.full((int(1.5 * small), text_w + 4, 3), 255, np.uint8)
                draw_text(patch, label, (2, 1), small, _INK)
                patch = np.rot90(patch)  # reads bottom to top
                ph, pw = patch.shape[:2]
                px, py = centre - pw // 2, axis_bottom + 6
                image[py : py + ph, px : px + pw] = np.minimum(
                    image[py : py + ph, px : px + pw], patch
                )
            else:
                text_w, _ = text_size(label, small)
                draw_text(image, label, (centre - text_w // 2, axis_bottom + 5), small, _INK)
        if len(labels) > 1:  # separate the mean from the videos
            xs = left + slot // 2 + len(videos) * slot - slot // 8
            for ys in range(axis_top, axis_bottom, 8):
                cv2.line(image, (xs, ys), (xs, min(ys + 4, axis_bottom)), (160, 160, 160), 1)
    return image


def plot_per_video_metrics(
    path_png: str | os.PathLike,
    rows: Sequence[dict],
    metric: str = "average_jaccard",
    groups: Sequence[str] | None = None,
    threshold: float | None = None,
    title: str | None = None,
) -> Path:
    """Write a grouped bar chart of one metric per video and method, one panel per group.

    Args:
        path_png: the PNG to write, atomically.
        rows: one dict per (method, video, group), videos in the order to plot them:
            ``method``, ``sequence`` (or ``video``),
            optionally ``group`` (``tools``, ``tissue``, ``all``; default ``all``), and the
            metric as a fraction in [0, 1]. Rows without the metric are ignored; NaN values
            leave a gap. A last bar group shows each method's mean over the videos.
        metric: which metric to plot, e.g. ``average_jaccard``,
            ``average_pts_within_thresh``, ``occlusion_accuracy``.
        groups: which groups to plot, in order (default: those present, tools first).
        threshold: draw a dashed line at this fraction (e.g. 0.75 for the paper's challenging
            cases).
        title: a line above the plot.

    Returns:
        The PNG path.
    """
    image = render_per_video_metrics(rows, metric, groups, threshold, title)
    path = write_png(path_png, image)
    log.info("plot written: %s", path)
    return path
