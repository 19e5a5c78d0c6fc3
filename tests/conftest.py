"""Shared fixtures. Tests never see the developer's installed plugins: entry-point autoload is
off, and each test that needs a plugin manager gets a fresh one with exactly the plugins it
names (the built-ins and this repository's first-party plugins)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Before anything imports tapkit.plugins' default host.
os.environ["TAPKIT_DISABLE_PLUGIN_AUTOLOAD"] = "1"
os.environ.pop("TAPKIT_PLUGINS", None)

REPO = Path(__file__).resolve().parents[1]
#: The real clips of ../shared/data/real (absent on some machines: tests skip cleanly).
REAL_DATA = REPO.parent / "shared" / "data" / "real"

#: First-party plugins under plugins/ (their modules, if installed).
FIRST_PARTY = ("tapkit_raft.plugin", "tapkit_loftr.plugin", "tapkit_sam.plugin")


def first_party_available() -> tuple[str, ...]:
    import importlib.util

    return tuple(m for m in FIRST_PARTY if importlib.util.find_spec(m.split(".")[0]))


@pytest.fixture
def host():
    """A fresh plugin host with the built-ins and the first-party plugins, set as the
    process-wide one for the test's duration."""
    from tapkit.plugins import create_host, set_host

    fresh = create_host(autoload=False, extra=first_party_available())
    set_host(fresh)
    yield fresh
    set_host(None)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Every test gets its own preprocessing cache; the synthetic demo is shared per session."""
    monkeypatch.setenv("TAPKIT_CACHE", str(tmp_path_factory.getbasetemp() / "tapkit-cache"))


@pytest.fixture
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.skip(f"real clips not found at {REAL_DATA}")
    return REAL_DATA
