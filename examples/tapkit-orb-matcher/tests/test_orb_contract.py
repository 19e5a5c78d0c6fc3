"""The plugin's tests: tapkit's matcher contract suite, plus one accuracy check."""

import numpy as np
from tapkit_orb._core import ORBMatcher
from tapkit_orb.config import ORBConfig

from tapkit.testing import MatcherContract, textured_pair


class TestORBMatcher(MatcherContract):
    def make_component(self):
        return ORBMatcher(ORBConfig())


def test_orb_recovers_a_translation():
    a, b, flow = textured_pair(height=160, width=200, shift=(4.0, -3.0))
    matches = ORBMatcher(ORBConfig())(a, b)
    assert len(matches) >= 10
    error = np.linalg.norm(matches.xy_j - matches.xy_i - flow[0, 0], axis=1)
    assert np.median(error) < 1.5
