"""Device validation (tapkit.components.device): one DeviceError naming the value, before any
work. CUDA is faked through ``torch.cuda`` where a test needs it present."""

from __future__ import annotations

import re

import pytest
import torch
from omegaconf import OmegaConf

from tapkit.components.device import check_trainer, resolve_device
from tapkit.errors import DeviceError


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)


@pytest.fixture
def two_gpus(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)


class TestResolveDevice:
    @pytest.mark.parametrize("name", ["tpu", "gpu", "cuda:x", "CUDA", "cuda:-1", "mps:0"])
    def test_not_a_device(self, name):
        with pytest.raises(DeviceError, match=f"device={name} is not a device") as info:
            resolve_device(name)
        assert "cuda:N" in info.value.hint

    def test_cuda_absent(self, no_cuda):
        assert resolve_device("auto") == "cpu" and resolve_device("cpu") == "cpu"
        for name in ("cuda", "cuda:0"):
            with pytest.raises(DeviceError, match=f"flow.device={name} .*CUDA is not available"):
                resolve_device(name, "flow.device")

    def test_cuda_index_beyond_the_count(self, two_gpus):
        assert resolve_device("auto") == "cuda" and resolve_device("cuda:1") == "cuda:1"
        with pytest.raises(DeviceError, match=r"device=cuda:2 .* 2 CUDA device\(s\)") as info:
            resolve_device("cuda:2")
        assert "cuda:0 .. cuda:1" in info.value.hint


class TestCheckTrainer:
    @pytest.mark.parametrize("node", [None, {}, {"accelerator": "cpu", "devices": 4},
                                      {"accelerator": "auto"}])
    def test_cpu_and_auto_pass_anywhere(self, no_cuda, node):
        check_trainer(node)

    @pytest.mark.parametrize("node", [{"accelerator": "gpu", "devices": 1},
                                      {"accelerator": "gpu", "devices": 2, "strategy": "ddp"},
                                      {"accelerator": "cuda"}])
    def test_gpus_without_cuda(self, no_cuda, node):
        with pytest.raises(DeviceError, match="CUDA is not available") as info:
            check_trainer(node)
        assert f"accelerator={node['accelerator']}" in info.value.message
        assert "trainer=cpu" in info.value.hint

    def test_accelerator_tapkit_does_not_train_with(self):
        with pytest.raises(DeviceError, match="accelerator=tpu"):
            check_trainer({"accelerator": "tpu"})

    @pytest.mark.parametrize("devices", [1, 2, "2", [0, 1], "0,1", -1, "auto"])
    def test_gpus_that_exist(self, two_gpus, devices):
        check_trainer({"accelerator": "gpu", "devices": devices})

    @pytest.mark.parametrize("devices", [3, "4", [0, 2], "1,2"])
    def test_more_gpus_than_there_are(self, two_gpus, devices):
        with pytest.raises(DeviceError, match=re.escape(f"trainer.devices={devices}")):
            check_trainer(OmegaConf.create({"accelerator": "gpu", "devices": devices}))


def test_the_run_checks_device_and_trainer_before_reading(no_cuda, host, tmp_path):
    """RunSettings resolves the device, and the pipeline checks the trainer, before any data
    is read: both are DeviceErrors naming the setting."""
    from tapkit.pipeline import RunSettings

    def settings(**top):
        return RunSettings.from_config(OmegaConf.create({"seed": 0, "cache_dir": str(tmp_path),
                                                         **top}), host.registry, tmp_path)

    assert settings(device="auto").device == "cpu"
    with pytest.raises(DeviceError, match="device=tpu"):
        settings(device="tpu")
    ddp = settings(device="cpu", trainer={"accelerator": "gpu", "devices": 2, "strategy": "ddp"})
    with pytest.raises(DeviceError, match="accelerator=gpu with strategy=ddp"):
        check_trainer(ddp.trainer)
