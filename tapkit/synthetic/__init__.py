"""Procedural surgical scenes with exact ground truth: the embedded demo and the test fixture.

>>> from tapkit.synthetic import SceneConfig, generate_scene
>>> scene = generate_scene(SceneConfig(seed=0, num_frames=4, width=64, height=48))
>>> scene.name, scene.frames.dtype.name, scene.group.tolist().count(1)
('synthetic_seed0_medium', 'uint8', 10)
"""

from tapkit.synthetic.scene import (
    DIFFICULTY_LEVELS,
    SceneConfig,
    SyntheticScene,
    difficulty_preset,
    generate_scene,
)
from tapkit.synthetic.writer import ensure_demo, write_surgicalmotion

__all__ = [
    "DIFFICULTY_LEVELS",
    "SceneConfig",
    "SyntheticScene",
    "difficulty_preset",
    "ensure_demo",
    "generate_scene",
    "write_surgicalmotion",
]
