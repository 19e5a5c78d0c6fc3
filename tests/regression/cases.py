"""The short runs whose tracks are stored in ``tests/regression/tracks/`` and must not change.

Each case is a method at ``preset=test`` on the embedded demo with weight-free components (the
seed, config and clip fixed), so a refactor of the run, the engine or a component that changes
what a run computes fails ``tests/regression/test_tracks.py``. After an intended change of
results, regenerate the stored tracks and say why in the commit::

    .venv/bin/python -m tests.regression.cases      # rewrites tests/regression/tracks/*.npz
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TRACKS = Path(__file__).resolve().parent / "tracks"
COMMON = ["preset=test", "progress=false", "output.overlay=false", "flow=dis", "matcher=sift",
          "mask=files"]
#: method -> extra overrides.
CASES: dict[str, list[str]] = {
    "omnimotion": [],
    "surgmotion": [],
    "flow_chain": [],
    "mft": [],
    "tool_chain": [],
}


def overrides(method: str) -> list[str]:
    return [f"+method={method}", *COMMON, *CASES[method]]


def run_case(method: str, run_dir: Path, host) -> dict[str, np.ndarray]:
    """Run one case into ``run_dir``; its tracks.npz arrays."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from tapkit.config import conf_dir, register_configs
    from tapkit.pipeline import run_pipeline

    register_configs(host)
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = compose("config", overrides=overrides(method))
        run_pipeline(cfg, host, run_dir=run_dir)
    finally:
        GlobalHydra.instance().clear()
    with np.load(run_dir / "tracks.npz") as stored:
        return {key: stored[key] for key in stored.files}


def main() -> None:  # pragma: no cover - a maintainer's command
    import os
    import tempfile

    os.environ["TAPKIT_DISABLE_PLUGIN_AUTOLOAD"] = "1"
    from tapkit.plugins import create_host, set_host

    host = create_host(autoload=False)
    set_host(host)
    TRACKS.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as folder:
        for method in CASES:
            arrays = run_case(method, Path(folder) / method, host)
            np.savez_compressed(TRACKS / f"{method}.npz", **arrays)
            print(f"{method}: {', '.join(f'{k} {v.shape}' for k, v in arrays.items())}")


if __name__ == "__main__":  # pragma: no cover
    main()
