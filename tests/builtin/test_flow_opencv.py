"""DIS and Farneback flow supervisors: the flow contract, accuracy on exact synthetic flow."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tapkit.builtin.config import DISConfig, FarnebackConfig
from tapkit.builtin.flow_opencv import DISFlow, FarnebackFlow
from tapkit.errors import ConfigError
from tapkit.testing import FlowContract, textured_pair


class TestDISContract(FlowContract):
    def make_component(self):
        return DISFlow(DISConfig())


class TestFarnebackContract(FlowContract):
    def make_component(self):
        return FarnebackFlow(FarnebackConfig())


def consecutive_tissue_epe(flow, scene) -> float:
    """Mean end-point error of ``flow`` on consecutive frames, over tissue pixels that stay
    visible (exact flow and validity from the scene)."""
    images = torch.from_numpy(scene.frames)
    predicted = flow(images[:-1], images[1:]).numpy()
    errors = []
    for i in range(scene.num_frames - 1):
        truth, valid = scene.flow(i, i + 1)
        pixels = valid & ~scene.tool_masks[i]
        errors.append(np.linalg.norm(predicted[i] - truth, axis=-1)[pixels])
    return float(np.concatenate(errors).mean())


class TestDISFlow:
    def test_recovers_a_translation(self):
        a, b, truth = textured_pair(96, 128, shift=(4.0, -2.5))
        out = DISFlow(DISConfig())(torch.from_numpy(a[None]), torch.from_numpy(b[None]))[0]
        inner = out[16:-16, 16:-16].numpy()
        assert np.abs(inner - truth[16:-16, 16:-16]).mean() < 0.2

    def test_tissue_end_point_error(self, scene):
        # measured 0.113 px mean EPE on 2026-12-13: seed-0 scene, 16 frames
        # 256x256, 15 consecutive pairs, visible tissue pixels, preset medium.
        assert consecutive_tissue_epe(DISFlow(DISConfig()), scene) < 0.2

    def test_presets_and_overrides(self):
        a, b, _ = textured_pair()
        for preset in ("ultrafast", "fast", "medium"):
            flow = DISFlow(DISConfig(preset=preset, finest_scale=1, variational_iterations=2))
            out = flow(torch.from_numpy(a[None]), torch.from_numpy(b[None]))
            assert out.shape == (1, 64, 80, 2)
            assert flow.describe()["preset"] == preset

    def test_unknown_preset_is_a_config_error(self):
        with pytest.raises(ConfigError, match="unknown preset"):
            DISFlow(DISConfig(preset="slow"))

    def test_threads_setting_is_restored(self):
        import cv2

        before = cv2.getNumThreads()
        a, b, _ = textured_pair()
        DISFlow(DISConfig(threads=1))(torch.from_numpy(a[None]), torch.from_numpy(b[None]))
        assert cv2.getNumThreads() == before

    def test_empty_batch(self):
        empty = torch.zeros((0, 32, 40, 3), dtype=torch.uint8)
        assert DISFlow(DISConfig())(empty, empty).shape == (0, 32, 40, 2)

    @pytest.mark.gpu
    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    def test_cuda_inputs_and_outputs(self):
        a, b, _ = textured_pair()
        flow = DISFlow(DISConfig(), device="cuda")
        out = flow(torch.from_numpy(a[None]).cuda(), torch.from_numpy(b[None]).cuda())
        assert out.device.type == "cuda" and out.dtype == torch.float32


class TestFarnebackFlow:
    def test_tissue_end_point_error(self, scene):
        # measured 0.210 px mean EPE on 2026-12-13, same scene and pixels as DIS.
        assert consecutive_tissue_epe(FarnebackFlow(FarnebackConfig()), scene) < 0.3

    def test_rejects_undocumented_poly_n(self):
        with pytest.raises(ConfigError, match="poly_n"):
            FarnebackFlow(FarnebackConfig(poly_n=9))
