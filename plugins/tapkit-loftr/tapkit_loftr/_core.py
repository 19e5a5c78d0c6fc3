"""LoFTR as a tapkit long-range matcher (kornia's model, local weights only).

kornia's ``LoFTR(pretrained=...)`` downloads its checkpoint (and retries for seconds when
offline), so the model is built with ``pretrained=None`` and the state dict is loaded here
from the file kornia would have cached, or from a path.

Coordinates. The frames are matched at a size whose sides are multiples of 8 (the reference
floors the frame size to multiples of 8; ``resize_to`` sets the long side instead), and the
matches are mapped back to pixels of the frames given, which the reference never does
(docs/reference.md §7.6). LoFTR's keypoints are in the frame of its reference implementation,
where the centre of pixel (x, y) is at (x + 0.5, y + 0.5) (kornia's LoFTR docstring,
"Convention"): a corner-origin frame, in which resizing is a pure scaling. So a keypoint k of
the resized image is at ``k * (W / W_resized) - 0.5`` in tapkit's pixel-centre frame.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from kornia.feature import LoFTR
from kornia.feature.loftr.loftr import default_cfg
from kornia.feature.loftr.loftr import urls as KORNIA_URLS

from tapkit.components.device import resolve_device as shared_resolve_device
from tapkit.components.matcher import Matcher
from tapkit.components.weights import find_checkpoint, load_checkpoint, torch_hub_checkpoint
from tapkit.errors import ConfigError, WeightsError
from tapkit.types import Matches
from tapkit_loftr.config import LoFTRConfig

log = logging.getLogger(__name__)

#: LoFTR's coarse stride: the matched image sides are multiples of it.
STRIDE = 8
#: ITU-R BT.601 luma weights, as cv2.imread(..., IMREAD_GRAYSCALE) in the reference.
LUMA = (0.299, 0.587, 0.114)


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; an unavailable CUDA is an error."""
    return torch.device(shared_resolve_device(None if device is None else str(device), "matcher.device"))


def variant_urls(variant: str) -> list[str]:
    """kornia's download URLs of a variant (the first names the cache file)."""
    if variant not in KORNIA_URLS:
        raise ConfigError(
            f"matcher=loftr: unknown variant {variant!r}",
            hint=f"matcher.variant is one of: {', '.join(KORNIA_URLS)}",
        )
    urls = KORNIA_URLS[variant]
    return [urls] if isinstance(urls, str) else list(urls)


def auto_checkpoint(variant: str) -> Path:
    """The file kornia's ``LoFTR(pretrained=variant)`` caches (and ``checkpoint: auto`` reads)."""
    return torch_hub_checkpoint(variant_urls(variant)[0])


def network_size(height: int, width: int, resize_to: int | None) -> tuple[int, int]:
    """The (height, width) frames are matched at: multiples of :data:`STRIDE`.

    Args:
        height: frame height.
        width: frame width.
        resize_to: long side to resize to, or ``None`` for the frame size floored to
            multiples of 8 (the reference's ``(W // 8 * 8, H // 8 * 8)``).
    """
    if resize_to is None:
        return max(STRIDE, height // STRIDE * STRIDE), max(STRIDE, width // STRIDE * STRIDE)
    scale = resize_to / max(height, width)

    def side(n: int) -> int:
        return max(STRIDE, round(n * scale / STRIDE) * STRIDE)

    return side(height), side(width)


def to_frame_pixels(keypoints: np.ndarray, scale_xy: tuple[float, float]) -> np.ndarray:
    """LoFTR keypoints of the resized image -> pixel-centre (x, y) of the original frame.

    Args:
        keypoints: float [M, 2], (x, y) in LoFTR's corner-origin frame of the resized image.
        scale_xy: (W / W_resized, H / H_resized).

    Returns:
        float32 [M, 2], (x, y) with pixel centres at integers (tapkit's convention).

    Example:
        >>> to_frame_pixels(np.array([[0.0, 0.0], [48.0, 44.0]]), (100 / 96, 90 / 88))
        array([[-0.5, -0.5],
               [49.5, 44.5]], dtype=float32)
    """
    scale = np.asarray(scale_xy, dtype=np.float64)
    return (np.asarray(keypoints, dtype=np.float64) * scale - 0.5).astype(np.float32)


def load_loftr_state_dict(model: LoFTR, path: Path) -> None:
    """Load a LoFTR checkpoint: kornia's files (``{"state_dict": ...}``), the original
    zju3dv Lightning checkpoints (keys under ``matcher.``, which kornia strips) or a bare
    state dict.

    Raises:
        WeightsError: the file cannot be read or does not fit the model.
    """
    hint = "give kornia's loftr_<variant>.ckpt, zju3dv's outdoor_ds.ckpt or a LoFTR state dict"
    checkpoint = load_checkpoint(path, component="matcher=loftr", hint=hint)
    state_dict = checkpoint
    if isinstance(checkpoint, Mapping) and isinstance(checkpoint.get("state_dict"), Mapping):
        state_dict = checkpoint["state_dict"]  # as kornia's pretrained loading does
    if not isinstance(state_dict, Mapping) or not state_dict:
        raise WeightsError(f"matcher=loftr: {path} holds no state dict", hint=hint)
    try:
        model.load_state_dict(dict(state_dict), strict=True)
    except RuntimeError as exc:
        raise WeightsError(
            f"matcher=loftr: {path} does not fit kornia's LoFTR: {exc}", hint=hint
        ) from exc


def build_loftr(variant: str) -> LoFTR:
    """kornia's LoFTR with random weights (never its downloader), configured for ``variant``."""
    config = copy.deepcopy(default_cfg)
    if variant == "indoor_new":  # what kornia does for that checkpoint
        config["coarse"]["temp_bug_fix"] = True
    return LoFTR(pretrained=None, config=config)


class LoFTRMatcher(Matcher):
    """Dense detector-free matches between two frames, in pixels of those frames.

    Args:
        config: the ``matcher=loftr`` options.
        device: where to run; ``None`` takes ``config.device`` (``"auto"``: CUDA if present).

    Raises:
        MissingWeights: the checkpoint file is not on disk (the message names the path).
        WeightsError: the file does not hold LoFTR weights.
    """

    def __init__(self, config: LoFTRConfig, device: str | None = None) -> None:
        resolved = resolve_device(device if device is not None else config.device)
        super().__init__(config, str(resolved))
        self.torch_device = resolved
        if config.max_matches is not None and config.max_matches < 0:
            raise ConfigError(f"matcher=loftr: max_matches must be >= 0, got {config.max_matches}")
        if config.resize_to is not None and config.resize_to < STRIDE:
            raise ConfigError(f"matcher=loftr: resize_to must be >= 8, got {config.resize_to}")
        urls = variant_urls(config.variant)
        self.checkpoint = find_checkpoint(
            config.checkpoint,
            component="matcher=loftr",
            auto_path=torch_hub_checkpoint(urls[0]),
            source=" or ".join(urls),
            fallback=config.fallback,
        )
        self.model = build_loftr(config.variant)
        if self.checkpoint is not None:
            load_loftr_state_dict(self.model, self.checkpoint)
            log.info("matcher=loftr: loaded %s", self.checkpoint)
        else:
            log.warning("matcher=loftr: random weights (checkpoint=null): for tests only")
        # random-weight LoFTR comes in training mode, whose coarse matching needs ground truth
        self.model.eval().requires_grad_(False).to(self.torch_device)
        self.model.coarse_matching.thr = float(config.coarse_threshold)

    def _gray(self, image: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
        """uint8 [H, W, 3] RGB -> float32 [1, 1, h, w] grayscale in [0, 1] on the device."""
        rgb = torch.from_numpy(np.ascontiguousarray(image)).to(self.torch_device)
        weights = torch.tensor(LUMA, device=self.torch_device)
        gray = (rgb.float() @ weights).div_(255.0)[None, None]
        if tuple(gray.shape[-2:]) != size:
            gray = F.interpolate(
                gray, size=size, mode="bilinear", align_corners=False, antialias=True
            )
        return gray.clamp_(0.0, 1.0)

    @torch.no_grad()
    def __call__(self, image_i: np.ndarray, image_j: np.ndarray) -> Matches:
        """Match two frames.

        Args:
            image_i: uint8 [H, W, 3], RGB.
            image_j: uint8 [H, W, 3], RGB, the same size.

        Returns:
            :class:`Matches` in pixels of the given frames (x, y), most confident first, scores
            (LoFTR's coarse dual-softmax confidence) in [0, 1], at most ``max_matches``.
        """
        image_i, image_j = np.asarray(image_i), np.asarray(image_j)
        if image_i.shape != image_j.shape or image_i.ndim != 3 or image_i.shape[2] != 3:
            raise ValueError(
                f"matcher=loftr: expected two uint8 [H, W, 3] frames of the same size, got "
                f"{image_i.shape} and {image_j.shape}"
            )
        height, width = image_i.shape[:2]
        size = network_size(height, width, self.config.resize_to)
        out = self.model({"image0": self._gray(image_i, size), "image1": self._gray(image_j, size)})
        keypoints_i = out["keypoints0"].float().cpu().numpy()
        keypoints_j = out["keypoints1"].float().cpu().numpy()
        score = out["confidence"].float().cpu().numpy()
        scale = (width / size[1], height / size[0])
        xy_i = to_frame_pixels(keypoints_i, scale)
        xy_j = to_frame_pixels(keypoints_j, scale)
        keep = (score > self.config.confidence_threshold) & inside(xy_i, height, width)
        keep &= inside(xy_j, height, width)
        order = np.argsort(-score[keep], kind="stable")
        if self.config.max_matches is not None:
            order = order[: self.config.max_matches]
        index = np.flatnonzero(keep)[order]
        return Matches(xy_i[index], xy_j[index], np.clip(score[index], 0.0, 1.0))

    def describe(self) -> dict[str, Any]:
        """What ran, for metrics.json."""
        return {
            "name": self.config.name,
            "variant": self.config.variant,
            "checkpoint": str(self.checkpoint) if self.checkpoint is not None else "random",
            "resize_to": self.config.resize_to,
        }


def inside(xy: np.ndarray, height: int, width: int) -> np.ndarray:
    """bool [M]: (x, y) within the frame, pixel edges included ([-0.5, W - 0.5])."""
    return (
        (xy[:, 0] >= -0.5)
        & (xy[:, 0] <= width - 0.5)
        & (xy[:, 1] >= -0.5)
        & (xy[:, 1] <= height - 0.5)
    )
