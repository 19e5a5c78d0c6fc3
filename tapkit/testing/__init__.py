"""Contract test suites that every component subclasses (first-party and third-party).

Subclass the suite of your component's kind in a test module and implement
``make_component``; pytest collects the inherited tests::

    from tapkit.testing import MatcherContract

    class TestMyMatcher(MatcherContract):
        def make_component(self):
            return MyMatcher(MyMatcherConfig())

The suites (``FlowContract``, ``MatcherContract``, ``MaskContract``, ``DeformationContract``,
``RigidityContract``, ``TrackerContract``) check the contract of :mod:`tapkit.components`
(types, shapes, dtypes, devices, determinism, empty inputs), not accuracy: accuracy tests belong
to each component.
"""

from tapkit.testing.contracts import (
    DeformationContract,
    FlowContract,
    MaskContract,
    MatcherContract,
    RigidityContract,
    TrackerContract,
)
from tapkit.testing.images import textured_pair, translating_clip

__all__ = [
    "DeformationContract",
    "FlowContract",
    "MaskContract",
    "MatcherContract",
    "RigidityContract",
    "TrackerContract",
    "textured_pair",
    "translating_clip",
]
