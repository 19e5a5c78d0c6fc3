"""Occlusion from the tool masks: tissue under a tool is hidden, tool points off every tool
are unseen (mode "all"), with a margin, never at the query frame; and the tracker's option."""

from __future__ import annotations

import numpy as np
import pytest

from tapkit.engine.occlusion import mask_occlusion, query_on_tool
from tapkit.errors import ConfigError
from tapkit.trackers.config import TTOConfig
from tapkit.trackers.tto import TTOTracker
from tapkit.types import Queries


def _masks(num_frames: int = 3, height: int = 20, width: int = 30) -> np.ndarray:
    """A tool covering columns 10..19 (all rows) in every frame."""
    masks = np.zeros((num_frames, height, width), bool)
    masks[:, :, 10:20] = True
    return masks


def test_tissue_on_a_tool_is_hidden_and_tool_points_stay_visible_on_tools():
    masks = _masks()
    # point 0: tissue at (3, 5) in frame 0, then on the tool (15, 5), then back off it
    # point 1: a tool point at (12, 5) in frame 1, then off the tool (25, 5), then at (18, 5)
    xy = np.array(
        [[[3, 5], [15, 5], [4, 5]], [[25, 5], [12, 5], [18, 5]]], np.float32
    )
    query_xy = np.array([[3, 5], [12, 5]], np.float32)
    query_t = np.array([0, 1])
    assert query_on_tool(query_xy, query_t, masks).tolist() == [False, True]
    tissue_only = mask_occlusion(xy, query_xy, query_t, masks, tolerance=0, tools=False)
    assert tissue_only.tolist() == [[False, True, False], [False, False, False]]
    both = mask_occlusion(xy, query_xy, query_t, masks, tolerance=0, tools=True)
    assert both.tolist() == [[False, True, False], [True, False, False]]


def test_the_margin_and_the_query_frame():
    masks = _masks()
    # tissue 1 px inside the tool edge (column 10): hidden without a margin, not with 2 px
    xy = np.array([[[3, 5], [10, 5], [10, 5]]], np.float32)
    q_xy, q_t = np.array([[3, 5]], np.float32), np.array([0])
    assert mask_occlusion(xy, q_xy, q_t, masks, tolerance=0).tolist() == [[False, True, True]]
    assert mask_occlusion(xy, q_xy, q_t, masks, tolerance=2).tolist() == [[False, False, False]]
    # a tool point 2 px off the tool (column 21) is seen with a 2 px margin, unseen without
    xy = np.array([[[15, 5], [21, 5], [15, 5]]], np.float32)
    q_xy = np.array([[15, 5]], np.float32)
    assert mask_occlusion(xy, q_xy, q_t, masks, 0, tools=True).tolist() == [[False, True, False]]
    assert mask_occlusion(xy, q_xy, q_t, masks, 2, tools=True).tolist() == [[False, False, False]]
    # the query frame is never marked, even where its own test would say so
    xy = np.array([[[15, 5], [15, 5], [15, 5]]], np.float32)
    hidden = mask_occlusion(xy, np.array([[3, 5]], np.float32), np.array([1]), masks, 0)
    assert hidden.tolist() == [[True, False, True]]


def test_out_of_frame_predictions():
    masks = _masks()
    # off the frame: a tool point is unseen; tissue is not "under a tool"
    xy = np.array([[[12, 5], [-40, 5], [12, 5]], [[3, 5], [300, 5], [np.nan, 5]]], np.float32)
    q_xy, q_t = np.array([[12, 5], [3, 5]], np.float32), np.array([0, 0])
    hidden = mask_occlusion(xy, q_xy, q_t, masks, 1, tools=True)
    assert hidden.tolist() == [[False, True, False], [False, False, False]]


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="do not match masks of 3 frames"):
        mask_occlusion(np.zeros((1, 2, 2)), np.zeros((1, 2)), np.zeros(1, int), _masks())


class _Supervision:
    def __init__(self, masks):
        self.masks = masks


def test_tracker_option_adds_mask_occlusion_and_checks_its_input():
    masks = _masks()
    xy = np.array([[[3, 5], [15, 5], [4, 5]]], np.float32)
    queries = Queries(t=np.array([0]), xy=np.array([[3, 5]], np.float32))
    off = TTOTracker(TTOConfig())
    assert not off._mask_occlusion(xy, queries, _Supervision(None)).any()
    tracker = TTOTracker(TTOConfig(mask_occlusion="tissue", mask_occlusion_px=0))
    assert tracker._mask_occlusion(xy, queries, _Supervision(masks)).tolist() == [
        [False, True, False]
    ]
    assert tracker.describe()["mask_occlusion"] == "tissue"
    with pytest.raises(ConfigError, match="needs tool masks"):
        tracker._mask_occlusion(xy, queries, _Supervision(None))
    with pytest.raises(ConfigError, match="(?s)'tisue' is not a mode.*off, tissue, all"):
        TTOTracker(TTOConfig(mask_occlusion="tisue"))
    with pytest.raises(ConfigError, match="mask_occlusion_px=-1"):
        TTOTracker(TTOConfig(mask_occlusion_px=-1))
