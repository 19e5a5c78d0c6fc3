"""Benchmarks: methods x clips through Hydra multirun, and the paper's tables from the run dirs.

``python -m tapkit.bench`` (:mod:`tapkit.bench.__main__`) plans the jobs (:mod:`.suite`),
launches the missing ones (:mod:`.launch`), reads the runs back (:mod:`.collect`) and writes
Tables I-III (:mod:`.tables`, :mod:`.ablation`), per-video plots and side-by-side videos
(:mod:`.report`). docs/benchmark.md has the commands.
"""
