"""tapkit.viz: overlay videos, codec choice and fallback, comparisons, contact sheets, plots."""

from __future__ import annotations

import logging
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tapkit.errors import TapkitError
from tapkit.types import TISSUE, TOOL, UNKNOWN, Tracks
from tapkit.viz import (
    contact_sheet,
    draw_tracks,
    plot_per_video_metrics,
    read_video,
    render_contact_sheet,
    side_by_side_frames,
    track_colours,
    write_overlay,
    write_side_by_side,
    write_video,
)
from tapkit.viz import video as video_module
from tapkit.viz.overlay import marker_sizes


def _clip(num_frames: int = 6, height: int = 64, width: int = 80, seed: int = 0):
    """Noise frames and three tracks (tool, tissue, unknown) moving right, one occluded late."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(40, 200, (num_frames, height, width, 3), dtype=np.uint8)
    t = np.arange(num_frames, dtype=np.float32)
    xy = np.stack(
        [
            np.stack([10 + 3 * t, np.full_like(t, 15)], -1),
            np.stack([20 + 2 * t, np.full_like(t, 35)], -1),
            np.stack([30 + 1 * t, np.full_like(t, 50)], -1),
        ]
    )
    occluded = np.zeros((3, num_frames), bool)
    occluded[0, num_frames // 2 :] = True
    return frames, Tracks(xy, occluded), np.array([TOOL, TISSUE, UNKNOWN])


@pytest.fixture
def no_h264(monkeypatch):
    """Make every H.264 route unavailable (as on a pip-only OpenCV without ffmpeg)."""
    monkeypatch.setattr(video_module, "_opencv_fourcc_works", lambda fourcc: fourcc == "mp4v")
    monkeypatch.setattr(video_module.shutil, "which", lambda name: None)
    monkeypatch.setattr(video_module, "_imageio_ffmpeg", lambda: None)
    monkeypatch.setattr(video_module, "_FALLBACK_WARNED", False)
    video_module.h264_encoder.cache_clear()
    yield
    video_module.h264_encoder.cache_clear()


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name)


class TestWriteOverlay:
    def test_decodes_to_the_same_frame_count_and_size(self, tmp_path):
        frames, tracks, group = _clip()
        info = write_overlay(tmp_path / "overlay.mp4", frames, tracks, group, fps=10)
        assert info.path == tmp_path / "overlay.mp4" and info.path.is_file()
        assert (info.frames, info.height, info.width) == (6, 64, 80)
        assert info.codec in ("h264", "mpeg4")
        assert info.to_dict()["browser_playable"] == (info.codec == "h264")
        decoded = read_video(info.path)
        assert decoded.shape == (6, 64, 80, 3)
        assert _leftovers(tmp_path) == []

    def test_odd_frame_size_is_padded_and_reads_back_whole(self, tmp_path):
        frames, tracks, group = _clip(height=51, width=67)
        info = write_overlay(tmp_path / "odd.mp4", frames, tracks, group, fps=10)
        assert (info.height, info.width) == (52, 68)
        assert read_video(info.path).shape == (6, 52, 68, 3)

    def test_mismatched_tracks_are_an_error_naming_both_lengths(self, tmp_path):
        frames, tracks, group = _clip()
        with pytest.raises(TapkitError, match="6"):
            write_overlay(tmp_path / "x.mp4", frames[:4], tracks, group, fps=10)
        with pytest.raises(TapkitError, match="group has 2"):
            write_overlay(tmp_path / "x.mp4", frames, tracks, group[:2], fps=10)
        assert list(tmp_path.iterdir()) == []


class TestMarkers:
    """Pixel checks on a blank frame, without a video codec in between."""

    def _draw(self, occluded: bool, group: int = TOOL, size: int = 256):
        frame = np.zeros((size, size, 3), np.uint8)
        centre = size / 2
        tracks = Tracks(np.full((1, 1, 2), centre, np.float32), np.array([[occluded]]))
        colours = track_colours(np.array([group]))
        return draw_tracks(frame, tracks, 0, colours, trail=0), int(centre), colours[0]

    def test_occluded_point_is_a_plus(self):
        image, c, colour = self._draw(occluded=True)
        arm = marker_sizes(256, 256)["cross"]
        lit = lambda y, x: int(image[y, x].astype(int).sum()) > 150  # noqa: E731
        assert lit(c, c) and lit(c, c + arm - 1) and lit(c, c - arm + 1)
        assert lit(c + arm - 1, c) and lit(c - arm + 1, c)
        # the quadrants between the arms stay dark: a cross, not a disc
        for dy, dx in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
            assert not lit(c + dy * (arm - 1), c + dx * (arm - 1))
        np.testing.assert_allclose(image[c, c], colour, atol=40)

    def test_visible_point_is_a_filled_disc(self):
        image, c, colour = self._draw(occluded=False)
        radius = marker_sizes(256, 256)["radius"]
        offset = max(1, int(radius * 0.6))
        for dy, dx in ((offset, offset), (-offset, offset), (0, 0)):
            np.testing.assert_allclose(image[c + dy, c + dx], colour, atol=40)
        # nothing far outside the disc (the dark rim is at most a pixel or two)
        assert image[c + radius + 4, c].sum() == 0

    def test_markers_grow_with_the_frame(self):
        small, big = marker_sizes(256, 320), marker_sizes(1024, 1280)
        assert big["radius"] >= 3 * small["radius"] and big["cross"] > small["cross"]

    def test_points_off_frame_or_nan_are_skipped(self):
        frame = np.zeros((32, 32, 3), np.uint8)
        tracks = Tracks(
            np.array([[[np.nan, 3.0]], [[1e9, -1e9]]], np.float32), np.zeros((2, 1), bool)
        )
        out = draw_tracks(frame, tracks, 0, track_colours(np.array([TOOL, TISSUE])))
        assert out.sum() == 0

    def test_trail_is_drawn_and_fades(self):
        frame = np.zeros((128, 128, 3), np.uint8)
        xy = np.stack([np.linspace(10, 100, 11), np.full(11, 64.0)], -1)[None]
        tracks = Tracks(xy.astype(np.float32), np.zeros((1, 11), bool))
        out = draw_tracks(frame, tracks, 10, track_colours(np.array([TOOL])), trail=10)
        old, recent = out[64, 20].astype(int).sum(), out[64, 88].astype(int).sum()
        assert 0 < old < recent


class TestColours:
    def test_groups_use_distinct_families(self):
        group = np.array([TOOL] * 6 + [TISSUE] * 6 + [UNKNOWN] * 3)
        colours = track_colours(group).astype(int)
        tools, tissue, unknown = colours[:6], colours[6:12], colours[12:]
        assert (tools[:, 0] > tools[:, 2] + 100).all()  # warm: red well above blue
        assert (tissue[:, 1] > tissue[:, 0] + 50).all()  # cool: green above red
        assert (unknown.min(1) > 180).all()  # near white
        # every point has its own colour inside its family
        assert len({tuple(c) for c in tools}) == 6 and len({tuple(c) for c in tissue}) == 6

    def test_drawn_colours_differ_between_groups(self):
        frame = np.zeros((64, 64, 3), np.uint8)
        xy = np.array([[[16.0, 32.0]], [[48.0, 32.0]]], np.float32)
        tracks = Tracks(xy, np.zeros((2, 1), bool))
        out = draw_tracks(frame, tracks, 0, track_colours(np.array([TOOL, TISSUE])))
        tool, tissue = out[32, 16].astype(int), out[32, 48].astype(int)
        assert tool[0] > tool[2] and tissue[1] > tissue[0]
        assert np.abs(tool - tissue).sum() > 150


class TestCodec:
    def test_fallback_to_mp4v_when_no_h264_encoder(self, tmp_path, no_h264, caplog):
        frames, tracks, group = _clip()
        with caplog.at_level(logging.WARNING, logger="tapkit.viz.video"):
            first = write_overlay(tmp_path / "a.mp4", frames, tracks, group, fps=10)
            second = write_overlay(tmp_path / "b.mp4", frames, tracks, group, fps=10)
        assert first.codec == second.codec == "mpeg4"
        assert first.encoder == "opencv:mp4v" and not first.browser_playable
        warnings = [r for r in caplog.records if "mp4v" in r.getMessage()]
        assert len(warnings) == 1 and "ffmpeg" in warnings[0].getMessage()
        assert read_video(first.path).shape == frames.shape
        assert _leftovers(tmp_path) == []

    def test_explicit_mp4v_does_not_warn(self, tmp_path, caplog, monkeypatch):
        monkeypatch.setattr(video_module, "_FALLBACK_WARNED", False)
        frames, _, _ = _clip()
        with caplog.at_level(logging.WARNING, logger="tapkit.viz.video"):
            info = write_video(tmp_path / "a.mp4", frames, 10, codec="mp4v")
        assert info.codec == "mpeg4" and not caplog.records

    def test_h264_required_but_unavailable_is_an_error(self, tmp_path, no_h264):
        frames, _, _ = _clip()
        with pytest.raises(TapkitError, match="ffmpeg"):
            write_video(tmp_path / "a.mp4", frames, 10, codec="h264")
        assert list(tmp_path.iterdir()) == []

    def test_unknown_codec_is_an_error(self, tmp_path):
        with pytest.raises(TapkitError, match="unknown video codec"):
            write_video(tmp_path / "a.mp4", _clip()[0], 10, codec="hevc")

    def test_opencv_h264_route_is_kept_only_when_it_reads_back(self, monkeypatch):
        monkeypatch.setattr(video_module, "_opencv_fourcc_works", lambda fourcc: fourcc == "H264")
        video_module.h264_encoder.cache_clear()
        try:
            assert video_module.h264_encoder() == "opencv:H264"
        finally:
            video_module.h264_encoder.cache_clear()

    def test_ffmpeg_route_writes_h264(self, tmp_path, monkeypatch):
        binary = shutil.which("ffmpeg") or video_module._imageio_ffmpeg()
        if not binary or not video_module._ffmpeg_has_libx264(binary):
            pytest.skip("no ffmpeg with libx264 on this machine")
        monkeypatch.setattr(video_module, "_opencv_fourcc_works", lambda fourcc: False)
        monkeypatch.setattr(video_module.shutil, "which", lambda name: binary)
        video_module.h264_encoder.cache_clear()
        try:
            frames, _, _ = _clip(height=51, width=67)
            info = write_video(tmp_path / "a.mp4", frames, 10)
        finally:
            video_module.h264_encoder.cache_clear()
        assert (info.codec, info.encoder) == ("h264", "ffmpeg:libx264")
        assert (info.frames, info.height, info.width) == (6, 52, 68)
        probe = subprocess.run(
            [binary, "-hide_banner", "-i", str(info.path)], capture_output=True, text=True
        )
        assert "h264" in probe.stderr and "yuv420p" in probe.stderr

    def test_ffmpeg_failure_is_an_error_with_its_message(self, tmp_path, monkeypatch):
        script = tmp_path / "bin" / "ffmpeg"
        script.parent.mkdir()
        script.write_text(
            "#!/bin/sh\ncat > /dev/null\necho 'unknown encoder libx264' >&2\nexit 1\n"
        )
        script.chmod(0o755)
        monkeypatch.setattr(video_module, "h264_encoder", lambda: f"ffmpeg:{script}")
        with pytest.raises(TapkitError, match="unknown encoder libx264"):
            write_video(tmp_path / "a.mp4", _clip()[0], 10)
        assert not (tmp_path / "a.mp4").exists() and _leftovers(tmp_path) == []

    def test_failed_write_leaves_no_temp_and_keeps_the_old_file(self, tmp_path):
        target = tmp_path / "keep.mp4"
        target.write_bytes(b"old")
        frames, _, _ = _clip()

        def broken():
            yield frames[0]
            yield frames[1][:10]  # wrong size mid-stream

        with pytest.raises(TapkitError, match="frame 1"):
            write_video(target, broken(), 10)
        assert target.read_bytes() == b"old"
        assert _leftovers(tmp_path) == []

    def test_bad_frames_are_an_error(self, tmp_path):
        with pytest.raises(TapkitError, match="uint8"):
            write_video(tmp_path / "a.mp4", np.zeros((2, 8, 8, 3), np.float32), 10)
        with pytest.raises(TapkitError, match="no frames"):
            write_video(tmp_path / "a.mp4", [], 10)


class TestSideBySide:
    def test_tiles_and_titles(self, tmp_path):
        frames, tracks, group = _clip()
        methods = {"flow_chain": tracks, "surgmotion": tracks}
        info = write_side_by_side(tmp_path / "cmp.mp4", frames, methods, group, fps=10)
        assert info.frames == 6 and info.width == 2 * 80 and info.height > 64
        assert read_video(info.path).shape[:3] == (6, info.height, info.width)
        assert _leftovers(tmp_path) == []

    def test_grid_for_many_methods_and_width_limit(self):
        frames, tracks, group = _clip()
        grid = next(side_by_side_frames(frames, {str(i): tracks for i in range(4)}, group))
        assert grid.shape[1] == 2 * 80 and grid.shape[0] > 2 * 64
        narrow = next(side_by_side_frames(frames, {"a": tracks, "b": tracks}, group, max_width=80))
        assert narrow.shape[1] == 80

    def test_no_methods_is_an_error(self, tmp_path):
        frames, _, group = _clip()
        with pytest.raises(TapkitError, match="no methods"):
            write_side_by_side(tmp_path / "c.mp4", frames, {}, group, fps=10)


class TestContactSheet:
    def test_png_with_the_chosen_frames(self, tmp_path):
        frames, tracks, group = _clip(num_frames=9)
        path = contact_sheet(tmp_path / "sheet.png", frames, tracks, group, num_frames=3)
        image = cv2.imread(str(path))
        assert image is not None and image.shape[1] > 3 * 80 and image.shape[0] > 64
        assert _leftovers(tmp_path) == []

    def test_frame_labels_are_drawn(self):
        frames = np.zeros((4, 64, 96, 3), np.uint8)
        tracks = Tracks(np.full((1, 4, 2), -100.0, np.float32), np.zeros((1, 4), bool))
        image = render_contact_sheet(frames, tracks, np.array([TOOL]), num_frames=2)
        gap = 4  # the white margin between panels at this frame size
        assert image.shape[1] == 2 * 96 + 3 * gap
        for index in range(2):
            x = gap + index * (96 + gap)
            panel = image[gap : gap + 64, x : x + 96]
            # nothing drawn on the black frame but its label, in the top-left corner
            assert (panel[:32, :64] > 200).any()
            assert panel[40:, :].max() == 0 and panel[:, 80:].max() == 0


class TestPlots:
    def _rows(self):
        rows = []
        for method, base in (("flow_chain", 0.5), ("surgmotion", 0.8)):
            for video in ("seq_a", "seq_b"):
                for group in ("tools", "tissue"):
                    rows.append(
                        {
                            "method": method,
                            "sequence": video,
                            "group": group,
                            "average_jaccard": base,
                        }
                    )
        return rows

    def test_writes_a_png(self, tmp_path):
        path = plot_per_video_metrics(
            tmp_path / "aj.png", self._rows(), threshold=0.75, title="AJ per video"
        )
        image = cv2.imread(str(path))
        assert image is not None and image.shape[0] > 200 and image.shape[1] > 300
        assert _leftovers(tmp_path) == []

    def test_missing_metric_is_an_error(self, tmp_path):
        with pytest.raises(TapkitError, match="occlusion_accuracy"):
            plot_per_video_metrics(tmp_path / "x.png", self._rows(), metric="occlusion_accuracy")


def test_viz_does_not_import_torch():
    code = "import sys, tapkit.viz; sys.exit(1 if 'torch' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_trails_blended_in_their_bounding_box_match_a_full_frame_blend():
    """draw_tracks blends each trail layer only over its segments' bounding box; outside it
    the layer is the canvas, so the pixels are those of blending whole frames (drawn here the
    plain way: every segment on a full copy, Python rounding of each coordinate)."""
    from tapkit.viz.overlay import _ONE, _SHIFT, draw_tracks, track_colours

    rng = np.random.default_rng(3)
    height, width, steps, points = 90, 120, 8, 40
    frame = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    xy = np.cumsum(rng.normal(0, 3, (points, steps, 2)), axis=1) + rng.uniform(
        [0, 0], [width, height], (points, 1, 2))
    xy[3, 4] = np.nan
    xy[4, 2:5] = [-300.0, 500.0]  # far outside: never drawn
    occluded = rng.random((points, steps)) < 0.3
    tracks = Tracks(xy=xy.astype(np.float32), occluded=occluded)
    colours = track_colours(rng.integers(0, 2, points))
    t, trail = steps - 1, 5
    drawn = draw_tracks(frame, tracks, t, colours, trail=trail)

    sizes = marker_sizes(height, width)
    margin = 4.0 * sizes["cross"]

    def fixed(p):
        return int(round(float(p[0]) * _ONE)), int(round(float(p[1]) * _ONE))

    def drawable(p):
        return bool(np.isfinite(p).all() and -margin < p[0] < width - 1 + margin
                    and -margin < p[1] < height - 1 + margin)

    expected = frame.copy()
    for age in range(trail, 0, -1):
        start, end = t - age, t - age + 1
        alpha = 0.85 * (1.0 - (age - 1) / trail)
        for hidden, opacity in ((False, alpha), (True, 0.35 * alpha)):
            layer = expected.copy()
            for n in range(points):
                if (drawable(xy[n, start]) and drawable(xy[n, end])
                        and bool(occluded[n, end]) == hidden):
                    cv2.line(layer, fixed(xy[n, start].astype(np.float32)),
                             fixed(xy[n, end].astype(np.float32)),
                             tuple(int(c) for c in colours[n]), sizes["trail"], cv2.LINE_AA,
                             _SHIFT)
            cv2.addWeighted(layer, opacity, expected, 1.0 - opacity, 0.0, dst=expected)
    # The markers go on top of the trails (trail=0 draws only them).
    expected = draw_tracks(expected, tracks, t, colours, trail=0)
    np.testing.assert_array_equal(drawn, expected)
    assert (drawn != draw_tracks(frame, tracks, t, colours, trail=0)).any()  # trails drawn
