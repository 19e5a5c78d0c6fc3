"""Procedural surgical scenes with exact ground truth: the embedded demo and the test fixture.

A scene is pink-red deforming tissue (multi-octave texture, branching vessels, moist
highlights that slide with the light, endoscope vignetting, optional haze and sensor noise)
under a drifting camera, with one or two articulated graspers (shaft, wrist, two jaws) that
pivot about trocars outside the view, enter and leave through the border, occlude the tissue
and each other (``instrument_crossing``, on in 'hard', makes the front one swing over the
other once), and have fast motion-blurred phases. Every point's motion is analytic, so the
tracks, occlusion, tool masks and the flow between any two frames are exact.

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
