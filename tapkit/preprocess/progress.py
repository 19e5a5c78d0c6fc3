"""Progress of a preprocessing stage's pair loop, for a terminal and for batch jobs alike.

A tqdm bar on stderr when it is a terminal; otherwise an INFO line (logger
``tapkit.preprocess.stage``) with done/total, rate and ETA every 10 % or 30 s; nothing when
disabled. The Python API's listener (:func:`tapkit.progress.notify`) is told either way.
"""

from __future__ import annotations

import logging
import sys
import time

from tapkit.progress import format_duration

__all__ = ["PROGRESS_LOG_FRACTION", "PROGRESS_LOG_SECONDS", "PairProgress"]

# Every preprocessing line goes to the logger docs/preprocessing.md names.
log = logging.getLogger("tapkit.preprocess.stage")

#: Without a terminal, a progress line is logged each time this share of a stage is done ...
PROGRESS_LOG_FRACTION = 0.1
#: ... or when this many seconds have passed since the last line, whichever comes first.
PROGRESS_LOG_SECONDS = 30.0
_clock = time.monotonic  # the progress lines' clock (a module attribute so tests can move it)


class PairProgress:
    """Progress of ``total`` pairs, ``initial`` of them already on disk (see the module doc).

    In a batch or SLURM job (stderr in a file) the log lines show how far a stage is; nothing
    at all is shown when ``enabled`` is False.
    """

    def __init__(self, total: int, initial: int, desc: str, enabled: bool) -> None:
        from tqdm.auto import tqdm

        terminal = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
        self.bar = tqdm(
            total=total,
            initial=initial,
            desc=desc,
            unit="pair",
            file=sys.stderr,
            disable=not (enabled and terminal),
            dynamic_ncols=True,
            leave=False,
        )
        self.logging = enabled and not terminal
        self.desc, self.total, self.initial, self.done = desc, total, initial, initial
        self.started = self.last_time = _clock()
        self.step = max(1, int(total * PROGRESS_LOG_FRACTION))
        self.next_done = initial + self.step

    def update(self, count: int) -> None:
        from tapkit.progress import notify

        self.bar.update(count)
        self.done += count
        elapsed = _clock() - self.started
        rate = (self.done - self.initial) / elapsed if elapsed > 0 else 0.0
        # The Python API's progress callback (tapkit.progress.listening), terminal or not.
        notify(self.desc, self.done, self.total, (self.total - self.done) / rate if rate else None)
        if not self.logging:
            return
        now = _clock()
        if self.done < self.total and (
            self.done < self.next_done and now - self.last_time < PROGRESS_LOG_SECONDS
        ):
            return
        self.next_done = self.done + self.step
        self.last_time = now
        elapsed = now - self.started
        rate = (self.done - self.initial) / elapsed if elapsed > 0 else float("inf")
        left = (self.total - self.done) / rate if rate > 0 else float("inf")
        log.info(
            "%s: %d/%d pairs (%.0f %%), %.1f pairs/s, elapsed %s, ETA %s",
            self.desc,
            self.done,
            self.total,
            100.0 * self.done / max(1, self.total),
            rate,
            format_duration(elapsed),
            format_duration(left),
        )

    def __enter__(self) -> PairProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()
