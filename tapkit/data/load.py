"""``load_clip``: the ``data`` config node -> a :class:`~tapkit.types.Clip` in input pixels.

The clip comes back at the resolution of the files; the run maps it to its working resolution
with :func:`working_resolution` (``WorkingResolution.clip_to_work``) and its tracks back with
``WorkingResolution.tracks_to_input``, so that everything written is in input pixels.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tapkit.data import config as dc
from tapkit.data.resolution import WorkingResolution
from tapkit.errors import DataError
from tapkit.types import Clip

__all__ = ["load_clip", "resolve_path", "working_resolution"]

logger = logging.getLogger(__name__)


def resolve_path(path: str | os.PathLike) -> Path:
    """An absolute path for a path the user gave, relative to where they started the run.

    Under Hydra (which may change the working directory when ``hydra.job.chdir=true``) this is
    ``hydra.utils.to_absolute_path``; otherwise the current directory. ``~`` is expanded.
    """
    text = os.path.expanduser(os.fspath(path))
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            from hydra.utils import to_absolute_path

            return Path(to_absolute_path(text))
    except ImportError:  # hydra is a dependency, but the readers do not need it
        pass
    return Path(text).resolve()


def _optional_path(path: str | None) -> Path | None:
    return resolve_path(path) if path not in (None, "") else None


def _load_demo(cfg: dc.DemoDataConfig, cache_dir: Path) -> Clip:
    from tapkit.data.surgicalmotion import read_surgicalmotion
    from tapkit.synthetic import SceneConfig, ensure_demo

    knobs = dict(
        seed=cfg.seed,
        num_frames=cfg.num_frames,
        width=cfg.width,
        height=cfg.height,
        num_instruments=cfg.num_instruments,
    )
    try:
        # The difficulty name selects a set of knobs; SceneConfig(difficulty=...) alone is
        # only a label.
        from tapkit.synthetic import difficulty_preset

        scene_cfg = difficulty_preset(cfg.difficulty, **knobs)
    except ImportError:
        scene_cfg = SceneConfig(difficulty=cfg.difficulty, **knobs)
    except ValueError as exc:
        raise DataError(
            f"bad demo scene settings: {exc}",
            hint="data.difficulty is easy, medium or hard; data.num_instruments is 1 or 2",
        ) from exc
    sequence_folder = Path(ensure_demo(cache_dir / "demo", scene_cfg))
    root = sequence_folder.parent.parent  # ROOT/data/<seq>
    clip = read_surgicalmotion(
        root,
        sequence_folder.name,
        max_frames=cfg.max_frames,
        stride=cfg.stride,
        out_of_view=cfg.out_of_view,
        fps=float(getattr(scene_cfg, "fps", 10.0)),
    )
    return dataclasses.replace(clip, source=f"synthetic:{sequence_folder}")


def _load_surgicalmotion(cfg: dc.SurgicalMotionDataConfig, cache_dir: Path) -> Clip:
    from tapkit.data.surgicalmotion import read_surgicalmotion

    return read_surgicalmotion(
        resolve_path(cfg.root),
        cfg.sequence,
        annotation=_optional_path(cfg.annotation),
        max_frames=cfg.max_frames,
        stride=cfg.stride,
        mask_threshold=cfg.mask_threshold,
        out_of_view=cfg.out_of_view,
        fps=cfg.fps,
    )


def _load_video(cfg: dc.VideoDataConfig, cache_dir: Path) -> Clip:
    from tapkit.data.frames import list_frame_files
    from tapkit.data.masks import read_masks
    from tapkit.data.queries import grid_queries, read_queries, validate_queries
    from tapkit.data.stream import is_lazy

    path = resolve_path(cfg.path)
    frames, fps = _video_frames(cfg, path)
    size = (frames.shape[2], frames.shape[1])
    masks = None
    mask_folder = _optional_path(cfg.masks)
    if mask_folder is not None:
        masks = read_masks(
            mask_folder,
            frame_files=list_frame_files(path) if path.is_dir() else None,
            num_frames=len(frames),
            size=size,
            threshold=cfg.mask_threshold,
            max_frames=cfg.max_frames,
            stride=cfg.stride,
            lazy=is_lazy(frames),
        )
    query_file = _optional_path(cfg.queries)
    if query_file is not None:
        queries = read_queries(query_file, num_frames=len(frames), size=size)
    else:
        queries = grid_queries(
            size, cfg.grid_step, t=cfg.grid_frame, margin=cfg.grid_margin, masks=masks
        )
        validate_queries(
            queries, len(frames), size, source="grid queries (data.grid_step, data.grid_frame)"
        )
        logger.info(
            "%s: %d grid queries (step %g px) at frame %d",
            path,
            len(queries),
            cfg.grid_step,
            cfg.grid_frame,
        )
    name = path.stem if path.is_file() else path.name
    return Clip(name=name, frames=frames, masks=masks, queries=queries, fps=fps, source=str(path))


def _video_frames(cfg: dc.VideoDataConfig, path: Path) -> tuple[Any, float]:
    """The frames of ``data=video``: an array, or :class:`~tapkit.data.stream.LazyFrames`
    when ``data.stream`` says to stream (:func:`~tapkit.data.stream.stream_wanted`). For
    ``auto`` the decision is taken from the container's frame count and size before decoding,
    so a clip read whole is decoded once, as before."""
    import numpy as np

    from tapkit.data.resolution import parse_work_size
    from tapkit.data.stream import probe_frames, stream_setting, stream_wanted
    from tapkit.data.video import read_frames_or_video

    setting = stream_setting(cfg.stream)

    def wanted(count: int, size: tuple[int, int]) -> bool:
        work = parse_work_size(cfg.resolution, size)
        return stream_wanted(setting, count * size[0] * size[1] * 3, size, work,
                             cfg.stream_above_mb)

    select = dict(max_frames=cfg.max_frames, stride=cfg.stride)
    if setting is False:
        return read_frames_or_video(path, **select)
    if setting == "auto":
        count, size = probe_frames(path, **select)
        if count is not None and not wanted(count, size):
            return read_frames_or_video(path, **select)
    frames, fps = read_frames_or_video(path, **select, lazy=True)
    if not wanted(len(frames), (frames.shape[2], frames.shape[1])):
        # auto with a container that gave no frame count: counted now, and small enough.
        return np.asarray(frames), fps
    logger.info("%s: %d frames of %dx%d streamed from disk (%.0f MB decoded, not held)", path,
                len(frames), frames.shape[2], frames.shape[1], frames.nbytes / 2**20)
    return frames, fps


def _load_tapvid(cfg: dc.TapVidDataConfig, cache_dir: Path) -> Clip:
    from tapkit.data.tapvid import read_tapvid

    return read_tapvid(
        resolve_path(cfg.path),
        cfg.video,
        query_mode=cfg.query_mode,
        query_stride=cfg.query_stride,
        max_frames=cfg.max_frames,
        stride=cfg.stride,
    )


def _load_sparse(cfg: dc.SparseDataConfig, cache_dir: Path) -> Clip:
    from tapkit.data.sparse import read_sparse

    return read_sparse(
        resolve_path(cfg.path),
        tracks=_optional_path(cfg.tracks),
        max_frames=cfg.max_frames,
        stride=cfg.stride,
        mask_threshold=cfg.mask_threshold,
        fps=cfg.fps,
    )


_LOADERS: dict[str, Callable[[Any, Path], Clip]] = {
    "demo": _load_demo,
    "surgicalmotion": _load_surgicalmotion,
    "video": _load_video,
    "tapvid": _load_tapvid,
    "sparse": _load_sparse,
}


def load_clip(data_cfg: Any, cache_dir: str | os.PathLike = ".tapkit_cache") -> Clip:
    """Load the clip a ``data`` config node describes.

    Args:
        data_cfg: the ``data`` node (DictConfig, dict or a :class:`DataConfig` dataclass);
            ``kind`` selects the reader.
        cache_dir: where generated data (the demo scene) is kept; relative paths are taken
            from the directory the run was started in.

    Returns:
        The clip, in pixels of its files (not yet at ``data.resolution``), with queries (the
        annotation's, the query file's or a grid) and ground truth where the source has it.

    Raises:
        ConfigError: for a bad data config (unknown kind or key, required field unset).
        DataError: for a file that cannot be used, naming it.
    """
    cfg = dc.data_config_from(data_cfg)
    return _LOADERS[cfg.kind](cfg, resolve_path(cache_dir))


def working_resolution(data_cfg: Any, clip: Clip) -> WorkingResolution:
    """The :class:`WorkingResolution` ``data.resolution`` asks for, for ``clip``."""
    resolution = (
        data_cfg.resolution
        if isinstance(data_cfg, dc.DataConfig)
        else dc.data_config_from(data_cfg).resolution
    )
    return WorkingResolution.for_clip(clip, resolution)
