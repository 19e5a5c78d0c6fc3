"""SAM / MedSAM as a tapkit mask provider (segment-anything's model, local weights only).

The model is assembled from ``segment_anything.modeling`` as ``build_sam_vit_*`` does, but at
``image_size`` (1024 for the published weights; position embeddings of a checkpoint are
resized for other sizes) and never from a path segment-anything opens itself, so the file is
checked first and loaded with ``weights_only=True``.

Preprocessing follows each variant's own inference code:

- ``sam``: ``ResizeLongestSide(image_size)``, SAM's pixel mean/std, zero padding to a square
  (``SamPredictor``); boxes scaled by the same factor; logits > 0 after SAM's
  ``postprocess_masks``.
- ``medsam``: bicubic anti-aliased resize of the whole frame to ``image_size`` squared, cast to
  uint8, min-max normalised to [0, 1], no mean/std (``MedSAM_Inference.py``); boxes scaled by
  ``image_size / W`` and ``image_size / H``; sigmoid of the low-resolution logits resized to the
  frame > 0.5.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from segment_anything.modeling import (
    ImageEncoderViT,
    MaskDecoder,
    PromptEncoder,
    Sam,
    TwoWayTransformer,
)
from segment_anything.utils.transforms import ResizeLongestSide

from tapkit.components.device import resolve_device as shared_resolve_device
from tapkit.components.mask import MaskProvider
from tapkit.components.weights import find_checkpoint, load_checkpoint, torch_hub_dir
from tapkit.errors import ConfigError, DataError, WeightsError
from tapkit.types import Clip
from tapkit_sam.carry import CarryOptions, CarryResult, boxes_from_mask, carry_boxes
from tapkit_sam.config import SAMConfig

log = logging.getLogger(__name__)

#: ViT sizes of segment-anything's build_sam_vit_* (embed dim, depth, heads, global blocks).
ENCODERS: dict[str, dict[str, Any]] = {
    "vit_b": {"embed_dim": 768, "depth": 12, "num_heads": 12, "global_attn_indexes": (2, 5, 8, 11)},
    "vit_l": {
        "embed_dim": 1024,
        "depth": 24,
        "num_heads": 16,
        "global_attn_indexes": (5, 11, 17, 23),
    },
    "vit_h": {
        "embed_dim": 1280,
        "depth": 32,
        "num_heads": 16,
        "global_attn_indexes": (7, 15, 23, 31),
    },
}
#: A one-block encoder and a narrow decoder: the whole pipeline in milliseconds, for tests.
TINY = {"embed_dim": 64, "depth": 1, "num_heads": 2, "global_attn_indexes": (0,)}
#: The official SAM checkpoints (https://github.com/facebookresearch/segment-anything).
SAM_FILES = {
    "vit_b": "sam_vit_b_01ec64.pth",
    "vit_l": "sam_vit_l_0b3195.pth",
    "vit_h": "sam_vit_h_4b8939.pth",
}
SAM_URL = "https://dl.fbaipublicfiles.com/segment_anything/{}"
MEDSAM_FILE = "medsam_vit_b.pth"
MEDSAM_SOURCE = (
    "the MedSAM project, https://github.com/bowang-lab/MedSAM (its README links the "
    "medsam_vit_b.pth checkpoint)"
)
PATCH = 16
PROMPTS = ("auto", "mask", "boxes", "color")


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; an unavailable CUDA is an error."""
    return torch.device(shared_resolve_device(None if device is None else str(device), "mask.device"))


def check_config(config: SAMConfig) -> None:
    """Refuse option values that cannot work, naming the option."""
    if config.variant not in ("sam", "medsam"):
        raise ConfigError(f"mask=sam: unknown variant {config.variant!r}", hint="sam or medsam")
    if config.model_type not in ENCODERS:
        raise ConfigError(
            f"mask=sam: unknown model_type {config.model_type!r}", hint="vit_b, vit_l or vit_h"
        )
    if config.variant == "medsam" and config.model_type != "vit_b":
        raise ConfigError(
            f"mask=sam: MedSAM is a vit_b model, got model_type={config.model_type}",
            hint="set mask.model_type=vit_b, or mask.variant=sam for vit_l / vit_h",
        )
    if config.encoder not in ("vit", "tiny"):
        raise ConfigError(f"mask=sam: unknown encoder {config.encoder!r}", hint="vit or tiny")
    if config.image_size < PATCH * 4 or config.image_size % PATCH:
        raise ConfigError(
            f"mask=sam: image_size must be a multiple of {PATCH} and at least 64, got "
            f"{config.image_size}"
        )
    if config.prompt not in PROMPTS:
        raise ConfigError(
            f"mask=sam: unknown prompt {config.prompt!r}", hint=f"one of {', '.join(PROMPTS)}"
        )
    if config.prompt == "boxes":
        prompt_boxes(config)


def prompt_boxes(config: SAMConfig) -> np.ndarray:
    """float32 [K, 4]: ``config.boxes`` checked."""
    usage = "mask.boxes=[[x0,y0,x1,y1],...] in frame-0 pixels, x1 >= x0 and y1 >= y0"
    try:
        boxes = np.asarray(config.boxes if config.boxes else [], np.float32).reshape(-1, 4)
    except (TypeError, ValueError):
        raise ConfigError(f"mask=sam: bad boxes {config.boxes!r}", hint=usage) from None
    if len(boxes) == 0 or (boxes[:, 2:] < boxes[:, :2]).any():
        raise ConfigError(f"mask=sam: prompt=boxes needs boxes, got {config.boxes!r}", hint=usage)
    return boxes


def auto_checkpoint(config: SAMConfig) -> Path:
    """``$TORCH_HOME/hub/checkpoints/<medsam_vit_b.pth | sam_vit_?_*.pth>``."""
    name = MEDSAM_FILE if config.variant == "medsam" else SAM_FILES[config.model_type]
    return torch_hub_dir() / "checkpoints" / name


def checkpoint_source(config: SAMConfig) -> str:
    if config.variant == "medsam":
        return MEDSAM_SOURCE
    return SAM_URL.format(SAM_FILES[config.model_type])


def build_sam(model_type: str, image_size: int = 1024, tiny: bool = False) -> Sam:
    """segment-anything's SAM at ``image_size``, random weights, in eval mode.

    Args:
        model_type: vit_b, vit_l or vit_h (ignored when ``tiny``).
        image_size: encoder input side, a multiple of 16 (1024 for the published weights).
        tiny: a 1-block, 64-channel encoder and a 32-channel decoder (tests only).
    """
    encoder = TINY if tiny else ENCODERS[model_type]
    prompt_dim = 32 if tiny else 256
    embedding = image_size // PATCH
    sam = Sam(
        image_encoder=ImageEncoderViT(
            depth=encoder["depth"],
            embed_dim=encoder["embed_dim"],
            img_size=image_size,
            mlp_ratio=4,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            num_heads=encoder["num_heads"],
            patch_size=PATCH,
            qkv_bias=True,
            use_rel_pos=True,
            global_attn_indexes=encoder["global_attn_indexes"],
            window_size=14,
            out_chans=prompt_dim,
        ),
        prompt_encoder=PromptEncoder(
            embed_dim=prompt_dim,
            image_embedding_size=(embedding, embedding),
            input_image_size=(image_size, image_size),
            mask_in_chans=16,
        ),
        mask_decoder=MaskDecoder(
            num_multimask_outputs=3,
            transformer=TwoWayTransformer(
                depth=2, embedding_dim=prompt_dim, mlp_dim=64 if tiny else 2048, num_heads=8
            ),
            transformer_dim=prompt_dim,
            iou_head_depth=3,
            iou_head_hidden_dim=32 if tiny else 256,
        ),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    )
    return sam.eval()


def fit_to_size(state_dict: dict[str, torch.Tensor], model: Sam) -> dict[str, torch.Tensor]:
    """Resize the position embeddings of a 1024-px checkpoint to ``model``'s input size:
    the absolute embedding grid bicubically, the relative tables of the global-attention
    blocks linearly (the windowed blocks' tables do not depend on the image size)."""
    target = model.state_dict()
    out = dict(state_dict)
    for key, value in state_dict.items():
        if key not in target or target[key].shape == value.shape:
            continue
        shape = target[key].shape
        if key.endswith("pos_embed") and value.ndim == 4:  # [1, h, w, C]
            grid = value.permute(0, 3, 1, 2).float()
            grid = F.interpolate(grid, size=shape[1:3], mode="bicubic", align_corners=False)
            out[key] = grid.permute(0, 2, 3, 1).to(value.dtype)
        elif key.endswith(("rel_pos_h", "rel_pos_w")) and value.ndim == 2:  # [2s - 1, C]
            table = value.t()[None].float()
            table = F.interpolate(table, size=shape[0], mode="linear", align_corners=False)
            out[key] = table[0].t().to(value.dtype)
    return out


def load_sam_state_dict(model: Sam, path: Path, config: SAMConfig) -> None:
    """Load a SAM / MedSAM checkpoint (a ``Sam`` state dict, or one wrapped under ``model`` or
    ``state_dict`` as training scripts save them).

    Raises:
        WeightsError: unreadable, or not a ``Sam`` of ``config.model_type``.
    """
    hint = (
        f"give a segment-anything {config.model_type} checkpoint (e.g. "
        f"{SAM_FILES[config.model_type]}) or MedSAM's {MEDSAM_FILE}; set mask.model_type to "
        "the checkpoint's encoder"
    )
    state_dict = load_checkpoint(path, component="mask=sam", hint=hint)
    if isinstance(state_dict, Mapping):
        for wrapper in ("model", "state_dict"):
            if isinstance(state_dict.get(wrapper), Mapping):
                state_dict = state_dict[wrapper]
                break
    if not isinstance(state_dict, Mapping) or not state_dict:
        raise WeightsError(f"mask=sam: {path} holds no state dict", hint=hint)
    state_dict = fit_to_size(dict(state_dict), model)
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        raise WeightsError(
            f"mask=sam: {path} does not fit a SAM {config.model_type}: {str(exc)[:500]}", hint=hint
        ) from exc


class SAMBoxPredictor:
    """Box-prompted masks of one frame at a time, with the variant's preprocessing.

    Args:
        sam: the model, on its device.
        variant: ``"sam"`` or ``"medsam"``.
    """

    def __init__(self, sam: Sam, variant: str) -> None:
        self.sam = sam
        self.variant = variant
        self.size = sam.image_encoder.img_size
        self.resize = ResizeLongestSide(self.size)
        self._embedding: torch.Tensor | None = None
        self._frame_size = (0, 0)
        self._input_size = (0, 0)

    @property
    def device(self) -> torch.device:
        return self.sam.device

    def _medsam_input(self, image: np.ndarray) -> torch.Tensor:
        """MedSAM_Inference.py: resize to size x size (bicubic, anti-aliased, cast to uint8),
        min-max normalise to [0, 1]. float32 [1, 3, size, size]."""
        x = torch.from_numpy(np.ascontiguousarray(image)).to(self.device)
        x = x.permute(2, 0, 1)[None].float()
        x = F.interpolate(x, size=(self.size, self.size), mode="bicubic", antialias=True)
        x = x.clamp(0, 255).floor()  # skimage's preserve_range result .astype(np.uint8)
        low, high = x.min(), x.max()
        return (x - low) / (high - low).clamp_min(1e-8)

    def _sam_input(self, image: np.ndarray) -> torch.Tensor:
        """SamPredictor.set_image: longest side to size (PIL bilinear), mean/std, pad."""
        resized = self.resize.apply_image(np.ascontiguousarray(image))
        self._input_size = resized.shape[:2]
        x = torch.as_tensor(resized, device=self.device).permute(2, 0, 1).float()
        return self.sam.preprocess(x)[None]

    @torch.no_grad()
    def set_image(self, image: np.ndarray) -> None:
        """Encode one uint8 [H, W, 3] RGB frame."""
        self._frame_size = image.shape[:2]
        if self.variant == "medsam":
            x = self._medsam_input(image)
            self._input_size = (self.size, self.size)
        else:
            x = self._sam_input(image)
        self._embedding = self.sam.image_encoder(x)

    def _model_boxes(self, boxes: np.ndarray) -> torch.Tensor:
        height, width = self._frame_size
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        if self.variant == "medsam":
            boxes = boxes / np.array([width, height, width, height]) * self.size
        else:
            boxes = self.resize.apply_boxes(boxes, (height, width))
        return torch.as_tensor(boxes, dtype=torch.float32, device=self.device)

    @torch.no_grad()
    def predict(self, boxes: np.ndarray) -> np.ndarray:
        """bool [K, H, W]: the mask of each box (float [K, 4], frame pixels) on the frame."""
        if self._embedding is None:
            raise RuntimeError("call set_image() before predict()")
        height, width = self._frame_size
        if len(boxes) == 0:
            return np.zeros((0, height, width), bool)
        sparse, dense = self.sam.prompt_encoder(
            points=None, boxes=self._model_boxes(boxes), masks=None
        )
        low_res, _ = self.sam.mask_decoder(
            image_embeddings=self._embedding,
            image_pe=self.sam.prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
            multimask_output=False,
        )
        if self.variant == "medsam":
            probability = torch.sigmoid(low_res)
            probability = F.interpolate(
                probability, size=(height, width), mode="bilinear", align_corners=False
            )
            masks = probability > 0.5
        else:
            logits = self.sam.postprocess_masks(low_res, self._input_size, (height, width))
            masks = logits > self.sam.mask_threshold
        return masks[:, 0].cpu().numpy()


class SAMMasks(MaskProvider):
    """Tool masks of a clip from SAM or MedSAM, prompted with boxes carried frame to frame.

    Args:
        config: the ``mask=sam`` options.
        device: where to run; ``None`` takes ``config.device`` (``"auto"``: CUDA if present).

    Attributes:
        last_result: the :class:`~tapkit_sam.carry.CarryResult` of the latest call (the boxes
            prompted on each frame), for inspection.

    Raises:
        MissingWeights: the checkpoint file is not on disk (the message names the path).
        WeightsError: the file is not a SAM state dict of ``config.model_type``.
    """

    def __init__(self, config: SAMConfig, device: str | None = None) -> None:
        resolved = resolve_device(device if device is not None else config.device)
        super().__init__(config, str(resolved))
        check_config(config)
        self.checkpoint = find_checkpoint(
            config.checkpoint,
            component="mask=sam",
            auto_path=auto_checkpoint(config),
            source=checkpoint_source(config),
            fallback=config.fallback,
        )
        self.sam = build_sam(config.model_type, config.image_size, tiny=config.encoder == "tiny")
        if self.checkpoint is not None:
            load_sam_state_dict(self.sam, self.checkpoint, config)
            log.info("mask=sam: loaded %s (%s)", self.checkpoint, config.variant)
        else:
            log.warning("mask=sam: random weights (checkpoint=null): for tests only")
        self.sam.requires_grad_(False).to(resolved)
        self.predictor = SAMBoxPredictor(self.sam, config.variant)
        self.last_result: CarryResult | None = None

    def colour_masks(self, clip: Clip) -> np.ndarray:
        """bool [T, H, W] from the weight-free colour segmenter (``mask=color``), which seeds
        ``prompt: color`` and re-seeds lost objects."""
        from tapkit.builtin.config import ColorMasksConfig
        from tapkit.builtin.mask_color import ColorMasks

        options = {k: v for k, v in dict(self.config.color).items() if k != "name"}
        return ColorMasks(ColorMasksConfig(**options))(clip)

    def _min_area(self, clip: Clip) -> float:
        return max(1.0, self.config.min_area_fraction * clip.height * clip.width)

    def first_boxes(self, clip: Clip, colour: Any) -> np.ndarray:
        """float32 [K, 4]: the prompts of frame 0, from ``config.prompt``."""
        prompt = self.config.prompt
        if prompt == "auto":
            prompt = "mask" if clip.masks is not None else "color"
        if prompt == "boxes":
            return prompt_boxes(self.config)
        if prompt == "mask":
            if clip.masks is None:
                raise DataError(
                    f"mask=sam: prompt=mask needs the clip's masks, and {clip.name!r} has none",
                    hint="give data masks, or set mask.prompt=color or mask.prompt=boxes",
                )
            first = np.asarray(clip.masks[0], bool)
        else:
            first = colour(0)
        return boxes_from_mask(first, self._min_area(clip))

    def __call__(self, clip: Clip) -> np.ndarray:
        """Tool masks of every frame.

        Args:
            clip: the clip; ``clip.masks`` (if any) seeds ``prompt: mask`` / ``auto``.

        Returns:
            bool [T, H, W], True on instruments.
        """
        frames = np.asarray(clip.frames)
        if len(frames) == 0:
            return np.zeros(frames.shape[:3], bool)
        cache: dict[str, np.ndarray] = {}

        def colour(t: int) -> np.ndarray:
            if "masks" not in cache:
                cache["masks"] = np.asarray(self.colour_masks(clip), bool)
            return cache["masks"][t]

        options = CarryOptions(
            margin=float(self.config.box_margin),
            min_area=self._min_area(clip),
            reseed=bool(self.config.reseed),
            reseed_every=int(self.config.reseed_every),
            max_objects=int(self.config.max_objects),
        )
        result = carry_boxes(
            frames, self.first_boxes(clip, colour), self.predictor, colour, options
        )
        self.last_result = result
        return result.masks

    def describe(self) -> dict[str, Any]:
        """What ran, for metrics.json."""
        c = self.config
        return {
            "name": c.name,
            "variant": c.variant,
            "model_type": "tiny" if c.encoder == "tiny" else c.model_type,
            "checkpoint": str(self.checkpoint) if self.checkpoint is not None else "random",
            "prompt": c.prompt,
            "image_size": c.image_size,
        }
