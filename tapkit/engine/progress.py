"""Training progress with an ETA: optimiser steps out of ``train.steps`` (tapkit.progress).

Lightning's own bar cannot show an ETA here: the pair stream is endless (the run stops at
``max_steps``), so its bar has no total. This callback counts ``trainer.global_step`` against
``max_steps`` instead, as a tqdm bar on a terminal and as log lines in a batch job, and tells
the Python API's progress callback.
"""

from __future__ import annotations

from typing import Any

import lightning as L

from tapkit.progress import Progress


class TrainProgress(L.Callback):
    """Reports ``train`` progress in optimiser steps (a resumed run starts at its step)."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.progress: Progress | None = None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero:  # one report per run, not one per DDP rank
            self.progress = Progress(int(trainer.max_steps), "train", "step", self.enabled,
                                     initial=int(trainer.global_step))

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule,
                           outputs: Any, batch: Any, batch_idx: int) -> None:
        if self.progress is not None:
            self.progress.update(int(trainer.global_step) - self.progress.done)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.progress is not None:
            self.progress.close()
            self.progress = None
