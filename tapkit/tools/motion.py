"""The tool-motion estimate: every instrument instance's 2-D similarity motion over a clip.

Why a library object and not a registry kind: it is not swappable supervision but a
deterministic function of two things runs already build (the mask provider and the flow
supervisor), so a tracker that wants it makes one from its own config node
(``tracker.motion``, :class:`~tapkit.tools.config.ToolMotionConfig`) -- ``tool_chain`` does,
and so does SurgMotion's ``loss.tool_motion`` term (``loss.tool_motion.motion``,
:class:`~tapkit.engine.losses.terms.ToolMotionTerm`) -- without a new config group in every run.

Per frame pair and instance, the motion is the more certain of two estimates
(:mod:`tapkit.tools.similarity`): the flow inside the mask under RANSAC when most of it agrees
(a sharp, textured instrument), else the outline alignment of the two masks started from the
flow fit, the previous step's motion, no motion and the centroid shift (a blurred or fast
instrument, whose silhouette the masks still give). Steps are chained into a transform from
the instance's first frame to every frame, and every ``keyframe_every`` frames the chain is
re-aligned directly against the last key frame's mask (off by default: measured worse on the
synthetic suite, where the silhouette changes between key frames; docs/methods.md).

Given the frames, every frame's chained transform is also refined against a key frame's
*texture* (``photometric``, on; :mod:`tapkit.tools.appearance`): the chain drifts along the
shaft, where neither the outline nor a plain shaft's flow sees the slide, and the rings,
wrist and jaws do. The correction is kept only where the texture correlates well and the
outline agrees; the key frame moves only from a well-aligned, sharp frame.

The estimate is one motion per instance; :func:`tapkit.tools.parts.carry_with_parts` carries
points on articulating parts (jaws, wrist) by it plus their part's own residual flow.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from tapkit.errors import DataError
from tapkit.tools import appearance
from tapkit.tools import similarity as sim
from tapkit.tools.config import ToolMotionConfig
from tapkit.tools.instances import components, match_instances, split_component

log = logging.getLogger(__name__)

#: Sources of a step: where the instance first appears, flow RANSAC, outline alignment.
FIRST, FLOW, OUTLINE = 0, 1, 2


@dataclass
class ToolMotion:
    """The estimate for one clip.

    Attributes:
        masks: instance id (1-based) -> bool [T, H, W], the instance's pixels per frame (empty
            where it is absent; two instances share the pixels where they overlap).
        transforms: id -> float64 [T, 3, 3], the similarity from the instance's first frame to
            frame t acting on (x, y) pixel columns; NaN where the instance is absent.
        uncertainty: id -> float32 [T], px: the outline distance left by the step into frame t
            (0 at the first frame, inf where absent).
        source: id -> int8 [T], :data:`FIRST`, :data:`FLOW` or :data:`OUTLINE` (-1 absent).
        steps: id -> float64 [T, 3, 3], the step estimated from frame t-1 into t from the flow
            or the outline, before the texture's drift correction moved ``transforms[t]``
            (NaN where there is none): what the flow said, for the parts' residual flow.
    """

    masks: dict[int, np.ndarray] = field(default_factory=dict)
    transforms: dict[int, np.ndarray] = field(default_factory=dict)
    uncertainty: dict[int, np.ndarray] = field(default_factory=dict)
    source: dict[int, np.ndarray] = field(default_factory=dict)
    steps: dict[int, np.ndarray] = field(default_factory=dict)

    def present(self, instance: int) -> np.ndarray:
        """bool [T]: frames where the instance is in view."""
        return np.isfinite(self.transforms[instance][:, 0, 0])

    def present_at(self, instance: int, t: int, caller: str) -> np.ndarray:
        """:meth:`present`, for carrying points queried on the instance at frame t.

        Raises:
            DataError: naming ``caller``, when the instance is not in view at t.
        """
        present = self.present(instance)
        if not present[t]:
            raise DataError(
                f"{caller}: instance {instance} is not in view at frame {t}",
                hint="pick the instance with ToolMotion.instance_at at the query frame",
            )
        return present

    def instance_at(self, t: np.ndarray, xy: np.ndarray, radius: int = 2) -> np.ndarray:
        """The instance under each point (within ``radius`` px), 0 for none.

        Args:
            t: int [N] frames; xy: float [N, 2] (x, y) pixels.

        Returns:
            int64 [N].
        """
        out = np.zeros(len(t), np.int64)
        best = np.full(len(t), np.inf)
        for instance, masks in self.masks.items():
            height, width = masks.shape[1:]
            for frame in np.unique(t):
                rows = np.flatnonzero(t == frame)
                if not masks[frame].any():
                    continue
                dist = cv2.distanceTransform((~masks[frame]).astype(np.uint8), cv2.DIST_L2, 3)
                px = np.clip(np.rint(xy[rows]).astype(np.int64), 0, [width - 1, height - 1])
                d = dist[px[:, 1], px[:, 0]]
                hit = (d <= radius) & (d < best[rows])
                out[rows[hit]], best[rows[hit]] = instance, d[hit]
        return out

    def carry(self, instance: int, t: int, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move points on an instance at frame t to every frame by the instance's motion.

        Args:
            instance: the instance id; t: the frame of ``xy``; xy: float [N, 2] (x, y).

        Returns:
            float32 [N, T, 2] positions (held at ``xy`` where the instance is absent) and
            bool [T], the frames where the instance is present.
        """
        transforms = self.transforms[instance]
        present = self.present_at(instance, t, "ToolMotion.carry")
        to_first = np.linalg.inv(transforms[t])
        out = np.repeat(np.asarray(xy, np.float64)[:, None], len(transforms), axis=1)
        for frame in np.flatnonzero(present):
            out[:, frame] = sim.apply(transforms[frame] @ to_first, xy)
        return out.astype(np.float32), present


def estimate_tool_motion(
    masks: np.ndarray,
    forward: np.ndarray,
    backward: np.ndarray,
    config: ToolMotionConfig,
    frames: np.ndarray | None = None,
) -> ToolMotion:
    """Estimate every instrument instance's motion through a clip.

    Args:
        masks: bool [T, H, W], True on instruments.
        forward: float32 [T-1, H, W, 2], flow t -> t+1; backward: float32 [T-1, H, W, 2],
            t+1 -> t (:func:`tapkit.trackers.flow_chain.adjacent_flows`).
        config: the estimate's options.
        frames: uint8 [T, H, W, 3] RGB at the masks' resolution, for the drift correction by
            the instruments' texture (``config.photometric``; None: no correction).

    Returns:
        The :class:`ToolMotion`.
    """
    masks = np.asarray(masks, bool)
    if masks.ndim != 3 or forward.shape[:3] != (len(masks) - 1, *masks.shape[1:]):
        raise DataError(
            f"tool motion: masks [T, H, W] = {masks.shape} and flows [T-1, H, W, 2] = "
            f"{forward.shape} do not match",
            hint="give one mask per frame, at the working resolution of the flow",
        )
    num_frames, height, width = masks.shape
    min_area = max(int(config.min_area_fraction * height * width), 10)
    max_jump = config.max_jump_fraction * max(width, height)
    state = _State(num_frames, (height, width))
    photometric = config.photometric and frames is not None
    if photometric:
        frames = _checked_frames(frames, masks.shape)
        current = appearance.prepare(frames[0])
    for comp in components(masks[0], min_area):
        state.start(0, comp)
        if photometric:
            _realign_photometric(state, state.alive[-1], 0, current, config)
    for t in range(num_frames - 1):
        guesses = {}
        predicted = {}
        for i in state.alive:
            mask = state.motion.masks[i][t]
            flow_fit, share = _flow_fit(mask, forward[t], backward[t], config)
            guesses[i] = (flow_fit, share)
            moved = [state.velocity[i]] + ([flow_fit] if flow_fit is not None else [])
            predicted[i] = np.any([_warp(mask, s) for s in moved], axis=0)
        comps = components(masks[t + 1], min_area)
        assigned, new = match_instances(predicted, comps, config.match_overlap, max_jump)
        steps = {}
        for i in list(state.alive):
            if i not in assigned:
                state.alive.remove(i)  # left the view, or hidden: a later return is a new id
                continue
            flow_fit, share = guesses[i]
            steps[i] = _step(state.motion.masks[i][t], assigned[i], flow_fit, share,
                             state.velocity[i], config)
        if config.resplit_shared:
            _resplit_shared(state, t, comps, assigned, steps, guesses, config)
        if photometric:
            current = appearance.prepare(frames[t + 1])
        for i, (step, cost, source) in steps.items():
            state.advance(i, t + 1, assigned[i], step, cost, source)
            if config.keyframe_every and t + 1 - state.key[i] >= config.keyframe_every:
                _realign_to_key(state, i, t + 1, config)
            if photometric:
                _realign_photometric(state, i, t + 1, current, config)
        for comp in new:
            state.start(t + 1, comp)
            if photometric:
                _realign_photometric(state, state.alive[-1], t + 1, current, config)
    if config.claim_backwards:
        _claim_backwards(state, masks, forward, backward, config)
    log.info(
        "tool motion: %d instance(s); steps from flow %d, from the outline %d",
        len(state.motion.masks),
        sum(int((s == FLOW).sum()) for s in state.motion.source.values()),
        sum(int((s == OUTLINE).sum()) for s in state.motion.source.values()),
    )
    return state.motion


class _State:
    """The estimate under construction and what the loop carries between frames."""

    def __init__(self, num_frames: int, shape: tuple[int, int]) -> None:
        self.num_frames, self.shape = num_frames, shape
        self.motion = ToolMotion()
        self.alive: list[int] = []
        self.velocity: dict[int, np.ndarray] = {}
        self.key: dict[int, int] = {}
        self.templates: dict[int, appearance.Template] = {}

    def start(self, t: int, mask: np.ndarray) -> None:
        i = len(self.motion.masks) + 1
        m = self.motion
        m.masks[i] = np.zeros((self.num_frames, *self.shape), bool)
        m.transforms[i] = np.full((self.num_frames, 3, 3), np.nan)
        m.uncertainty[i] = np.full(self.num_frames, np.inf, np.float32)
        m.source[i] = np.full(self.num_frames, -1, np.int8)
        m.steps[i] = np.full((self.num_frames, 3, 3), np.nan)
        m.masks[i][t], m.transforms[i][t] = mask, np.eye(3)
        m.uncertainty[i][t], m.source[i][t] = 0.0, FIRST
        self.alive.append(i)
        self.velocity[i], self.key[i] = np.eye(3), t

    def advance(self, i: int, t: int, mask: np.ndarray, step: np.ndarray, cost: float,
                source: int) -> None:
        m = self.motion
        m.masks[i][t] = mask
        m.transforms[i][t] = step @ m.transforms[i][t - 1]
        m.steps[i][t] = step
        m.uncertainty[i][t], m.source[i][t] = cost, source
        self.velocity[i] = step


def _checked_frames(frames: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.shape[:3] != tuple(shape) or frames.ndim != 4 or frames.dtype != np.uint8:
        raise DataError(
            f"tool motion: frames {frames.shape} {frames.dtype} do not match the masks "
            f"[T, H, W] = {tuple(shape)}",
            hint="give uint8 [T, H, W, 3] RGB frames at the masks' (the flow's) resolution",
        )
    return frames


def _realign_photometric(state: _State, i: int, t: int, frame: appearance.Frame,
                         config: ToolMotionConfig) -> None:
    """Refine instance i's transform at t against its key frame's texture
    (:mod:`tapkit.tools.appearance`), and move the key frame where that no longer fits."""
    m = state.motion
    mask = m.masks[i][t]

    def new_template() -> appearance.Template | None:
        return appearance.template(frame, t, mask, config.erode_px, config.photo_texture_min,
                                   config.photo_points, config.photo_min_points)

    tpl = state.templates.get(i)
    if tpl is None:
        fresh = new_template()
        if fresh is not None:
            state.templates[i] = fresh
        return
    transforms = m.transforms[i]
    chained = transforms[t] @ np.linalg.inv(transforms[tpl.frame])

    def align(start: np.ndarray, levels: tuple[int, ...] | None = None) -> tuple:
        return appearance.align(start, tpl, frame, mask, config.photo_iterations,
                                config.border_px, levels)

    refined, before, after, used = align(chained)
    if after < config.photo_rekey:
        # No close fit from the chain, which drifts along the shaft (the outline cannot see
        # that slide, blurred steps underestimate it) further than one alignment's reach:
        # search shifts along the axis at the coarse level, and refine the best fully. A start
        # away from the chain must win clearly (a ring pattern repeats along the shaft).
        axis = _principal_axis(mask)
        shifts = np.arange(-config.photo_search_px, config.photo_search_px + 1e-9,
                           config.photo_search_step)
        coarse = {float(shift): align(sim.translation(shift * axis) @ chained, (0,))
                  for shift in shifts}
        best = max(coarse, key=lambda k: coarse[k][2] - (config.photo_shift_margin if k else 0))
        if best:
            found = align(coarse[best][0])
            if found[2] > after:
                refined, _, after, used = found
    moved = float(np.linalg.norm(
        sim.apply(refined, tpl.points) - sim.apply(chained, tpl.points), axis=1).mean())
    if after < config.photo_accept or after <= before or moved > config.photo_max_px:
        return  # blurred, articulated or turned: the chain's transform stands, the key too
    # The silhouette must agree: the texture may slide the tool along its shaft, where the
    # outline is blind, but not off its outline (a tip moved off the mask's end).
    key_mask = m.masks[i][tpl.frame]
    points_key = sim.outline_points(key_mask, config.border_px, config.outline_points)
    points_t = sim.outline_points(mask, config.border_px, config.outline_points)
    field_key, _ = sim.distance_field(key_mask, config.chamfer_truncate)
    field_t, _ = sim.distance_field(mask, config.chamfer_truncate)

    def outline_cost(transform: np.ndarray) -> float:
        return sim.chamfer_cost(transform, points_key, field_t, points_t, field_key,
                                config.border_px)

    if outline_cost(refined) > outline_cost(chained) + config.flow_chamfer_slack:
        return
    transforms[t] = refined @ transforms[tpl.frame]
    if after < config.photo_rekey:
        # The appearance is drifting away from the key's (a jaw opening, the shaft rolling):
        # move the key here, where the alignment still holds, and only to a frame about as
        # sharp as the key (a blurred one has fewer textured pixels).
        fresh = new_template()
        if fresh is not None and len(fresh.points) >= 0.8 * used:
            state.templates[i] = fresh


def _flow_fit(mask: np.ndarray, flow: np.ndarray, back: np.ndarray, config: ToolMotionConfig):
    """:func:`~tapkit.tools.similarity.fit_flow_similarity` with the config's options."""
    return sim.fit_flow_similarity(mask, flow, back, config.erode_px, config.flow_stride,
                                   config.ransac_px)


def _warp(mask: np.ndarray, transform: np.ndarray) -> np.ndarray:
    height, width = mask.shape
    out = cv2.warpAffine(mask.astype(np.uint8), transform[:2], (width, height),
                         flags=cv2.INTER_NEAREST, borderValue=0)
    return out.astype(bool)


def _step(
    mask_a: np.ndarray,
    mask_b: np.ndarray,
    flow_fit: np.ndarray | None,
    share: float,
    velocity: np.ndarray,
    config: ToolMotionConfig,
) -> tuple[np.ndarray, float, int]:
    """One instance's motion a -> b: (transform [3, 3], outline cost px, source)."""
    points_a = sim.outline_points(mask_a, config.border_px, config.outline_points)
    points_b = sim.outline_points(mask_b, config.border_px, config.outline_points)
    distance_b = sim.outline_distance(mask_b)
    field_a, _ = sim.distance_field(mask_a, config.chamfer_truncate)
    field_b, grad_b = sim.truncated(distance_b, config.chamfer_truncate)
    # Coarse to fine: a wide truncation first, so a guess 10-30 px off (fast motion) still
    # feels the outline, then the working one, which ignores articulating parts.
    wide_b, wide_grad_b = sim.truncated(distance_b, config.coarse_truncate)

    def cost(s: np.ndarray) -> float:
        return sim.chamfer_cost(s, points_a, field_b, points_b, field_a, config.border_px)

    def refine(s: np.ndarray, wide: bool) -> np.ndarray:
        if wide:
            s = sim.refine_on_outline(s, points_a, wide_b, wide_grad_b, config.border_px,
                                      config.refine_iterations)
        return sim.refine_on_outline(s, points_a, field_b, grad_b, config.border_px,
                                     config.refine_iterations)

    starts = [velocity, sim.IDENTITY, sim.translation(_centroid(mask_b) - _centroid(mask_a))]
    tip_a, tip_b = sim.tip(mask_a), sim.tip(mask_b)
    if tip_a is not None and tip_b is not None:
        starts.append(sim.translation(tip_b - tip_a))
    if flow_fit is not None:
        starts.append(flow_fit)
    refined = [refine(s, wide) for s in starts for wide in (False, True)]
    costs = [cost(s) for s in refined]
    best = int(np.argmin(costs))
    if flow_fit is not None and share >= config.flow_min_inliers:
        flow_cost = cost(flow_fit)
        if flow_cost <= costs[best] + config.flow_chamfer_slack:
            return flow_fit, flow_cost, FLOW
    return refined[best], costs[best], OUTLINE


def _resplit_shared(state: _State, t: int, comps: list[np.ndarray],
                    assigned: dict[int, np.ndarray], steps: dict, guesses: dict,
                    config: ToolMotionConfig) -> None:
    """Instruments that share a component (crossing, overlapping): split it again by each
    one's mask moved by its own estimated step, and re-estimate the steps from those parts.

    The first split is by the predictions (velocity and flow fit together), which are loose:
    their union covers more than one instrument, and the shared pixels go to both, so one
    instance can take the whole union and then follow it. One more round with each
    instance's own step keeps each part the size of its instrument.
    """
    for comp in comps:
        group = [i for i in steps if (assigned[i] & comp).any()]
        if len(group) < 2:
            continue
        moved = {i: _warp(state.motion.masks[i][t], steps[i][0]) for i in group}
        parts = split_component(comp, moved)
        for i in group:
            if parts[i].sum() < 10:
                continue
            flow_fit, share = guesses[i]
            assigned[i] = parts[i]
            steps[i] = _step(state.motion.masks[i][t], parts[i], flow_fit, share,
                             state.velocity[i], config)


def _claim_backwards(
    state: _State, masks: np.ndarray, forward: np.ndarray, backward: np.ndarray,
    config: ToolMotionConfig,
) -> None:
    """Give each instance the mask pieces that become part of it, back to where it enters.

    An instrument enters the view as slivers: a jaw tip at the border, a few dozen pixels,
    too small to be an instance of its own (``min_area_fraction`` keeps mask noise out), and
    the forward pass cannot know that the sliver joins an instance one frame later. A query
    on it -- the first visible frame of a point on an entering instrument, exactly where
    TAP-Vid queries it -- then had no instance and went to the tissue chain, and was lost.
    Here, from the last frame back, every instance's mask at t+1 is moved back to t (by the
    backward flow's similarity, and by the inverse of its step t -> t+1 or of its first step)
    and takes the unowned mask components of frame t it covers; its step t -> t+1 is
    re-estimated from the grown mask, and the transforms before t are re-based so that their
    own steps are unchanged.
    """
    m = state.motion
    num_frames = len(masks)
    for t in range(num_frames - 2, -1, -1):
        owned = np.zeros(masks.shape[1:], bool)
        for i in m.masks:
            owned |= m.masks[i][t]
        orphans = components(masks[t] & ~owned, config.claim_min_area_px)
        if not orphans:
            continue
        moved = {
            i: _moved_back(m, i, t, backward, forward, config)
            for i in m.masks if m.masks[i][t + 1].any()
        }
        claims: dict[int, list[np.ndarray]] = {}
        for comp in orphans:
            best, best_share = 0, config.claim_overlap
            for i, back in moved.items():
                share = float((back & comp).sum()) / comp.sum()
                if share >= best_share:
                    best, best_share = i, share
            if best:
                claims.setdefault(best, []).append(comp)
        for i, comps in claims.items():
            _grow_back(m, i, t, np.any([m.masks[i][t], *comps], axis=0), forward, backward,
                       config)


def _moved_back(motion: ToolMotion, i: int, t: int, backward: np.ndarray,
                forward: np.ndarray, config: ToolMotionConfig) -> np.ndarray:
    """bool [H, W]: instance i's mask at t+1 moved back to frame t by every guess of the
    motion t+1 -> t (its step inverted where it has one, else its first step inverted, and
    the backward flow's similarity)."""
    mask = motion.masks[i][t + 1]
    transforms = motion.transforms[i]
    guesses = []
    if np.isfinite(transforms[t, 0, 0]):
        guesses.append(transforms[t] @ np.linalg.inv(transforms[t + 1]))
    elif t + 2 < len(transforms) and np.isfinite(transforms[t + 2, 0, 0]):
        guesses.append(transforms[t + 1] @ np.linalg.inv(transforms[t + 2]))
    back_fit, _ = _flow_fit(mask, backward[t], forward[t], config)
    if back_fit is not None:
        guesses.append(back_fit)
    return np.any([mask] + [_warp(mask, g) for g in guesses], axis=0)


def _grow_back(motion: ToolMotion, i: int, t: int, grown: np.ndarray, forward: np.ndarray,
               backward: np.ndarray, config: ToolMotionConfig) -> None:
    """Set instance i's mask at t to ``grown`` and re-estimate its step t -> t+1."""
    transforms = motion.transforms[i]
    was_present = bool(np.isfinite(transforms[t, 0, 0]))
    nxt = t + 2 < len(transforms) and np.isfinite(transforms[t + 2, 0, 0])
    velocity = transforms[t + 2] @ np.linalg.inv(transforms[t + 1]) if nxt else sim.IDENTITY
    flow_fit, share = _flow_fit(grown, forward[t], backward[t], config)
    step, cost, source = _step(grown, motion.masks[i][t + 1], flow_fit, share, velocity, config)
    new_t = np.linalg.inv(step) @ transforms[t + 1]
    if was_present:
        # Right-multiplying keeps every earlier step (T[s+1] @ inv(T[s])) as it was.
        rebase = np.linalg.inv(transforms[t]) @ new_t
        earlier = np.flatnonzero(np.isfinite(transforms[:t, 0, 0]))
        transforms[earlier] = transforms[earlier] @ rebase
    else:
        motion.uncertainty[i][t], motion.source[i][t] = 0.0, FIRST
    transforms[t] = new_t
    motion.steps[i][t + 1] = step
    motion.masks[i][t] = grown
    motion.uncertainty[i][t + 1], motion.source[i][t + 1] = cost, source


def _realign_to_key(state: _State, i: int, t: int, config: ToolMotionConfig) -> None:
    """Re-estimate key -> t directly on the two outlines; keep it when it fits better."""
    m = state.motion
    key = state.key[i]
    mask_key, mask_t = m.masks[i][key], m.masks[i][t]
    chained = m.transforms[i][t] @ np.linalg.inv(m.transforms[i][key])
    points_key = sim.outline_points(mask_key, config.border_px, config.outline_points)
    points_t = sim.outline_points(mask_t, config.border_px, config.outline_points)
    field_key, _ = sim.distance_field(mask_key, config.chamfer_truncate)
    field_t, grad_t = sim.distance_field(mask_t, config.chamfer_truncate)
    direct = sim.refine_on_outline(chained, points_key, field_t, grad_t, config.border_px,
                                   config.refine_iterations)
    before = sim.chamfer_cost(chained, points_key, field_t, points_t, field_key, config.border_px)
    after = sim.chamfer_cost(direct, points_key, field_t, points_t, field_key, config.border_px)
    if after < before - 0.1:
        m.transforms[i][t] = direct @ m.transforms[i][key]
    state.key[i] = t


def _principal_axis(mask: np.ndarray) -> np.ndarray:
    """float64 [2]: the unit direction of a mask's largest spread (an instrument's shaft)."""
    ys, xs = np.nonzero(mask)
    if len(xs) < 3:
        return np.array([1.0, 0.0])
    d = np.stack([xs, ys], axis=1).astype(np.float64)
    d -= d.mean(axis=0)
    _, vectors = np.linalg.eigh(d.T @ d)
    return vectors[:, 1]


def _centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()]) if len(xs) else np.zeros(2)
