"""Launching a benchmark's missing jobs: one Hydra multirun per product block.

Each launch gets its own sweep folder ``runs/launch-NNN`` (numbered past the ones there), so
a resumed benchmark never writes into an earlier launch's runs.
"""

from __future__ import annotations

import logging
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path

from tapkit.bench.suite import Job, LaunchOptions, multirun_command, product_blocks, shell_line
from tapkit.errors import TapkitError

__all__ = ["launch", "next_launch_number", "split_overrides"]

log = logging.getLogger("tapkit.bench")


def split_overrides(overrides: Sequence[str]) -> tuple[list[str], list[str]]:
    """(task overrides, launch-only ``hydra.*`` / ``hydra/...`` overrides)."""
    task, hydra = [], []
    for override in overrides:
        if "=" not in override:
            raise TapkitError(f"{override!r} is not a key=value override")
        key = override.split("=", 1)[0].lstrip("+~")
        (hydra if key == "hydra" or key.startswith(("hydra.", "hydra/")) else task).append(override)
    return task, hydra


def next_launch_number(runs: Path) -> int:
    """One past the highest ``runs/launch-NNN`` number (1 for a new folder)."""
    numbers = [
        int(p.name.split("-", 1)[1])
        for p in runs.glob("launch-*")
        if p.name.split("-", 1)[1].isdigit()
    ]
    return max(numbers, default=0) + 1


def launch(
    missing: Sequence[Job],
    runs: Path,
    options: LaunchOptions,
    dry_run: bool = False,
    run: Callable[[list[str]], int] | None = None,
) -> list[list[str]]:
    """Launch the missing jobs, one multirun per product block; returns the commands.

    A failing multirun is logged and the next block still runs: the tables say what is missing.
    """
    run = run or (lambda argv: subprocess.run(argv, check=False).returncode)
    commands = []
    first = next_launch_number(runs)
    for index, block in enumerate(product_blocks(missing)):
        sweep_dir = runs / f"launch-{first + index:03d}"
        argv = multirun_command(block, sweep_dir, options)
        commands.append(argv)
        log.info("launch: %s", shell_line(argv))
        if dry_run:
            continue
        sweep_dir.mkdir(parents=True, exist_ok=True)  # reserves the number before the run
        status = run(argv)
        if status != 0:
            log.warning("the multirun in %s exited with status %d", sweep_dir, status)
    return commands
