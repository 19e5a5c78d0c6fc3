"""Test-only components (importable from tests, and by ``python -m tapkit`` subprocesses with
``PYTHONPATH=tests``): a weighted flow supervisor registered as a plugin, and a flow class to
build through ``<kind>._target_`` with ``allow_custom_targets=true``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from tapkit.components.base import WeightedConfig
from tapkit.components.flow import FlowSupervisor
from tapkit.components.weights import find_checkpoint
from tapkit.hookspecs import hookimpl


@dataclass
class WeightedTestConfig(WeightedConfig):
    """A flow that needs a checkpoint (its contents are never used)."""

    name: str = "weighted_test"
    checkpoint: str | None = "auto"  # "auto" (auto_path below), a path, or null
    fallback: str | None = "dis"  # weight-free flow run instead when the auto file is missing
    auto_path: str = "/nonexistent/tapkit-test-cache/weighted_test.pth"  # the "library cache"


class WeightedTestFlow(FlowSupervisor):
    """Zero flow, after finding its checkpoint as a real weighted component does."""

    def __init__(self, config: WeightedTestConfig, device: str = "cpu") -> None:
        super().__init__(config, device)
        self.checkpoint = find_checkpoint(
            config.checkpoint, component="flow=weighted_test", auto_path=Path(config.auto_path),
            source="https://example.org/weighted_test.pth", fallback=config.fallback,
        )

    def __call__(self, images_i: torch.Tensor, images_j: torch.Tensor) -> torch.Tensor:
        return torch.zeros((*images_i.shape[:3], 2), dtype=torch.float32, device=self.device)

    def describe(self) -> dict[str, Any]:
        return {"name": self.config.name,
                "checkpoint": str(self.checkpoint) if self.checkpoint else "random"}


@hookimpl
def tapkit_register_components(registry) -> None:
    registry.add("flow", "weighted_test", WeightedTestConfig,
                 "custom_components.WeightedTestFlow", "test-only weighted flow")


class ConstantFlow(FlowSupervisor):
    """What a user's own ``flow._target_`` class may look like: called with the node (a
    DictConfig without ``_target_``); a constant flow of ``dx`` px to the right."""

    def __init__(self, config: Any, device: str = "cpu") -> None:
        super().__init__(config, device)
        self.dx = float(config.get("dx", 1.0))

    def __call__(self, images_i: torch.Tensor, images_j: torch.Tensor) -> torch.Tensor:
        flow = torch.zeros((*images_i.shape[:3], 2), dtype=torch.float32, device=self.device)
        flow[..., 0] = self.dx
        return flow

    def describe(self) -> dict[str, Any]:
        return {"name": "constant", "dx": self.dx, "checkpoint": "none"}
