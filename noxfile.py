"""nox sessions: lint, tests, one per first-party plugin, bench, docs.

Sessions run in the project's own .venv (``scripts/bootstrap.sh`` makes it): a fresh venv per
session would install torch (several GB) each time. Run them as ``.venv/bin/nox -s tests``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import nox

nox.options.default_venv_backend = "none"
nox.options.sessions = ["lint", "tests"]

ROOT = Path(__file__).parent
#: The interpreter nox runs under (.venv/bin/nox: the project venv), not `python` on PATH.
PYTHON = sys.executable
PLUGINS = sorted(p.name for p in (ROOT / "plugins").iterdir() if (p / "pyproject.toml").exists())


@nox.session
def lint(session: nox.Session) -> None:
    """ruff check of the whole tree, as .ci/run does (lint rules only; no format check).

    The rules and exclusions are pyproject.toml's [tool.ruff]; extra arguments go to ruff,
    e.g. ``nox -s lint -- --fix``.
    """
    session.run(PYTHON, "-m", "ruff", "check", ".", *session.posargs)


@nox.session
def tests(session: nox.Session) -> None:
    """The whole test suite (what CI runs)."""
    session.run(PYTHON, "-m", "pytest", *session.posargs)


@nox.session
@nox.parametrize("plugin", PLUGINS)
def plugins(session: nox.Session, plugin: str) -> None:
    """Install one first-party plugin and run its tests (its contract suite included)."""
    session.run(PYTHON, "-m", "pip", "install", "-q", "--no-deps", "-e", f"plugins/{plugin}")
    session.run(PYTHON, "-m", "pytest", f"plugins/{plugin}/tests", *session.posargs)


#: Benchmarks with a session of their own (hours at their defaults), left out of ``bench``.
OWN_SESSION = {"bench_scaling.py"}


@nox.session
def bench(session: nox.Session) -> None:
    """The performance suite: JSON under benchmarks/results/ (never timed tests). The
    long-clip sweep is ``nox -s scaling``."""
    for script in sorted((ROOT / "benchmarks").glob("bench_*.py")):
        if script.name not in OWN_SESSION:
            session.run(PYTHON, str(script), *session.posargs)


@nox.session
def scaling(session: nox.Session) -> None:
    """Time per stage, peak memory and AJ against clip length (40, 100, 200, 500 frames of
    the built-in generator) for every method: benchmarks/results/scaling.json, its .png plot
    and a markdown table (docs/results.md, "Long clips"). Hours at the defaults on 2 CPU
    cores; arguments go to the script, e.g.
    ``nox -s scaling -- --frames 40,100 --methods flow_chain,mft --resume``."""
    session.run(PYTHON, str(ROOT / "benchmarks" / "bench_scaling.py"), *session.posargs)


@nox.session
def docs(session: nox.Session) -> None:
    """Check that the docs' doctests run, docs/hooks.md is current and the documented examples
    work (plugins.md's plugin, reference.md's cited sections)."""
    session.run(PYTHON, "scripts/gen_hooks_doc.py", "--check")
    session.run(PYTHON, "-m", "pytest", "--doctest-modules", "tapkit/eval", "tapkit/types.py")
    session.run(PYTHON, "-m", "pytest", "tests/test_plugin_docs.py", "tests/test_hooks_doc.py",
                "tests/test_reference_doc.py", *session.posargs)
