"""train.precision=auto: the probe patched both ways, explicit choices, the cached probe."""

from __future__ import annotations

import json
import logging

import pytest

from tapkit.engine import precision as P
from tapkit.errors import ConfigError


def _probe(onednn: bool, fp32: float, bf16: float):
    result = P.ProbeResult(fp32_gflops=fp32, bf16_gflops=bf16, onednn_bf16=onednn,
                           capability="AVX512" if onednn else "AVX2")
    return lambda cache_dir: result


NATIVE = _probe(True, 150.0, 900.0)  # AMX-like: bf16 6x fp32
AVX2 = _probe(False, 140.0, 1.0)  # AVX2-only: bf16 emulated, 140x slower
CLAIMED_BUT_SLOW = _probe(True, 150.0, 100.0)  # oneDNN says yes, the GEMM says otherwise


class TestAuto:
    def test_native_bf16_cpu_trains_in_bf16(self):
        choice = P.choose_precision("auto", "cpu", probe=NATIVE)
        assert choice.precision == "bf16-mixed"
        assert choice.reason.startswith("auto: native bf16")
        assert choice.probe["bf16_speedup"] == pytest.approx(6.0)

    def test_avx2_cpu_trains_in_fp32(self):
        choice = P.choose_precision("auto", "cpu", probe=AVX2)
        assert choice.precision == "32-true"
        assert "no native bf16" in choice.reason and "AVX2" in choice.reason

    def test_onednn_claim_is_checked_by_the_gemm(self):
        choice = P.choose_precision("auto", "cpu", probe=CLAIMED_BUT_SLOW)
        assert choice.precision == "32-true"
        assert "bf16 is slower" in choice.reason

    def test_cuda_follows_the_gpu(self, monkeypatch):
        import torch

        monkeypatch.setattr(torch.cuda, "get_device_name", lambda index=None: "Test GPU")
        for supported, expected in ((True, "bf16-mixed"), (False, "32-true")):
            monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda s=supported: s)
            choice = P.choose_precision("auto", "gpu", "cuda:0", probe=AVX2)
            assert choice.precision == expected
            assert "Test GPU" in choice.reason


class TestExplicit:
    def test_slow_explicit_bf16_is_honoured_with_one_warning(self, caplog):
        with caplog.at_level(logging.WARNING, logger="tapkit.engine.precision"):
            choice = P.choose_precision("bf16-mixed", "cpu", probe=AVX2)
        assert choice.precision == "bf16-mixed"
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "140x slower" in warnings[0].getMessage()

    def test_fast_explicit_choices_do_not_warn(self, caplog):
        with caplog.at_level(logging.WARNING, logger="tapkit.engine.precision"):
            assert P.choose_precision("bf16-mixed", "cpu", probe=NATIVE).precision == "bf16-mixed"
            assert P.choose_precision("32-true", "cpu", probe=AVX2).precision == "32-true"
        assert not [r for r in caplog.records if r.levelno == logging.WARNING]

    def test_unknown_precision_is_a_config_error(self):
        with pytest.raises(ConfigError, match=r"(?s)train.precision='fp7'.*auto, 32-true"):
            P.choose_precision("fp7", "cpu", probe=AVX2)


class TestCachedProbe:
    def test_measured_once_per_machine(self, tmp_path, monkeypatch):
        calls = []

        def fake_probe():
            calls.append(1)
            return P.ProbeResult(120.0, 2.0, False, "AVX2")

        monkeypatch.setattr(P, "gemm_probe", fake_probe)
        first = P.cached_probe(tmp_path)
        second = P.cached_probe(tmp_path)
        assert len(calls) == 1
        assert second.fp32_gflops == first.fp32_gflops == 120.0
        stored = json.loads((tmp_path / "machine" / "precision_probe.json").read_text())
        assert list(stored) == [P.machine_key()]

    def test_an_emulated_isa_is_another_machine(self, tmp_path, monkeypatch):
        calls = []
        monkeypatch.setattr(P, "gemm_probe",
                            lambda: calls.append(1) or P.ProbeResult(100.0, 500.0, True, "X"))
        P.cached_probe(tmp_path)
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
        P.cached_probe(tmp_path)
        assert len(calls) == 2
        assert len(json.loads((tmp_path / "machine" / "precision_probe.json").read_text())) == 2

    def test_a_damaged_cache_is_measured_again(self, tmp_path, monkeypatch):
        path = tmp_path / "machine" / "precision_probe.json"
        path.parent.mkdir()
        path.write_text('{"truncated')
        monkeypatch.setattr(P, "gemm_probe", lambda: P.ProbeResult(100.0, 1.0, False, "AVX2"))
        assert P.cached_probe(tmp_path).fp32_gflops == 100.0
        assert P.machine_key() in json.loads(path.read_text())


def test_the_real_probe_measures_both_dtypes():
    result = P.gemm_probe(size=64, repeats=1)
    assert result.fp32_gflops > 0 and result.bf16_gflops > 0
    assert result.capability
    # oneDNN's answer and the probe are recorded as they are, not assumed.
    assert isinstance(result.onednn_bf16, bool)
