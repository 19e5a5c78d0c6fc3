"""Weight-free optical-flow supervisors from OpenCV: DIS and Farneback.

Both run on the CPU (OpenCV has no GPU path in opencv-python-headless); inputs on another
device are copied to the host, and the flow is returned on :attr:`FlowSupervisor.device`, so
they drop into a GPU run unchanged. OpenCV's flow works on 8-bit grayscale, converted with
``cv2.COLOR_RGB2GRAY`` (ITU-R 601 luma), the conversion OpenCV's own samples use.

Measured on the 2-core CI machine (MEASURED.md): DIS medium 4.5 ms per pair at 256x256 and
20-25 ms at 640x512; Farneback 12 / 65-74 ms. Farneback breaks on large motion.

Example:
    >>> import torch
    >>> from tapkit.builtin.config import DISConfig
    >>> from tapkit.testing import textured_pair
    >>> a, b, true_flow = textured_pair()
    >>> flow = DISFlow(DISConfig())(torch.from_numpy(a[None]), torch.from_numpy(b[None]))
    >>> tuple(flow.shape), flow.dtype
    ((1, 64, 80, 2), torch.float32)
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
import torch

from tapkit.builtin.config import DISConfig, FarnebackConfig, weight_free_description
from tapkit.components.flow import FlowSupervisor
from tapkit.errors import ConfigError

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def _to_gray_batch(images: torch.Tensor) -> list[np.ndarray]:
    """uint8 [B, H, W, 3] RGB (any device) -> B contiguous uint8 [H, W] grayscale arrays."""
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"expected uint8 [B, H, W, 3] RGB images, got shape {tuple(images.shape)}")
    array = images.detach().to("cpu").numpy()
    if array.dtype != np.uint8:
        # Accept float images in [0, 255] too, but the contract is uint8.
        array = np.clip(np.rint(array), 0, 255).astype(np.uint8)
    return [cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY) for image in array]


@contextlib.contextmanager
def _cv2_threads(threads: int) -> Iterator[None]:
    """Set OpenCV's (process-wide) thread count for the duration of a call, then restore it."""
    if threads <= 0:
        yield
        return
    previous = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        yield
    finally:
        cv2.setNumThreads(previous)


class _OpenCVFlow(FlowSupervisor):
    """Shared batching: a CPU loop over pairs, one flow field per pair."""

    threads = 0

    def _pair_flow(self, gray_i: np.ndarray, gray_j: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def __call__(self, images_i: torch.Tensor, images_j: torch.Tensor) -> torch.Tensor:
        """Flow from each image of ``images_i`` to the same-index image of ``images_j``.

        Args:
            images_i: uint8 [B, H, W, 3], RGB, on any device.
            images_j: uint8 [B, H, W, 3], RGB, same shape.

        Returns:
            float32 [B, H, W, 2] on :attr:`device`, (dx, dy) in pixels.
        """
        if images_i.shape != images_j.shape:
            raise ValueError(
                f"images_i and images_j differ in shape: {tuple(images_i.shape)} vs "
                f"{tuple(images_j.shape)}"
            )
        gray_i, gray_j = _to_gray_batch(images_i), _to_gray_batch(images_j)
        with _cv2_threads(self.threads):
            flows = [self._pair_flow(a, b) for a, b in zip(gray_i, gray_j)]
        height, width = images_i.shape[1:3]
        out = np.stack(flows) if flows else np.zeros((0, height, width, 2), np.float32)
        return torch.from_numpy(out.astype(np.float32, copy=False)).to(self.device)


class DISFlow(_OpenCVFlow):
    """OpenCV's Dense Inverse Search flow (Kroeger et al., ECCV 2016).

    Args:
        config: :class:`~tapkit.builtin.config.DISConfig` (preset and overrides).
        device: where returned flows live; computation is always on the CPU.
    """

    def __init__(self, config: DISConfig, device: str | torch.device = "cpu") -> None:
        super().__init__(config, device)
        if config.preset not in _DIS_PRESETS:
            raise ConfigError(
                f"flow=dis: unknown preset {config.preset!r}",
                hint=f"use one of {', '.join(_DIS_PRESETS)}",
            )
        self.threads = int(config.threads)
        self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[config.preset])
        if config.finest_scale is not None:
            self._dis.setFinestScale(int(config.finest_scale))
        if config.variational_iterations is not None:
            self._dis.setVariationalRefinementIterations(int(config.variational_iterations))
        self._dis.setUseSpatialPropagation(bool(config.use_spatial_propagation))

    def _pair_flow(self, gray_i: np.ndarray, gray_j: np.ndarray) -> np.ndarray:
        # DIS keeps no state between calls (no flow initialisation is passed), so the batched
        # loop gives exactly the per-pair result.
        return self._dis.calc(gray_i, gray_j, None)

    def describe(self) -> dict[str, Any]:
        # The thread count changes the speed, not the flow.
        return weight_free_description(self.config, leave_out=("threads",))


class FarnebackFlow(_OpenCVFlow):
    """OpenCV's Farneback polynomial-expansion flow (small motion only).

    Args:
        config: :class:`~tapkit.builtin.config.FarnebackConfig`.
        device: where returned flows live; computation is always on the CPU.
    """

    def __init__(self, config: FarnebackConfig, device: str | torch.device = "cpu") -> None:
        super().__init__(config, device)
        if config.poly_n not in (5, 7):
            # OpenCV accepts other values but documents 5 and 7 only (with sigma 1.1 and 1.5).
            raise ConfigError(
                f"flow=farneback: poly_n must be 5 or 7, got {config.poly_n}",
                hint="use poly_n=5 with poly_sigma=1.1, or poly_n=7 with poly_sigma=1.5",
            )

    def _pair_flow(self, gray_i: np.ndarray, gray_j: np.ndarray) -> np.ndarray:
        c = self.config
        return cv2.calcOpticalFlowFarneback(
            gray_i,
            gray_j,
            None,
            c.pyr_scale,
            c.levels,
            c.winsize,
            c.iterations,
            c.poly_n,
            c.poly_sigma,
            0,
        )

    def describe(self) -> dict[str, Any]:
        return weight_free_description(self.config)
