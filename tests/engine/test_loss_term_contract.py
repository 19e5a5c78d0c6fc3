"""Every built-in loss term passes the ``loss`` kind's contract suite (tapkit.testing)."""

from __future__ import annotations

import pytest

from tapkit.engine.plugin import TERMS
from tapkit.testing.contracts import LossTermContract


# tool_motion needs a prepared estimate: its contract run is in test_tool_motion_term.py.
@pytest.mark.parametrize("name", [name for name, *_ in TERMS if name != "tool_motion"])
class TestBuiltinTerms(LossTermContract):
    @pytest.fixture(autouse=True)
    def _term(self, name):
        self.name = name

    def make_component(self):
        from tapkit.engine.losses.terms import builtin_terms

        # Weight 1 so that every term is on (several default to 0).
        terms = builtin_terms(**{self.name: {"value": 1.0}})
        return next(term for term in terms if term.name == self.name)
