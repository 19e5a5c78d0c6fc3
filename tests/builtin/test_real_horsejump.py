"""DIS and SIFT on real video: errors at the manually labelled joints of horsejump-high.

The clip (``shared/data/real/horsejump-high``, 854x480, FORMATS.md "Sparse real labels") has 20
horse joints labelled on 10 of its 50 frames (0, 2, 7, 8, 18, 26, 36, 39, 47, 49). The first 27
frames are used here (labelled 0, 2, 7, 8, 18, 26): a few seconds of DIS on 2 cores. For
every ordered pair of labelled frames (a, b) and every joint visible in both:

- **chained DIS**: the joint is carried from a to b through the adjacent DIS flows (bilinear
  at each step), as the flow_chain tracker and the preprocessing's chaining do, and compared
  with its label in b. *Cycle-valid* means the forward-backward check passed (< 3 px, the
  preprocessing's ``cycle_threshold``) at every step.
- **SIFT**: the nearest match starting on the horse mask within 24 px of the joint in a
  carries the joint to b (joint + the match's displacement). Also: the share of matches
  starting on the horse that end on the horse mask in b.

The joints lie inside the body, not on its surface, and BADJA's labels were rescaled to this
size: a perfect tracker still shows a few pixels of error. The values measured here are in
docs/results.md (section Supervisors); rerun them with
``pytest -s tests/builtin/test_real_horsejump.py`` (each test prints its numbers).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tapkit.builtin.config import DISConfig, SIFTConfig
from tapkit.builtin.flow_opencv import DISFlow
from tapkit.builtin.match_sift import SIFTMatcher
from tapkit.data.sparse import read_sparse
from tapkit.preprocess.warp import sample_points

FOLDER = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "horsejump-high"
FRAMES = 27  # labelled frames 0, 2, 7, 8, 18, 26
CYCLE_PX = 3.0  # PreprocessConfig.cycle_threshold
MATCH_RADIUS_PX = 24.0  # a joint borrows the motion of an on-horse match at most this far away
#: Labelled pairs SIFT runs on (both directions): 1-2 frames apart and 5-10 frames apart.
NEAR_SIFT_PAIRS = [(0, 2), (7, 8)]
MID_SIFT_PAIRS = [(2, 7), (8, 18)]


@pytest.fixture(scope="module")
def clip():
    if not (FOLDER / "tracks.npz").is_file():
        pytest.skip(f"real data not found at {FOLDER}")
    return read_sparse(FOLDER, max_frames=FRAMES)


@pytest.fixture(scope="module")
def visible(clip):
    """bool [N, T]: joint labelled as visible, with a finite position."""
    truth = clip.truth
    return truth.labelled & ~truth.tracks.occluded & np.isfinite(truth.tracks.xy).all(-1)


@pytest.fixture(scope="module")
def adjacent_flows(clip):
    """(forward, backward): float32 [T-1, H, W, 2], t -> t+1 and t+1 -> t."""
    frames = torch.from_numpy(clip.frames)
    dis = DISFlow(DISConfig())
    return dis(frames[:-1], frames[1:]).numpy(), dis(frames[1:], frames[:-1]).numpy()


def chain_points(adjacent_flows, a: int, b: int, xy: np.ndarray):
    """Points carried from frame a to frame b through the adjacent flows.

    Returns:
        (float32 [M, 2] positions in b, bool [M] cycle-consistent at every step).
    """
    forward, backward = adjacent_flows
    step = 1 if b > a else -1
    points = np.asarray(xy, np.float32).copy()
    consistent = np.ones(len(points), bool)
    for t in range(a, b, step):
        there, back = (forward[t], backward[t]) if step > 0 else (backward[t - 1], forward[t - 1])
        motion = sample_points(there, points)
        landed = points + motion
        consistent &= np.linalg.norm(motion + sample_points(back, landed), axis=-1) < CYCLE_PX
        points = landed
    return points, consistent


def chained_errors(clip, visible, adjacent_flows, gaps: range):
    """Chained-DIS errors (px) and cycle validity over labelled pairs whose gap is in gaps."""
    xy = clip.truth.tracks.xy
    labelled = np.flatnonzero(visible.any(0))
    errors, consistent = [], []
    for a in labelled:
        for b in labelled:
            both = visible[:, a] & visible[:, b]
            if abs(a - b) not in gaps or not both.any():
                continue
            carried, ok = chain_points(adjacent_flows, a, b, xy[both, a])
            errors.append(np.linalg.norm(carried - xy[both, b], axis=-1))
            consistent.append(ok)
    return np.concatenate(errors), np.concatenate(consistent)


def _on(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    col = np.clip(np.rint(xy[:, 0]).astype(int), 0, mask.shape[1] - 1)
    row = np.clip(np.rint(xy[:, 1]).astype(int), 0, mask.shape[0] - 1)
    return mask[row, col]


def sift_quality(clip, visible, pairs):
    """SIFT on ``pairs`` and their reverses: (joint-transfer errors px, joints without an
    on-horse match nearby, matches starting on the horse, of those ending on it)."""
    matcher = SIFTMatcher(SIFTConfig())
    xy, masks = clip.truth.tracks.xy, clip.masks
    errors, unmatched, on_horse, stays = [], 0, 0, 0
    for i, j in [*pairs, *[(j, i) for i, j in pairs]]:
        matches = matcher(clip.frames[i], clip.frames[j])
        starts = _on(masks[i], matches.xy_i)
        on_horse += int(starts.sum())
        stays += int((starts & _on(masks[j], matches.xy_j)).sum())
        for k in np.flatnonzero(visible[:, i] & visible[:, j]):
            distance = np.where(starts, np.linalg.norm(matches.xy_i - xy[k, i], axis=-1), np.inf)
            if not len(distance) or distance.min() > MATCH_RADIUS_PX:
                unmatched += 1
                continue
            n = int(np.argmin(distance))
            carried = xy[k, i] + matches.xy_j[n] - matches.xy_i[n]
            errors.append(float(np.linalg.norm(carried - xy[k, j])))
    return np.asarray(errors), unmatched, on_horse, stays


def static_errors(clip, visible, gaps: range) -> np.ndarray:
    """The error of not moving at all: how far the joints travel between the labelled pairs."""
    xy = clip.truth.tracks.xy
    labelled = np.flatnonzero(visible.any(0))
    distances = []
    for a in labelled:
        for b in labelled:
            both = visible[:, a] & visible[:, b]
            if abs(a - b) in gaps and both.any():
                distances.append(np.linalg.norm(xy[both, a] - xy[both, b], axis=-1))
    return np.concatenate(distances)


def report(name: str, errors: np.ndarray, extra: str = "") -> None:
    if not len(errors):
        print(f"\n{name}: no joints{extra}")
        return
    print(
        f"\n{name}: {len(errors)} joints, median {np.median(errors):.2f} px, mean "
        f"{errors.mean():.2f} px, within 8 px {np.mean(errors < 8):.3f}{extra}"
    )


# Thresholds: measured on 2026-12-13 (OpenCV DIS preset medium, SIFT default config, first
# 27 frames at 854x480), each with a margin; the measured value is in the comment.


class TestChainedDIS:
    def test_labelled_frames_1_to_2_apart(self, clip, visible, adjacent_flows):
        errors, consistent = chained_errors(clip, visible, adjacent_flows, range(1, 3))
        static = static_errors(clip, visible, range(1, 3))
        report("chained DIS, 1-2 frames", errors, f", cycle-valid {consistent.mean():.3f}")
        report("  not moving", static)
        assert len(errors) == 64  # visible joints over (0, 2), (7, 8) and their reverses
        assert np.median(errors) < 4.5  # measured 3.22 px (not moving: 17.54 px)
        assert np.mean(errors < 8) > 0.8  # measured 0.906
        assert consistent.mean() > 0.75  # measured 0.875

    def test_labelled_frames_5_to_11_apart(self, clip, visible, adjacent_flows):
        errors, consistent = chained_errors(clip, visible, adjacent_flows, range(5, 12))
        static = static_errors(clip, visible, range(5, 12))
        report("chained DIS, 5-11 frames", errors, f", cycle-valid {consistent.mean():.3f}")
        report("  cycle-valid only", errors[consistent])
        report("  not moving", static)
        assert len(errors) >= 150  # measured 190
        assert np.median(errors) < 25  # measured 17.70 px (not moving: 73.15 px)
        # The cycle check keeps the accurate half: measured 0.547 kept, median 8.20 px.
        assert 0.4 < consistent.mean() < 0.7
        assert np.median(errors[consistent]) < 11

    def test_labelled_frames_16_to_26_apart(self, clip, visible, adjacent_flows):
        errors, consistent = chained_errors(clip, visible, adjacent_flows, range(16, 27))
        static = static_errors(clip, visible, range(16, 27))
        report("chained DIS, 16-26 frames", errors, f", cycle-valid {consistent.mean():.3f}")
        report("  cycle-valid only", errors[consistent])
        report("  not moving", static)
        # Chaining fails across the jump (measured median 143.44 px; not moving: 129.04 px);
        # the cycle check rejects most of it: 0.213 kept, median 17.48 px.
        assert consistent.mean() < 0.35
        assert np.median(errors[consistent]) < 30
        assert np.median(errors[consistent]) < np.median(errors) / 4


class TestSIFT:
    def test_labelled_frames_1_to_2_apart(self, clip, visible):
        errors, unmatched, on_horse, stays = sift_quality(clip, visible, NEAR_SIFT_PAIRS)
        report("SIFT joint transfer, 1-2 frames", errors, f", no match {unmatched}")
        print(f"  on-horse matches {on_horse}, ending on the horse {stays / on_horse:.3f}")
        assert len(errors) >= 20  # measured 28 of 64 joints with an on-horse match in 24 px
        assert np.median(errors) < 4  # measured 2.82 px
        assert np.mean(errors < 8) > 0.85  # measured 0.964
        assert on_horse >= 120 and stays / on_horse > 0.97  # measured 177, 0.994

    def test_labelled_frames_5_to_10_apart(self, clip, visible):
        errors, unmatched, on_horse, stays = sift_quality(clip, visible, MID_SIFT_PAIRS)
        report("SIFT joint transfer, 5-10 frames", errors, f", no match {unmatched}")
        print(f"  on-horse matches {on_horse}, ending on the horse {stays / max(on_horse, 1):.3f}")
        # The few matches SIFT keeps on the moving horse stay on it (measured 14 of 14), but
        # none lies within 24 px of a joint: its long-range matches are on the background.
        assert on_horse >= 5
        assert stays / on_horse > 0.85
