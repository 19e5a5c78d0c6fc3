"""Occlusion from the tool masks: in surgery, instruments are in front of the tissue.

The canonical volume's depth order (:mod:`tapkit.engine.inference`) only predicts occlusion
once the optimisation has pulled the instruments into a layer of their own, which a short
CPU-sized run barely does (on the demo at ``preset=fast``, 0-3.5 % of point-frames score
above the 0.99 threshold). The mask provider already says, per frame,
where the instruments are, and that is enough for the two cases that matter:

- a **tissue** point (its query pixel is not on a tool) whose prediction in frame j lies on a
  tool is hidden by that tool;
- a **tool** point whose prediction in frame j is not on any tool is not seen there: it has
  left the view, is behind the other instrument, or the track has lost it (saying "occluded"
  then costs less than a confident wrong position).

Masks are not exact at the edges (a segmenter's, or a prediction a pixel off a thin shaft),
so both tests keep a margin of ``tolerance`` pixels: tissue counts as covered only inside the
tool mask eroded by it, a tool point as seen anywhere within the mask dilated by it. The query
frame itself is never marked (a query is visible where it is given). This only adds occlusion
to the depth-order test; it never removes any.
"""

from __future__ import annotations

import numpy as np

#: The occlusion score given to a point outside the frame (above every tracker's threshold).
OUT_OF_FRAME_SCORE = 2.0


def outside_frame(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """bool [...]: where (x, y) ``xy`` [..., 2] lies more than half a pixel outside a
    ``width`` x ``height`` frame (pixel centres are integers). The trackers' out-of-view rule:
    such a point is occluded (score :data:`OUT_OF_FRAME_SCORE`), as TAP-Vid's ground truth
    marks out-of-view points."""
    x, y = xy[..., 0], xy[..., 1]
    return (x < -0.5) | (x > width - 0.5) | (y < -0.5) | (y > height - 0.5)


def _nearest_pixel(xy: np.ndarray, width: int, height: int) -> tuple[np.ndarray, ...]:
    """(column, row, inside) of the nearest pixel to each (x, y); pixel centres are integers."""
    finite = np.isfinite(xy).all(-1)
    xy = np.where(finite[..., None], xy, -1.0)  # a NaN prediction is off the frame
    col = np.floor(xy[..., 0] + 0.5).astype(np.int64)
    row = np.floor(xy[..., 1] + 0.5).astype(np.int64)
    inside = finite & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    return np.clip(col, 0, width - 1), np.clip(row, 0, height - 1), inside


def _morph(masks: np.ndarray, radius: int, erode: bool) -> np.ndarray:
    """Each frame's mask eroded / dilated by a disc of ``radius`` pixels."""
    if radius <= 0:
        return masks
    import cv2

    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    op = cv2.erode if erode else cv2.dilate
    frames = [op(m.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE) for m in masks]
    return np.stack(frames).astype(bool)


def query_on_tool(query_xy: np.ndarray, query_t: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """bool [N]: the query pixel is on a tool in its own frame (the tracker's own label, from
    the masks, not from any ground truth).

    Args:
        query_xy: float [N, 2] (x, y) pixels.
        query_t: int [N] query frames.
        masks: bool [T, H, W] tool masks.
    """
    _, height, width = masks.shape
    col, row, inside = _nearest_pixel(np.asarray(query_xy, np.float64), width, height)
    return inside & masks[np.asarray(query_t, np.int64), row, col]


def mask_occlusion(
    xy: np.ndarray,
    query_xy: np.ndarray,
    query_t: np.ndarray,
    masks: np.ndarray,
    tolerance: int = 2,
    tools: bool = True,
) -> np.ndarray:
    """Occlusion implied by the tool masks (see the module docstring).

    Args:
        xy: float [N, T, 2] predicted (x, y) pixels in every frame.
        query_xy: float [N, 2] query pixels; query_t: int [N] their frames.
        masks: bool [T, H, W] tool masks at the same resolution as ``xy``.
        tolerance: margin in pixels (erosion for tissue, dilation for tools).
        tools: also mark tool points off every tool (False: tissue points only).

    Returns:
        bool [N, T]: True where the masks say the point is hidden.
    """
    xy = np.asarray(xy, np.float64)
    masks = np.asarray(masks, bool)
    num_frames, height, width = masks.shape
    if xy.ndim != 3 or xy.shape[1] != num_frames:
        raise ValueError(f"tracks {xy.shape} do not match masks of {num_frames} frames")
    query_t = np.asarray(query_t, np.int64)
    tool = query_on_tool(query_xy, query_t, masks)  # [N]
    covered = _morph(masks, tolerance, erode=True)
    near_tool = _morph(masks, tolerance, erode=False)
    col, row, inside = _nearest_pixel(xy, width, height)  # [N, T]
    frames = np.broadcast_to(np.arange(num_frames), col.shape)
    tissue_hidden = inside & covered[frames, row, col]
    tool_unseen = ~(inside & near_tool[frames, row, col])
    hidden = np.where(tool[:, None], tool_unseen & tools, tissue_hidden)
    hidden[np.arange(len(query_t)), query_t] = False
    return hidden
