"""Hydra callbacks of ``python -m tapkit`` (configured in conf/config.yaml, ``hydra.callbacks``).

:class:`SaveConfigAtomically` writes ``<run dir>/.hydra/{config,hydra,overrides}.yaml`` as
Hydra would (tapkit's config sets ``hydra.output_subdir: null`` so Hydra itself writes
nothing), through Hydra's public callback API, and atomically: a full disk leaves no empty or
half-written file and is one clear :class:`~tapkit.errors.DataError`.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict, read_write


class SaveConfigAtomically(Callback):
    """Save the job's config, Hydra's config and the overrides at the start of each job.

    Args:
        subdir: the folder below the run dir (Hydra's default ``.hydra``).
    """

    def __init__(self, subdir: str = ".hydra") -> None:
        self.subdir = subdir

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        from hydra.core.hydra_config import HydraConfig

        from tapkit.data.atomic import atomic_write_text

        folder = Path(str(config.hydra.runtime.output_dir)) / self.subdir
        task = copy.deepcopy(config)
        with read_write(task), open_dict(task):
            del task["hydra"]
        files = {
            "config.yaml": task,
            "hydra.yaml": HydraConfig.instance().cfg,
            "overrides.yaml": config.hydra.overrides.task,
        }
        for name, node in files.items():
            atomic_write_text(folder / name, OmegaConf.to_yaml(node))
