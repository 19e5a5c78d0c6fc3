"""Pictures of tracks: overlay videos, side-by-side comparisons, contact sheets, metric plots.

Everything here needs numpy and OpenCV only (Pillow, where installed, for nicer text); nothing
imports torch. Videos are mp4, H.264 where an encoder exists (see :mod:`tapkit.viz.video`),
and every file is written atomically.

>>> from tapkit.viz import write_overlay, contact_sheet  # doctest: +SKIP
>>> info = write_overlay("overlay.mp4", frames, tracks, group, fps=10)  # doctest: +SKIP
>>> info.codec  # doctest: +SKIP
'h264'
"""

from tapkit.viz.compare import side_by_side_frames, write_side_by_side
from tapkit.viz.lines import plot_scaling, render_line_plots
from tapkit.viz.overlay import draw_tracks, overlay_frames, track_colours, write_overlay
from tapkit.viz.plots import plot_per_video_metrics, render_per_video_metrics
from tapkit.viz.sheet import contact_sheet, render_contact_sheet, write_png
from tapkit.viz.video import VideoInfo, h264_encoder, read_video, write_video

__all__ = [
    "VideoInfo",
    "contact_sheet",
    "draw_tracks",
    "h264_encoder",
    "overlay_frames",
    "plot_per_video_metrics",
    "plot_scaling",
    "read_video",
    "render_contact_sheet",
    "render_line_plots",
    "render_per_video_metrics",
    "side_by_side_frames",
    "track_colours",
    "write_overlay",
    "write_png",
    "write_side_by_side",
    "write_video",
]
