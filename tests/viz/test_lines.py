"""tapkit.viz.plot_scaling: one line per method, one panel per quantity, written as a PNG."""

from __future__ import annotations

import numpy as np
import pytest

from tapkit.errors import TapkitError
from tapkit.viz import plot_scaling, render_line_plots
from tapkit.viz.plots import METHOD_PALETTE

SERIES = {
    "wall time (min)": {"flow_chain": [(40, 1.0), (100, 2.5), (200, 5.0)],
                        "surgmotion": [(40, 9.0), (100, 22.0)]},
    "AJ tools (%)": {"flow_chain": [(40, 30.0), (200, 20.0)], "surgmotion": [(40, 18.0)]},
}


def _has_colour(image: np.ndarray, colour: tuple[int, int, int]) -> bool:
    return bool((np.abs(image.astype(int) - np.array(colour)).sum(axis=-1) < 30).any())


def test_every_method_is_drawn_in_its_colour():
    image = render_line_plots(SERIES, x_label="frames (T)", title="scaling")
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    for colour in METHOD_PALETTE[:2]:
        assert _has_colour(image, colour)
    assert not _has_colour(image, METHOD_PALETTE[2])  # only two methods


def test_more_panels_make_a_taller_image():
    one = render_line_plots({"wall time (min)": SERIES["wall time (min)"]})
    two = render_line_plots(SERIES)
    assert two.shape[0] > one.shape[0] and two.shape[1] == one.shape[1]


def test_a_method_with_no_point_in_a_panel_is_left_out_of_it():
    image = render_line_plots({"AJ": {"a": [], "b": [(10, 1.0)]}})
    assert _has_colour(image, METHOD_PALETTE[1])


def test_nothing_to_plot_is_an_error():
    with pytest.raises(TapkitError, match="no point"):
        render_line_plots({"AJ": {"a": []}})


def test_plot_scaling_writes_a_png(tmp_path):
    path = plot_scaling(SERIES, tmp_path / "out" / "scaling.png")
    assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
