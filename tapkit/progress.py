"""Progress of a long stage (training steps, inference chunks) with rate and ETA.

:class:`Progress` is what preprocessing's pair loops do (tapkit/preprocess/stage.py), for any
unit: a tqdm bar on stderr when it is a terminal; otherwise (a batch or SLURM job, a notebook)
an INFO line with done/total, rate and ETA every 10 % or 30 s. Nothing at all when disabled
(``progress=false``, ``tapkit.track(..., progress=False)``).

Every stage, preprocessing included, also reports to the listener set with
:func:`listening` (the Python API's ``progress=callable``): ``listener(stage, done, total,
eta_seconds)``, ``eta_seconds`` None while unknown.
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import time
from collections.abc import Callable, Iterator

__all__ = ["Listener", "Progress", "format_duration", "listening", "notify"]

log = logging.getLogger("tapkit.progress")

#: ``listener(stage, done, total, eta_seconds)``.
Listener = Callable[[str, int, int, "float | None"], None]

#: Without a terminal, a line is logged each time this share of a stage is done ...
LOG_FRACTION = 0.1
#: ... or when this many seconds have passed since the last line, whichever comes first.
LOG_SECONDS = 30.0
_clock = time.monotonic  # a module attribute so that tests can move it

_listener: Listener | None = None


def format_duration(seconds: float) -> str:
    """``75`` -> ``'1m15s'``; ``'unknown'`` for inf / NaN."""
    if not math.isfinite(seconds):
        return "unknown"
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    if seconds >= 60:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds}s"


@contextlib.contextmanager
def listening(listener: Listener | None) -> Iterator[None]:
    """Send every stage's progress to ``listener`` inside the ``with`` block."""
    global _listener
    saved, _listener = _listener, listener
    try:
        yield
    finally:
        _listener = saved


def notify(stage: str, done: int, total: int, eta: float | None) -> None:
    """Tell the listener (if any) how far ``stage`` is; a failing listener only warns once
    per call site, it never stops the run."""
    if _listener is None:
        return
    try:
        _listener(stage, int(done), int(total), eta if eta is None or math.isfinite(eta)
                  else None)
    except Exception as exc:  # a user's callback must not kill a long run
        log.warning("progress callback failed on %s: %s", stage, exc)


class Progress:
    """Progress of one stage of ``total`` units.

    Args:
        total: units in the stage.
        desc: the stage's name (``train``, ``track``).
        unit: what is counted (``step``, ``point``).
        enabled: False: no bar, no lines (the listener is still told).
        initial: units already done (a resumed stage).
    """

    def __init__(self, total: int, desc: str, unit: str, enabled: bool = True,
                 initial: int = 0) -> None:
        from tqdm.auto import tqdm

        terminal = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
        self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr,
                        disable=not (enabled and terminal), dynamic_ncols=True, leave=False)
        self.logging = enabled and not terminal
        self.desc, self.unit, self.total = desc, unit, int(total)
        self.initial = self.done = int(initial)
        self.started = self.last_time = _clock()
        self.step = max(1, int(self.total * LOG_FRACTION))
        self.next_done = self.initial + self.step

    def eta(self) -> float:
        """Seconds left at the rate so far (inf before any unit is done)."""
        elapsed = _clock() - self.started
        rate = (self.done - self.initial) / elapsed if elapsed > 0 else math.inf
        return (self.total - self.done) / rate if rate > 0 else math.inf

    def update(self, count: int = 1) -> None:
        self.bar.update(count)
        self.done += count
        notify(self.desc, self.done, self.total, self.eta())
        if not self.logging:
            return
        now = _clock()
        if self.done < self.total and (self.done < self.next_done
                                       and now - self.last_time < LOG_SECONDS):
            return
        self.next_done = self.done + self.step
        self.last_time = now
        elapsed = now - self.started
        rate = (self.done - self.initial) / elapsed if elapsed > 0 else math.inf
        log.info("%s: %d/%d %ss (%.0f %%), %.1f %ss/s, elapsed %s, ETA %s", self.desc,
                 self.done, self.total, self.unit, 100.0 * self.done / max(1, self.total),
                 rate, self.unit, format_duration(elapsed), format_duration(self.eta()))

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
