"""Tool chain: instruments carried by their estimated rigid motion, tissue by chained flow.

A training-free tracker for surgical video (issue 13). A query on an instrument (on a tool
mask at its query frame) moves with that instrument's 2-D similarity motion
(:func:`tapkit.tools.motion.estimate_tool_motion`), forwards and backwards in time, so a point
that enters at the border or is smeared by blur is carried by the whole instrument's motion
and not by the texture at its pixel. It is occluded where its instrument is absent, where it
leaves the frame, or where it falls off its instrument's mask (hidden by another one). Each
carried position is then refined onto where the point's own query-frame disc matches, within
a few px (``point_refine``, :func:`tapkit.tools.appearance.refine_points`), so a jaw or wrist
point keeps up with the articulation without a chain that could drift. With ``motion.parts``
on (off by default), a point on the mask also follows its part's residual flow where that is
reliable (:mod:`tapkit.tools.parts`).

A query on tissue is carried by MFT (``tissue=mft``, the default; :mod:`tapkit.trackers.mft`:
the best of several flow chains, from reference frames 1, 2, 4, ... back) or by the flow chain
(``tissue=flow_chain``, :mod:`tapkit.trackers.flow_chain`), with the flow under the instruments
replaced by the tissue flow around them: under a tool, the flow is the tool's, and a tissue
point carried by it would leave with the tool. Instruments are in front of the tissue, so a tissue point on a
tool mask is occluded.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from tapkit.components.tracker import Tracker, TrackInputs
from tapkit.engine.occlusion import outside_frame
from tapkit.errors import ConfigError
from tapkit.tools import appearance
from tapkit.tools.motion import ToolMotion, estimate_tool_motion
from tapkit.tools.parts import carry_with_parts
from tapkit.trackers.config import ToolChainConfig
from tapkit.trackers.flow_chain import FlowChainTracker, adjacent_flows
from tapkit.trackers.mft import MFTTracker, PairFlow
from tapkit.types import Queries, Tracks

log = logging.getLogger(__name__)

#: What ``tracker.tissue`` may name: the tracker of the queries on no instrument.
TISSUE_TRACKERS = ("flow_chain", "mft")


def tissue_flow(flow: np.ndarray, tool: np.ndarray, dilate_px: int, sigma: float) -> np.ndarray:
    """The flow with its values on (and just around) the tools replaced by the tissue's.

    Normalised convolution: a Gaussian average of the flow outside the dilated tool mask,
    divided by the same average of the outside indicator, fills the inside smoothly.

    Args:
        flow: float32 [H, W, 2]; tool: bool [H, W] the tool mask of the flow's source frame.

    Returns:
        float32 [H, W, 2].
    """
    if not tool.any():
        return flow
    m = tool.astype(np.uint8)
    if dilate_px > 0:
        m = cv2.dilate(m, np.ones((2 * dilate_px + 1,) * 2, np.uint8))
    outside = (1 - m).astype(np.float32)
    if outside.sum() == 0:
        return flow
    weight = cv2.GaussianBlur(outside, (0, 0), sigma)
    filled = np.stack(
        [cv2.GaussianBlur(flow[..., c] * outside, (0, 0), sigma) for c in range(2)], axis=-1
    ) / np.maximum(weight, 1e-6)[..., None]
    return np.where(m[..., None] > 0, filled, flow).astype(np.float32)


class ToolChainTracker(Tracker):
    """Tracker ``tool_chain``: tool-motion estimate for instruments, flow chain for tissue.

    Args:
        config: :class:`~tapkit.trackers.config.ToolChainConfig`.
    """

    uses = ("mask", "flow")
    config: ToolChainConfig

    def __init__(self, config: ToolChainConfig) -> None:
        super().__init__(config)
        if config.tissue not in TISSUE_TRACKERS:
            raise ConfigError(
                f"tracker.tissue={config.tissue!r}: unknown tissue tracker",
                hint=f"use one of {', '.join(TISSUE_TRACKERS)}",
            )
        if config.tissue == "mft":
            MFTTracker(config.mft)  # its options checked now, before any flow is computed

    def track(self, inputs: TrackInputs, queries: Queries) -> Tracks:
        clip = inputs.clip
        mask_provider = inputs.components["mask"]
        if mask_provider is None:
            raise ConfigError(
                "tracker=tool_chain needs tool masks, but mask=none",
                hint="set mask=files (the clip's masks), mask=color or mask=sam",
            )
        flow = inputs.components["flow"]
        with inputs.stage("masks"):
            masks = np.asarray(mask_provider(clip), bool)
        pair_flow = None
        if self.config.tissue == "mft":
            # MFT's flows (the preprocessing cache's, with the adjacent pairs among them) serve
            # the tool motion too: one set of flows, computed once per clip and flow component.
            pair_flow = MFTTracker(self.config.mft).flow_lookup(inputs, queries)
            with inputs.stage("flow"):
                steps = range(len(clip.frames) - 1)
                forward = np.stack([pair_flow(t, t + 1) for t in steps])
                backward = np.stack([pair_flow(t + 1, t) for t in steps])
        else:
            with inputs.stage("flow"):
                forward, backward = adjacent_flows(flow, clip.frames, self.config.batch_pairs)
        with inputs.stage("tool_motion"):
            frames = np.asarray(clip.frames)
            motion = estimate_tool_motion(masks, forward, backward, self.config.motion, frames)
        return self.track_with(queries, masks, forward, backward, motion, pair_flow, frames)

    def track_with(
        self,
        queries: Queries,
        masks: np.ndarray,
        forward: np.ndarray,
        backward: np.ndarray,
        motion: ToolMotion,
        pair_flow: PairFlow | None = None,
        frames: np.ndarray | None = None,
    ) -> Tracks:
        """Track from precomputed masks bool [T, H, W], adjacent flows [T-1, H, W, 2] each
        direction and the tool-motion estimate; with ``tissue=mft`` also ``pair_flow(i, j)``,
        the flows of :func:`tapkit.trackers.mft.needed_pairs`, and the uint8 [T, H, W, 3]
        frames for MFT's appearance check and the tool points' refinement (None: neither;
        :meth:`track` always passes them)."""
        num_frames, height, width = masks.shape
        instance = motion.instance_at(queries.t, queries.xy, self.config.query_radius_px)
        xy = np.zeros((len(queries), num_frames, 2), np.float32)
        score = np.zeros((len(queries), num_frames), np.float32)

        tissue = np.flatnonzero(instance == 0)
        if len(tissue):
            tracks = self._track_tissue(queries.subset(tissue), masks, forward, backward,
                                        pair_flow, frames)
            xy[tissue], score[tissue] = tracks.xy, tracks.occlusion_score
            under = self._on_mask(masks, tracks.xy, -self.config.tissue_occlusion_px)
            score[tissue] = np.where(under, np.maximum(score[tissue], 2.0), score[tissue])

        for k in np.unique(instance[instance > 0]):
            rows = np.flatnonzero(instance == k)
            for t in np.unique(queries.t[rows]):
                sub = rows[queries.t[rows] == t]
                if self.config.motion.parts:
                    carried, present = carry_with_parts(
                        motion, int(k), int(t), queries.xy[sub], forward, backward,
                        self.config.motion,
                    )
                else:
                    carried, present = motion.carry(int(k), int(t), queries.xy[sub])
                xy[sub] = carried
                hidden = ~present[None, :] | outside_frame(carried, width, height)
                if self.config.tool_occlusion_px >= 0:
                    off = ~self._on_mask(motion.masks[int(k)], carried,
                                         self.config.tool_occlusion_px)
                    hidden |= off & present[None, :]
                hidden[:, t] = False
                score[sub] = np.where(hidden, 2.0, 0.0)
        if self.config.point_refine and frames is not None and (instance > 0).any():
            self._refine_tool_points(queries, instance, motion, frames, xy, score)
        return Tracks(xy=xy, occluded=score > 1.0, occlusion_score=score)

    def _refine_tool_points(self, queries: Queries, instance: np.ndarray, motion: ToolMotion,
                            frames: np.ndarray, xy: np.ndarray, score: np.ndarray) -> None:
        """Move each visible tool point onto where its query-frame disc matches, near where its
        instrument carried it (in place): a jaw or wrist point follows its part, which one
        similarity per instrument cannot; never chained, so it cannot drift."""
        cfg = self.config
        groups = []
        for k in np.unique(instance[instance > 0]):
            rows = np.flatnonzero(instance == k)
            for t in np.unique(queries.t[rows]):
                sub = rows[queries.t[rows] == t]
                groups.append((int(k), int(t), sub))
        templates = {}
        query, query_frame = None, None
        for k, t, sub in sorted(groups, key=lambda g: g[1]):
            if t != query_frame:  # each query frame prepared once; not kept (long clips)
                query, query_frame = appearance.prepare(frames[t]), t
            offsets, values, on = appearance.point_templates(
                query, queries.xy[sub], motion.masks[k][t], cfg.point_radius_px)
            # A flat disc (a plain shaft) says nothing: those points keep the carried track.
            spread = np.array([values[n][on[n]].std() if on[n].sum() >= 8 else 0.0
                               for n in range(len(sub))])
            templates[(k, t)] = (offsets, values, on, spread >= cfg.point_min_std)
        for f in range(len(frames)):
            frame = None
            for k, t, sub in groups:
                offsets, values, on, textured = templates[(k, t)]
                transforms = motion.transforms[k]
                pick = textured & (score[sub, f] <= 1.0)
                if f == t or not np.isfinite(transforms[f, 0, 0]) or not pick.any():
                    continue
                frame = frame if frame is not None else appearance.prepare(frames[f])
                rows = sub[pick]
                linear = (transforms[f] @ np.linalg.inv(transforms[t]))[:2, :2]
                refined, match = appearance.refine_points(
                    frame, xy[rows, f], np.repeat(linear[None], len(rows), 0), offsets,
                    values[pick], on[pick], motion.masks[k][f], cfg.point_iterations)
                moved = np.linalg.norm(refined - xy[rows, f], axis=1)
                keep = (match >= cfg.point_accept) & (moved <= cfg.point_max_px)
                xy[rows[keep], f] = refined[keep]

    def _track_tissue(
        self,
        queries: Queries,
        masks: np.ndarray,
        forward: np.ndarray,
        backward: np.ndarray,
        pair_flow: PairFlow | None,
        frames: np.ndarray | None,
    ) -> Tracks:
        """The tissue queries, by the flow chain or MFT on tissue flow (the flow of each pair's
        source frame filled under its tools)."""
        num_frames, height, width = masks.shape

        def fill(flow: np.ndarray, source: int) -> np.ndarray:
            return tissue_flow(flow, masks[source], self.config.fill_dilate_px,
                               self.config.fill_sigma_px)

        if self.config.tissue == "mft":
            if pair_flow is None:
                raise ConfigError(
                    "tool_chain with tracker.tissue=mft needs MFT's flows (pair_flow)",
                    hint="call track(), or pass pair_flow to track_with()",
                )
            mft = MFTTracker(self.config.mft)
            return mft.track_with_flows(queries, lambda i, j: fill(pair_flow(i, j), i),
                                        num_frames, (width, height), frames)
        fwd = np.stack([fill(forward[t], t) for t in range(num_frames - 1)])
        bwd = np.stack([fill(backward[t], t + 1) for t in range(num_frames - 1)])
        chain = FlowChainTracker(self.config.flow_chain_config())
        return chain.track_with_flows(queries, fwd, bwd, (width, height))

    @staticmethod
    def _on_mask(masks: np.ndarray, xy: np.ndarray, grow_px: int) -> np.ndarray:
        """bool [N, T]: the point lies on the mask of its frame grown by ``grow_px`` (shrunk
        when negative); points outside the frame are not on it."""
        num_frames, height, width = masks.shape
        out = np.zeros(xy.shape[:2], bool)
        kernel = np.ones((2 * abs(grow_px) + 1,) * 2, np.uint8)
        inside = ~outside_frame(xy, width, height)
        px = np.clip(np.rint(xy).astype(np.int64), 0, [width - 1, height - 1])
        for t in range(num_frames):
            m = masks[t].astype(np.uint8)
            if grow_px > 0:
                m = cv2.dilate(m, kernel)
            elif grow_px < 0:
                m = cv2.erode(m, kernel)
            out[:, t] = m[px[:, t, 1], px[:, t, 0]] > 0
        return out & inside
