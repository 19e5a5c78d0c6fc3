"""Readers and writers: the only place file formats and coordinate orders are converted.

Everything a reader returns is in tapkit's contract (:mod:`tapkit.types`): frames uint8
``[T, H, W, 3]`` RGB, masks bool ``[T, H, W]``, points ``(x, y)`` in pixels of the frames with
the origin at the centre of the top-left pixel. docs/formats.md lists every format.

Entry point for a run: :func:`load_clip` (a ``data`` config node -> :class:`~tapkit.types.Clip`)
and :class:`WorkingResolution` (input pixels <-> working pixels). No module here imports torch.
"""

from tapkit.data.atomic import atomic_open, atomic_write_bytes, atomic_write_text
from tapkit.data.config import (
    DATA_CONFIGS,
    DataConfig,
    DemoDataConfig,
    SparseDataConfig,
    SurgicalMotionDataConfig,
    TapVidDataConfig,
    VideoDataConfig,
    data_config_from,
)
from tapkit.data.frames import FRAME_SUFFIXES, list_frame_files, read_frames, read_image
from tapkit.data.load import load_clip, resolve_path, working_resolution
from tapkit.data.masks import read_mask, read_masks
from tapkit.data.queries import annotation_queries, grid_queries, read_queries, validate_queries
from tapkit.data.resolution import WorkingResolution, parse_work_size
from tapkit.data.safe_pickle import RestrictedUnpickler, safe_load_pickle
from tapkit.data.sparse import read_sparse, read_sparse_tracks
from tapkit.data.surgicalmotion import (
    annotation_to_npz_dict,
    list_sequences,
    read_surgicalmotion,
    read_surgicalmotion_annotation,
)
from tapkit.data.tapvid import list_tapvid_videos, read_tapvid, read_tapvid_all
from tapkit.data.video import VIDEO_SUFFIXES, read_frames_or_video, read_video
from tapkit.data.writers import read_tracks, to_jsonable, write_json, write_tracks

__all__ = [
    "DATA_CONFIGS",
    "FRAME_SUFFIXES",
    "VIDEO_SUFFIXES",
    "DataConfig",
    "DemoDataConfig",
    "RestrictedUnpickler",
    "SparseDataConfig",
    "SurgicalMotionDataConfig",
    "TapVidDataConfig",
    "VideoDataConfig",
    "WorkingResolution",
    "annotation_queries",
    "annotation_to_npz_dict",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_text",
    "data_config_from",
    "grid_queries",
    "list_frame_files",
    "list_sequences",
    "list_tapvid_videos",
    "load_clip",
    "parse_work_size",
    "read_frames",
    "read_frames_or_video",
    "read_image",
    "read_mask",
    "read_masks",
    "read_queries",
    "read_sparse",
    "read_sparse_tracks",
    "read_surgicalmotion",
    "read_surgicalmotion_annotation",
    "read_tapvid",
    "read_tapvid_all",
    "read_tracks",
    "read_video",
    "resolve_path",
    "safe_load_pickle",
    "to_jsonable",
    "validate_queries",
    "working_resolution",
    "write_json",
    "write_tracks",
]
