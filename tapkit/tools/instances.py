"""Instrument instances in binary tool masks, with identities kept from frame to frame.

Masks are the union of all instruments; an instance is a connected component. Identity is
kept by matching each instance's *predicted* mask (its last mask moved by its estimated
motion) to the next frame's components: overlap first, then, for what is left, the nearest
centroid of similar area (a fast instrument can jump past its own width between frames, so
overlap alone would lose it). When two instruments cross they touch and form one component;
its pixels are split between them by distance to their predicted masks, so both identities
survive the crossing.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np


def components(mask: np.ndarray, min_area: int) -> list[np.ndarray]:
    """Connected components (8-connected) of a bool [H, W] mask with at least min_area pixels,
    as bool [H, W] masks, largest first."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    order = [i for i in range(1, count) if stats[i, cv2.CC_STAT_AREA] >= min_area]
    order.sort(key=lambda i: -stats[i, cv2.CC_STAT_AREA])
    return [labels == i for i in order]


def _centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.array([np.nan, np.nan])
    return np.array([xs.mean(), ys.mean()])


def match_instances(
    predicted: dict[int, np.ndarray],
    comps: list[np.ndarray],
    min_overlap: float,
    max_jump: float,
) -> tuple[dict[int, np.ndarray], list[np.ndarray]]:
    """Assign the next frame's components to the instances alive now.

    Args:
        predicted: instance id -> bool [H, W], its mask moved to the next frame by its motion.
        comps: the next frame's components (:func:`components`).
        min_overlap: share of an instance's predicted (in-frame) mask a component must cover.
        max_jump: farthest centroid distance, px, for a match without overlap.

    Returns:
        (instance id -> its bool [H, W] mask in the next frame, the components no instance
        took: new instruments, or ones re-entering the view).
    """
    owners: dict[int, list[int]] = {j: [] for j in range(len(comps))}
    taken: set[int] = set()
    for i, pred in predicted.items():
        area = pred.sum()
        if area == 0 or not comps:
            continue
        shares = [float((pred & c).sum()) / area for c in comps]
        j = int(np.argmax(shares))
        if shares[j] >= min_overlap:
            owners[j].append(i)
            taken.add(i)
    # Instances with no overlap: the best one-to-one centroid assignment among the free
    # components (brute force: a scene has a handful of instruments).
    left = [i for i in predicted if i not in taken and predicted[i].any()]
    free = [j for j in owners if not owners[j]]
    if left and free:
        cost = {
            (i, j): _jump_cost(predicted[i], comps[j], max_jump) for i in left for j in free
        }
        best, best_cost = (), np.inf
        for size in range(min(len(left), len(free)), 0, -1):
            for who in itertools.permutations(left, size):
                for where in itertools.combinations(free, size):
                    pairs = tuple(zip(who, where))
                    total = sum(cost[p] for p in pairs) - 1e6 * size
                    if np.isfinite(total) and total < best_cost:
                        best, best_cost = pairs, total
        for i, j in best:
            owners[j].append(i)
    assigned: dict[int, np.ndarray] = {}
    unclaimed = []
    for j, comp in enumerate(comps):
        ids = owners[j]
        if not ids:
            unclaimed.append(comp)
        elif len(ids) == 1:
            assigned[ids[0]] = comp
        else:
            assigned.update(split_component(comp, {i: predicted[i] for i in ids}))
    return assigned, unclaimed


def _jump_cost(pred: np.ndarray, comp: np.ndarray, max_jump: float) -> float:
    distance = float(np.linalg.norm(_centroid(pred) - _centroid(comp)))
    ratio = comp.sum() / max(pred.sum(), 1)
    if distance > max_jump or not 0.25 < ratio < 4.0:
        return np.inf
    return distance + 20.0 * abs(np.log(ratio))


def split_component(comp: np.ndarray, predicted: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Split one component between the instances whose predictions it covers.

    Each pixel goes to every instance whose predicted mask holds it; a pixel in none goes to
    the nearest prediction. Pixels in two predictions (where instruments overlap) belong to
    both: which is in front cannot be told from a binary mask.
    """
    ids = list(predicted)
    dist = np.stack([
        cv2.distanceTransform((~predicted[i]).astype(np.uint8), cv2.DIST_L2, 3) for i in ids
    ])
    nearest = np.argmin(dist, axis=0)
    return {
        i: comp & ((dist[k] == 0) | (nearest == k)) for k, i in enumerate(ids)
    }
