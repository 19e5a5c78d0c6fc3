"""A synthetic clip in the public SurgMotion code's on-disk format, and a runnable copy of that
code, for timing its training step on this machine (``bench_reference.py``).

Nothing of the reference is in this repository: :func:`prepare_checkout` copies the user's own
clone of https://github.com/zhanbh1019/SurgicalMotion into a scratch folder and, on a machine
without CUDA, rewrites its hard-coded ``device='cuda'`` defaults to ``'cpu'`` (seven in four
files of the stored 6b68d96, three of them on the training path; nothing else changes, so a
step computes what it computes on the authors' GPU).

The layout (REFERENCE.md section 1, what ``loaders/raft.py`` reads), for F frames of H x W:

=================================  ===========================================================
``color/00000.png`` ...            RGB uint8 [H, W, 3]; PNG, so ``mask/<colour file name>``
                                   exists (the loader's file-name rule, REFERENCE.md 1)
``mask/00000.png`` ...             uint8 [H, W], tool 255, tissue 0
``raft_exhaustive/<a>_<b>.npy``    float32 [H, W, 2] flow (dx, dy) in pixels, every ordered
                                   pair; ``<a>`` keeps its extension (``00000.png``)
``raft_masks/<a>_<b>.png``         uint8 RGB [H, W, 3]: ch0 cycle-consistent 0/255, ch1
                                   occluded but reliable 0/255, ch2 0 (the loader appends
                                   ``.png`` to ``<a>_<b>``, so the name ends ``.png.png``)
``count_maps/<a>``                 uint16 [H, W]: how many pairs are valid at each pixel
``flow_stats.json``                ``{a: {b: valid pixel count}}``
``LoFTR_exhaustive/<a>_<b>.npz``   ``mkpts0`` / ``mkpts1`` float32 [M, 2] (x, y in frames a
                                   and b), ``mconf`` float32 [M]
=================================  ===========================================================

The motion is known: textured tissue translating by :data:`TISSUE_VELOCITY` pixels a frame
under a textured disk "instrument" moving by :data:`TOOL_VELOCITY`. Flows are exact; a tenth
of the matches are outliers. The cost of a step does not depend on the content, only that
every field the loader reads is present and plausible (about 6 % of points on the tool, as
on the real clips).
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np

TISSUE_VELOCITY = np.array([0.7, 0.4])  # pixels a frame (x, y)
TOOL_VELOCITY = np.array([-1.5, 1.0])
TOOL_CENTRE = np.array([52.0, 18.0])  # in frame 0, at 80 x 64 (scaled with the frame size)
TOOL_RADIUS = 9.0

#: Files a SurgicalMotion checkout must have for the training step.
REQUIRED = ("train.py", "trainer.py", "config.py", "configs/default.txt", "criterion.py",
            "util.py", "loaders/raft.py", "loaders/create_training_dataset.py",
            "networks/mfn.py", "networks/nvp_simplified.py", "networks/pe_relu.py")
_CUDA_DEFAULT = re.compile(r"""device\s*=\s*(['"])cuda\1""")


class ReferenceCheckoutError(ValueError):
    """The folder given as the reference checkout is not one."""


def write_reference_sequence(out: Path, frames: int = 12, height: int = 64, width: int = 80,
                             seed: int = 0, matches_per_pair: int = 200) -> Path:
    """Write a synthetic clip in the SurgicalMotion layout (module docstring) under ``out``.

    Returns:
        ``out``. Every ordered pair gets a flow, a flow mask and a match file, so
        ``frames * (frames - 1)`` of each (132 for the default 12 frames).
    """
    import cv2

    out = Path(out)
    rng = np.random.default_rng(seed)
    for folder in ("color", "mask", "raft_exhaustive", "raft_masks", "count_maps",
                   "LoFTR_exhaustive"):
        (out / folder).mkdir(parents=True, exist_ok=True)
    names = [f"{i:05d}.png" for i in range(frames)]
    scale = np.array([width / 80.0, height / 64.0])
    centre0, radius = TOOL_CENTRE * scale, TOOL_RADIUS * float(scale.min())

    pad = int(np.ceil(np.abs(TISSUE_VELOCITY).max() * frames)) + 4
    tissue = _texture(rng, height + 2 * pad, width + 2 * pad, 2.0)
    tissue = 0.25 + 0.6 * tissue * np.array([1.0, 0.55, 0.5], np.float32)  # reddish
    size = 2 * int(radius) + 8
    metal = _texture(rng, size, size, 1.0).mean(-1, keepdims=True).repeat(3, -1)
    metal = 0.55 + 0.35 * metal  # grey

    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    tools = []
    for i, name in enumerate(names):
        shift = i * TISSUE_VELOCITY
        image = cv2.remap(tissue, xs + np.float32(pad - shift[0]), ys + np.float32(pad - shift[1]),
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        centre = centre0 + i * TOOL_VELOCITY
        tool = (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2 <= radius ** 2
        drawn = cv2.remap(metal, xs - np.float32(centre[0] - size / 2),
                          ys - np.float32(centre[1] - size / 2), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)
        image[tool] = drawn[tool]
        rgb = (255 * np.clip(image, 0, 1)).astype(np.uint8)
        _write_png(out / "color" / name, rgb[..., ::-1])  # OpenCV writes BGR
        _write_png(out / "mask" / name, (255 * tool).astype(np.uint8))
        tools.append(tool)

    stats: dict[str, dict[str, int]] = {name: {} for name in names}
    counts = [np.zeros((height, width), np.int64) for _ in names]
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            if i == j:
                continue
            flow = np.where(tools[i][..., None], (j - i) * TOOL_VELOCITY,
                            (j - i) * TISSUE_VELOCITY).astype(np.float32)
            np.save(out / "raft_exhaustive" / f"{a}_{b}.npy", flow)
            x2, y2 = xs + flow[..., 0], ys + flow[..., 1]
            inside = (x2 >= 0) & (x2 <= width - 1) & (y2 >= 0) & (y2 <= height - 1)
            tool_there = tools[j][np.clip(np.round(y2).astype(int), 0, height - 1),
                                  np.clip(np.round(x2).astype(int), 0, width - 1)]
            consistent = inside & np.where(tools[i], tool_there, ~tool_there)
            occluded = inside & ~tools[i] & tool_there  # tissue under the tool in frame j
            masks = np.zeros((height, width, 3), np.uint8)
            masks[..., 0], masks[..., 1] = 255 * consistent, 255 * occluded
            _write_png(out / "raft_masks" / f"{a}_{b}.png", masks[..., ::-1])
            valid = consistent | occluded
            stats[a][b] = int(valid.sum())
            counts[i] += valid
            _write_matches(out / "LoFTR_exhaustive" / f"{a}_{b}.npz", rng, xs, ys, flow,
                           inside, matches_per_pair)
    for name, count in zip(names, counts):
        _write_png(out / "count_maps" / name, count.astype(np.uint16))
    (out / "flow_stats.json").write_text(json.dumps(stats))
    return out


def prepare_checkout(repo: Path, work: Path, cuda: bool) -> dict[str, int]:
    """Copy a SurgicalMotion checkout to ``work`` (without ``.git``), runnable on this machine.

    Without CUDA every ``device='cuda'`` default in its Python files becomes ``'cpu'``; the
    empty ``__init__.py`` files of ``loaders/`` and ``networks/`` are created if missing.

    Returns:
        ``{relative path: replacements}`` of the files changed (what the JSON records).

    Raises:
        ReferenceCheckoutError: ``repo`` lacks a file the training step needs.
    """
    repo = Path(repo).expanduser()
    missing = [name for name in REQUIRED if not (repo / name).is_file()]
    if missing:
        raise ReferenceCheckoutError(
            f"{repo} is not a SurgicalMotion checkout: {', '.join(missing)} missing. Clone it "
            "with `git clone https://github.com/zhanbh1019/SurgicalMotion` and pass that "
            "folder as --repo (or TAPKIT_REFERENCE_REPO)")
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(repo, work, ignore=shutil.ignore_patterns(".git", "__pycache__"))
    for package in ("loaders", "networks"):
        (work / package / "__init__.py").touch()
    changed: dict[str, int] = {}
    if not cuda:
        for path in sorted(work.rglob("*.py")):
            text = path.read_text(encoding="utf-8", errors="surrogateescape")
            new, count = _CUDA_DEFAULT.subn("device='cpu'", text)
            if count:
                path.write_text(new, encoding="utf-8", errors="surrogateescape")
                changed[str(path.relative_to(work))] = count
    return changed


def _texture(rng: np.random.Generator, height: int, width: int, sigma: float) -> np.ndarray:
    """float32 [height, width, 3] in [0, 1]: smoothed noise."""
    import cv2

    noise = cv2.GaussianBlur(rng.random((height, width, 3)).astype(np.float32), (0, 0), sigma)
    return (noise - noise.min()) / (noise.max() - noise.min())


def _write_matches(path: Path, rng: np.random.Generator, xs: np.ndarray, ys: np.ndarray,
                   flow: np.ndarray, inside: np.ndarray, count: int) -> None:
    """LoFTR-like matches: ``count`` pixels whose target is inside, a tenth of them wrong."""
    height, width = inside.shape
    chosen = rng.choice(np.flatnonzero(inside), min(count, int(inside.sum())), replace=False)
    first = np.stack([xs.ravel()[chosen], ys.ravel()[chosen]], -1)
    first = first + rng.uniform(0, 0.99, first.shape)  # sub-pixel, as LoFTR's fine level
    second = first + flow.reshape(-1, 2)[chosen]
    wrong = rng.random(len(chosen)) < 0.1
    second[wrong] += rng.normal(0, 4, (int(wrong.sum()), 2))
    limit = np.array([width - 1, height - 1])
    confidence = rng.uniform(0.2, 1.0, len(chosen))
    confidence[wrong] *= 0.5
    np.savez(path, mkpts0=np.clip(first, 0, limit).astype(np.float32),
             mkpts1=np.clip(second, 0, limit).astype(np.float32),
             mconf=confidence.astype(np.float32))


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), np.ascontiguousarray(image)):
        raise OSError(f"could not write {path}")
