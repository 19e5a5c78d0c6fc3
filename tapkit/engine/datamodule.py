"""The Lightning data module of test-time optimisation.

It wraps a :class:`~tapkit.engine.sampling.PairSampler` in an endless
:class:`~tapkit.engine.sampling.PairStream` and keeps the one number a resumed run needs: the
index of the next batch to train on. That index is taken when a batch is moved to the device
(:meth:`PairDataModule.transfer_batch_to_device`, called right before its training step),
not when the DataLoader fetches it, so Lightning's one-batch prefetch does not shift it. It is
saved in every checkpoint (:meth:`state_dict`) and restored before the stream starts
(:meth:`load_state_dict`): since a batch is a pure function of (seed, rank, index), the
resumed run draws exactly the batches an uninterrupted one would.

The curriculum step is that same batch index, known in-process: no shared counter between
processes is needed (``train.num_workers`` > 0 splits the indices between workers).
"""

from __future__ import annotations

from typing import Any

import lightning as L
import torch

from tapkit.engine.batch import PairBatch
from tapkit.engine.sampling import PairSampler, PairStream


class PairDataModule(L.LightningDataModule):
    """Training batches ``(index, PairBatch)`` for :class:`~tapkit.engine.module.TTOModule`.

    Args:
        sampler: the pair sampler of the clip.
        num_workers: DataLoader worker processes (0: in-process, the default).
    """

    def __init__(self, sampler: PairSampler, num_workers: int = 0) -> None:
        super().__init__()
        self.sampler = sampler
        self.num_workers = int(num_workers)
        self.next_index = 0

    def train_dataloader(self) -> torch.utils.data.DataLoader:
        trainer = getattr(self, "trainer", None)
        if trainer is not None:
            self.sampler.rank = int(trainer.global_rank)
        stream = PairStream(self.sampler, start=self.next_index)
        return torch.utils.data.DataLoader(
            stream,
            batch_size=None,  # the sampler already batches
            num_workers=self.num_workers,
            persistent_workers=False,
        )

    def transfer_batch_to_device(
        self, batch: tuple[int, PairBatch], device: torch.device, dataloader_idx: int
    ) -> tuple[int, PairBatch]:
        index, pairs = batch
        self.next_index = int(index) + 1
        return int(index), pairs.to(device)

    def state_dict(self) -> dict[str, Any]:
        return {"next_index": self.next_index, "seed": self.sampler.train.seed}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.next_index = int(state_dict["next_index"])
