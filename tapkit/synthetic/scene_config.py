"""The knobs of a synthetic scene (:class:`SceneConfig`) and the three difficulty presets.

>>> difficulty_preset("hard", seed=3).name
'synthetic_seed3_hard'
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DIFFICULTY_LEVELS", "REFERENCE_WIDTH", "SceneConfig", "difficulty_preset"]

REFERENCE_WIDTH = 320  # pixel-valued knobs are given for this width and scale with the frame


@dataclass
class SceneConfig:
    """Knobs of a synthetic scene; pixel quantities are for a 320 px wide frame and scale."""

    seed: int = 0  # the only source of randomness (numpy Generator streams spawned from it)
    num_frames: int = 40  # T
    width: int = 320  # W, px
    height: int = 256  # H, px
    fps: float = 10.0  # frame rate written with the scene (motion is defined per frame)
    num_instruments: int = 2  # 1 or 2 graspers
    difficulty: str = "medium"  # label used in the scene name; difficulty_preset sets the knobs
    tissue_deformation: float = 4.0  # peak non-rigid tissue displacement, px
    breathing: float = 0.04  # peak local expansion of the breathing bump (0.04 = 4 %)
    camera_motion: float = 1.5  # peak camera drift speed, px/frame (roll and zoom scale with it)
    tool_speed: float = 1.0  # time scale of the slow instrument motion (2 = twice as fast)
    fast_motion: float = 0.5  # expected fast phases per instrument per 20 frames; > 0: at least 1
    fast_speed: float = 24.0  # peak instrument speed during a fast phase, px/frame
    motion_blur: bool = True  # average sub-frame instrument renders over the exposure
    blur_samples: int = 7  # most sub-frame renders per frame (used where the tool moves fast)
    shutter: float = 0.6  # exposure time as a fraction of the frame interval
    enter_exit: bool = True  # instruments enter and/or leave the view through the border
    specular: bool = True  # moist specular highlights on the tissue
    smoke: float = 0.0  # peak opacity of cautery haze (0 = none)
    noise: float = 2.0  # std of additive Gaussian sensor noise, grey levels
    vignetting: float = 0.45  # darkening at the frame corners (0 none, 1 black)
    # Two instruments: the front one swings across the other once (its shaft passes over the
    # other's wrist at mid-scene), so instruments occlude each other; off, they rarely touch.
    instrument_crossing: bool = False

    def __post_init__(self) -> None:
        if self.num_instruments not in (1, 2):
            raise ValueError(f"num_instruments must be 1 or 2, got {self.num_instruments}")
        if self.num_frames < 2:
            raise ValueError(f"num_frames must be at least 2, got {self.num_frames}")
        if self.width < 48 or self.height < 48:
            raise ValueError(f"frames must be at least 48x48, got {self.width}x{self.height}")
        if self.blur_samples < 1:
            raise ValueError(f"blur_samples must be >= 1, got {self.blur_samples}")

    @property
    def px(self) -> float:
        """Scale from reference-width pixels to this frame's pixels."""
        return self.width / REFERENCE_WIDTH

    @property
    def name(self) -> str:
        """Sequence name, e.g. ``synthetic_seed0_medium``."""
        return f"synthetic_seed{self.seed}_{self.difficulty}"


DIFFICULTY_LEVELS: dict[str, dict] = {
    "easy": dict(
        tissue_deformation=2.0,
        breathing=0.02,
        camera_motion=0.8,
        tool_speed=0.6,
        fast_motion=0.0,
        enter_exit=False,
        specular=False,
        smoke=0.0,
        noise=1.0,
    ),
    "medium": {},
    "hard": dict(
        tissue_deformation=7.0,
        breathing=0.06,
        camera_motion=3.0,
        tool_speed=1.6,
        fast_motion=1.0,
        fast_speed=36.0,
        smoke=0.35,
        noise=4.0,
        instrument_crossing=True,
    ),
}


def difficulty_preset(level: str, **overrides) -> SceneConfig:
    """Config for a difficulty level ('easy', 'medium', 'hard'); keyword overrides win.

    >>> difficulty_preset("hard", seed=3).name
    'synthetic_seed3_hard'
    >>> difficulty_preset("easy").fast_motion
    0.0
    """
    if level not in DIFFICULTY_LEVELS:
        raise ValueError(f"unknown difficulty {level!r}; choose from {sorted(DIFFICULTY_LEVELS)}")
    return SceneConfig(**{**DIFFICULTY_LEVELS[level], "difficulty": level, **overrides})
