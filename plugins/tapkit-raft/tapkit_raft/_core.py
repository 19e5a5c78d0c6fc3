"""RAFT optical flow as a tapkit flow supervisor (torchvision's model, local weights only).

Preprocessing follows torchvision's ``OpticalFlow`` transform (uint8 -> [-1, 1]); frames are
replicate-padded to a multiple of 8, split evenly on both sides as the reference's
``InputPadder`` does (and to at least 128 px a side, which torchvision's correlation pyramid
needs), and the flow is cropped back. Checkpoints come from disk only:
torchvision's own cache file for ``checkpoint: auto``, or a path, which may also hold the
original princeton-vl weights (``raft-things.pth``) with their key names.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torchvision.models.optical_flow import (
    Raft_Large_Weights,
    Raft_Small_Weights,
    raft_large,
    raft_small,
)

from tapkit.components.device import resolve_device as shared_resolve_device
from tapkit.components.flow import FlowSupervisor
from tapkit.components.weights import find_checkpoint, load_checkpoint, torch_hub_checkpoint
from tapkit.errors import ConfigError, WeightsError
from tapkit_raft.config import RAFTConfig

log = logging.getLogger(__name__)

#: model option -> (builder, weights enum).
MODELS = {
    "large": (raft_large, Raft_Large_Weights),
    "small": (raft_small, Raft_Small_Weights),
}

#: Where the original weights are published (for checkpoint paths holding them).
PRINCETON_SOURCE = "https://github.com/princeton-vl/RAFT (download_models.sh: raft-things.pth)"


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; an unavailable CUDA is an error."""
    return torch.device(shared_resolve_device(None if device is None else str(device), "flow.device"))


def default_weights(config: RAFTConfig) -> Any:
    """The torchvision weights entry whose cached file ``checkpoint: auto`` reads."""
    if config.model not in MODELS:
        raise ConfigError(
            f"flow=raft: unknown model {config.model!r}", hint="flow.model is large or small"
        )
    enum = MODELS[config.model][1]
    try:
        return enum[config.weights]
    except KeyError:
        names = ", ".join(["DEFAULT", *enum.__members__])
        raise ConfigError(
            f"flow=raft: {enum.__name__} has no weights {config.weights!r}",
            hint=f"flow.weights is one of: {names}",
        ) from None


def auto_checkpoint(config: RAFTConfig) -> Path:
    """Where torchvision caches the weights ``checkpoint: auto`` stands for."""
    return torch_hub_checkpoint(default_weights(config).url)


# The original princeton-vl checkpoint ---------------------------------------------------

_ENCODER_TOP = {"conv1": "convnormrelu.0", "norm1": "convnormrelu.1", "conv2": "conv"}
_MOTION_ENCODER = {
    "convc1": "convcorr1.0",
    "convc2": "convcorr2.0",
    "convf1": "convflow1.0",
    "convf2": "convflow2.0",
    "conv": "conv.0",
}


def is_princeton_state_dict(state_dict: Mapping[str, Any]) -> bool:
    """Whether the keys are those of princeton-vl/RAFT (``module.fnet...``)."""
    return any(k.startswith(("module.", "fnet.", "cnet.")) for k in state_dict)


def from_princeton(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename the keys of an original RAFT checkpoint to torchvision's.

    The two implementations have the same layers (torchvision ported these weights); only
    the module names differ. The original blocks also list their downsampling norm twice
    (``normN`` and ``downsample.1``, the same module); the duplicate is dropped.

    Args:
        state_dict: the checkpoint of princeton-vl/RAFT (``raft-things.pth``,
            ``raft-small.pth``, ...), saved from ``nn.DataParallel`` (``module.`` prefix) or not.

    Returns:
        A state dict for torchvision's ``raft_large`` (or ``raft_small``).
    """
    source = {k.removeprefix("module."): v for k, v in state_dict.items()}
    renamed: dict[str, torch.Tensor] = {}
    for key, value in source.items():
        new = _rename_princeton_key(key, source)
        if new is not None:
            renamed[new] = value
    return renamed


def _rename_princeton_key(key: str, source: Mapping[str, Any]) -> str | None:
    encoder = re.match(r"^(fnet|cnet)\.(.+)$", key)
    if encoder:
        prefix = "feature_encoder" if encoder[1] == "fnet" else "context_encoder"
        rest = encoder[2]
        top = re.match(r"^(conv1|norm1|conv2)\.(.+)$", rest)
        if top:
            return f"{prefix}.{_ENCODER_TOP[top[1]]}.{top[2]}"
        block = re.match(r"^(layer\d+\.\d+)\.(conv|norm)(\d)\.(.+)$", rest)
        if block:
            name, kind, index, param = block.groups()
            # A block's norms follow its convs (norm_k after conv_k); one more norm, when
            # present, is the downsampling norm, saved a second time as downsample.1.
            num_convs = sum(
                1
                for k in source
                if re.match(rf"^{encoder[1]}\.{re.escape(name)}\.conv\d\.weight$", k)
            )
            if kind == "norm" and int(index) == num_convs + 1:
                return None
            return f"{prefix}.{name}.convnormrelu{index}.{1 if kind == 'norm' else 0}.{param}"
        return f"{prefix}.{rest}"  # layerA.B.downsample.{0,1}.* keep their names
    motion = re.match(r"^update_block\.encoder\.(\w+)\.(.+)$", key)
    if motion:
        return f"update_block.motion_encoder.{_MOTION_ENCODER[motion[1]]}.{motion[2]}"
    gru = re.match(r"^update_block\.gru\.conv([zrq])([12]?)\.(.+)$", key)
    if gru:
        return f"update_block.recurrent_block.convgru{gru[2] or 1}.conv{gru[1]}.{gru[3]}"
    mask = re.match(r"^update_block\.mask\.([02])\.(.+)$", key)
    if mask:
        return f"mask_predictor.{'convrelu.0' if mask[1] == '0' else 'conv'}.{mask[2]}"
    return key  # update_block.flow_head.* has the same names


# Loading --------------------------------------------------------------------------------


def load_raft_state_dict(model: torch.nn.Module, path: Path, config: RAFTConfig) -> str:
    """Load a checkpoint file into ``model``; returns the format found.

    Raises:
        WeightsError: the file cannot be read, or does not fit ``raft_<model>``.
    """
    state_dict = load_checkpoint(
        path, component="flow=raft",
        hint="give a torchvision RAFT state dict (.pth) or princeton-vl's raft-things.pth",
    )
    if isinstance(state_dict, Mapping):
        for wrapper in ("state_dict", "model"):
            if isinstance(state_dict.get(wrapper), Mapping):
                state_dict = state_dict[wrapper]
                break
    if not isinstance(state_dict, Mapping) or not state_dict:
        raise WeightsError(
            f"flow=raft: {path} holds no state dict (found {type(state_dict).__name__})",
            hint="give a torchvision RAFT state dict (.pth) or princeton-vl's raft-things.pth",
        )
    found = "torchvision"
    if is_princeton_state_dict(state_dict):
        state_dict = from_princeton(state_dict)
        found = "princeton-vl"
    expected = set(model.state_dict())
    given = set(state_dict)
    if expected != given:
        missing, unexpected = sorted(expected - given), sorted(given - expected)
        other = "small" if config.model == "large" else "large"
        raise WeightsError(
            f"flow=raft: {path} ({found} format) does not fit raft_{config.model}: "
            f"{len(missing)} missing keys (e.g. {missing[:3]}), {len(unexpected)} unexpected "
            f"(e.g. {unexpected[:3]})",
            hint=f"is it a raft_{other} checkpoint? then set flow.model={other}. Expected: a "
            "torchvision RAFT state dict or princeton-vl's raft-things.pth / raft-small.pth",
        )
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:  # same keys, other shapes
        raise WeightsError(
            f"flow=raft: {path} does not fit raft_{config.model}: {exc}",
            hint="check flow.model (large or small) against the checkpoint",
        ) from exc
    return found


#: torchvision's 4-level correlation pyramid needs 1/8-resolution maps of at least 16 cells.
MIN_SIDE = 128


def pad_for_raft(images: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int, int, int]]:
    """Replicate-pad [B, C, H, W] to multiples of 8, half on each side (the reference's
    ``InputPadder``, sintel mode), and to at least :data:`MIN_SIDE` per side.

    Returns:
        The padded images [B, C, H', W'] and the pads (left, right, top, bottom).
    """
    height, width = images.shape[-2:]
    pad_h = max(MIN_SIDE, height + (-height) % 8) - height
    pad_w = max(MIN_SIDE, width + (-width) % 8) - width
    pads = (pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2)
    if pad_h == 0 and pad_w == 0:
        return images, pads
    return F.pad(images, pads, mode="replicate"), pads


class RAFTFlow(FlowSupervisor):
    """Dense RAFT flow between frame pairs, batched on the component's device.

    Args:
        config: the ``flow=raft`` options.
        device: where to run; ``None`` takes ``config.device`` (``"auto"``: CUDA if present).

    Raises:
        MissingWeights: the checkpoint file is not on disk (the message names the path).
        WeightsError: the file does not hold RAFT weights of ``config.model``.

    Example:
        >>> flow = RAFTFlow(RAFTConfig(model="small", checkpoint=None, iters=2), device="cpu")
        >>> images = torch.zeros(1, 64, 80, 3, dtype=torch.uint8)
        >>> flow(images, images).shape
        torch.Size([1, 64, 80, 2])
    """

    def __init__(self, config: RAFTConfig, device: str | torch.device | None = None) -> None:
        super().__init__(config, resolve_device(device if device is not None else config.device))
        if config.iters < 1:
            raise ConfigError(f"flow=raft: iters must be at least 1, got {config.iters}")
        if config.batch_size < 1:
            raise ConfigError(f"flow=raft: batch_size must be at least 1, got {config.batch_size}")
        weights = default_weights(config)
        self.checkpoint = find_checkpoint(
            config.checkpoint,
            component="flow=raft",
            auto_path=torch_hub_checkpoint(weights.url),
            source=weights.url
            if config.checkpoint == "auto"
            else f"{weights.url} or {PRINCETON_SOURCE}",
            fallback=config.fallback,
        )
        builder = MODELS[config.model][0]
        self.model = builder(weights=None, progress=False)  # never torchvision's downloader
        self.checkpoint_format = "random"
        if self.checkpoint is not None:
            self.checkpoint_format = load_raft_state_dict(self.model, self.checkpoint, config)
            log.info(
                "flow=raft: loaded %s weights from %s", self.checkpoint_format, self.checkpoint
            )
        else:
            log.warning("flow=raft: random weights (checkpoint=null): for tests only")
        self.model.eval().requires_grad_(False).to(self.device)

    def _to_network(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 [B, H, W, 3] -> float [B, 3, H, W] in [-1, 1] on the device (torchvision's
        ``OpticalFlow`` transform)."""
        images = torch.as_tensor(images).to(self.device, non_blocking=True)
        return images.permute(0, 3, 1, 2).float().div_(255.0).mul_(2.0).sub_(1.0).contiguous()

    @torch.no_grad()
    def __call__(self, images_i: torch.Tensor, images_j: torch.Tensor) -> torch.Tensor:
        """Flow from each image of ``images_i`` to the same-index image of ``images_j``.

        Args:
            images_i: uint8 [B, H, W, 3], RGB.
            images_j: uint8 [B, H, W, 3], RGB.

        Returns:
            float32 [B, H, W, 2] on :attr:`device`, (dx, dy) pixels.
        """
        if images_i.shape != images_j.shape or images_i.ndim != 4 or images_i.shape[-1] != 3:
            raise ValueError(
                f"flow=raft: expected two uint8 [B, H, W, 3] batches of the same shape, got "
                f"{tuple(images_i.shape)} and {tuple(images_j.shape)}"
            )
        height, width = images_i.shape[1:3]
        flows = []
        for start in range(0, images_i.shape[0], self.config.batch_size):
            stop = start + self.config.batch_size
            image1, pads = pad_for_raft(self._to_network(images_i[start:stop]))
            image2, _ = pad_for_raft(self._to_network(images_j[start:stop]))
            flow = self.model(image1, image2, num_flow_updates=self.config.iters)[-1]
            left, top = pads[0], pads[2]
            flow = flow[:, :, top : top + height, left : left + width]
            flows.append(flow.permute(0, 2, 3, 1).float())
        if not flows:
            return torch.zeros((0, height, width, 2), dtype=torch.float32, device=self.device)
        return torch.cat(flows).contiguous()

    def describe(self) -> dict[str, Any]:
        """What ran, for metrics.json."""
        return {
            "name": self.config.name,
            "model": self.config.model,
            "iters": self.config.iters,
            "checkpoint": str(self.checkpoint) if self.checkpoint is not None else "random",
        }
