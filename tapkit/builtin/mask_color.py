"""A classical instrument segmenter for surgical video: no weights, a few ms per frame.

Laparoscopic instruments are metal (grey, low saturation) or black plastic; tissue is red,
pink or yellowish. A pixel is a tool candidate when it is

- weakly saturated (HSV saturation below ``max_saturation``),
- not too dark (value above ``min_value``: shadows and the black endoscope border are not
  metal), and
- not red (``r - max(g, b)`` below ``max_redness``: blood-tinted tissue is low-saturation in
  places but always red-dominant).

The candidate map is cleaned morphologically (an opening removes speckle and thin specular
streaks, a closing fills the shaft across highlights and dark grooves), holes are filled,
components smaller than ``min_area_fraction`` of the frame are dropped (isolated specular
highlights on wet tissue pass the colour test but are small), and optionally a temporal median
(majority vote over ``temporal_window`` frames) removes flicker. The work is done at
``work_width`` pixels wide so that the radii mean the same thing at every resolution.

Measured accuracy (IoU of the tool mask, 2026-12-13, defaults of
:class:`~tapkit.builtin.config.ColorMasksConfig`; the defaults were tuned on a coarse grid over
saturation, redness, value, closing radius and minimum area, for the mean of the two first
numbers below):

- real da Vinci frame (``shared/data/real/surgery-frame``, 1920x1080, against the union of both
  instruments' part masks): IoU 0.869;
- synthetic scenes (:mod:`tapkit.synthetic`, 256x256): seeds 0-3 (24 frames, tuning set) mean
  0.946; held out: seeds 4 and 5 0.935 and 0.940, a "hard" scene (smoke, fast tools) 0.941, an
  "easy" one 0.968; the 16-frame seed-0 scene of the tests 0.935.
- A temporal window of 3 lowered the synthetic IoU by 0.01-0.03 (fast tools move more than the
  flicker it removes), so the default stays per-frame.

On the real frame the main error is pale, specular tissue next to the right instrument,
taken for metal. Other failure modes to expect (not measured here): blood-stained or deeply
shadowed instruments, dense smoke, white gauze. A learned segmenter (``mask=sam``) does better
when its weights are available.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from tapkit.builtin.config import ColorMasksConfig, weight_free_description
from tapkit.components.mask import MaskProvider
from tapkit.types import Clip


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill background regions that do not touch the frame border."""
    background = (~mask).astype(np.uint8)
    count, labels = cv2.connectedComponents(background, connectivity=4)
    if count <= 1:
        return mask
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    outside = np.isin(labels, border) & (background > 0)
    return ~outside


def tool_candidates(rgb: np.ndarray, config: ColorMasksConfig) -> np.ndarray:
    """The per-pixel colour test, before any cleaning.

    Args:
        rgb: uint8 [H, W, 3], RGB.
        config: the thresholds.

    Returns:
        bool [H, W], True where the colour looks like an instrument.
    """
    image = rgb.astype(np.float32) / 255.0
    value = image.max(-1)
    saturation = (value - image.min(-1)) / np.maximum(value, 1e-6)
    redness = image[..., 0] - np.maximum(image[..., 1], image[..., 2])
    return (
        (saturation < config.max_saturation)
        & (value > config.min_value)
        & (redness < config.max_redness)
    )


def segment_frame(rgb: np.ndarray, config: ColorMasksConfig) -> np.ndarray:
    """Tool mask of one frame at its own resolution (no temporal filtering).

    Args:
        rgb: uint8 [H, W, 3], RGB.
        config: thresholds, radii (pixels at ``work_width``) and area limit.

    Returns:
        bool [H, W].
    """
    height, width = rgb.shape[:2]
    scale = 1.0
    if config.work_width and width > config.work_width:
        scale = config.work_width / width
        rgb = cv2.resize(
            rgb, (config.work_width, max(1, round(height * scale))), interpolation=cv2.INTER_AREA
        )
    mask = tool_candidates(rgb, config).astype(np.uint8)
    if config.open_radius > 0:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disc(config.open_radius))
    if config.close_radius > 0:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disc(config.close_radius))
    tool = mask > 0
    if config.fill_holes:
        tool = _fill_holes(tool)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(tool.astype(np.uint8), 8)
    min_area = config.min_area_fraction * tool.size
    keep = np.zeros(count, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    if config.border_connected and count > 1:
        x, y = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
        w, h = stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT]
        touches = (x == 0) | (y == 0) | (x + w >= tool.shape[1]) | (y + h >= tool.shape[0])
        keep &= touches
    tool = keep[labels]
    if scale != 1.0:
        tool = cv2.resize(tool.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST)
        tool = tool > 0
    return tool


def temporal_majority(masks: np.ndarray, window: int) -> np.ndarray:
    """Median of binary masks over a centred window of frames (a majority vote).

    Args:
        masks: bool [T, H, W].
        window: frames per vote; 1 (or less) returns ``masks`` unchanged. At the ends of the
            clip the window is cut short.

    Returns:
        bool [T, H, W].
    """
    if window <= 1 or len(masks) <= 1:
        return masks
    half = window // 2
    cumulative = np.concatenate(
        [np.zeros((1,) + masks.shape[1:], np.int32), np.cumsum(masks, axis=0, dtype=np.int32)]
    )
    out = np.empty_like(masks)
    for t in range(len(masks)):
        lo, hi = max(0, t - half), min(len(masks), t + half + 1)
        votes = cumulative[hi] - cumulative[lo]
        out[t] = 2 * votes > hi - lo
    return out


class ColorMasks(MaskProvider):
    """Instrument masks from colour, saturation and shape alone.

    Args:
        config: :class:`~tapkit.builtin.config.ColorMasksConfig`.
        device: unused (OpenCV on the CPU); kept for the common signature.
    """

    def __init__(self, config: ColorMasksConfig, device: str = "cpu") -> None:
        super().__init__(config, device)

    def __call__(self, clip: Clip) -> np.ndarray:
        """Tool masks of every frame.

        Args:
            clip: the clip; only ``clip.frames`` (uint8 [T, H, W, 3]) is used.

        Returns:
            bool [T, H, W], True on instruments.
        """
        frames = np.asarray(clip.frames)
        if len(frames) == 0:
            return np.zeros(frames.shape[:3], bool)
        masks = np.stack([segment_frame(frame, self.config) for frame in frames])
        return temporal_majority(masks, int(self.config.temporal_window))

    def describe(self) -> dict[str, Any]:
        return weight_free_description(self.config)
