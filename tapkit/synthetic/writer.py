"""Write a synthetic scene in the SurgicalMotion dataset layout (FORMATS.md).

```
ROOT/data/<name>/color/00000.jpg ...    frames, JPEG quality 95, 4:4:4 chroma
ROOT/data/<name>/mask/00000.png ...     tool masks, 0 / 255
ROOT/data/<name>/synthetic.json         manifest: config, its hash, generator version
ROOT/Anotation/<name>.pkl               ground truth (the dataset's spelling of the folder)
ROOT/flow_gt/<name>/forward.npz         optional: exact flows i -> i+1 and their validity
```

Every file is written to a temporary name in its own folder and moved into place with
``os.replace``, so an interrupted write never leaves a half file; the manifest is written last,
so its presence with the right hash means the sequence is complete.
"""

from __future__ import annotations

import dataclasses
import io
import json
import pickle
import re
from pathlib import Path

import cv2
import numpy as np

from tapkit.data.atomic import atomic_write_bytes
from tapkit.hashing import digest
from tapkit.synthetic.scene import SceneConfig, SyntheticScene, generate_scene

__all__ = ["GENERATOR_VERSION", "config_hash", "ensure_demo", "write_surgicalmotion"]

GENERATOR_VERSION = "2"  # bump when the same config renders differently
MANIFEST = "synthetic.json"
JPEG_QUALITY = 95
#: Knobs added since the generator version was last bumped, each with a test of whether it
#: leaves the scene as the generator rendered it before the knob existed. Such a knob is left
#: out of the hash, so the scenes that do not use it keep their cache key; a config that uses it
#: is a new config with a new key, so adding a knob needs no version bump.
_NEUTRAL_KNOBS = {
    "instrument_crossing": lambda c: not c["instrument_crossing"] or c["num_instruments"] < 2,
}


def config_hash(cfg: SceneConfig) -> str:
    """Stable hash of a config and the generator version (hex, 16 characters)."""
    config = dataclasses.asdict(cfg)
    for knob, renders_as_before in _NEUTRAL_KNOBS.items():
        if renders_as_before(config):
            del config[knob]
    return digest({"config": config, "version": GENERATOR_VERSION})


def _encode(ext: str, image: np.ndarray, params: list[int] | None = None) -> bytes:
    ok, buf = cv2.imencode(ext, image, params or [])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {ext} image of shape {image.shape}")
    return buf.tobytes()


def _remove_stale_frames(folder: Path, ext: str, num_frames: int) -> None:
    """Delete numbered frames left over from an earlier, longer sequence."""
    pattern = re.compile(rf"^(\d{{5}}){re.escape(ext)}$")
    for entry in folder.iterdir():
        m = pattern.match(entry.name)
        if m and int(m.group(1)) >= num_frames:
            entry.unlink()


def _group_annotation(scene: SyntheticScene, select: np.ndarray) -> dict:
    """One of the pkl's 'tools' / 'tissue' dicts for the selected points."""
    xy = scene.points_xy[select].astype(np.float32).copy()
    xy[~scene.in_view[select]] = -1.0  # SurgicalMotion convention for out of view
    return {
        "query_points": scene.query_points[select][None].astype(np.float32),  # (t, y, x)
        "target_points": xy[None],  # (x, y)
        "occluded": scene.occluded[select][None].astype(bool),
        # Instrument (1-based) for tool points, 0 for tissue; the reference never reads it.
        "trackgroup": scene.point_instrument[select][None].astype(np.int64),
    }


def annotation(scene: SyntheticScene) -> dict:
    """The SurgicalMotion annotation dict of a scene (what the pkl holds)."""
    return {
        "video": scene.frames[None],
        "tools": _group_annotation(scene, scene.group == 1),
        "tissue": _group_annotation(scene, scene.group == 0),
    }


def write_surgicalmotion(scene: SyntheticScene, root: Path, write_flow: bool = False) -> Path:
    """Write a scene into ``root`` in the SurgicalMotion layout.

    Args:
        scene: the scene to write.
        root: dataset root (created if missing).
        write_flow: also write the exact consecutive flows to ``root/flow_gt/<name>/forward.npz``
            (``flow`` float32 [T-1, H, W, 2] (dx, dy), ``valid`` bool [T-1, H, W]).

    Returns:
        The sequence folder ``root/data/<name>``.
    """
    root = Path(root)
    seq = root / "data" / scene.name
    color, mask = seq / "color", seq / "mask"
    color.mkdir(parents=True, exist_ok=True)
    mask.mkdir(parents=True, exist_ok=True)
    manifest = seq / MANIFEST
    if manifest.exists():
        manifest.unlink()  # the sequence is incomplete until the new manifest lands
    jpeg = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    if hasattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR"):
        # Full-resolution chroma: thin red vessels on pink tissue are mostly chroma detail.
        jpeg += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    for t in range(scene.num_frames):
        bgr = cv2.cvtColor(scene.frames[t], cv2.COLOR_RGB2BGR)
        atomic_write_bytes(color / f"{t:05d}.jpg", _encode(".jpg", bgr, jpeg))
        m = scene.tool_masks[t].astype(np.uint8) * 255
        atomic_write_bytes(mask / f"{t:05d}.png", _encode(".png", m))
    _remove_stale_frames(color, ".jpg", scene.num_frames)
    _remove_stale_frames(mask, ".png", scene.num_frames)

    pkl = pickle.dumps(annotation(scene), protocol=4)
    atomic_write_bytes(root / "Anotation" / f"{scene.name}.pkl", pkl)

    if write_flow:
        flow, valid = scene.forward_flows
        buf = io.BytesIO()
        np.savez_compressed(buf, flow=flow, valid=valid)
        atomic_write_bytes(root / "flow_gt" / scene.name / "forward.npz", buf.getvalue())

    info = {
        "name": scene.name,
        "config": dataclasses.asdict(scene.config),
        "config_hash": config_hash(scene.config),
        "generator_version": GENERATOR_VERSION,
        "num_frames": scene.num_frames,
        "fps": scene.fps,
        "flow": bool(write_flow),
    }
    atomic_write_bytes(manifest, (json.dumps(info, indent=2, sort_keys=True) + "\n").encode())
    return seq


def _is_current(seq: Path, root: Path, cfg: SceneConfig) -> bool:
    try:
        info = json.loads((seq / MANIFEST).read_text())
    except (OSError, ValueError):
        return False
    if info.get("config_hash") != config_hash(cfg):
        return False
    frames = info.get("num_frames", -1)
    return (
        (root / "Anotation" / f"{cfg.name}.pkl").is_file()
        and (seq / "color" / f"{frames - 1:05d}.jpg").is_file()
        and (seq / "mask" / f"{frames - 1:05d}.png").is_file()
    )


def ensure_demo(root: Path, cfg: SceneConfig | None = None) -> Path:
    """Write the demo scene into ``root`` unless an identical one is already there.

    The manifest's config hash decides: a changed config (or generator version) regenerates.

    Returns:
        The sequence folder ``root/data/<name>``.
    """
    root = Path(root)
    cfg = cfg or SceneConfig()
    seq = root / "data" / cfg.name
    if _is_current(seq, root, cfg):
        return seq
    return write_surgicalmotion(generate_scene(cfg), root)
