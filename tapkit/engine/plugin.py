"""The built-in loss terms of test-time optimisation, registered through the same hook as any
plugin's (kind ``loss``), in the order the engine sums them (which fixes the float sum)."""

from __future__ import annotations

from tapkit.engine import config as e
from tapkit.hookspecs import hookimpl


@hookimpl
def tapkit_register_components(registry) -> None:
    add = registry.add
    terms = "tapkit.engine.losses.terms"
    add("loss", "flow", e.FlowTermConfig, f"{terms}.FlowTerm", "flow L1 in pixels")
    add("loss", "flow_grad", e.FlowGradTermConfig, f"{terms}.FlowGradTerm",
        "the reference's flow 'gradient' loss")
    add("loss", "photometric", e.PhotometricTermConfig, f"{terms}.PhotometricTerm",
        "rendered colour MSE + its gradient loss")
    add("loss", "depth_range", e.DepthRangeTermConfig, f"{terms}.DepthRangeTerm",
        "mapped samples inside the depth range")
    add("loss", "distortion", e.DistortionTermConfig, f"{terms}.DistortionTerm",
        "mip-NeRF 360 distortion of the compositing weights")
    add("loss", "scene_flow", e.SceneFlowTermConfig, f"{terms}.SceneFlowTerm",
        "scene-flow smoothness over frames i - 1, i, i + 1")
    add("loss", "sphere", e.SphereTermConfig, f"{terms}.SphereTerm", "canonical sphere prior")
    add("loss", "mask", e.MaskTermConfig, f"{terms}.MaskTerm",
        "SurgMotion's tool-mask loss (tool points inside the tool masks)")
    add("loss", "rigidity", e.RigidityTermConfig, f"{terms}.RigidityTerm",
        "the rigidity component's cost on tool points (SurgMotion's ARAP)")
    add("loss", "layers", e.LayersTermConfig, f"{terms}.LayersTerm",
        "tools in front of the tissue (depth layers)")
    add("loss", "long_term", e.LongTermTermConfig, f"{terms}.LongTermTerm",
        "SurgMotion's long-term loss on long-range matches")
