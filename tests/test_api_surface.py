"""A snapshot of the public contract: hook signatures and the component bases' methods.
Changing one of these breaks third-party plugins: update the snapshot deliberately."""

from __future__ import annotations

import inspect
import subprocess
import sys
from pathlib import Path

import pytest

from tapkit import hookspecs
from tapkit.components.deformation import DeformationModel
from tapkit.components.flow import FlowSupervisor
from tapkit.components.loss import LossTerm
from tapkit.components.mask import MaskProvider
from tapkit.components.matcher import Matcher
from tapkit.components.rigidity import RigidityPrior
from tapkit.components.tracker import Tracker

REPO = Path(__file__).resolve().parents[1]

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
    Tracker: {"track": "(self, inputs: 'TrackInputs', queries: 'Queries') -> 'Tracks'"},
    LossTerm: {
        "__call__": "(self, inputs: 'TermInputs') -> 'torch.Tensor'",
        "sampling": "(self) -> 'Sampling'",
        "weight": "(self, step: 'int', total_steps: 'int') -> 'float'",
        "applies": "(self, inputs: 'TermInputs') -> 'bool'",
        "enabled": "(self) -> 'bool'",
    },
}


def test_tracker_and_loss_term_class_contracts():
    """What the run reads off a tracker class and a loss term class besides their methods."""
    import dataclasses

    from tapkit.components.loss import Sampling, TermInputs
    from tapkit.components.tracker import TrackInputs

    assert Tracker.uses == () and Tracker.needs_supervision is False
    assert LossTerm.needs_masks is False
    assert [f.name for f in dataclasses.fields(TrackInputs)] == [
        "clip", "components", "settings", "run_dir", "supervision", "stage", "runtime"]
    assert [f.name for f in dataclasses.fields(TermInputs)] == [
        "batch", "outputs", "model", "rigidity", "render", "drop_max"]
    assert [f.name for f in dataclasses.fields(Sampling)] == ["match_fraction", "tool_field"]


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


#: Everything a plugin author imports from ``tapkit.components`` (docs/plugins.md uses it).
COMPONENTS_API = {
    "ComponentConfig": "tapkit.components.base",
    "WeightedConfig": "tapkit.components.base",
    "FlowSupervisor": "tapkit.components.flow",
    "Matcher": "tapkit.components.matcher",
    "MaskProvider": "tapkit.components.mask",
    "DeformationModel": "tapkit.components.deformation",
    "RigidityPrior": "tapkit.components.rigidity",
    "Tracker": "tapkit.components.tracker",
    "MissingWeights": "tapkit.components.weights",
    "find_checkpoint": "tapkit.components.weights",
    "load_checkpoint": "tapkit.components.weights",
    "Clip": "tapkit.types",
    "Matches": "tapkit.types",
    "Queries": "tapkit.types",
    "Tracks": "tapkit.types",
}


def test_tapkit_components_exports_what_a_plugin_needs():
    import importlib

    import tapkit.components as components

    assert sorted(components.__all__) == sorted(COMPONENTS_API)
    for name, module in COMPONENTS_API.items():
        # The very object its defining module has (no copy, no wrapper).
        assert getattr(components, name) is getattr(importlib.import_module(module), name), name
    assert set(COMPONENTS_API) <= set(dir(components))
    with pytest.raises(AttributeError, match="no attribute 'Matchr'"):
        components.Matchr  # noqa: B018


def test_importing_tapkit_components_stays_light():
    """A plugin's plugin.py imports ComponentConfig from here; that must not pull in torch
    (STYLE.md: plugin modules import light). Checked in a fresh interpreter."""
    code = (
        "import sys; import tapkit.components; "
        "from tapkit.components import ComponentConfig, WeightedConfig; "
        "print(sorted(m for m in ('torch', 'numpy', 'cv2', 'lightning') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True, cwd=REPO)
    assert result.stdout.strip() == "[]", result.stdout
