"""Frame folders: order, conversions, selection and every error path."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tapkit.data.frames import natural_key, read_frames, read_image, select_indices
from tapkit.errors import DataError


class TestReadFrames:
    def test_png_round_trip_is_exact(self, tmp_path, helpers):
        frames = helpers.random_frames(4, 12, 16)
        helpers.write_frame_folder(tmp_path / "f", frames)
        out = read_frames(tmp_path / "f")
        assert out.dtype == np.uint8 and out.shape == (4, 12, 16, 3)
        np.testing.assert_array_equal(out, frames)  # RGB in, RGB out (no BGR swap left)

    def test_natural_numeric_order(self, tmp_path, helpers):
        frames = np.stack([np.full((4, 4, 3), v, np.uint8) for v in (8, 9, 10)])
        helpers.write_frame_folder(tmp_path / "f", frames, names=["f8.png", "f9.png", "f10.png"])
        out = read_frames(tmp_path / "f")
        assert out[:, 0, 0, 0].tolist() == [8, 9, 10]  # "f10" < "f8" as text

    def test_mixed_suffixes_and_other_files(self, tmp_path, helpers):
        folder = tmp_path / "f"
        helpers.write_frame_folder(folder, helpers.random_frames(2, 8, 8), names=["0.png", "1.bmp"])
        (folder / "notes.txt").write_text("not a frame")
        (folder / "._0.png").write_bytes(b"macOS resource fork")
        assert read_frames(folder).shape == (2, 8, 8, 3)

    def test_jpeg(self, tmp_path, helpers):
        frames = np.full((3, 16, 16, 3), (200, 100, 50), np.uint8)
        helpers.write_frame_folder(tmp_path / "f", frames, ".jpg")
        out = read_frames(tmp_path / "f")
        assert np.abs(out.astype(int) - frames).max() <= 3  # lossy, but RGB order kept

    def test_max_frames_and_stride(self, tmp_path, helpers):
        frames = np.stack([np.full((4, 4, 3), v, np.uint8) for v in range(10)])
        helpers.write_frame_folder(tmp_path / "f", frames)
        out = read_frames(tmp_path / "f", max_frames=3, stride=2)
        assert out[:, 0, 0, 0].tolist() == [0, 2, 4]

    def test_grayscale_rgba_16bit_converted_and_logged_once(self, tmp_path, helpers, caplog):
        gray = tmp_path / "gray"
        helpers.write_frame_folder(gray, np.full((3, 5, 6), 77, np.uint8))
        with caplog.at_level(logging.INFO, logger="tapkit.data.frames"):
            out = read_frames(gray)
        assert out.shape == (3, 5, 6, 3) and (out == 77).all()
        assert sum("grayscale" in r.getMessage() for r in caplog.records) == 1

        rgba = tmp_path / "rgba"
        bgra = np.zeros((2, 5, 6, 4), np.uint8)
        bgra[..., 0], bgra[..., 2], bgra[..., 3] = 10, 30, 0  # B=10, R=30, alpha 0
        helpers.write_frame_folder(rgba, bgra)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="tapkit.data.frames"):
            out = read_frames(rgba)
        assert out[0, 0, 0].tolist() == [30, 0, 10]
        assert sum("alpha" in r.getMessage() for r in caplog.records) == 1

        deep = tmp_path / "deep"
        helpers.write_frame_folder(deep, np.full((2, 5, 6, 3), 65535, np.uint16))
        assert (read_frames(deep) == 255).all()
        helpers.write_frame_folder(deep, np.full((2, 5, 6, 3), 257 * 100, np.uint16))
        assert (read_frames(deep) == 100).all()


class TestFrameErrors:
    def test_missing_folder(self, tmp_path):
        with pytest.raises(DataError, match="does not exist") as info:
            read_frames(tmp_path / "nope")
        assert str(tmp_path / "nope") in str(info.value)

    def test_empty_folder(self, tmp_path):
        (tmp_path / "empty").mkdir()
        with pytest.raises(DataError, match="holds no images") as info:
            read_frames(tmp_path / "empty")
        assert "empty" in str(info.value)

    def test_not_a_folder(self, tmp_path):
        (tmp_path / "file.png").write_bytes(b"x")
        with pytest.raises(DataError, match="not a folder"):
            read_frames(tmp_path / "file.png")

    def test_single_frame(self, tmp_path, helpers):
        helpers.write_frame_folder(tmp_path / "f", helpers.random_frames(1))
        with pytest.raises(DataError, match="at least 2"):
            read_frames(tmp_path / "f")

    def test_mixed_sizes_names_two_files(self, tmp_path, helpers):
        folder = tmp_path / "f"
        helpers.write_frame_folder(folder, helpers.random_frames(2, 8, 8))
        helpers.write_frame_folder(folder, helpers.random_frames(1, 9, 7), names=["00002.png"])
        with pytest.raises(DataError) as info:
            read_frames(folder)
        message = str(info.value)
        assert "00000.png" in message and "00002.png" in message
        assert "8x8" in message and "7x9" in message

    def test_garbage_file(self, tmp_path, helpers):
        folder = tmp_path / "f"
        helpers.write_frame_folder(folder, helpers.random_frames(2))
        (folder / "00002.png").write_bytes(b"this is not a png")
        with pytest.raises(DataError, match="cannot decode") as info:
            read_frames(folder)
        assert "00002.png" in str(info.value)

    def test_zero_byte_file(self, tmp_path, helpers):
        folder = tmp_path / "f"
        helpers.write_frame_folder(folder, helpers.random_frames(2))
        (folder / "00002.jpg").write_bytes(b"")
        with pytest.raises(DataError, match="empty") as info:
            read_frames(folder)
        assert "00002.jpg" in str(info.value)

    @pytest.mark.parametrize("ext", [".jpg", ".png"])
    def test_truncated_file(self, tmp_path, helpers, ext):
        folder = tmp_path / "f"
        paths = helpers.write_frame_folder(folder, helpers.random_frames(3, 64, 64), ext)
        data = paths[1].read_bytes()
        paths[1].write_bytes(data[: int(len(data) * 0.9)])
        with pytest.raises(DataError, match="truncated") as info:
            read_frames(folder)
        assert paths[1].name in str(info.value)

    def test_truncated_progressive_jpeg(self, tmp_path, helpers):
        # Some libjpeg builds decode a progressive JPEG cut after a few scans (with only a
        # warning); the missing end marker is caught before decoding, whatever the build.
        folder = tmp_path / "f"
        helpers.write_frame_folder(folder, helpers.random_frames(2, 64, 64))
        image = helpers.random_frames(1, 64, 64)[0]
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
        data = buf.tobytes()
        cut = data[: int(len(data) * 0.6)]
        (folder / "00002.jpg").write_bytes(cut)
        with pytest.raises(DataError, match="truncated") as info:
            read_frames(folder)
        assert "00002.jpg" in str(info.value)

    def test_jpeg_with_exif_thumbnail_style_marker_is_not_truncated(self, tmp_path, helpers):
        # An FF D9 inside a header segment (as in an EXIF thumbnail) must not hide truncation,
        # and a complete file with trailing bytes after its end marker must still be read.
        image = helpers.random_frames(1, 32, 32)[0]
        data = cv2.imencode(".jpg", image)[1].tobytes()
        path = tmp_path / "a.jpg"
        path.write_bytes(data + b"\x00\x00trailing metadata")
        assert read_image(path).shape == (32, 32, 3)
        comment = b"\xff\xfe" + (2 + 4).to_bytes(2, "big") + b"\xff\xd9\xff\xd9"
        fake = data[:2] + comment + data[2:]
        path.write_bytes(fake[: len(fake) - 200])
        with pytest.raises(DataError, match="truncated"):
            read_image(path)

    @pytest.mark.parametrize("kwargs", [{"stride": 0}, {"max_frames": 0}])
    def test_bad_selection(self, tmp_path, helpers, kwargs):
        helpers.write_frame_folder(tmp_path / "f", helpers.random_frames(3))
        with pytest.raises(DataError):
            read_frames(tmp_path / "f", **kwargs)


def test_natural_key_and_select_indices():
    assert sorted(["b2", "a10", "a9"], key=natural_key) == ["a9", "a10", "b2"]
    assert select_indices(5).tolist() == [0, 1, 2, 3, 4]
    assert select_indices(5, stride=3).tolist() == [0, 3]


_IMAGE_KINDS = st.sampled_from(["gray8", "rgb8", "rgba8", "gray16", "rgb16"])


@settings(max_examples=25, deadline=None)
@given(
    kind=_IMAGE_KINDS,
    t=st.integers(2, 4),
    h=st.integers(1, 9),
    w=st.integers(1, 9),
    seed=st.integers(0, 2**16),
)
def test_property_frames_read_back_as_rgb8(kind, t, h, w, seed):
    """Any shape and pixel type written as PNG reads back as the documented uint8 RGB."""
    rng = np.random.default_rng(seed)
    deep = kind.endswith("16")
    dtype = np.uint16 if deep else np.uint8
    channels = {"gray": 0, "rgb": 3, "rgba": 4}[kind[:-2] if deep else kind[:-1]]
    shape = (t, h, w) + ((channels,) if channels else ())
    stored = rng.integers(0, np.iinfo(dtype).max + 1, shape, dtype=dtype)  # cv2 order (BGR)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for i, image in enumerate(stored):
            assert cv2.imwrite(str(folder / f"{i}.png"), image)
        out = read_frames(folder)
    assert out.shape == (t, h, w, 3) and out.dtype == np.uint8
    expected = stored.astype(np.float64)
    if deep:
        expected = np.rint(expected / 257.0)
    if channels == 0:
        expected = np.repeat(expected[..., None], 3, axis=-1)
    else:
        expected = expected[..., [2, 1, 0]]  # BGR(A) -> RGB, alpha dropped
    np.testing.assert_array_equal(out, expected.astype(np.uint8))


class TestMissingFrames:
    """A frame lost from a folder is an error, not a silent jump between frames."""

    def test_gap_in_numbering_names_the_missing_number(self, tmp_path, helpers):
        folder = tmp_path / "f"
        names = ["000.png", "001.png", "003.png"]
        helpers.write_frame_folder(folder, helpers.random_frames(3), names=names)
        with pytest.raises(DataError, match="frame number 2 is missing") as info:
            read_frames(folder)
        message = str(info.value)
        assert "001.png" in message and "003.png" in message and str(folder) in message
        assert "renumber" in info.value.hint

    def test_constant_step_and_unnumbered_names_are_complete(self, tmp_path, helpers):
        names = ["frame_00000.jpg", "frame_00005.jpg", "frame_00010.jpg"]
        helpers.write_frame_folder(tmp_path / "every5", helpers.random_frames(3), names=names)
        assert read_frames(tmp_path / "every5").shape[0] == 3
        names = ["left.png", "middle.png", "right.png"]
        helpers.write_frame_folder(tmp_path / "named", helpers.random_frames(3), names=names)
        assert read_frames(tmp_path / "named").shape[0] == 3

    def test_gap_in_a_constant_step_is_found(self, tmp_path, helpers):
        names = ["00000.png", "00005.png", "00010.png", "00020.png"]
        helpers.write_frame_folder(tmp_path / "f", helpers.random_frames(4), names=names)
        with pytest.raises(DataError, match="frame number 15 is missing"):
            read_frames(tmp_path / "f")

    def test_dangling_link_is_named(self, tmp_path, helpers):
        folder = tmp_path / "f"
        helpers.write_frame_folder(folder, helpers.random_frames(3))
        (folder / "00003.png").symlink_to(tmp_path / "gone.png")
        with pytest.raises(DataError, match="does not exist") as info:
            read_frames(folder)
        assert "00003.png" in str(info.value) and "gone.png" in str(info.value)

    def test_permission_denied_is_named(self, tmp_path, helpers, monkeypatch):
        # chmod 000 does not stop root (tests may run as root): refuse the read itself.
        folder = tmp_path / "f"
        paths = helpers.write_frame_folder(folder, helpers.random_frames(3))
        read_bytes = Path.read_bytes

        def denied(self):
            if self == paths[1]:
                raise PermissionError(13, "Permission denied", str(self))
            return read_bytes(self)

        monkeypatch.setattr(Path, "read_bytes", denied)
        with pytest.raises(DataError, match="cannot read frame file .*00001.png: Permission"):
            read_frames(folder)
