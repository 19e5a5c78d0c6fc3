"""tapkit's built-in components, registered through the same hook as any plugin."""

from __future__ import annotations

from tapkit.builtin import config as c
from tapkit.hookspecs import hookimpl
from tapkit.models import config as m
from tapkit.trackers import config as t

#: (kind, name, config dataclass, target or None for a "none" option, description).
COMPONENTS = (
    ("flow", "dis", c.DISConfig, "tapkit.builtin.flow_opencv.DISFlow",
     "OpenCV DIS optical flow (weight-free, default offline supervisor)"),
    ("flow", "farneback", c.FarnebackConfig, "tapkit.builtin.flow_opencv.FarnebackFlow",
     "OpenCV Farneback optical flow (weight-free; small motion only)"),
    ("matcher", "sift", c.SIFTConfig, "tapkit.builtin.match_sift.SIFTMatcher",
     "OpenCV SIFT, mutual NN + ratio test + local motion consistency"),
    ("matcher", "none", c.NoMatcherConfig, None, "no long-range matches"),
    ("mask", "files", c.FileMasksConfig, "tapkit.builtin.mask_files.FileMasks",
     "tool masks from a mask folder or the dataset's masks"),
    ("mask", "color", c.ColorMasksConfig, "tapkit.builtin.mask_color.ColorMasks",
     "classical colour/saturation instrument segmenter"),
    ("mask", "none", c.NoMasksConfig, None, "no tool masks"),
    ("deformation", "realnvp", m.RealNVPConfig, "tapkit.models.realnvp.RealNVPDeformation",
     "OmniMotion's Real-NVP bijections + canonical GaborNet field"),
    ("rigidity", "kmeans_arap", m.KMeansARAPConfig, "tapkit.models.rigidity.KMeansARAP",
     "as-rigid-as-possible over K-means motion clusters (torch, batched)"),
    ("rigidity", "none", c.NoRigidityConfig, None, "no rigidity prior"),
    ("tracker", "flow_chain", t.FlowChainConfig, "tapkit.trackers.flow_chain.FlowChainTracker",
     "chained optical flow with a forward-backward occlusion test"),
    ("tracker", "mft", t.MFTConfig, "tapkit.trackers.mft.MFTTracker",
     "MFT: best of flows from reference frames t - 1, 2, 4 ... by forward-backward error"),
    ("tracker", "tto", t.TTOConfig, "tapkit.trackers.tto.TTOTracker",
     "test-time optimisation of a quasi-3-D canonical volume (OmniMotion, SurgMotion)"),
    ("tracker", "tool_chain", t.ToolChainConfig, "tapkit.trackers.tool_chain.ToolChainTracker",
     "instruments by their estimated rigid motion from masks, tissue by chained flow"),
)


@hookimpl
def tapkit_register_components(registry) -> None:
    for kind, name, config, target, description in COMPONENTS:
        registry.add(kind, name, config, target, description)
