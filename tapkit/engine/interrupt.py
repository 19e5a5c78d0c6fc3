"""A stopped training run never passes for a finished one.

SIGTERM (what ``timeout``, ``kill`` and cluster schedulers send) and SIGINT (Ctrl+C) during
training are caught by :class:`InterruptGuard`: the step in progress finishes, a checkpoint is
written to ``<run dir>/checkpoints/last.ckpt``, training stops, and
:class:`TrainingInterrupted` ends the run (``interrupted at step N of M; rerun the same command
to resume``, exit status 130 / 143) before inference, so no tracks or metrics are written.
Lightning's own handling would end ``fit`` early (SIGTERM) or exit with status 1 (SIGINT), and
the caller would go on as if training had finished. A second Ctrl+C stops at once.

A fit that returns before ``train.steps`` for any other reason is refused the same way.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path
from typing import Any

from tapkit.errors import TapkitError

log = logging.getLogger(__name__)

#: The signals caught during training.
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class TrainingInterrupted(TapkitError):
    """Training stopped before its last step; the checkpoint is kept, nothing else written.

    Attributes:
        step: the steps done.
        steps: ``train.steps``.
        exit_status: 128 + the signal number (130 SIGINT, 143 SIGTERM), 1 without a signal.
    """

    def __init__(self, step: int, steps: int, signum: int | None) -> None:
        if signum is not None:
            message = (f"interrupted at step {step} of {steps} "
                       f"({signal.Signals(signum).name}); rerun the same command to resume")
        else:
            message = (f"training stopped at step {step} of {steps} before it finished: no "
                       "tracks or metrics were written; rerun the same command to resume")
        super().__init__(message)
        self.step, self.steps, self.signum = step, steps, signum
        self.exit_status = 128 + int(signum) if signum is not None else 1


class InterruptGuard:
    """Catches SIGINT and SIGTERM while it is entered (main thread only), and stops training
    at the end of the current step with a checkpoint.

    Args:
        checkpoint: where to save the checkpoint (the resume source, ``last.ckpt``).
    """

    def __init__(self, checkpoint: Path) -> None:
        self.checkpoint = Path(checkpoint)
        self.signum: int | None = None
        self.saved_at: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> InterruptGuard:
        if threading.current_thread() is threading.main_thread():
            for signum in SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl+C: stop now
        if self.signum is None:
            log.warning("%s received: stopping after this training step (checkpoint kept)",
                        signal.Signals(signum).name)
        self.signum = signum

    def callback(self) -> Any:
        """The Lightning callback that saves and stops once a signal has arrived."""
        import lightning as L

        guard = self

        class _StopOnSignal(L.Callback):
            def on_train_batch_end(self, trainer: Any, *args: Any) -> None:
                if guard.signum is not None:
                    guard.save(trainer)
                    trainer.should_stop = True

        return _StopOnSignal()

    def save(self, trainer: Any) -> None:
        """Checkpoint the trainer's state (once per step)."""
        step = int(trainer.global_step)
        if self.saved_at == step:
            return
        trainer.save_checkpoint(str(self.checkpoint))
        self.saved_at = step

    def stopped_early(self, error: BaseException) -> bool:
        """Whether ``error``, raised by ``fit``, is Lightning ending the fit for our signal."""
        from lightning.pytorch.utilities.exceptions import SIGTERMException

        return self.signum is not None and isinstance(error, (SIGTERMException, SystemExit))

    def check(self, trainer: Any, steps: int) -> None:
        """Raise :class:`TrainingInterrupted` unless the fit ran all ``steps`` undisturbed.

        A signal that arrived after the last step's callbacks still stops the run (it was
        asked to stop), with its checkpoint saved here.
        """
        step = int(trainer.global_step)
        if self.signum is not None:
            if self.saved_at != step:
                try:
                    self.save(trainer)
                except Exception as error:  # the last periodic checkpoint remains
                    log.warning("could not checkpoint step %d: %s", step, error)
            raise TrainingInterrupted(step, steps, self.signum)
        if step < steps:
            raise TrainingInterrupted(step, steps, None)
