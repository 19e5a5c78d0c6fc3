"""Behaviour kept: each short run's tracks equal the stored ones (tests/regression/cases.py).

Direct trackers are compared exactly. Test-time optimisation is compared to 0.01 px: its
float sums differ in the last bits with the thread count (1 or 2 threads move the test
preset's tracks by about 3e-4 px), but any change of what a step computes moves them by far
more. Occlusion flags are compared exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.regression.cases import CASES, TRACKS, run_case

#: Largest position difference allowed, pixels of the input frames.
TOLERANCE_PX = {"omnimotion": 0.01, "surgmotion": 0.01}


@pytest.mark.parametrize("method", sorted(CASES))
def test_tracks_equal_the_stored_ones(method, host, tmp_path):
    stored_path = TRACKS / f"{method}.npz"
    with np.load(stored_path) as stored:
        expected = {key: stored[key] for key in stored.files}
    got = run_case(method, tmp_path / method, host)
    assert sorted(got) == sorted(expected)
    for key in ("query_points", "group", "occluded"):
        np.testing.assert_array_equal(got[key], expected[key], err_msg=f"{method}: {key}")
    tolerance = TOLERANCE_PX.get(method, 0.0)
    np.testing.assert_allclose(got["tracks"], expected["tracks"], rtol=0, atol=tolerance,
                               err_msg=f"{method}: tracks moved (stored: {stored_path})")
    np.testing.assert_allclose(got["occlusion_score"], expected["occlusion_score"], rtol=0,
                               atol=1e-3 if tolerance else 0.0, err_msg=f"{method}: scores")
