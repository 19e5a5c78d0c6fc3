"""A snapshot of the public contract: hook signatures and the component bases' methods.
Changing one of these breaks third-party plugins: update the snapshot deliberately."""

from __future__ import annotations

import inspect

from tapkit import hookspecs
from tapkit.components.deformation import DeformationModel
from tapkit.components.flow import FlowSupervisor
from tapkit.components.mask import MaskProvider
from tapkit.components.matcher import Matcher
from tapkit.components.rigidity import RigidityPrior
from tapkit.components.tracker import Tracker

HOOKS = {
    "tapkit_register_components": "(registry: 'Registry') -> 'None'",
    "tapkit_config_searchpath": "() -> 'list[str] | None'",
}

METHODS = {
    FlowSupervisor: {"__call__": "(self, images_i: 'torch.Tensor', images_j: 'torch.Tensor') -> 'torch.Tensor'"},
    Matcher: {"__call__": "(self, image_i: 'np.ndarray', image_j: 'np.ndarray') -> 'Matches'"},
    MaskProvider: {"__call__": "(self, clip: 'Clip') -> 'np.ndarray'"},
    DeformationModel: {
        "to_canonical": "(self, x: 'torch.Tensor', frames: 'torch.Tensor') -> 'torch.Tensor'",
        "from_canonical": "(self, x: 'torch.Tensor', frames: 'torch.Tensor') -> 'torch.Tensor'",
        "canonical_field": "(self, x: 'torch.Tensor') -> 'tuple[torch.Tensor, torch.Tensor]'",
    },
    RigidityPrior: {
        "forward": "(self, x_i: 'torch.Tensor', x_j: 'torch.Tensor', tool: 'torch.Tensor') -> 'torch.Tensor'"
    },
    Tracker: {"track": "(self, context: 'RunContext', queries: 'Queries') -> 'Tracks'"},
}


def test_hook_signatures():
    found = {
        name: str(inspect.signature(getattr(hookspecs, name)))
        for name in dir(hookspecs) if name.startswith("tapkit_")
    }
    assert found == HOOKS


def test_every_hook_is_documented():
    for name in HOOKS:
        doc = inspect.getdoc(getattr(hookspecs, name)) or ""
        assert "Returns" in doc or "Args" in doc, name


def test_component_base_signatures():
    for base, methods in METHODS.items():
        for name, signature in methods.items():
            assert str(inspect.signature(getattr(base, name))) == signature, (base, name)
