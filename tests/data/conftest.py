"""Fixtures of the tapkit.data tests: small files written in tmp_path, and the real clips."""

from __future__ import annotations

import pickle
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

#: ../shared/data/real next to the repository (absent on some machines: tests skip cleanly).
REAL_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"


def random_frames(t: int = 4, h: int = 12, w: int = 16, seed: int = 0) -> np.ndarray:
    """uint8 [T, H, W, 3] noise."""
    return np.random.default_rng(seed).integers(0, 256, (t, h, w, 3), dtype=np.uint8)


def write_frame_folder(
    folder: Path, frames: np.ndarray, ext: str = ".png", names: list[str] | None = None
) -> list[Path]:
    """Write RGB frames [T, H, W, 3] (or any array cv2 can write per frame) as files."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, frame in enumerate(frames):
        path = folder / (names[i] if names else f"{i:05d}{ext}")
        image = frame[..., ::-1] if frame.ndim == 3 and frame.shape[2] == 3 else frame
        assert cv2.imwrite(str(path), np.ascontiguousarray(image))
        paths.append(path)
    return paths


def write_masks(folder: Path, masks: np.ndarray, names: list[str] | None = None) -> list[Path]:
    """Write bool [T, H, W] masks as 0 / 255 PNGs."""
    return write_frame_folder(folder, masks.astype(np.uint8) * 255, ".png", names=names)


def surgicalmotion_annotation(
    t: int, h: int, w: int, n_tools: int = 2, n_tissue: int = 3, seed: int = 0
) -> dict:
    """A SurgicalMotion annotation dict with a known structure.

    Tool point 0 is out of view, (-1, -1), at the last frame; every point is queried at
    frame 0 at its frame-0 position.
    """
    rng = np.random.default_rng(seed)
    video = rng.integers(0, 256, (1, t, h, w, 3), dtype=np.uint8)

    def group(n: int, offset: int) -> dict:
        xy = np.stack(
            [rng.uniform(1, w - 2, (n, t)), rng.uniform(1, h - 2, (n, t))], axis=-1
        ).astype(np.float32)
        occ = np.zeros((n, t), dtype=bool)
        if n:
            occ[0, 1] = True
        tyx = np.stack([np.zeros(n), xy[:, 0, 1], xy[:, 0, 0]], axis=-1).astype(np.float32)
        return {
            "query_points": tyx[None],
            "target_points": xy[None],
            "occluded": occ[None],
            "trackgroup": (np.arange(n) + offset)[None],
        }

    tools = group(n_tools, 0)
    if n_tools:
        tools["target_points"][0, 0, -1] = (-1.0, -1.0)
    return {"video": video, "tools": tools, "tissue": group(n_tissue, n_tools)}


def make_surgicalmotion(
    root: Path,
    sequence: str = "seq01",
    t: int = 5,
    h: int = 16,
    w: int = 20,
    annotation: str | None = "pkl",
    masks: bool = True,
    frame_ext: str = ".png",
) -> dict:
    """Write ROOT/data/<seq>/{color,mask} and ROOT/Anotation/<seq>.<annotation>.

    Frames are the annotation's video (png: lossless, so they can be compared exactly).
    Returns the annotation dict, with "masks" added (bool [T, H, W]).
    """
    from tapkit.data.surgicalmotion import annotation_to_npz_dict

    ann = surgicalmotion_annotation(t, h, w)
    seq = root / "data" / sequence
    write_frame_folder(seq / "color", ann["video"][0], frame_ext)
    mask_array = np.zeros((t, h, w), dtype=bool)
    mask_array[:, : h // 2, : w // 2] = True
    if masks:
        write_masks(seq / "mask", mask_array)
    if annotation:
        folder = root / "Anotation"
        folder.mkdir(parents=True, exist_ok=True)
        if annotation == "pkl":
            with open(folder / f"{sequence}.pkl", "wb") as f:
                pickle.dump(ann, f)
        else:
            np.savez(folder / f"{sequence}.npz", **annotation_to_npz_dict(ann))
    return {**ann, "masks": mask_array}


@pytest.fixture
def frames_dir(tmp_path: Path) -> Callable[..., Path]:
    """Factory: a folder of PNG frames in tmp_path; returns the folder."""

    def make(frames: np.ndarray | None = None, name: str = "frames", ext: str = ".png") -> Path:
        folder = tmp_path / name
        write_frame_folder(folder, random_frames() if frames is None else frames, ext)
        return folder

    return make


@pytest.fixture
def real_data() -> Path:
    """The shared real clips, or a clean skip."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real data not found at {REAL_DATA}")
    return REAL_DATA


@pytest.fixture(scope="session")
def helpers() -> SimpleNamespace:
    """The writing helpers of this conftest, for tests (conftest modules are not imported)."""
    return SimpleNamespace(
        random_frames=random_frames,
        write_frame_folder=write_frame_folder,
        write_masks=write_masks,
        surgicalmotion_annotation=surgicalmotion_annotation,
        make_surgicalmotion=make_surgicalmotion,
    )
