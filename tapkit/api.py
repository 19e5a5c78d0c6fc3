"""tapkit from Python: :func:`track`, :func:`evaluate` and :func:`load`.

:func:`track` composes the packaged Hydra config with Hydra's compose API, with the plugins
loaded and their configs registered exactly as ``python -m tapkit`` does, and runs the same
:func:`~tapkit.pipeline.run_pipeline`, so a run from a notebook writes the same run dir
(``tracks.npz``, ``tracks.csv``, ``metrics.json``, ``overlay.mp4``) and raises the same
:class:`~tapkit.errors.TapkitError` s as the command line::

    import tapkit
    result = tapkit.track("clip.mp4", queries=16, method="flow_chain")
    result.tracks.shape          # (N, T, 2), (x, y) pixels of the input frames

Coordinates: ``Result.tracks`` are ``(x, y)``; ``queries`` and ``Result.query_points`` are
TAP-Vid's ``(t, y, x)`` (internally :class:`~tapkit.types.Queries` hold ``(t, xy)``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.errors import ConfigError, DataError, TapkitError
from tapkit.result import Result, load

__all__ = ["Result", "compose_config", "evaluate", "load", "track"]

log = logging.getLogger("tapkit")


def compose_config(method: str | None = "surgmotion", overrides: Sequence[str] = (),
                   host: Any = None):  # -> DictConfig (with its hydra node)
    """The config ``python -m tapkit +method=<method> <overrides>`` would run, hydra node
    included (``cfg.hydra.runtime.choices`` ...).

    Raises:
        ConfigError: for what Hydra refuses (an unknown option, group or key), with Hydra's
            message.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from tapkit.__main__ import _hydra_config_error
    from tapkit.config import conf_dir, register_configs
    from tapkit.plugins import get_host

    host = host or get_host()
    register_configs(host)
    argv = ([f"+method={method}"] if method else []) + [str(o) for o in overrides]
    paths = host.searchpaths()
    if paths:
        argv.append(f"hydra.searchpath=[{','.join(paths)}]")
    from hydra.initialize import get_gh_backup, restore_gh_from_backup

    # Called from inside a Hydra app (or a notebook that initialised Hydra), compose needs its
    # own initialisation: the caller's is put back afterwards.
    outer = get_gh_backup() if GlobalHydra.instance().is_initialized() else None
    if outer is not None:
        GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            return compose("config", overrides=argv, return_hydra_config=True)
    except Exception as error:
        message = _hydra_config_error(error)
        if message is None:
            raise
        raise ConfigError(message, hint="check the overrides; python -m tapkit plugins lists "
                          "every component option") from error
    finally:
        if outer is not None:
            restore_gh_from_backup(outer)


def _video_overrides(video: Any, queries: Any, masks: Any) -> list[str]:
    """The ``data`` overrides for a video given as a path (and a query file, grid step or
    mask folder given as such)."""
    from tapkit.bench.suite import quote_value

    paths = [n for n, x in (("queries", queries), ("masks", masks))
             if isinstance(x, str | os.PathLike)]
    if paths and not isinstance(video, str | os.PathLike):
        # The files would be read against a video the readers do not see: say so.
        raise ConfigError(f"{' and '.join(paths)} given as a file, but the video is not a path",
                          hint="pass them as arrays, or give the video as a file / frame folder")
    if video is None:
        return []
    if not isinstance(video, str | os.PathLike):
        return ["data=video", "data.path=in-memory"]  # the clip is handed to the pipeline
    path = Path(video).expanduser()
    if not path.exists():
        raise DataError(f"video {path} does not exist",
                        hint="give an mp4 / avi / mov file, a frame folder or a uint8 array "
                        "[T, H, W, 3]")
    argv = ["data=video", f"data.path={quote_value(path.resolve())}"]
    if isinstance(queries, str | os.PathLike):
        argv.append(f"data.queries={quote_value(Path(queries).expanduser().resolve())}")
    if isinstance(masks, str | os.PathLike):
        argv.append(f"data.masks={quote_value(Path(masks).expanduser().resolve())}")
    return argv


def _as_array(value: Any, name: str) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor, without importing torch here
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _frames_of(video: Any) -> np.ndarray:
    frames = _as_array(video, "video")
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise DataError(f"video array has shape {frames.shape}; expected [T, H, W, 3] (RGB)",
                        hint="pass frames as uint8 [T, H, W, 3]; permute a [T, 3, H, W] tensor "
                        "with .permute(0, 2, 3, 1)")
    if frames.dtype != np.uint8:
        raise DataError(f"video array has dtype {frames.dtype}; expected uint8",
                        hint="convert floats in [0, 1] with (frames * 255).round()"
                        ".astype(np.uint8)")
    return np.ascontiguousarray(frames)


def _in_memory_clip(cfg: Any, video: Any, queries: Any, masks: Any, cache_dir: Path):
    """The clip to hand the pipeline when an array is involved (video, queries or masks);
    None when everything is a path the data reader takes itself."""
    from tapkit.data import load_clip
    from tapkit.data.queries import grid_queries, validate_queries
    from tapkit.types import Clip, Queries

    arrays = [x is not None and not isinstance(x, str | os.PathLike | int | float)
              for x in (video, queries, masks)]
    grid_step = isinstance(queries, int | float) and not isinstance(queries, bool)
    # A path video takes a grid step as data.grid_step; any other source needs the clip here.
    if not any(arrays) and not (grid_step and video is None):
        return None
    if arrays[0]:
        frames = _frames_of(video)
        # The file readers apply max_frames and stride; do the same for an array.
        stride = int(cfg.data.get("stride", 1) or 1)
        max_frames = cfg.data.get("max_frames")
        index = np.arange(0, len(frames), stride)[: None if max_frames is None else
                                                   int(max_frames)]
        clip = Clip(name="array", frames=frames[index], fps=float(cfg.data.get("fps", 10.0)
                                                                   or 10.0), source="array")
    else:
        index = None
        clip = load_clip(cfg.data, cache_dir)
    size = (clip.width, clip.height)
    if arrays[2]:
        mask_array = _as_array(masks, "masks").astype(bool)
        mask_array = mask_array[index] if index is not None else mask_array
        if mask_array.shape != (clip.num_frames, clip.height, clip.width):
            raise DataError(f"masks array has shape {mask_array.shape}; expected [T, H, W] = "
                            f"{(clip.num_frames, clip.height, clip.width)} (after "
                            "max_frames / stride)", hint="one bool tool mask per frame")
        clip = dataclasses.replace(clip, masks=mask_array)
    if arrays[1]:
        tyx = _as_array(queries, "queries").astype(np.float64)
        if tyx.ndim != 2 or tyx.shape[1] not in (3, 4):
            raise DataError(f"queries array has shape {tyx.shape}; expected [N, 3] (t, y, x) "
                            "or [N, 4] (t, y, x, group)", hint="TAP-Vid's query_points order")
        group = tyx[:, 3] if tyx.shape[1] == 4 else None
        chosen = validate_queries(Queries.from_tyx(tyx[:, :3], group=group), clip.num_frames,
                                  size, source="queries (the array given to tapkit.track)")
    elif grid_step and not arrays[0] and video is not None:
        chosen = clip.queries  # the reader made the grid (data.grid_step)
    elif grid_step:
        chosen = grid_queries(clip, step=float(queries))
    else:
        chosen = clip.queries
    if (arrays[1] or grid_step) and clip.truth is not None:
        # The annotation scores the annotation's own queries; other queries cannot be scored.
        log.info("queries given: the clip's ground truth is not used for scoring")
        clip = dataclasses.replace(clip, truth=None)
    return dataclasses.replace(clip, queries=chosen)


@contextlib.contextmanager
def _progress_lines_shown() -> Iterator[None]:
    """Show tapkit's INFO lines (stages, progress with ETA) on stderr during the call when
    nothing is configured to show them (a notebook); a configured logging is left alone."""
    logger = logging.getLogger("tapkit")
    if logger.handlers or logging.getLogger().handlers:
        yield
        return
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("[%(asctime)s] %(message)s", "%H:%M:%S"))
    saved_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(saved_level)


def _default_run_dir(method: str | None) -> Path:
    stamp = datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S-%f")
    return Path("outputs") / (method or "run") / "api" / stamp


def track(video: Any = None, queries: Any = None, method: str | None = "surgmotion",
          overrides: Sequence[str] = (), masks: Any = None,
          run_dir: str | os.PathLike | None = None,
          progress: bool | Callable[[str, int, int, float | None], None] = True) -> Result:
    """Track points through a video, as ``python -m tapkit +method=<method> ...`` does.

    Args:
        video: a video file or frame folder (path), a uint8 array / torch tensor
            ``[T, H, W, 3]`` RGB, or None for the configured ``data`` (the demo by default, or
            e.g. ``overrides=["data=surgicalmotion", "data.root=...", "data.sequence=..."]``).
        queries: ``[N, 3]`` ``(t, y, x)`` pixels of the input frames (``[N, 4]`` with a group
            column), a number (a grid with that step at frame 0), a query file, or None (the
            source's own queries: a query file, the annotation, else a 16-pixel grid).
        method: ``flow_chain``, ``omnimotion``, ``surgmotion`` or a plugin's method.
        overrides: Hydra overrides, as on the command line (``["preset=test", "flow=dis"]``).
        masks: tool masks, bool ``[T, H, W]`` or a folder of mask PNGs; None: none.
        run_dir: where the run writes its files; None: ``outputs/<method>/api/<time>``.
        progress: True: progress with an ETA for preprocessing (pairs), training (steps) and
            inference (points): a bar on a terminal, else log lines (shown here when logging
            is not configured); False: none; a callable: ``progress(stage, done, total,
            eta_seconds)`` for every update instead (``eta_seconds`` None while unknown).

    Returns:
        The :class:`Result` (read back from the run dir, so it is what the files hold).

    Raises:
        TapkitError: the errors the command line reports (ConfigError, DataError,
            WeightsError, DeviceError), naming the bad value or file.
    """
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict, read_write

    from tapkit.__main__ import user_error
    from tapkit.pipeline import run_pipeline
    from tapkit.plugins import get_host
    from tapkit.progress import listening

    host = get_host()
    argv = [*_video_overrides(video, queries, masks)]
    if isinstance(queries, int | float) and not isinstance(queries, bool) and video is not None:
        argv.append(f"data.grid_step={queries}")
    shown = progress is True
    argv += [str(o) for o in overrides] + [f"progress={str(shown).lower()}"]
    cfg = compose_config(method, argv, host)
    run_dir = Path(run_dir) if run_dir is not None else _default_run_dir(method)
    run_dir = run_dir.expanduser().resolve()
    # As Hydra's run_job: HydraConfig holds the hydra node (choices, output dir) during the
    # job, and the job's config is the rest.
    with read_write(cfg.hydra):
        cfg.hydra.runtime.output_dir = str(run_dir)
    hydra_config = HydraConfig.instance()
    saved = hydra_config.cfg
    stack = contextlib.ExitStack()
    hydra_config.set_config(cfg)
    with read_write(cfg), open_dict(cfg):
        del cfg["hydra"]
    listener = progress if callable(progress) else None
    try:
        stack.enter_context(listening(listener))
        if shown:
            stack.enter_context(_progress_lines_shown())
        cache_dir = Path(str(cfg.cache_dir)).expanduser()
        clip = _in_memory_clip(cfg, video, queries, masks, cache_dir)
        run_pipeline(cfg, host, run_dir=run_dir, clip=clip)
    except TapkitError:
        raise
    except Exception as error:
        user = user_error(error)  # a full disk anywhere in the run: one DataError
        if user is None:
            raise
        raise user from error
    finally:
        stack.close()
        hydra_config.cfg = saved
    return load(run_dir)


def evaluate(result: Result, truth: Any, frame_size: tuple[int, int] | None = None,
             protocol: str = "tapvid_first") -> dict[str, Any]:
    """Score ``result`` against ground truth with the TAP-Vid metrics (per group).

    Args:
        result: a :class:`Result` (from :func:`track` or :func:`load`).
        truth: a :class:`~tapkit.types.GroundTruth`, a :class:`~tapkit.types.Clip` with one,
            another Result or run dir (its tracks taken as the truth), or a dict of TAP-Vid
            arrays ``target_points`` [N, T, 2] (x, y) and ``occluded`` [N, T].
        frame_size: ``(W, H)`` of the input frames; None: what the run recorded.
        protocol: ``tapvid_first``, ``tapvid_strided`` or ``surgmotion_paper``.

    Returns:
        ``{"tools": {...}, "tissue": {...}, "all": {...}, "protocol": {...}}``, also stored in
        ``result.metrics``.

    Raises:
        DataError: truth of another shape than the result, or no frame size known.
    """
    from tapkit.eval import score_tracks
    from tapkit.types import Clip, GroundTruth

    if isinstance(truth, str | os.PathLike):
        truth = load(truth)
    labelled = None
    if isinstance(truth, Clip):
        if truth.truth is None:
            raise DataError(f"clip {truth.name} has no ground truth to evaluate against")
        frame_size = frame_size or (truth.width, truth.height)
        truth = truth.truth
    if isinstance(truth, GroundTruth):
        gt_xy, gt_occluded, labelled = truth.tracks.xy, truth.tracks.occluded, truth.labelled
    elif isinstance(truth, Result):
        gt_xy, gt_occluded = truth.tracks, truth.occluded
    elif isinstance(truth, dict):
        gt_xy, gt_occluded = np.asarray(truth["target_points"]), np.asarray(truth["occluded"])
    else:
        raise DataError(f"cannot evaluate against a {type(truth).__name__}",
                        hint="pass a GroundTruth, a Clip, a Result, a run dir or a dict with "
                        "target_points and occluded")
    if np.shape(gt_xy) != result.tracks.shape:
        raise DataError(f"ground truth has shape {np.shape(gt_xy)} but the tracks "
                        f"{result.tracks.shape}",
                        hint="evaluate tracks of the annotation's own queries (track without "
                        "queries= on an annotated clip)")
    frame_size = frame_size or result.frame_size
    if frame_size is None:
        raise DataError("the frame size is unknown", hint="pass frame_size=(W, H)")
    scores = score_tracks(result.tracks, result.occluded, gt_xy, gt_occluded,
                          result.query_points, frame_size, group=result.group,
                          protocol=protocol, labelled=labelled)
    result.metrics = scores
    return scores
