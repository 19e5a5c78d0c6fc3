"""Line plots of a quantity against a numeric axis (e.g. time, memory, AJ against clip
length: ``benchmarks/bench_scaling.py``), drawn with OpenCV like :mod:`tapkit.viz.plots`.

One panel per quantity, stacked; one line per method in :data:`~tapkit.viz.plots.METHOD_PALETTE`
order, a marker at every measured point, a shared legend. x is linear from 0 to the largest x.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from tapkit.errors import TapkitError
from tapkit.viz.overlay import draw_text, text_size
from tapkit.viz.plots import METHOD_PALETTE
from tapkit.viz.sheet import write_png

_INK = (40, 40, 40)
_GRID = (225, 225, 225)

#: panel title -> method -> [(x, y), ...]
Series = Mapping[str, Mapping[str, Sequence[tuple[float, float]]]]


def _nice_top(value: float) -> float:
    """The smallest of 1, 2, 2.5, 5 x 10^k at or above ``value`` (> 0)."""
    if value <= 0 or not math.isfinite(value):
        return 1.0
    power = 10 ** math.floor(math.log10(value))
    for step in (1, 2, 2.5, 5, 10):
        if step * power >= value * (1 - 1e-9):
            return step * power
    return 10 * power


def _label(value: float) -> str:
    return f"{value:g}" if abs(value) >= 0.01 or value == 0 else f"{value:.1e}"


def render_line_plots(series: Series, x_label: str = "x", title: str | None = None,
                      panel_size: tuple[int, int] = (420, 180)) -> np.ndarray:
    """The plot of :func:`plot_scaling` as an RGB image.

    Args:
        series: panel title -> method -> points (x, y); a method may miss points or panels.
        x_label: the x axis' name (under the last panel).
        title: a line above everything.
        panel_size: (width, height) of one panel's plotting area, pixels.

    Returns:
        uint8 [H, W, 3] RGB.

    Raises:
        TapkitError: no point to draw.
    """
    panels = [name for name, lines in series.items() if any(len(p) for p in lines.values())]
    if not panels:
        raise TapkitError("no point to plot")
    methods: list[str] = []
    for name in panels:
        methods += [m for m in series[name] if m not in methods]
    points = [p for name in panels for line in series[name].values() for p in line]
    x_top = _nice_top(max(x for x, _ in points))
    font, small = 15, 13
    plot_w, plot_h = panel_size
    left, right, top = 64, 24, 10
    legend_w = sum(text_size(m, font)[0] + 40 for m in methods)
    width = max(left + plot_w + right, left + legend_w + right)
    title_h = 2 * font if title else 0
    legend_h = 2 * font
    panel_h = top + font + 8 + plot_h + small + 12
    height = title_h + legend_h + panel_h * len(panels) + small + 12
    image = np.full((height, width, 3), 255, np.uint8)
    if title:
        draw_text(image, title, (left, font // 2), font, _INK)
    x = left
    for index, method in enumerate(methods):
        colour = METHOD_PALETTE[index % len(METHOD_PALETTE)]
        y = title_h + legend_h // 2
        cv2.line(image, (x, y), (x + 16, y), colour, 2, cv2.LINE_AA)
        cv2.circle(image, (x + 8, y), 3, colour, -1, cv2.LINE_AA)
        draw_text(image, method, (x + 22, y - font // 2 - 1), font, _INK)
        x += text_size(method, font)[0] + 40

    for panel, name in enumerate(panels):
        y0 = title_h + legend_h + panel * panel_h + top
        draw_text(image, name, (left, y0), font, _INK)
        axis_top, axis_bottom = y0 + font + 8, y0 + font + 8 + plot_h
        values = [y for line in series[name].values() for _, y in line]
        y_top = _nice_top(max(max(values), 0.0))

        def to_px(px: float, py: float, bottom: int = axis_bottom, top_: int = axis_top,
                  y_top: float = y_top) -> tuple[int, int]:
            u = left + int(round(px / x_top * plot_w))
            v = int(round(bottom - np.clip(py / y_top, 0.0, 1.05) * (bottom - top_)))
            return u, v

        for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
            _, v = to_px(0.0, tick * y_top)
            cv2.line(image, (left, v), (left + plot_w, v), _GRID if tick > 0 else _INK, 1)
            label = _label(tick * y_top)
            draw_text(image, label, (left - 8 - text_size(label, small)[0], v - small // 2 - 1),
                      small, _INK)
        cv2.line(image, (left, axis_top), (left, axis_bottom), _INK, 1)
        for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
            u, _ = to_px(tick * x_top, 0.0)
            cv2.line(image, (u, axis_bottom), (u, axis_bottom + 3), _INK, 1)
            label = _label(tick * x_top)
            draw_text(image, label, (u - text_size(label, small)[0] // 2, axis_bottom + 5),
                      small, _INK)
        for index, method in enumerate(methods):
            line = sorted(series[name].get(method, ()))
            if not line:
                continue
            colour = METHOD_PALETTE[index % len(METHOD_PALETTE)]
            pixels = [to_px(px, py) for px, py in line]
            for a, b in zip(pixels, pixels[1:]):
                cv2.line(image, a, b, colour, 2, cv2.LINE_AA)
            for p in pixels:
                cv2.circle(image, p, 4, colour, -1, cv2.LINE_AA)
    label_w, _ = text_size(x_label, small)
    draw_text(image, x_label, (left + plot_w // 2 - label_w // 2, height - small - 8), small, _INK)
    return image


def plot_scaling(series: Series, path: str | os.PathLike, x_label: str = "frames (T)",
                 title: str | None = None) -> Path:
    """Write :func:`render_line_plots` to a PNG, atomically; its path.

    >>> plot_scaling({"wall time (min)": {"flow_chain": [(40, 1.0), (100, 2.4)]}},
    ...              "scaling.png")  # doctest: +SKIP
    """
    return write_png(path, render_line_plots(series, x_label=x_label, title=title))
