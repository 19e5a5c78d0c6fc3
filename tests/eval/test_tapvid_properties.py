"""Property tests: the vectorised metric equals a loop-by-loop statement of the official one."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tapkit.eval.protocol import scale_to_scored_frame, score_tracks
from tapkit.eval.tapvid import (
    METRIC_NAMES,
    compute_tapvid_metrics,
    compute_tapvid_metrics_masked,
    sample_queries_first,
    sample_queries_strided,
)

from ._reference import (
    reference_compute_tapvid_metrics,
    reference_metrics_masked,
    reference_sample_queries_first,
    reference_sample_queries_strided,
)

SETTINGS = settings(max_examples=120, deadline=None)

# Offsets that land on, just inside and just outside every threshold, plus NaN predictions.
OFFSETS = (0.0, 0.5, -0.5, 0.6, 0.8, 1.0, -1.0, 1.5, 2.0, -2.0, 3.0, 4.0, 8.0, 15.5, 16.0, 17.0)


@st.composite
def tapvid_batches(draw, with_nan: bool = True):
    """Random (query_points, gt_occ, gt, pred_occ, pred) with exact-threshold distances."""
    batch = draw(st.integers(1, 3))
    num_points = draw(st.integers(1, 5))
    num_frames = draw(st.integers(1, 7))
    dtype = draw(st.sampled_from([np.float64, np.float32]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)

    shape = (batch, num_points, num_frames)
    gt = rng.integers(0, 20, (*shape, 2)).astype(dtype) + dtype(0.5) * rng.integers(
        0, 2, (*shape, 2)
    )
    offsets = rng.choice(np.array(OFFSETS), (*shape, 2)) * rng.integers(0, 2, (*shape, 1))
    pred = (gt + offsets).astype(dtype)
    if with_nan:
        pred[rng.random(shape) < 0.05] = np.nan
    p_occ = draw(st.sampled_from([0.0, 0.3, 0.7, 1.0]))
    gt_occ = rng.random(shape) < p_occ
    pred_occ = rng.random(shape) < draw(st.sampled_from([0.0, 0.3, 1.0]))

    # Query frames: integers (negatives wrap), or halves whose round-half-even stays in range.
    frames = rng.integers(-num_frames, num_frames, (batch, num_points)).astype(np.float64)
    halves = frames + 0.5
    halves_ok = (np.round(halves) < num_frames) & (rng.random((batch, num_points)) < 0.3)
    query_t = np.where(halves_ok, halves, frames)
    query = np.stack(
        [query_t, rng.uniform(0, 20, query_t.shape), rng.uniform(0, 20, query_t.shape)], -1
    )
    return query, gt_occ, gt, pred_occ, pred


def assert_metrics_equal(actual, expected):
    assert list(actual) == list(METRIC_NAMES)
    for name in METRIC_NAMES:
        np.testing.assert_array_equal(actual[name], expected[name], err_msg=name)


@SETTINGS
@given(data=tapvid_batches(), mode=st.sampled_from(["first", "strided"]), trackwise=st.booleans())
def test_compute_tapvid_metrics_equals_loop_reference_exactly(data, mode, trackwise):
    query, gt_occ, gt, pred_occ, pred = data
    with np.errstate(invalid="ignore", divide="ignore"):
        actual = compute_tapvid_metrics(query, gt_occ, gt, pred_occ, pred, mode, trackwise)
    expected = reference_compute_tapvid_metrics(query, gt_occ, gt, pred_occ, pred, mode, trackwise)
    assert_metrics_equal(actual, expected)


@SETTINGS
@given(data=tapvid_batches(), mask_seed=st.integers(0, 2**32 - 1))
def test_masked_core_equals_loop_reference_on_any_mask(data, mask_seed):
    _, gt_occ, gt, pred_occ, pred = data
    mask = np.random.default_rng(mask_seed).random(gt_occ.shape) < 0.6
    with np.errstate(invalid="ignore", divide="ignore"):
        actual = compute_tapvid_metrics_masked(gt_occ, gt, pred_occ, pred, mask)
    assert_metrics_equal(actual, reference_metrics_masked(gt_occ, gt, pred_occ, pred, mask))


@SETTINGS
@given(data=tapvid_batches(with_nan=False), mode=st.sampled_from(["first", "strided"]))
def test_metric_invariants(data, mode):
    query, gt_occ, gt, pred_occ, pred = data
    with np.errstate(invalid="ignore", divide="ignore"):
        m = compute_tapvid_metrics(query, gt_occ, gt, pred_occ, pred, mode)
        # Pooled integer counts: the order of the points changes nothing.
        order = np.random.default_rng(0).permutation(gt.shape[1])
        permuted = compute_tapvid_metrics(
            query[:, order],
            gt_occ[:, order],
            gt[:, order],
            pred_occ[:, order],
            pred[:, order],
            mode,
        )
    assert_metrics_equal(permuted, m)
    for name in METRIC_NAMES:
        value = m[name][~np.isnan(m[name])]
        assert np.all((value >= 0) & (value <= 1)), name
    thresholds = (1, 2, 4, 8, 16)
    for lo, hi in zip(thresholds, thresholds[1:]):
        for kind in ("pts_within", "jaccard"):
            a, b = m[f"{kind}_{lo}"], m[f"{kind}_{hi}"]
            ok = np.isnan(a) | np.isnan(b) | (a <= b)
            assert ok.all(), (kind, lo, hi)
        j, p = m[f"jaccard_{lo}"], m[f"pts_within_{lo}"]
        assert (np.isnan(j) | np.isnan(p) | (j <= p)).all()  # TP <= correct, denominator >= visible


@SETTINGS
@given(
    num_points=st.integers(0, 6),
    num_frames=st.integers(1, 12),
    p_occ=st.sampled_from([0.0, 0.5, 0.9, 1.0]),
    stride=st.integers(1, 6),
    seed=st.integers(0, 2**32 - 1),
)
def test_samplers_equal_loop_reference(num_points, num_frames, p_occ, stride, seed):
    rng = np.random.default_rng(seed)
    occ = rng.random((num_points, num_frames)) < p_occ
    pts = rng.uniform(0, 1, (num_points, num_frames, 2)).astype(np.float32)
    frames = np.zeros((num_frames, 2, 2, 3), np.float32)

    strided = sample_queries_strided(occ, pts, frames, query_stride=stride)
    queries, groups = reference_sample_queries_strided(occ, pts, stride)
    np.testing.assert_array_equal(strided["query_points"][0], queries)
    assert strided["trackgroup"][0].tolist() == groups
    np.testing.assert_array_equal(strided["target_points"][0], pts[groups])
    np.testing.assert_array_equal(strided["occluded"][0], occ[groups])

    queries, kept = reference_sample_queries_first(occ, pts)
    if not kept:
        return
    first = sample_queries_first(occ, pts, frames)
    np.testing.assert_array_equal(first["query_points"][0], queries)
    np.testing.assert_array_equal(first["target_points"][0], pts[kept])
    np.testing.assert_array_equal(first["occluded"][0], occ[kept])
    assert first["video"].shape == (1, *frames.shape)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), width=st.integers(16, 2000), height=st.integers(16, 2000))
def test_scaling_is_bit_identical_to_the_reference_division(seed, width, height):
    xy = np.random.default_rng(seed).uniform(-10, 2010, (50, 2))
    reference = xy / (width / 256, height / 256)  # SurgMotion evaluation.py
    np.testing.assert_array_equal(scale_to_scored_frame(xy, (width, height)), reference)


@SETTINGS
@given(data=tapvid_batches(with_nan=False), width=st.sampled_from([20, 256, 640]))
def test_protocols_reduce_to_the_official_modes_on_clean_data(data, width):
    """With every GT and prediction inside the frame, the protocols are the official modes."""
    query, gt_occ, gt, pred_occ, pred = (a[0] for a in data)
    query = query.copy()
    query[:, 0] = np.mod(np.round(query[:, 0]), gt.shape[1])  # frames in range
    height = 20
    gt = np.clip(gt.astype(np.float64), 0, 19)  # inside a 20x20 frame (and any larger)
    pred = np.clip(pred.astype(np.float64), 0, 19)
    gt256 = scale_to_scored_frame(gt, (width, height))[None]
    pred256 = scale_to_scored_frame(pred, (width, height))[None]
    for protocol, mode in (
        ("tapvid_first", "first"), ("tapvid_strided", "strided"), ("surgmotion_paper", "strided")
    ):
        got = score_tracks(pred, pred_occ, gt, gt_occ, query, (width, height), protocol=protocol)
        with np.errstate(invalid="ignore", divide="ignore"):
            official = compute_tapvid_metrics(
                query[None], gt_occ[None], gt256, pred_occ[None], pred256, mode
            )
        for name in METRIC_NAMES:
            np.testing.assert_array_equal(got["all"][name], official[name][0], err_msg=name)
