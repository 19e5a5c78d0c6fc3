"""scripts/bootstrap.sh, the README's set-up, run against a stand-in ``.venv`` and ``df``.

The real install takes minutes and 6 GiB, so these tests replace ``.venv/bin/python`` with a
script that logs its arguments (and has no torch), and ``df`` with one that reports a chosen
amount of free space: what is checked is the script's own logic, not pip.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _executable(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)


@pytest.fixture()
def checkout(tmp_path: Path) -> Path:
    """A copy of the files bootstrap.sh reads, with a fake interpreter in ``.venv``."""
    root = tmp_path / "repo"
    (root / "scripts").mkdir(parents=True)
    shutil.copy2(REPO / "scripts" / "bootstrap.sh", root / "scripts" / "bootstrap.sh")
    shutil.copy2(REPO / "pyproject.toml", root / "pyproject.toml")
    for plugin in sorted((REPO / "plugins").glob("*/pyproject.toml")):
        (root / "plugins" / plugin.parent.name).mkdir(parents=True)
        shutil.copy2(plugin, root / "plugins" / plugin.parent.name / "pyproject.toml")
    # No torch yet (``-c "import torch"`` fails); every other call is logged, as pip's would be.
    _executable(
        root / ".venv" / "bin" / "python",
        '#!/usr/bin/env bash\n'
        'if [ "$1" = "-c" ]; then exit 1; fi\n'
        'echo "$@" >> "$(dirname "$0")/../calls.log"\n',
    )
    return root


def _run(root: Path, free_kib: int) -> subprocess.CompletedProcess[str]:
    fake_bin = root.parent / "fake-bin"
    # POSIX ``df -Pk`` output: a header, then the filesystem line with "Available" 4th.
    _executable(
        fake_bin / "df",
        "#!/usr/bin/env bash\n"
        "echo 'Filesystem 1024-blocks Used Available Capacity Mounted on'\n"
        f"echo '/dev/fake 999999999 1 {free_kib} 1% /'\n",
    )
    env = dict(os.environ, PATH=f"{fake_bin}{os.pathsep}{os.environ['PATH']}")
    return subprocess.run(
        ["bash", str(root / "scripts" / "bootstrap.sh")],
        capture_output=True, text=True, env=env, timeout=60,
    )


def test_too_little_disk_stops_before_pip_and_says_how_much(checkout: Path) -> None:
    result = _run(checkout, free_kib=2 * 1024 * 1024)  # 2 GiB
    assert result.returncode == 1
    assert "only 2 GiB free" in result.stderr
    assert str(checkout / ".venv") in result.stderr
    assert "nothing was installed" in result.stderr
    assert not (checkout / ".venv" / "calls.log").exists()  # pip never ran
    assert not (checkout / ".venv" / ".tapkit-installed").exists()


def test_enough_disk_installs_the_pinned_builds_then_is_idempotent(checkout: Path) -> None:
    result = _run(checkout, free_kib=50 * 1024 * 1024)
    assert result.returncode == 0, result.stderr
    calls = (checkout / ".venv" / "calls.log").read_text().splitlines()
    assert len(calls) == 1
    pip = calls[0].split()
    assert pip[:3] == ["-m", "pip", "install"]
    assert "torch==2.14.1" in pip and "torchvision==0.29.1" in pip
    plugins = sorted(p.parent.name for p in (checkout / "plugins").glob("*/pyproject.toml"))
    assert [a for a in pip if a.startswith("plugins/")] == [f"plugins/{p}/" for p in plugins]
    assert (checkout / ".venv" / ".tapkit-installed").exists()

    again = _run(checkout, free_kib=1)  # up to date: neither the disk nor pip is consulted
    assert again.returncode == 0, again.stderr
    assert "up to date" in again.stdout
    assert len((checkout / ".venv" / "calls.log").read_text().splitlines()) == 1


def test_a_changed_pyproject_reinstalls(checkout: Path) -> None:
    assert _run(checkout, free_kib=50 * 1024 * 1024).returncode == 0
    with (checkout / "pyproject.toml").open("a") as f:
        f.write("\n# changed\n")
    assert _run(checkout, free_kib=50 * 1024 * 1024).returncode == 0
    assert len((checkout / ".venv" / "calls.log").read_text().splitlines()) == 2


def test_the_dev_tools_ci_runs_are_installed(checkout: Path) -> None:
    """.ci/run lints with ruff before the tests; ruff must come from what bootstrap installs
    (the ``dev`` extra of the editable install), or CI fails on a missing module."""
    tomllib = pytest.importorskip("tomllib", reason="tomllib is in the stdlib from Python 3.11")
    assert _run(checkout, free_kib=50 * 1024 * 1024).returncode == 0
    pip = (checkout / ".venv" / "calls.log").read_text().split()
    extras = next(a for a in pip if a.startswith(".["))  # -e ".[dev,...]"
    assert "dev" in extras[2:-1].split(",")
    dev = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]["dev"]
    assert any(dep.split(">")[0].split("=")[0].strip() == "ruff" for dep in dev), dev

    ci = (REPO / ".ci" / "run").read_text().splitlines()
    lint = next(i for i, line in enumerate(ci) if "ruff check ." in line)
    tests = next(i for i, line in enumerate(ci) if "pytest" in line and "ruff" not in line)
    assert not ci[lint].lstrip().startswith("#") and lint < tests
