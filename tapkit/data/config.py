"""Config dataclasses of the ``data`` group: one per option in ``conf/data/``.

Light on purpose (no cv2, no torch): the config layer imports it at start-up. Relative paths
are resolved by :func:`tapkit.data.load.resolve_path` against the directory the user started
in, not Hydra's run dir.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from omegaconf import MISSING

__all__ = [
    "DATA_CONFIGS",
    "DataConfig",
    "DemoDataConfig",
    "SparseDataConfig",
    "SurgicalMotionDataConfig",
    "TapVidDataConfig",
    "VideoDataConfig",
    "data_config_from",
]


@dataclass
class DataConfig:
    """Fields every data option has."""

    kind: str = MISSING  # which reader: demo, surgicalmotion, video, tapvid, sparse
    resolution: list[int] | None = None  # working [w, h] (one may be -1: keep aspect); null: input
    max_frames: int | None = None  # keep at most this many frames (after stride); null: all
    stride: int = 1  # keep every stride-th frame, from the first


@dataclass
class DemoDataConfig(DataConfig):
    """The built-in synthetic surgical scene, generated once into the cache and read back with
    the SurgicalMotion reader (so the demo exercises the real reader)."""

    kind: str = "demo"
    seed: int = 0  # the scene's only source of randomness
    num_frames: int = 40  # T
    width: int = 320  # W, pixels
    height: int = 256  # H, pixels
    difficulty: str = "medium"  # easy, medium or hard (tapkit.synthetic.DIFFICULTY_LEVELS)
    num_instruments: int = 2  # 1 or 2 graspers
    out_of_view: str = "occluded"  # ground truth out of view: "occluded" or "unlabelled"


@dataclass
class SurgicalMotionDataConfig(DataConfig):
    """One sequence of the SurgicalMotion dataset layout (docs/formats.md)."""

    kind: str = "surgicalmotion"
    root: str = MISSING  # the dataset root: holds data/<sequence>/ and Anotation/
    sequence: str = MISSING  # a folder name under ROOT/data
    annotation: str | None = None  # an annotation .pkl/.npz to use instead of ROOT/Anotation/
    mask_threshold: float = 127  # mask pixel (summed over RGB) above this is a tool
    out_of_view: str = "occluded"  # (-1,-1) ground truth: "occluded" (TAP-Vid) or "unlabelled"
    fps: float = 10.0  # frame rate recorded for outputs (the layout stores none)


@dataclass
class VideoDataConfig(DataConfig):
    """A user's video file or frame folder, with optional queries and tool masks."""

    kind: str = "video"
    path: str = MISSING  # an mp4 / avi / mov file or a folder of frames
    queries: str | None = None  # a .npy / .txt of (t, y, x[, group]) rows in input pixels
    masks: str | None = None  # a folder of tool masks, one per frame
    grid_step: float = 16  # grid spacing in pixels, used when no queries are given
    grid_frame: int = 0  # the frame the grid is queried at
    grid_margin: float | None = None  # grid distance from the border; null: grid_step / 2
    mask_threshold: float = 127  # mask pixel (summed over RGB) above this is a tool
    # Decode the input frames when used instead of holding them (tapkit.data.stream): auto
    # streams when the working size is smaller and the decoded frames pass stream_above_mb.
    stream: Any = "auto"  # auto, true or false
    stream_above_mb: float = 1024


@dataclass
class TapVidDataConfig(DataConfig):
    """One video of a TAP-Vid file (DAVIS, Kinetics, RGB-Stacking): the official .pkl or its
    pickle-free .npz form (docs/formats.md)."""

    kind: str = "tapvid"
    path: str = MISSING  # the .pkl (or .npz) file, e.g. tapvid_davis.pkl
    video: Any = None  # a video name or index in the file; null: the first
    query_mode: str = "first"  # "first" (one query per track) or "strided" (every query_stride)
    query_stride: int = 5  # spacing of the query frames in "strided" mode


@dataclass
class SparseDataConfig(DataConfig):
    """A frame folder with sparse point labels (e.g. shared/data/real/horsejump-high)."""

    kind: str = "sparse"
    path: str = MISSING  # folder with color/, tracks.npz and optional masks/
    tracks: str | None = None  # a label .npz to use instead of PATH/tracks.npz
    mask_threshold: float = 127  # mask pixel (summed over RGB) above this is True
    fps: float = 10.0  # frame rate recorded for outputs


#: kind -> config dataclass.
DATA_CONFIGS: dict[str, type[DataConfig]] = {
    "demo": DemoDataConfig,
    "surgicalmotion": SurgicalMotionDataConfig,
    "video": VideoDataConfig,
    "tapvid": TapVidDataConfig,
    "sparse": SparseDataConfig,
}


def data_config_from(node: Any) -> DataConfig:
    """Validate a ``data`` config node (DictConfig, dict or dataclass) into its dataclass.

    Raises:
        ConfigError: for an unknown ``kind``, an unknown key, a value of the wrong type, or a
            required field left ``???``; the message names ``data.<key>``.
    """
    from omegaconf import DictConfig, OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from tapkit.errors import ConfigError

    if isinstance(node, DataConfig):
        node = OmegaConf.structured(node)
    elif isinstance(node, dict):
        node = OmegaConf.create(node)
    if not isinstance(node, DictConfig):
        raise ConfigError(f"data config must be a mapping, got {type(node).__name__}")
    # `in` is False for a ??? value; keys() lists it.
    has_kind = "kind" in node.keys() and not OmegaConf.is_missing(node, "kind")
    kind = node["kind"] if has_kind else None
    if kind not in DATA_CONFIGS:
        raise ConfigError(
            f"data.kind is {kind!r}; expected one of {sorted(DATA_CONFIGS)}",
            hint="choose a data option: data=demo, data=video data.path=..., data=surgicalmotion "
            "..., data=tapvid ..., data=davis_sparse ...",
        )
    schema = OmegaConf.structured(DATA_CONFIGS[kind])
    try:
        merged = OmegaConf.merge(schema, node)
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None) or getattr(exc, "key", None)
        fields = ", ".join(k for k in schema)
        raise ConfigError(
            f"bad data config for kind {kind!r}"
            + (f" at data.{key}" if key else "")
            + f": {str(getattr(exc, 'msg', exc)).splitlines()[0]}",
            hint=f"data options of kind {kind!r}: {fields}",
        ) from exc
    missing = sorted(OmegaConf.missing_keys(merged))
    if missing:
        raise ConfigError(
            f"data.{missing[0]} is required for data={kind} but not set",
            hint=f"add it on the command line, e.g. data.{missing[0]}=<value>",
        )
    return OmegaConf.to_object(merged)  # type: ignore[return-value]
