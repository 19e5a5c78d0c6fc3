"""tapkit.engine.allocator: the host allocator setting of CPU training.

The effect is checked where it is visible without timing anything: page faults. A loop of
"steps" that each allocate, touch and free a handful of 8-64 MiB buffers (the sizes of a
paper-sized step's activations) faults every buffer in again on every step with glibc's
defaults (each is mmap-backed and unmapped on free), and, with the setting, settles on
reusing the heap's pages within a few steps. Each case runs in a fresh interpreter (the
setting is process-wide and permanent).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from tapkit.engine import allocator
from tapkit.engine.config import TrainConfig
from tapkit.engine.fit import host_allocator
from tapkit.errors import ConfigError

GLIBC_LINUX = allocator._why_not_tunable() is None

STEPS = textwrap.dedent("""
    import json, resource, sys
    import torch
    from tapkit.engine.allocator import tune_host_allocator
    done = tune_host_allocator(sys.argv[1])
    sizes = json.loads(sys.argv[2])
    faults = []
    for _ in range(int(sys.argv[3])):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        buffers = [torch.empty(mib * 256 * 1024).fill_(1.0) for mib in sizes]
        del buffers
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(json.dumps({"done": done, "faults": faults}))
""")


def _steps(mode: str, sizes_mib=(64, 16, 32, 64, 8, 64), steps: int = 8) -> dict:
    result = subprocess.run([sys.executable, "-c", STEPS, mode, json.dumps(list(sizes_mib)),
                             str(steps)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not GLIBC_LINUX, reason="the setting exists for glibc on Linux only")
def test_tuned_stops_faulting_the_buffers_in_every_step():
    tuned, system = _steps("tuned"), _steps("system")
    assert tuned["done"].startswith("glibc malloc tuned")
    assert system["done"] == "system (train.host_allocator=system)"
    pages = 248 * 256  # 248 MiB of 4 KiB pages per step
    # glibc's defaults: every step faults (nearly) all of its pages in again.
    assert min(system["faults"]) > 0.8 * pages
    # The setting: the first step faults them in, the last steps reuse them.
    assert tuned["faults"][0] > 0.8 * pages
    assert sum(tuned["faults"][-3:]) < 0.25 * sum(system["faults"][-3:])


@pytest.mark.skipif(not GLIBC_LINUX, reason="the setting exists for glibc on Linux only")
def test_a_step_that_frees_gigabytes_is_not_trimmed_and_faulted_in_again():
    # 2.5 GiB per step, all freed at its end, as a paper-sized backward pass frees its
    # activations: a finite trim threshold (glibc's default, or the 1 GiB this setting once
    # used: 1.9 GiB faulted in again every step of this loop) hands the heap's top back to
    # the kernel every step. Two steps to settle, then nothing.
    tuned = _steps("tuned", sizes_mib=(64,) * 40, steps=5)
    pages = 40 * 64 * 256
    assert tuned["faults"][0] > 0.8 * pages
    assert max(tuned["faults"][2:]) < 0.05 * pages


class TestModes:
    @pytest.fixture(autouse=True)
    def fresh_state(self, monkeypatch):
        monkeypatch.setattr(allocator, "_state", None)

    def test_an_unknown_mode_is_refused(self):
        with pytest.raises(ValueError, match="host_allocator='fast'.*tuned, system"):
            allocator.tune_host_allocator("fast")

    def test_the_first_call_decides_for_the_process(self):
        assert allocator.tune_host_allocator("system") == "system (train.host_allocator=system)"
        assert allocator.tune_host_allocator("tuned") == "system (train.host_allocator=system)"

    @pytest.mark.parametrize("preload", ["/usr/lib/libjemalloc.so.2", "libtcmalloc_minimal.so"])
    def test_a_preloaded_allocator_is_left_alone(self, monkeypatch, preload):
        monkeypatch.setattr(allocator.sys, "platform", "linux")
        monkeypatch.setattr(allocator.platform, "libc_ver", lambda: ("glibc", "2.39"))
        monkeypatch.setenv("LD_PRELOAD", preload)
        done = allocator.tune_host_allocator("tuned")
        assert done.startswith("system (") and "preloaded" in done

    def test_glibc_tunables_take_precedence(self, monkeypatch):
        monkeypatch.setattr(allocator.sys, "platform", "linux")
        monkeypatch.setattr(allocator.platform, "libc_ver", lambda: ("glibc", "2.39"))
        monkeypatch.delenv("LD_PRELOAD", raising=False)
        monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.mmap_max=0")
        assert allocator.tune_host_allocator("tuned") == "system (GLIBC_TUNABLES sets malloc)"

    @pytest.mark.parametrize("platform_name, libc, words", [
        ("darwin", ("", ""), "not Linux: darwin"),
        ("linux", ("musl", "1.2"), "not glibc: musl"),
    ])
    def test_other_platforms_are_left_alone(self, monkeypatch, platform_name, libc, words):
        monkeypatch.setattr(allocator.sys, "platform", platform_name)
        monkeypatch.setattr(allocator.platform, "libc_ver", lambda: libc)
        assert allocator.tune_host_allocator("tuned") == f"system ({words})"


class TestTrackerSetting:
    def test_a_bad_value_is_a_config_error_naming_the_option(self):
        with pytest.raises(ConfigError, match="train.host_allocator='heap'") as caught:
            host_allocator(TrainConfig(host_allocator="heap"), "cpu")
        assert "tuned, system" in caught.value.hint

    def test_gpu_training_leaves_malloc_alone(self, monkeypatch):
        monkeypatch.setattr(allocator, "_state", None)
        assert host_allocator(TrainConfig(), "gpu") == "system (training on gpu)"
        assert allocator._state is None  # nothing was applied

    def test_the_setting_does_not_change_the_fingerprint(self):
        from tapkit.engine.checkpoint import fingerprint
        from tapkit.engine.config import RenderConfig
        from tapkit.engine.losses.terms import builtin_terms

        loss = {term.name: term.config for term in builtin_terms() if term.enabled()}
        stamps = {fingerprint({"train": TrainConfig(host_allocator=mode), "loss": loss,
                               "render": RenderConfig(), "clip": [10, 32, 32]})
                  for mode in allocator.MODES}
        assert len(stamps) == 1  # a run resumes whichever way malloc was set
