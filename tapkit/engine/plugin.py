"""The built-in loss terms of test-time optimisation, registered through the same hook as any
plugin's (kind ``loss``), in the order the engine sums them (which fixes the float sum)."""

from __future__ import annotations

from tapkit.engine import config as e
from tapkit.hookspecs import hookimpl

#: (name, config dataclass, class in tapkit.engine.losses.terms, description), in sum order.
TERMS = (
    ("flow", e.FlowTermConfig, "FlowTerm", "flow L1 in pixels"),
    ("flow_grad", e.FlowGradTermConfig, "FlowGradTerm", "the reference's flow 'gradient' loss"),
    ("photometric", e.PhotometricTermConfig, "PhotometricTerm",
     "rendered colour MSE + its gradient loss"),
    ("depth_range", e.DepthRangeTermConfig, "DepthRangeTerm",
     "mapped samples inside the depth range"),
    ("distortion", e.DistortionTermConfig, "DistortionTerm",
     "mip-NeRF 360 distortion of the compositing weights"),
    ("scene_flow", e.SceneFlowTermConfig, "SceneFlowTerm",
     "scene-flow smoothness over frames i - 1, i, i + 1"),
    ("sphere", e.SphereTermConfig, "SphereTerm", "canonical sphere prior"),
    ("mask", e.MaskTermConfig, "MaskTerm",
     "SurgMotion's tool-mask loss (tool points inside the tool masks)"),
    ("rigidity", e.RigidityTermConfig, "RigidityTerm",
     "the rigidity component's cost on tool points (SurgMotion's ARAP)"),
    ("layers", e.LayersTermConfig, "LayersTerm", "tools in front of the tissue (depth layers)"),
    ("long_term", e.LongTermTermConfig, "LongTermTerm",
     "SurgMotion's long-term loss on long-range matches"),
    ("tool_motion", e.ToolMotionTermConfig, "ToolMotionTerm",
     "tool points along their instrument's estimated 2-D motion (tapkit.tools)"),
)


@hookimpl
def tapkit_register_components(registry) -> None:
    for name, config, cls, description in TERMS:
        registry.add("loss", name, config, f"tapkit.engine.losses.terms.{cls}", description)
