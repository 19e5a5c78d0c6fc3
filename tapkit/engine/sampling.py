"""Pair and point sampling of test-time optimisation: :class:`PairSampler` turns the cached
supervision of a clip into :class:`~tapkit.engine.batch.PairBatch` es.

The rules are the reference's (docs/reference.md §4, "Pair and point sampling"), with its
crashes removed:

1. frame i uniform over frames that have a flow pair;
2. frame j within the interval curriculum (:func:`~tapkit.engine.schedule.max_interval`),
   with P(j | i) proportional to the pair's valid-pixel count and the adjacent frames boosted
   (:func:`~tapkit.engine.schedule.pair_probabilities`). Flows exist for both directions, so
   the reference's random direction swap is the draw of (i, j) itself;
3. flow points: pixels of frame i drawn without replacement, proportional to
   1/sqrt(count_map + 1); optionally a share of them on tool pixels (``tool_point_share``);
4. match points: the last ``match_fraction`` of each pair's points are long-range matches of
   the pair, with replacement when there are fewer than needed; a pair without matches keeps
   flow points there (the reference's ``np.random.choice(0, 64)`` raised). Optionally
   ``match_pair_share`` of the pairs are drawn among the pairs that have matches, whatever
   their interval, and ``tool_match_share`` of a pair's match points among its matches that
   start on a tool;
5. ``flow_valid`` = adjacent OR cycle-consistent OR occluded-but-reliable (True for matches),
   and, with ``tool_flow_max_interval``, False for tool pixels of pairs further apart;
   ``weight`` = the pair's interval decay ``cos((|i-j|-1)/M_int * pi/2)`` (matches: 1, unless
   ``match_decay``);
6. ``tool_i`` from the masks, ``tool_field_j`` the mask-loss target of frame j, precomputed once
   per frame (the binary mask for ``loss.mask.form=reference``, else the distance field).

A batch is a pure function of ``(seed, rank, index)``: the generator of batch ``index`` is
seeded from those three numbers. The sampler therefore has no hidden state, a resumed run
(which restarts at the next unconsumed index) draws exactly the batches an uninterrupted run
draws, and DataLoader workers can split the indices between them.

Everything a step reads is a torch tensor in memory: the frames, masks, count-map weights,
mask fields and matches always; the flows when they fit in ``train.preload_max_mb``. Else
they are read at the sampled pixels only (``supervision.flow_at``, memory-mapped files), or,
from a supervision without ``flow_at``, a pair at a time into an LRU cache of
``train.lazy_cache_pairs`` pairs.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from typing import Any

import numpy as np
import torch

from tapkit.components.loss import Sampling
from tapkit.engine.batch import PairBatch
from tapkit.engine.config import TrainConfig
from tapkit.engine.render import sample_bilinear
from tapkit.engine.schedule import max_interval, pair_probabilities, pair_weight

log = logging.getLogger(__name__)

#: Bits of the packed per-pixel validity.
_CYCLE, _OCCLUDED = 1, 2


def batch_seed(seed: int, rank: int, index: int, stream: int = 0) -> int:
    """A 63-bit seed for random stream ``stream`` of batch ``index`` of process ``rank``:
    independent streams from one run seed, reproducible without any saved RNG state."""
    state = np.random.SeedSequence(
        [int(seed) % 2**32, int(rank), int(index), int(stream)]
    ).generate_state(2)
    return (int(state[0]) << 31) ^ int(state[1])


def batch_generator(
    seed: int, rank: int, index: int, stream: int = 0, device: torch.device | str = "cpu"
) -> torch.Generator:
    """A generator on ``device`` seeded with :func:`batch_seed` (stream 0 is the sampler's)."""
    generator = torch.Generator(device=device)
    generator.manual_seed(batch_seed(seed, rank, index, stream))
    return generator


class _FlowTable:
    """Per-pixel flow and validity of every flow pair, gathered at sampled pixels.

    Preloaded: one float32 [P, H*W, 2] tensor and one uint8 [P, H*W] validity tensor (bit 0:
    cycle-consistent, bit 1: occluded-but-reliable), indexed by ``pair_index[i, j]``. Lazy:
    a supervision that offers ``flow_at(i, j, pixels)`` (the on-disk
    :class:`~tapkit.preprocess.supervision.Supervision`) is read at the sampled pixels only
    (a pair is 740 KB at 320x256 and a step uses ~1 KB of it); any other is read a pair at a
    time into an LRU cache of ``cache_pairs`` pairs. The three give the same values.
    """

    def __init__(
        self, supervision: Any, pairs: list[tuple[int, int]], preload: bool, cache_pairs: int
    ) -> None:
        self.supervision = supervision
        self.num_frames = int(supervision.num_frames)
        self.pair_index = torch.full((self.num_frames, self.num_frames), -1, dtype=torch.long)
        for k, (i, j) in enumerate(pairs):
            self.pair_index[i, j] = k
        self.preloaded = preload
        self.cache_pairs = max(1, int(cache_pairs))
        self._cache: OrderedDict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = (
            OrderedDict()
        )
        if preload:
            hw = int(supervision.height) * int(supervision.width)
            self.flow = torch.empty((len(pairs), hw, 2), dtype=torch.float32)
            self.bits = torch.empty((len(pairs), hw), dtype=torch.uint8)
            for k, (i, j) in enumerate(pairs):
                flow, bits = self._load(i, j)
                self.flow[k] = flow
                self.bits[k] = bits

    def _load(self, i: int, j: int) -> tuple[torch.Tensor, torch.Tensor]:
        pair = self.supervision.flow(i, j)
        flow = torch.from_numpy(np.ascontiguousarray(pair.flow, dtype=np.float32)).reshape(-1, 2)
        bits = np.asarray(pair.cycle_valid, dtype=np.uint8) * _CYCLE
        bits = bits | (np.asarray(pair.occluded_reliable, dtype=np.uint8) * _OCCLUDED)
        return flow, torch.from_numpy(bits.reshape(-1))

    def _lazy(self, i: int, j: int) -> tuple[torch.Tensor, torch.Tensor]:
        key = (i, j)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        value = self._load(i, j)
        self._cache[key] = value
        if len(self._cache) > self.cache_pairs:
            self._cache.popitem(last=False)
        return value

    def gather(
        self, frames_i: torch.Tensor, frames_j: torch.Tensor, pixels: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Flow and validity bits at ``pixels`` (long [B, N], flat indices) of each pair.

        Returns:
            flow float32 [B, N, 2] and bits uint8 [B, N].
        """
        if self.preloaded:
            rows = self.pair_index[frames_i, frames_j].unsqueeze(1)
            return self.flow[rows, pixels], self.bits[rows, pixels]
        flows, bits = [], []
        read_at = getattr(self.supervision, "flow_at", None)
        for b in range(len(frames_i)):
            i, j = int(frames_i[b]), int(frames_j[b])
            if read_at is not None:
                flow, cycle, occluded = read_at(i, j, pixels[b].numpy())
                bit = (cycle.astype(np.uint8) * _CYCLE) | (occluded.astype(np.uint8) * _OCCLUDED)
                flows.append(torch.from_numpy(flow))
                bits.append(torch.from_numpy(bit))
                continue
            flow, bit = self._lazy(i, j)
            flows.append(flow[pixels[b]])
            bits.append(bit[pixels[b]])
        return torch.stack(flows), torch.stack(bits)


class _MatchTable:
    """Every pair's long-range matches, concatenated: ``xy_i``/``xy_j`` float32 [M_total, 2],
    with ``start[i, j]`` and ``count[i, j]`` (long [T, T]) into them. Within a pair, matches
    that start on a tool pixel of frame i (``masks``, nearest pixel) come first:
    ``tool_count[i, j]`` of them."""

    def __init__(self, supervision: Any, min_score: float, width: int, height: int,
                 masks: np.ndarray | None = None) -> None:
        num_frames = int(supervision.num_frames)
        self.start = torch.zeros((num_frames, num_frames), dtype=torch.long)
        self.count = torch.zeros((num_frames, num_frames), dtype=torch.long)
        self.tool_count = torch.zeros((num_frames, num_frames), dtype=torch.long)
        pairs = list(supervision.match_pairs()) if hasattr(supervision, "match_pairs") else []
        xy_i, xy_j, offset = [], [], 0
        for i, j in pairs:
            matches = supervision.matches(i, j)
            if matches is None or len(matches) == 0:
                continue
            a, b = np.asarray(matches.xy_i), np.asarray(matches.xy_j)
            keep = np.asarray(matches.score) >= min_score
            # A match must start inside frame i (its target may leave frame j's view).
            keep &= (a[:, 0] >= 0) & (a[:, 0] <= width - 1) & (a[:, 1] >= 0)
            keep &= a[:, 1] <= height - 1
            keep &= np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
            m = int(keep.sum())
            if m == 0:
                continue
            a, b = a[keep], b[keep]
            if masks is not None:
                px = np.clip(np.rint(a).astype(np.int64), 0, [width - 1, height - 1])
                on_tool = masks[i][px[:, 1], px[:, 0]]
                order = np.argsort(~on_tool, kind="stable")
                a, b = a[order], b[order]
                self.tool_count[i, j] = int(on_tool.sum())
            xy_i.append(a)
            xy_j.append(b)
            self.start[i, j], self.count[i, j] = offset, m
            offset += m
        self.total = offset
        self.xy_i, self.xy_j = _concat(xy_i), _concat(xy_j)


def _concat(parts: list[np.ndarray]) -> torch.Tensor:
    """float32 [M, 2] from a list of [m, 2] arrays (an empty list gives [0, 2])."""
    if not parts:
        return torch.zeros((0, 2))
    return torch.from_numpy(np.concatenate(parts).astype(np.float32))


class PairSampler:
    """Draws :class:`PairBatch` es from a clip's supervision.

    Args:
        supervision: the preprocessing result (:mod:`tapkit.preprocess`): ``num_frames``,
            ``height``, ``width``, ``masks``, ``flow_pairs()``, ``flow(i, j)``,
            ``pair_stats()``, ``count_map(i)``, ``match_pairs()``, ``matches(i, j)``.
        frames: uint8 [T, H, W, 3], the clip's RGB frames (working resolution).
        train: the ``train`` config (B, N, curriculum, sampling options, seed).
        sampling: what the run's loss terms need drawn (the match share, the tool field:
            :func:`~tapkit.components.loss.combined_sampling`).
        rank: the process rank (DDP): each rank draws its own stream.
        preload: force (True) or forbid (False) preloading the flows; ``None`` decides from
            ``train.preload_max_mb``.

    Raises:
        ValueError: the clip has no frame pair with a flow, or frames and supervision differ
            in size.
    """

    def __init__(
        self,
        supervision: Any,
        frames: np.ndarray,
        train: TrainConfig,
        sampling: Sampling,
        *,
        rank: int = 0,
        preload: bool | None = None,
    ) -> None:
        self.train = train
        self.sampling = sampling
        self.rank = int(rank)
        self.num_frames = int(supervision.num_frames)
        self.height, self.width = int(supervision.height), int(supervision.width)
        frames = np.asarray(frames)
        if frames.shape[:3] != (self.num_frames, self.height, self.width):
            raise ValueError(
                f"frames {frames.shape[:3]} do not match the supervision "
                f"({self.num_frames}, {self.height}, {self.width})"
            )
        hw = self.height * self.width
        if train.points_per_pair > hw:
            raise ValueError(f"train.points_per_pair={train.points_per_pair} > {hw} pixels")

        pairs = sorted((int(i), int(j)) for i, j in supervision.flow_pairs() if i != j)
        if not pairs:
            raise ValueError("the supervision has no frame pair with a flow: nothing to train on")
        available = torch.zeros((self.num_frames, self.num_frames), dtype=torch.bool)
        for i, j in pairs:
            available[i, j] = True
        self.available = available
        self.stats = torch.as_tensor(np.asarray(supervision.pair_stats()), dtype=torch.float64)

        flow_bytes = len(pairs) * hw * 9
        if preload is None:
            preload = flow_bytes <= train.preload_max_mb * 2**20
        log.info(
            "sampler: %d frame pairs, %.0f MB of flow, %s", len(pairs), flow_bytes / 2**20,
            "preloaded" if preload else f"lazy (LRU of {train.lazy_cache_pairs} pairs)",
        )
        self.flows = _FlowTable(supervision, pairs, preload, train.lazy_cache_pairs)

        self.rgb = torch.from_numpy(np.ascontiguousarray(frames[..., :3])).reshape(
            self.num_frames, hw, 3
        )
        if train.count_map_sampling:
            counts = np.stack([np.asarray(supervision.count_map(t), np.float32)
                               for t in range(self.num_frames)])
            self.pixel_weight = torch.from_numpy(1.0 / np.sqrt(counts.reshape(-1, hw) + 1.0))
        else:
            self.pixel_weight = torch.ones((self.num_frames, hw))
        self.pixel_weight = self.pixel_weight.to(torch.float32).clamp_min(1e-12)

        masks = getattr(supervision, "masks", None)
        self.has_masks = masks is not None
        if masks is not None:
            masks = np.asarray(masks, dtype=bool)
            self.tool = torch.from_numpy(masks.reshape(self.num_frames, hw).astype(np.float32))
            self.tool_field = self._mask_fields(masks, sampling.tool_field)
        else:
            self.tool = torch.zeros((self.num_frames, hw))
            self.tool_field = None

        self.matches = _MatchTable(supervision, train.match_min_score, self.width, self.height,
                                   masks if self.has_masks else None)
        # Pairs with matches and flow, for train.match_pair_share.
        has = (self.matches.count > 0) & self.available
        self.match_pairs = torch.nonzero(has)  # long [P_m, 2]
        # Match points are supervised by the terms that ask for them (never by flow), so a run
        # without such a term draws none: an OmniMotion run or an ablation row without the
        # long-term loss keeps every point for flow instead of wasting a quarter of them.
        uses_matches = self.matches.total > 0 and sampling.match_fraction > 0
        self.num_match_points = (
            int(round(train.points_per_pair * sampling.match_fraction)) if uses_matches else 0
        )
        # Only the latest interval's table is kept: the curriculum's interval only grows, so
        # older ones are never drawn from again, and a table is T x T float64 (2 MB at 500
        # frames; one per interval would grow with T^2 times the number of intervals).
        self._prob_cache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    @staticmethod
    def _mask_fields(masks: np.ndarray, kind: str) -> torch.Tensor:
        """float32 [T, H, W]: the mask-loss target of each frame, computed once."""
        if kind == "binary":
            return torch.from_numpy(masks.astype(np.float32))
        from tapkit.engine.losses import tool_distance_field

        fields = [torch.as_tensor(tool_distance_field(m), dtype=torch.float32) for m in masks]
        return torch.stack(fields)

    # The draw ---------------------------------------------------------------------------

    def interval(self, index: int) -> int:
        """M_int of batch ``index``."""
        return max_interval(
            index, self.train.start_interval, self.train.interval_growth, self.num_frames
        )

    def probabilities(self, max_int: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(P(j | i) float64 [T, T], P(i) float64 [T]) at interval ``max_int`` (the latest one
        cached)."""
        if max_int not in self._prob_cache:
            prob_j = pair_probabilities(
                self.stats, self.available, max_int, self.train.adjacent_share
            )
            has = (prob_j.sum(dim=1) > 0).to(torch.float64)
            if not bool(has.any()):
                raise ValueError(f"no frame pair with a flow within interval {max_int}")
            self._prob_cache = {max_int: (prob_j, has / has.sum())}
        return self._prob_cache[max_int]

    def sample(self, index: int) -> PairBatch:
        """Batch number ``index`` (a pure function of seed, rank and index).

        Returns:
            A :class:`PairBatch` of B = ``train.pairs_per_step`` pairs and
            N = ``train.points_per_pair`` points; the last round(N * match_fraction) points of
            a pair are match points when the pair has matches.
        """
        g = batch_generator(self.train.seed, self.rank, index)
        num_pairs, num_points = self.train.pairs_per_step, self.train.points_per_pair
        max_int = self.interval(index)
        prob_j, prob_i = self.probabilities(max_int)
        frames_i = torch.multinomial(prob_i, num_pairs, replacement=True, generator=g)
        frames_j = torch.multinomial(prob_j[frames_i], 1, generator=g).squeeze(1)
        num_long = int(round(self.train.match_pair_share * num_pairs))
        if num_long and self.num_match_points and len(self.match_pairs):
            pick = torch.randint(len(self.match_pairs), (num_long,), generator=g)
            frames_i[:num_long], frames_j[:num_long] = self.match_pairs[pick].unbind(1)
        interval = (frames_j - frames_i).abs()
        # Pairs drawn among the match pairs may lie beyond the curriculum: clamp the decay.
        w_pair = pair_weight(interval.clamp(max=max_int), max_int)

        pixels = self._flow_pixels(frames_i, num_points, g)
        flow, bits = self.flows.gather(frames_i, frames_j, pixels)
        xy_i = torch.stack([pixels % self.width, pixels // self.width], dim=-1).to(torch.float32)
        xy_j = xy_i + flow
        flow_valid = (bits != 0) | (interval == 1).unsqueeze(1)
        rgb_i = self.rgb[frames_i.unsqueeze(1), pixels].to(torch.float32) / 255.0
        tool_i = self.tool[frames_i.unsqueeze(1), pixels]
        limit = self.train.tool_flow_max_interval
        if limit is not None and self.has_masks:
            flow_valid &= (tool_i < 0.5) | (interval <= limit).unsqueeze(1)
        weight = w_pair.unsqueeze(1).expand(num_pairs, num_points).clone()
        is_match = torch.zeros((num_pairs, num_points), dtype=torch.bool)
        if self.num_match_points:
            self._place_matches(
                frames_i, frames_j, w_pair, g, xy_i, xy_j, rgb_i, tool_i, weight, flow_valid,
                is_match,
            )
        tool_field_j = self.tool_field[frames_j] if self.tool_field is not None else None
        return PairBatch(
            frames_i=frames_i, frames_j=frames_j, xy_i=xy_i, xy_j=xy_j, rgb_i=rgb_i,
            weight=weight, flow_valid=flow_valid, is_match=is_match, tool_i=tool_i,
            tool_field_j=tool_field_j, height=self.height, width=self.width,
        )

    def _flow_pixels(
        self, frames_i: torch.Tensor, num_points: int, g: torch.Generator
    ) -> torch.Tensor:
        """long [B, N] flat pixel indices: count-map weighted, a share on tool pixels."""
        weights = self.pixel_weight[frames_i]
        pixels = torch.multinomial(weights, num_points, replacement=False, generator=g)
        num_tool = int(round(self.train.tool_point_share * (num_points - self.num_match_points)))
        if num_tool > 0 and self.has_masks:
            tool = self.tool[frames_i]
            # Frames with fewer tool pixels than asked: draw those rows from all pixels.
            enough = (tool > 0).sum(dim=1, keepdim=True) >= num_tool
            tool_weights = torch.where(enough, weights * tool, weights)
            pixels[:, :num_tool] = torch.multinomial(
                tool_weights, num_tool, replacement=False, generator=g
            )
        return pixels

    def _place_matches(
        self,
        frames_i: torch.Tensor,
        frames_j: torch.Tensor,
        w_pair: torch.Tensor,
        g: torch.Generator,
        xy_i: torch.Tensor,
        xy_j: torch.Tensor,
        rgb_i: torch.Tensor,
        tool_i: torch.Tensor,
        weight: torch.Tensor,
        flow_valid: torch.Tensor,
        is_match: torch.Tensor,
    ) -> None:
        """Overwrite the last match points of each pair that has matches (in place)."""
        need = self.num_match_points
        tail = slice(xy_i.shape[1] - need, xy_i.shape[1])
        counts = self.matches.count[frames_i, frames_j]
        starts = self.matches.start[frames_i, frames_j]
        tools = self.matches.tool_count[frames_i, frames_j]
        need_tool = int(round(self.train.tool_match_share * need))
        for b in torch.nonzero(counts > 0).flatten().tolist():
            count, tool_count = int(counts[b]), int(tools[b])
            n_tool = need_tool if tool_count else 0
            pick = torch.cat([
                _draw(tool_count, n_tool, g),  # tool matches are the pair's first
                _draw(count, need - n_tool, g),
            ])
            rows = int(starts[b]) + pick
            a, target = self.matches.xy_i[rows], self.matches.xy_j[rows]
            frame = int(frames_i[b])
            xy_i[b, tail], xy_j[b, tail] = a, target
            hw = (self.height, self.width)
            rgb_i[b, tail] = sample_bilinear(self.rgb[frame].view(*hw, 3)[None], a[None])[0] / 255.0
            tool_i[b, tail] = sample_bilinear(self.tool[frame].view(*hw)[None], a[None])[0]
            weight[b, tail] = w_pair[b] if self.train.match_decay else 1.0
            flow_valid[b, tail] = True
            is_match[b, tail] = True


def _draw(population: int, count: int, g: torch.Generator) -> torch.Tensor:
    """``count`` indices into ``range(population)``: without replacement when there are
    enough, with replacement otherwise (long [count]; empty when either is 0)."""
    if count <= 0 or population <= 0:
        return torch.zeros(0, dtype=torch.long)
    if population >= count:
        return torch.randperm(population, generator=g)[:count]
    return torch.randint(population, (count,), generator=g)


class PairStream(torch.utils.data.IterableDataset):
    """The endless stream of ``(index, PairBatch)`` from ``start`` on.

    With DataLoader workers, worker w of n yields indices ``start + w, start + w + n, ...``;
    the DataLoader's round-robin then delivers them in order, so the stream is the same
    with any number of workers. Use ``DataLoader(stream, batch_size=None)``.
    """

    def __init__(self, sampler: PairSampler, start: int = 0) -> None:
        super().__init__()
        self.sampler = sampler
        self.start = int(start)

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        offset, stride = (info.id, info.num_workers) if info is not None else (0, 1)
        index = self.start + offset
        while True:
            yield index, self.sampler.sample(index)
            index += stride
