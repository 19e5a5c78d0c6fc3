"""Loop-by-loop statements of the official TAP-Vid formulas, to check the vectorised code against.

Written from the semantics of google-deepmind/tapnet ``tapnet/tapvid/evaluation_datasets.py``
(per video, per point, per frame; Python integer counts), deliberately without sharing any code
or array trick with :mod:`tapkit.eval.tapvid`.
"""

from __future__ import annotations

import math

import numpy as np

THRESHOLDS = (1, 2, 4, 8, 16)


def _ratio(numerator: int, denominator: int) -> float:
    # numpy's int/int division gives nan for 0/0; nothing else reaches a zero denominator.
    return math.nan if denominator == 0 else numerator / denominator


def _query_frame(t: float, num_frames: int) -> int:
    frame = round(float(t))  # Python rounds half to even, as np.round does
    if not -num_frames <= frame < num_frames:
        raise IndexError(f"query frame {frame} out of range for {num_frames} frames")
    return frame % num_frames  # a negative frame counts from the end, as numpy indexing does


def reference_evaluation_mask(query_points, num_frames: int, query_mode: str) -> np.ndarray:
    """[B, N, T] bool: which entries the official rule scores."""
    if query_mode not in ("first", "strided"):
        raise ValueError(query_mode)
    batch, num_points = query_points.shape[:2]
    mask = np.zeros((batch, num_points, num_frames), dtype=bool)
    for b in range(batch):
        for n in range(num_points):
            q = _query_frame(query_points[b, n, 0], num_frames)
            for t in range(num_frames):
                mask[b, n, t] = t > q if query_mode == "first" else t != q
    return mask


def reference_metrics_masked(
    gt_occluded, gt_tracks, pred_occluded, pred_tracks, mask, trackwise: bool = False
) -> dict[str, np.ndarray]:
    """The official counts restricted to ``mask``, one counter set per video (or per track)."""
    batch, num_points, num_frames = np.shape(gt_occluded)
    out_shape = (batch, num_points) if trackwise else (batch,)
    keys = [(b, n) for b in range(batch) for n in range(num_points)] if trackwise else range(batch)
    evaluated = dict.fromkeys(keys, 0)
    agree = dict.fromkeys(keys, 0)
    visible = dict.fromkeys(keys, 0)
    correct = {thr: dict.fromkeys(keys, 0) for thr in THRESHOLDS}
    true_pos = {thr: dict.fromkeys(keys, 0) for thr in THRESHOLDS}
    false_pos = {thr: dict.fromkeys(keys, 0) for thr in THRESHOLDS}

    for b in range(batch):
        for n in range(num_points):
            key = (b, n) if trackwise else b
            for t in range(num_frames):
                if not mask[b, n, t]:
                    continue
                gt_vis = not bool(gt_occluded[b, n, t])
                pred_vis = not bool(pred_occluded[b, n, t])
                evaluated[key] += 1
                agree[key] += int(bool(gt_occluded[b, n, t]) == bool(pred_occluded[b, n, t]))
                visible[key] += int(gt_vis)
                # Scalar arithmetic in the inputs' own dtype, as the official array expression.
                dx = pred_tracks[b, n, t, 0] - gt_tracks[b, n, t, 0]
                dy = pred_tracks[b, n, t, 1] - gt_tracks[b, n, t, 1]
                squared = dx * dx + dy * dy
                for thr in THRESHOLDS:
                    within = bool(squared < thr * thr)
                    is_correct = within and gt_vis
                    correct[thr][key] += int(is_correct)
                    if pred_vis and is_correct:
                        true_pos[thr][key] += 1
                    if pred_vis and (not gt_vis or not within):
                        false_pos[thr][key] += 1

    def fill(values: dict) -> np.ndarray:
        arr = np.empty(out_shape, dtype=np.float64)
        for key, value in values.items():
            arr[key] = value
        return arr

    metrics = {"occlusion_accuracy": fill({k: _ratio(agree[k], evaluated[k]) for k in keys})}
    for thr in THRESHOLDS:
        metrics[f"pts_within_{thr}"] = fill({k: _ratio(correct[thr][k], visible[k]) for k in keys})
        metrics[f"jaccard_{thr}"] = fill(
            {k: _ratio(true_pos[thr][k], visible[k] + false_pos[thr][k]) for k in keys}
        )
    for name, prefix in (
        ("average_jaccard", "jaccard"),
        ("average_pts_within_thresh", "pts_within"),
    ):
        total = metrics[f"{prefix}_1"].copy()
        for thr in THRESHOLDS[1:]:
            total = total + metrics[f"{prefix}_{thr}"]
        metrics[name] = total / len(THRESHOLDS)
    return metrics


def reference_compute_tapvid_metrics(
    query_points,
    gt_occluded,
    gt_tracks,
    pred_occluded,
    pred_tracks,
    query_mode,
    get_trackwise_metrics=False,
):
    mask = reference_evaluation_mask(query_points, np.shape(gt_tracks)[2], query_mode)
    return reference_metrics_masked(
        gt_occluded, gt_tracks, pred_occluded, pred_tracks, mask, get_trackwise_metrics
    )


def reference_sample_queries_first(target_occluded, target_points):
    """(query_points [M, 3], kept track indices) of the official 'first' sampler."""
    queries, kept = [], []
    for n in range(target_occluded.shape[0]):
        frames = [t for t in range(target_occluded.shape[1]) if target_occluded[n, t] == 0]
        if not frames:
            continue
        t = frames[0]
        queries.append([float(t), float(target_points[n, t, 1]), float(target_points[n, t, 0])])
        kept.append(n)
    return np.array(queries, dtype=np.float64).reshape(-1, 3), kept


def reference_sample_queries_strided(target_occluded, target_points, query_stride=5):
    """(query_points [Q, 3], source track of each query) of the official 'strided' sampler."""
    queries, groups = [], []
    for t in range(0, target_occluded.shape[1], query_stride):
        for n in range(target_occluded.shape[0]):
            if target_occluded[n, t] == 0:
                queries.append(
                    [float(t), float(target_points[n, t, 1]), float(target_points[n, t, 0])]
                )
                groups.append(n)
    return np.array(queries, dtype=np.float64).reshape(-1, 3), groups
