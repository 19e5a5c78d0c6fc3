"""Carrying box prompts through a video: the logic of ``mask=sam``, free of any model.

Boxes are ``[x0, y0, x1, y1]`` float pixel coordinates of the frame, ``x1``/``y1`` the last
pixel covered (inclusive), as SAM's and MedSAM's tools derive boxes from masks.

Frame by frame: the frame is segmented with one box prompt per object; each object's box for
the next frame is the bounding box of what was found, widened by a margin for the motion
between frames. An object whose mask comes back (nearly) empty is lost; then the frame is
re-seeded from a weight-free segmenter, whose components that the carried objects' masks do
not (mostly) cover are prompted as new objects.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np


class BoxPredictor(Protocol):
    """What the carrying needs of a promptable segmenter."""

    def set_image(self, image: np.ndarray) -> None:
        """Encode one frame, uint8 [H, W, 3] RGB (the expensive step, once per frame)."""

    def predict(self, boxes: np.ndarray) -> np.ndarray:
        """bool [K, H, W]: one mask per box of ``boxes`` (float [K, 4]) on the current frame."""


def components(mask: np.ndarray, min_area: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The connected components of at least ``min_area`` pixels, largest first.

    Args:
        mask: bool [H, W].
        min_area: smallest component kept, pixels.

    Returns:
        (box float32 [4] ``[x0, y0, x1, y1]`` with inclusive pixel indices, bool [H, W]
        component mask) pairs.
    """
    count, labels, stats, _ = cv2.connectedComponentsWithStats(
        np.asarray(mask, np.uint8), connectivity=8
    )
    rows = []
    for label in range(1, count):
        x, y, w, h, area = stats[label]
        if area >= max(min_area, 1):
            box = np.array([x, y, x + w - 1, y + h - 1], np.float32)
            rows.append((area, label, box))
    rows.sort(key=lambda row: -row[0])
    return [(box, labels == label) for _, label, box in rows]


def boxes_from_mask(mask: np.ndarray, min_area: float) -> np.ndarray:
    """float32 [K, 4]: one box per connected component of at least ``min_area`` pixels,
    largest first, ``[x0, y0, x1, y1]`` (inclusive pixel indices)."""
    boxes = [box for box, _ in components(mask, min_area)]
    return np.stack(boxes) if boxes else np.zeros((0, 4), np.float32)


def object_box(mask: np.ndarray, min_area: float) -> np.ndarray | None:
    """The box around the components of ``mask`` of at least ``min_area`` pixels (an object
    may show in pieces, e.g. a shaft cut by a highlight); ``None`` when there are none."""
    boxes = boxes_from_mask(mask, min_area)
    if len(boxes) == 0:
        return None
    return np.concatenate([boxes[:, :2].min(0), boxes[:, 2:].max(0)]).astype(np.float32)


def widen(boxes: np.ndarray, margin: float, height: int, width: int) -> np.ndarray:
    """Boxes grown by ``margin`` pixels on each side, clipped to the frame. float32 [K, 4]."""
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4).copy()
    boxes[:, :2] -= margin
    boxes[:, 2:] += margin
    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, width - 1)
    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, height - 1)
    return boxes


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float [Ka, Kb]: intersection over union of inclusive pixel boxes."""
    a = np.asarray(a, np.float64).reshape(-1, 1, 4)
    b = np.asarray(b, np.float64).reshape(1, -1, 4)
    w = (np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]) + 1).clip(0)
    h = (np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]) + 1).clip(0)
    inter = w * h

    def area(x):
        return (x[..., 2] - x[..., 0] + 1) * (x[..., 3] - x[..., 1] + 1)

    return inter / np.maximum(area(a) + area(b) - inter, 1e-9)


def drop_duplicates(boxes: np.ndarray, threshold: float = 0.7) -> np.ndarray:
    """Keep the first of boxes overlapping by more than ``threshold`` IoU (two prompts that
    converged on one object)."""
    kept: list[np.ndarray] = []
    for box in np.asarray(boxes, np.float32).reshape(-1, 4):
        if not kept or box_iou(box, np.stack(kept)).max() <= threshold:
            kept.append(box)
    return np.stack(kept) if kept else np.zeros((0, 4), np.float32)


@dataclass
class CarryOptions:
    """How boxes are carried (the matching ``mask=sam`` options).

    Attributes:
        margin: pixels added on each side of a carried box.
        min_area: an object with fewer pixels than this is lost.
        reseed: re-seed from the seed masks when an object is lost or none is carried.
        reseed_every: also re-seed every this many frames, for objects entering the view
            (0: only on a loss).
        max_objects: at most this many boxes per frame.
        covered_fraction: a seed component this much covered by the carried objects' masks
            is one of them, not a new object.
    """

    margin: float = 8.0
    min_area: float = 1.0
    reseed: bool = True
    reseed_every: int = 0
    max_objects: int = 8
    covered_fraction: float = 0.5


@dataclass
class CarryResult:
    """Masks and the prompts that produced them.

    Attributes:
        masks: bool [T, H, W], the union of the objects' masks per frame.
        prompts: per frame, float32 [K_t, 4], every box prompted on that frame (carried ones
            first, then re-seeded ones).
        reseeded: per frame, how many of the prompts came from the seed masks.
    """

    masks: np.ndarray
    prompts: list[np.ndarray] = field(default_factory=list)
    reseeded: list[int] = field(default_factory=list)


def carry_boxes(
    frames: np.ndarray,
    first_boxes: np.ndarray,
    predictor: BoxPredictor,
    seed_mask: Callable[[int], np.ndarray] | None,
    options: CarryOptions,
) -> CarryResult:
    """Segment every frame, prompting each with the boxes carried from the previous one.

    Args:
        frames: uint8 [T, H, W, 3], RGB.
        first_boxes: float [K, 4], the prompts of frame 0 (may be empty: then frame 0 is
            seeded, if ``options.reseed``).
        predictor: the segmenter (:class:`BoxPredictor`).
        seed_mask: ``t -> bool [H, W]``, a weight-free tool mask of frame t for re-seeding;
            called only when needed. ``None`` disables re-seeding.
        options: margins, areas and limits.

    Returns:
        :class:`CarryResult`.
    """
    num_frames, height, width = frames.shape[:3]
    masks = np.zeros((num_frames, height, width), bool)
    result = CarryResult(masks=masks)
    boxes = np.asarray(first_boxes, np.float32).reshape(-1, 4)[: options.max_objects]
    for t in range(num_frames):
        predictor.set_image(frames[t])
        found_masks, found_boxes, prompts = [], [], [boxes]
        lost = 0
        if len(boxes):
            for mask in predictor.predict(boxes):
                box = object_box(mask, options.min_area)
                if box is None:
                    lost += 1
                    continue
                found_masks.append(mask)
                found_boxes.append(box)
        reseeded = 0
        periodic = options.reseed_every > 0 and t > 0 and t % options.reseed_every == 0
        if options.reseed and seed_mask is not None and (lost or not found_boxes or periodic):
            covered = np.logical_or.reduce(found_masks) if found_masks else None
            seeds = [
                box
                for box, component in components(np.asarray(seed_mask(t), bool), options.min_area)
                if covered is None or covered[component].mean() < options.covered_fraction
            ]
            seeds = np.asarray(seeds, np.float32).reshape(-1, 4)
            seeds = seeds[: max(0, options.max_objects - len(found_boxes))]
            if len(seeds):
                prompts.append(seeds)
                reseeded = len(seeds)
                for mask in predictor.predict(seeds):
                    box = object_box(mask, options.min_area)
                    if box is not None:
                        found_masks.append(mask)
                        found_boxes.append(box)
        if found_masks:
            masks[t] = np.logical_or.reduce(found_masks)
        result.prompts.append(np.concatenate(prompts).reshape(-1, 4))
        result.reseeded.append(reseeded)
        boxes = drop_duplicates(
            widen(np.asarray(found_boxes).reshape(-1, 4), options.margin, height, width)
        )
    return result
