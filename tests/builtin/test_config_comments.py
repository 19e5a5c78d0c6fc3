"""Every field of the built-in component configs (supervisors, trackers, models, loss terms,
the train and render nodes) and of the preprocess config is commented.

The plugins' ``test_every_config_field_is_commented`` requires a ``#`` on the field's line;
this is the same rule, read with ``tokenize`` so that a comment may also sit on the field's
continuation lines (``field(...)`` over several lines) or on a comment line right above it
(``# text``; a ``#     text`` line aligned under the previous field's comment continues that
one and does not count).
Inherited fields are checked where they are defined (``tapkit/components/base.py``).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import re
import textwrap
import tokenize
from dataclasses import dataclass

import pytest

import tapkit.builtin.config as builtin_config
import tapkit.engine.config as engine_config
import tapkit.models.config as model_config
import tapkit.trackers.config as tracker_config
from tapkit.preprocess.config import PreprocessConfig

#: ``name`` is the option's own name ("dis" for flow=dis): the plugins' tests exempt it too.
EXEMPT = {"name"}


def _owner(cls: type, field: str) -> type:
    return next(k for k in cls.__mro__ if field in k.__dict__.get("__annotations__", {}))


def _comment_lines(source: str) -> set[int]:
    tokens = tokenize.generate_tokens(io.StringIO(source).readline)
    return {t.start[0] for t in tokens if t.type == tokenize.COMMENT}


def uncommented_fields(cls: type) -> list[str]:
    """The fields of dataclass ``cls`` (own and inherited) without a comment."""
    missing = []
    for field in dataclasses.fields(cls):
        if field.name in EXEMPT:
            continue
        owner = _owner(cls, field.name)
        source = textwrap.dedent(inspect.getsource(owner))
        comments = _comment_lines(source)
        node = next(
            n
            for n in ast.walk(ast.parse(source))
            if isinstance(n, ast.AnnAssign)
            and isinstance(n.target, ast.Name)
            and n.target.id == field.name
        )
        lines = set(range(node.lineno, node.end_lineno + 1))
        above = source.splitlines()[node.lineno - 2] if node.lineno > 1 else ""
        heading = re.match(r"\s*# \S", above) is not None
        if not (lines & comments or heading):
            missing.append(f"{owner.__qualname__}.{field.name}")
    return missing


def _configs_of(module) -> list[type]:
    return [obj for _, obj in inspect.getmembers(module, inspect.isclass)
            if dataclasses.is_dataclass(obj) and obj.__module__ == module.__name__]


#: The built-in components' configs: supervisors, trackers, models and loss terms (with the
#: train / render nodes that live beside the terms).
BUILTIN_CONFIGS = [
    *_configs_of(builtin_config), *_configs_of(tracker_config), *_configs_of(model_config),
    *_configs_of(engine_config),
]


def test_every_builtin_config_is_found():
    names = {cls.__name__ for cls in BUILTIN_CONFIGS}
    assert {"DISConfig", "FarnebackConfig", "SIFTConfig", "ColorMasksConfig", "TTOConfig",
            "RealNVPConfig", "MaskTermConfig", "TrainConfig"} <= names


@pytest.mark.parametrize("cls", [*BUILTIN_CONFIGS, PreprocessConfig], ids=lambda c: c.__name__)
def test_every_config_field_is_commented(cls):
    assert uncommented_fields(cls) == []


# fmt: off
@dataclass
class _Sample:
    commented: int = 1  # a comment on the line
    # a comment above
    above: int = 2
    spread: list[int] = dataclasses.field(
        default_factory=list
    )  # a comment on a continuation line
    bare: int = 3
    after_continuation: int = 4  # a comment on the line, continued
    #                              below, which is not a comment of the next field
    bare_too: int = 5
# fmt: on


def test_the_check_finds_an_uncommented_field():
    assert uncommented_fields(_Sample) == ["_Sample.bare", "_Sample.bare_too"]
