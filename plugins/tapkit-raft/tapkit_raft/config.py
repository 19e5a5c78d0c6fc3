"""The options of ``flow=raft``: no torch here, so listing plugins stays fast."""

from __future__ import annotations

from dataclasses import dataclass

from tapkit.components.base import WeightedConfig


@dataclass
class RAFTConfig(WeightedConfig):
    """RAFT (Teed & Deng 2020), torchvision's implementation, the flow supervisor of the
    OmniMotion and SurgMotion references (which run 20 iterations on raft-things).

    ``checkpoint: auto`` reads the file torchvision itself caches for the model's default
    weights, ``$TORCH_HOME/hub/checkpoints/raft_large_C_T_SKHT_V2-ff5fadd5.pth`` (or
    ``raft_small_C_T_V2-01064c6d.pth`` for ``model: small``); nothing is ever downloaded. A path
    may hold a torchvision state dict or the original princeton-vl checkpoint
    (``raft-things.pth``, ``raft-small.pth``), whose keys are renamed on load.
    """

    name: str = "raft"
    checkpoint: str | None = "auto"  # "auto" (torchvision cache file), a .pth path, or null
    fallback: str | None = "dis"  # weight-free flow run instead when the checkpoint is missing
    device: str = "auto"  # "auto" (the run's device), "cpu" or "cuda[:N]"
    model: str = "large"  # "large" (raft_large, 5.3 M params) or "small" (raft_small, 1.0 M)
    weights: str = "DEFAULT"  # torchvision weights whose file checkpoint=auto reads: DEFAULT
    # (C_T_SKHT_V2 large, C_T_V2 small), or a member of Raft_Large_Weights / Raft_Small_Weights
    iters: int = 20  # recurrent refinement iterations (the references use 20; torchvision 12)
    batch_size: int = 4  # frame pairs per network call (memory ~ batch x (H/8 x W/8)^2 floats)
