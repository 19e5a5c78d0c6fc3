"""No non-finite result is ever written as one.

A model that diverged (a learning rate too high, a precision too low) can still produce a
finite loss on most steps, or skip the non-finite ones (``train.nan_policy=skip``), and then
answer with infinite or NaN positions. Those are an error naming the step, not tracks: the
checkpoint stays, so the run can be inspected or resumed with other settings.
"""

from __future__ import annotations

import numpy as np

from tapkit.errors import TapkitError


class NonFiniteTracks(TapkitError):
    """A tracker produced positions or occlusion scores that are not finite."""


def check_finite_tracks(xy: np.ndarray, score: np.ndarray | None = None, *,
                        step: int | None = None, steps: int | None = None,
                        precision: str | None = None, tracker: str = "tto") -> None:
    """Raise :class:`NonFiniteTracks` when any position (or occlusion score) is NaN or ±inf.

    Args:
        xy: float [N, T, 2] positions.
        score: float [N, T] occlusion scores, or None.
        step, steps: the training step the model was trained to, and ``train.steps`` (test-time
            optimisation; None for a training-free tracker).
        precision: ``train.precision`` (named in the hint).
        tracker: the tracker's name, for the message.
    """
    bad = ~np.isfinite(np.asarray(xy, np.float64)).all(axis=-1)
    if score is not None:
        bad |= ~np.isfinite(np.asarray(score, np.float64))
    if not bad.any():
        return
    count, total = int(bad.sum()), int(bad.size)
    if step is None:
        raise NonFiniteTracks(
            f"tracker={tracker} produced non-finite positions for {count} of {total} "
            "point-frames: no tracks were written",
            hint="check the input frames and the tracker's settings",
        )
    raise NonFiniteTracks(
        f"the model trained to step {step} of {steps} gives non-finite tracks for {count} of "
        f"{total} point-frames: the training diverged, no tracks were written (the checkpoint "
        "is kept)",
        hint=f"lower the learning rates (train.lr_code, train.lr_deform, train.lr_field), set "
        f"train.grad_clip, or train in full precision (train.precision=32-true; this run: "
        f"{precision}); then use a new run dir or train.resume=false",
    )
