"""The data contract of tapkit: every shape and coordinate order, stated once.

Inside tapkit, coordinates are pixels of the frames given to the run: x to the right, y down,
origin at the centre of the top-left pixel. Points are (x, y). Only at the boundary (files,
metrics) do TAP-Vid's conventions apply: query points are (t, y, x) and tracks are (x, y).
Conversion happens only in :mod:`tapkit.data`; the helpers here (:meth:`Queries.from_tyx`,
:meth:`Queries.to_tyx`) are the one place the (t, y, x) order is spelled out.

Arrays are numpy at rest (readers, writers, metrics) and torch tensors on the training device
inside components; the shapes and meanings are the same.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: ``group`` value of a point on an instrument.
TOOL = 1
#: ``group`` value of a point on tissue.
TISSUE = 0
#: ``group`` value of a point of unknown kind (e.g. user queries on a video without masks).
UNKNOWN = -1


@dataclass
class Queries:
    """Points to track, each given at one frame.

    Attributes:
        t: int64 [N], the frame index of each query, in [0, T).
        xy: float32 [N, 2], (x, y) pixel position in frame ``t``.
        group: int8 [N], :data:`TOOL`, :data:`TISSUE` or :data:`UNKNOWN`.
    """

    t: np.ndarray
    xy: np.ndarray
    group: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.int64).reshape(-1)
        self.xy = np.asarray(self.xy, dtype=np.float32).reshape(-1, 2)
        if self.group is None:
            self.group = np.full(len(self.t), UNKNOWN, dtype=np.int8)
        self.group = np.asarray(self.group, dtype=np.int8).reshape(-1)
        if not (len(self.t) == len(self.xy) == len(self.group)):
            raise ValueError(
                f"Queries: t, xy and group must have the same length, got "
                f"{len(self.t)}, {len(self.xy)}, {len(self.group)}"
            )

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def from_tyx(cls, tyx: np.ndarray, group: np.ndarray | None = None) -> Queries:
        """Build from TAP-Vid query points.

        Args:
            tyx: float [N, 3], (t, y, x); t is rounded to the nearest frame.
            group: optional int [N].
        """
        tyx = np.asarray(tyx, dtype=np.float64).reshape(-1, 3)
        return cls(t=np.rint(tyx[:, 0]).astype(np.int64), xy=tyx[:, [2, 1]], group=group)

    def to_tyx(self) -> np.ndarray:
        """float32 [N, 3]: (t, y, x), the TAP-Vid order."""
        return np.concatenate([self.t[:, None], self.xy[:, ::-1]], axis=1).astype(np.float32)

    def subset(self, index: np.ndarray) -> Queries:
        """The queries selected by a boolean mask or an index array."""
        return Queries(self.t[index], self.xy[index], self.group[index])


@dataclass
class Tracks:
    """Positions and visibility of N points over T frames.

    Attributes:
        xy: float32 [N, T, 2], (x, y) pixels; may lie outside the frame.
        occluded: bool [N, T], True where the point is hidden or out of view.
        occlusion_score: float32 [N, T], the tracker's confidence that the point is hidden
            (higher = more likely occluded); ``occluded`` is this score thresholded.
    """

    xy: np.ndarray
    occluded: np.ndarray
    occlusion_score: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.xy = np.asarray(self.xy, dtype=np.float32)
        self.occluded = np.asarray(self.occluded, dtype=bool)
        if self.occlusion_score is None:
            self.occlusion_score = self.occluded.astype(np.float32)
        self.occlusion_score = np.asarray(self.occlusion_score, dtype=np.float32)
        if self.xy.ndim != 3 or self.xy.shape[-1] != 2:
            raise ValueError(f"Tracks.xy must be [N, T, 2], got {self.xy.shape}")
        if self.occluded.shape != self.xy.shape[:2]:
            raise ValueError(
                f"Tracks.occluded must be [N, T] = {self.xy.shape[:2]}, got {self.occluded.shape}"
            )

    @property
    def num_points(self) -> int:
        return self.xy.shape[0]

    @property
    def num_frames(self) -> int:
        return self.xy.shape[1]


@dataclass
class GroundTruth:
    """Annotated tracks of a clip.

    Attributes:
        queries: the annotated points, at their query frame (first visible frame by default).
        tracks: the true positions and occlusion; ``tracks.xy`` is NaN where not annotated.
        labelled: bool [N, T], entries that carry an annotation and may be scored.
    """

    queries: Queries
    tracks: Tracks
    labelled: np.ndarray


@dataclass
class Clip:
    """A video and everything known about it, as readers deliver it.

    Attributes:
        name: a short name for the sequence (used in run dirs and tables).
        frames: uint8 [T, H, W, 3], RGB.
        masks: optional bool [T, H, W], True on instruments.
        queries: optional points to track (if absent, the run asks the data config for a grid).
        truth: optional ground truth for scoring.
        fps: frames per second, for videos written from the clip.
        source: where the clip came from (a path or "synthetic:..."), for error messages.
    """

    name: str
    frames: np.ndarray
    masks: np.ndarray | None = None
    queries: Queries | None = None
    truth: GroundTruth | None = None
    fps: float = 10.0
    source: str = ""

    @property
    def num_frames(self) -> int:
        return self.frames.shape[0]

    @property
    def height(self) -> int:
        return self.frames.shape[1]

    @property
    def width(self) -> int:
        return self.frames.shape[2]


@dataclass
class Matches:
    """Correspondences between two frames found by a long-range matcher.

    Attributes:
        xy_i: float32 [M, 2], (x, y) in frame i.
        xy_j: float32 [M, 2], (x, y) in frame j.
        score: float32 [M], the matcher's confidence in [0, 1].
    """

    xy_i: np.ndarray
    xy_j: np.ndarray
    score: np.ndarray

    def __post_init__(self) -> None:
        self.xy_i = np.asarray(self.xy_i, dtype=np.float32).reshape(-1, 2)
        self.xy_j = np.asarray(self.xy_j, dtype=np.float32).reshape(-1, 2)
        self.score = np.asarray(self.score, dtype=np.float32).reshape(-1)
        if not (len(self.xy_i) == len(self.xy_j) == len(self.score)):
            raise ValueError("Matches: xy_i, xy_j and score must have the same length")

    def __len__(self) -> int:
        return len(self.score)

    @classmethod
    def empty(cls) -> Matches:
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))

    def subset(self, index: np.ndarray) -> Matches:
        return Matches(self.xy_i[index], self.xy_j[index], self.score[index])
