"""The result of preprocessing: lazy, read-only access to a clip's cached supervision.

Flows stay on disk and are read one pair at a time (about 2.7 MB per pair at 640x512), so a
60-frame 640x512 all-pairs clip (about 9.9 GB of flow) never has to fit in memory. Masks and pair
statistics are small and loaded up front; count maps are memory-mapped.

Validity: each :class:`PairFlow` carries two clean masks, ``cycle_valid`` and
``occluded_reliable``; the training loader decides how to combine them with its own tests
(the reference's OR with the in-range test, docs/reference.md §7.2, lives behind
``loss.flow.validity`` in the engine, not here).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.errors import TapkitError
from tapkit.preprocess.cache import FlowCache, load_json, pair_name, read_matches
from tapkit.preprocess.integrity import reading
from tapkit.types import Matches

Pair = tuple[int, int]


class MissingPairError(TapkitError, LookupError):
    """A pair was asked for that the preprocessing did not compute."""


@dataclass
class PairFlow:
    """Flow of one ordered pair and its validity.

    Attributes:
        flow: float32 [H, W, 2], (dx, dy) from frame i to frame j.
        cycle_valid: bool [H, W], cycle-consistent (direct, or chained where chaining ran).
        occluded_reliable: bool [H, W], occluded-but-reliable (only for |i - j| < 3; all False
            otherwise). Disjoint from ``cycle_valid``.
        chained: True if (part of) the flow came from chaining.
    """

    flow: np.ndarray
    cycle_valid: np.ndarray
    occluded_reliable: np.ndarray
    chained: bool

    @property
    def valid(self) -> np.ndarray:
        """bool [H, W]: cycle-consistent or occluded-but-reliable (what the counts count)."""
        return self.cycle_valid | self.occluded_reliable


class Supervision:
    """A clip's preprocessed supervision, as cached on disk.

    Built by :func:`tapkit.preprocess.preprocess`; read-only afterwards and cheap to keep
    around (it holds file names, masks and the pair statistics).

    Attributes:
        num_frames: T.
        height: H.
        width: W.
        masks: bool [T, H, W] tool masks from the mask provider, or None (``mask=none``).
        components: ``describe()`` of the components that ran, by kind (``flow``,
            ``matcher``, ``mask``); ``{"name": "none"}`` for an absent one.
        cache_dir: the flow folder of the cache (:mod:`tapkit.preprocess.cache`).
        timings: seconds spent by the :func:`~tapkit.preprocess.preprocess` call that built
            it, per stage (``masks``, ``flow`` with ``flow_supervisor`` inside it, ``chain``,
            ``counts``, ``matches``, ``total``); near zero for a cache hit.
        computed: pairs computed by that call (``flow_pairs``, ``chain_pairs``,
            ``match_pairs``); zeros for a cache hit.
    """

    def __init__(
        self,
        cache_dir: Path,
        match_dir: Path | None,
        masks: np.ndarray | None,
        components: dict[str, dict[str, Any]],
    ) -> None:
        self.cache_dir = Path(cache_dir)
        manifest = load_json(self.cache_dir / "manifest.json")
        if manifest is None:
            raise TapkitError(
                f"no preprocessing manifest in {self.cache_dir}",
                hint="run tapkit.preprocess.preprocess first (or delete the folder to redo it)",
            )
        self.manifest = manifest
        self.num_frames = int(manifest["num_frames"])
        self.height = int(manifest["height"])
        self.width = int(manifest["width"])
        self.masks = masks
        self.components = components
        self._cache = FlowCache(self.cache_dir, self.height, self.width)
        self._direct = {tuple(p) for p in manifest["direct_pairs"]}
        self._chained_only = {tuple(p) for p in manifest["chained_only_pairs"]}
        self._chain = bool(manifest["chain"])
        # Pairs further apart than the dense window are anchors: direct flow, never chained.
        self._dense_interval = int(manifest.get("max_interval") or self.num_frames)
        self._flow_pairs = sorted(self._direct | self._chained_only)
        self._match_dir = Path(match_dir) if match_dir is not None else None
        self._match_pairs: list[Pair] = []
        self._match_check = False
        if self._match_dir is not None:
            match_manifest = load_json(self._match_dir / "manifest.json") or {}
            self._match_pairs = sorted(tuple(p) for p in match_manifest.get("pairs", []))
            self._match_check = bool(match_manifest.get("flow_check", False))
        self._match_set = set(self._match_pairs)
        self._pair_stats: np.ndarray | None = None
        self._count_maps: np.ndarray | None = None
        self.timings: dict[str, float] = {}
        self.computed: dict[str, int] = {}

    # Flow ------------------------------------------------------------------------------------

    def flow_pairs(self) -> list[Pair]:
        """Ordered pairs (i, j) with flow, sorted."""
        return list(self._flow_pairs)

    def has_flow(self, i: int, j: int) -> bool:
        """Whether pair (i, j) has flow (direct or chained)."""
        return (int(i), int(j)) in self._direct or (int(i), int(j)) in self._chained_only

    def flow(self, i: int, j: int) -> PairFlow:
        """The flow i -> j and its validity masks, read from disk.

        Raises:
            MissingPairError: the pair has no flow (outside the schedule or ``max_interval``).
        """
        pair = (int(i), int(j))
        self._require(pair)
        direct = self._cache.read_direct(*pair) if pair in self._direct else None
        if not self._chained(pair):
            assert direct is not None
            return PairFlow(direct.flow, direct.cycle_valid, direct.occluded_reliable, False)
        chained = self._cache.read_chain(*pair)
        if direct is None:
            occluded = np.zeros((self.height, self.width), bool)
            return PairFlow(chained.flow(None), chained.valid, occluded, True)
        return PairFlow(
            chained.flow(direct.flow),
            chained.valid,
            direct.occluded_reliable,
            bool(chained.replaced.any()),
        )

    def flow_at(
        self, i: int, j: int, pixels: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``flow(i, j)`` at flat pixel indices only, reading only those pixels from disk.

        Why: training draws ~100 pixels of each of 8 pairs a step, and on a long clip the
        pairs do not fit in memory; reading a whole pair for them cost 4-10 ms (200 frames).

        Args:
            pixels: int [N], flat indices ``y * W + x``.

        Returns:
            flow float32 [N, 2], cycle_valid bool [N], occluded_reliable bool [N]: the same
            values as ``flow(i, j)``'s ``flow``, ``cycle_valid`` and ``occluded_reliable``
            at those pixels.

        Raises:
            MissingPairError: the pair has no flow.
        """
        pair = (int(i), int(j))
        self._require(pair)
        pixels = np.asarray(pixels, np.int64).reshape(-1)
        if pair in self._direct:
            flow, cycle, occluded = self._cache.direct_at(*pair, pixels)
        else:
            flow = np.zeros((len(pixels), 2), np.float32)
            occluded = np.zeros(len(pixels), bool)
        if self._chained(pair):
            cycle = self._cache.chain_at(*pair, pixels, flow)
        return flow, cycle, occluded

    def valid_mask(self, i: int, j: int) -> np.ndarray:
        """bool [H, W]: ``flow(i, j).valid`` without reading the flow itself (cheap)."""
        pair = (int(i), int(j))
        if not self.has_flow(*pair):
            return np.zeros((self.height, self.width), bool)
        occluded = np.zeros((self.height, self.width), bool)
        if pair in self._direct:
            direct = self._cache.read_direct(*pair, flow=False)
            occluded = direct.occluded_reliable
            cycle = direct.cycle_valid
        if self._chained(pair):
            cycle = self._cache.read_chain(*pair, values=False).valid
        return cycle | occluded

    def _require(self, pair: Pair) -> None:
        """Raise the MissingPairError that names ``pair`` when it has no flow."""
        if not self.has_flow(*pair):
            raise MissingPairError(
                f"no flow for frame pair {pair} in {self.cache_dir} (schedule "
                f"{self.manifest['schedule']!r}, max_interval {self.manifest['max_interval']}, "
                f"{self.num_frames} frames)",
                hint="check has_flow(i, j) or flow_pairs() first, or raise preprocess.max_interval",
            )

    def _chained(self, pair: Pair) -> bool:
        """Whether the pair's flow went through chaining (an anchor pair's did not)."""
        return self._chain and abs(pair[0] - pair[1]) <= self._dense_interval

    # Statistics ------------------------------------------------------------------------------

    def pair_stats(self) -> np.ndarray:
        """int64 [T, T]: valid pixels of each ordered pair (0 on the diagonal and without flow)."""
        if self._pair_stats is None:
            path = self._cache.counts_path
            with reading(path), np.load(path) as data:
                self._pair_stats = np.asarray(data["pair_stats"], np.int64)
        return self._pair_stats.copy()

    def count_map(self, i: int) -> np.ndarray:
        """float32 [H, W]: for each pixel of frame i, the number of frames it has a valid
        correspondence in."""
        if self._count_maps is None:
            path = self._cache.count_maps_path
            with reading(path):
                self._count_maps = np.load(path, mmap_mode="r")
        return np.asarray(self._count_maps[int(i)], np.float32)

    # Matches ---------------------------------------------------------------------------------

    def match_pairs(self) -> list[Pair]:
        """Ordered pairs the matcher ran on, sorted (empty without a matcher)."""
        return list(self._match_pairs)

    def matches(self, i: int, j: int) -> Matches:
        """Matches of pair (i, j) that passed the flow check; empty if none or not matched."""
        pair = (int(i), int(j))
        if self._match_dir is None or pair not in self._match_set:
            return Matches.empty()
        matches, consistent = read_matches(self._match_dir / pair_name(*pair))
        return matches.subset(consistent) if self._match_check else matches

    def __repr__(self) -> str:
        return (
            f"Supervision({self.num_frames} frames {self.width}x{self.height}, "
            f"{len(self._flow_pairs)} flow pairs, {len(self._match_pairs)} match pairs, "
            f"masks={'yes' if self.masks is not None else 'no'}, cache_dir={self.cache_dir})"
        )
