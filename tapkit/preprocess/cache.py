"""The on-disk cache of the preprocessing: keys, layout, atomic per-pair files, manifests.

Layout under ``cache_root``::

    <clip name>-<frames hash>/                  one folder per clip content
        masks-<mask key>.npz                     tool masks, packed bits
        flow-<flow key>/                         Supervision.cache_dir
            manifest.json                        inputs, schedule, status
            query/direct/00003_00017.npz         pairs outside the schedule (mft: query frame to t)
            direct/00003_00005.npz               flow float32 [H,W,2], cycle + occluded bits
            chain/00003_00009.npz                chain validity bits, replaced bits, values
            counts.npz, count_maps.npy           pair stats int64 [T,T], count maps uint16
            matches-<match key>/
                manifest.json
                00003_00040.npz                  xy_i, xy_j, score, flow_consistent

Keys are SHA-256 hashes (first 16 hex digits) of a JSON document of everything that changes
the stored result, plus :data:`FORMAT_VERSION`:

- frames hash: the frames' bytes, shape and dtype;
- flow key: frames hash, the flow supervisor (class, ``describe()`` and its config
  dataclass), and every :class:`~tapkit.preprocess.config.PreprocessConfig` field except the
  match fields and ``batch_pairs``;
- match key (inside a flow folder, so the flows are implied): the matcher (class, describe,
  config) and the match fields;
- mask key: the mask provider (class, describe, config) and a hash of ``clip.masks``.

A component's fingerprint also holds the size and a digest of the first and last MiB of the
checkpoint file it names (:func:`checkpoint_fingerprint`), so that a new file at the same path
(a re-downloaded ``auto`` checkpoint, a fine-tuned copy) recomputes what it produced.

Splitting the key this way means changing the matcher or the masks never recomputes flows,
the expensive part. Each pair is one file, written to a temporary name in the same folder and
renamed with ``os.replace`` (atomic on POSIX), so an interrupted run leaves only whole files, and
a rerun skips every pair whose file exists and is whole. Files are not fsync'ed (thousands of
small files): after a power cut in mid-write a damaged file is found, deleted with a warning and
computed again (:mod:`tapkit.preprocess.integrity`).
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.data.atomic import atomic_write_bytes
from tapkit.hashing import digest, file_fingerprint
from tapkit.preprocess.chain import ChainedFlow, DirectFlow
from tapkit.preprocess.config import (
    KEY_WHEN_SET,
    MATCH_FIELDS,
    NON_KEY_FIELDS,
    PreprocessConfig,
)
from tapkit.preprocess.integrity import reading
from tapkit.types import Matches

log = logging.getLogger(__name__)

#: Bump when the layout or the meaning of a stored array changes: old caches are then ignored.
FORMAT_VERSION = 1

Pair = tuple[int, int]


# Keys -----------------------------------------------------------------------------------------


#: ``checkpoint`` values that name no file: a weight-free, random-weight or unresolved one.
_NO_CHECKPOINT_FILE = frozenset({"", "auto", "none", "random", "null"})

def checkpoint_fingerprint(
    component: Any, described: Mapping[str, Any] | None = None
) -> dict[str, dict[str, Any]] | None:
    """``{path: file_fingerprint(path)}`` of the checkpoint files a component names.

    Looks at ``describe()["checkpoint"]`` (the resolved path the weighted components report;
    pass ``described`` when ``describe()`` has already been called), a ``checkpoint``
    attribute and ``config.checkpoint``; values that are not an existing file (``"auto"``,
    ``"random"``, ``"none"``, None) are skipped. None when no file is named.
    """
    if described is None:
        described = component.describe()
    candidates = [
        described.get("checkpoint") if isinstance(described, Mapping) else None,
        getattr(component, "checkpoint", None),
        getattr(getattr(component, "config", None), "checkpoint", None),
    ]
    files: dict[str, dict[str, Any]] = {}
    for value in candidates:
        if not isinstance(value, (str, os.PathLike)) or str(value) in _NO_CHECKPOINT_FILE:
            continue
        path = Path(value).expanduser()
        if not path.is_file():
            continue
        resolved = str(path.resolve())
        if resolved not in files:
            files[resolved] = file_fingerprint(path)
    return files or None


def component_fingerprint(component: Any) -> dict[str, Any] | None:
    """What identifies a component's results: its class, ``describe()``, config fields and
    checkpoint file contents.

    The config is included as well as ``describe()`` because a component may describe itself
    briefly (the base classes report only ``name``) while every config field can change what
    it computes; the checkpoint file because ``describe()`` names only its path.
    """
    if component is None:
        return None
    cls = type(component)
    config = getattr(component, "config", None)
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config_doc: Any = dataclasses.asdict(config)
    elif isinstance(config, Mapping):
        config_doc = dict(config)
    else:
        config_doc = repr(config)
    if isinstance(config_doc, dict):
        # The device a component runs on does not change what it computes.
        config_doc.pop("device", None)
    described = component.describe()
    fingerprint = {
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "describe": described,
        "config": config_doc,
    }
    checkpoint = checkpoint_fingerprint(component, described)
    if checkpoint is not None:
        # Only where a file is named, so that weight-free components keep their old keys.
        fingerprint["checkpoint_file"] = checkpoint
    return fingerprint


def _config_fields(config: PreprocessConfig, match: bool) -> dict[str, Any]:
    if config.schedule == "auto" or config.match_budget_per_frame is not None:
        # The key is of what is computed: resolve the length rules first.
        raise ValueError("resolve the preprocess config for the clip before hashing it "
                         "(tapkit.preprocess.config.resolve_for_clip)")
    values = dataclasses.asdict(config)
    if isinstance(values.get("anchor_intervals"), str):
        # "auto" only adds anchors where schedule=auto chose the window: for an explicit
        # schedule it is none, so the key is the one it had before anchors existed.
        values["anchor_intervals"] = None
    return {
        k: v
        for k, v in values.items()
        if k not in NON_KEY_FIELDS and ((k in MATCH_FIELDS) == match)
        and not (k in KEY_WHEN_SET and v is None)
    }


def flow_key_document(frames_hash: str, flow: Any, config: PreprocessConfig) -> dict[str, Any]:
    """The JSON document hashed into the flow key (also written to the manifest)."""
    return {
        "format_version": FORMAT_VERSION,
        "frames": frames_hash,
        "flow": component_fingerprint(flow),
        "preprocess": _config_fields(config, match=False),
    }


def match_key_document(matcher: Any, config: PreprocessConfig) -> dict[str, Any]:
    """The JSON document hashed into the match key."""
    return {
        "format_version": FORMAT_VERSION,
        "matcher": component_fingerprint(matcher),
        "preprocess": _config_fields(config, match=True),
    }


def mask_key_document(masks: Any, clip_masks_hash: str | None) -> dict[str, Any]:
    """The JSON document hashed into the mask key."""
    return {
        "format_version": FORMAT_VERSION,
        "mask": component_fingerprint(masks),
        "clip_masks": clip_masks_hash,
    }


def key_of(document: dict[str, Any]) -> str:
    """The 16-hex-digit key of a key document (compact JSON, as the keys have always been)."""
    return digest(document, separators=(",", ":"))


def clip_folder_name(name: str, frames_hash: str) -> str:
    """``<sanitised clip name>-<first 12 digits of the frames hash>``."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name or "clip").strip("._") or "clip"
    return f"{safe[:60]}-{frames_hash[:12]}"


# Files ----------------------------------------------------------------------------------------


def save_bytes(path: Path, data: bytes) -> None:
    """Write one cache file atomically but without fsync: thousands of small files, and a file
    torn by a power cut is found and recomputed (:mod:`tapkit.preprocess.integrity`). A full
    disk raises :class:`~tapkit.errors.DataError` like every other write."""
    atomic_write_bytes(path, data, durable=False)


def save_npz(path: Path, **arrays: np.ndarray) -> None:
    """Atomically write an uncompressed npz (flows compress poorly; speed matters more)."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    save_bytes(path, buffer.getvalue())


def save_json(path: Path, document: dict[str, Any]) -> None:
    save_bytes(path, (json.dumps(document, indent=1, sort_keys=True, default=str) + "\n").encode())


def load_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def pack(mask: np.ndarray) -> np.ndarray:
    """bool [...] -> uint8 bits (1 bit per pixel)."""
    return np.packbits(np.asarray(mask, bool).reshape(-1))


def unpack(bits: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of :func:`pack`."""
    count = int(np.prod(shape))
    return np.unpackbits(bits, count=count).reshape(shape).astype(bool)


def bits_at(bits: np.ndarray, index: np.ndarray) -> np.ndarray:
    """bool [N]: the bits at flat ``index`` (int [N]) of a :func:`pack` ed mask, without
    unpacking it (``unpack(bits, shape).reshape(-1)[index]``)."""
    index = np.asarray(index, np.int64)
    return ((np.asarray(bits[index >> 3], np.int64) >> (7 - (index & 7))) & 1).astype(bool)


#: Set bits of every byte value.
_POPCOUNT = np.array([bin(value).count("1") for value in range(256)], np.int64)


def rank_at(bits: np.ndarray, index: np.ndarray) -> np.ndarray:
    """int64 [N]: how many bits are set before each flat ``index`` of a packed mask, i.e. the
    row of a pixel among the mask's pixels in row-major order (the row of its value in a
    chain file's ``values``)."""
    index = np.asarray(index, np.int64)
    per_byte = _POPCOUNT[np.asarray(bits)]
    before = np.cumsum(per_byte) - per_byte  # set bits in the bytes before each byte
    byte = np.asarray(bits[index >> 3], np.int64)
    # np.packbits puts a byte's first pixel in its highest bit: the k pixels before
    # position k of its byte are its k highest bits (byte >> 8 is 0 for k = 0).
    return before[index >> 3] + _POPCOUNT[byte >> (8 - (index & 7))]


def npz_members(path: Path) -> dict[str, np.ndarray]:
    """Read-only, memory-mapped views of the arrays of an uncompressed npz (what
    :func:`save_npz` writes): indexing a view reads only the pages it touches.

    Why: a training step needs a pair's flow at about a hundred of its pixels, and
    ``np.load`` copies the whole pair (740 KB at 320x256) to give them. The views share one
    memory map of the file, which lives as long as they do.

    Raises:
        ValueError: a member is compressed, or not a plain array (not written by save_npz).
    """
    with zipfile.ZipFile(path) as archive:
        infos = archive.infolist()
    raw = np.memmap(path, dtype=np.uint8, mode="r")
    members: dict[str, np.ndarray] = {}
    for info in infos:
        if info.compress_type != zipfile.ZIP_STORED:
            raise ValueError(f"member {info.filename} is compressed")
        local = raw[info.header_offset : info.header_offset + 30].tobytes()
        name_length = int.from_bytes(local[26:28], "little")
        extra_length = int.from_bytes(local[28:30], "little")
        start = info.header_offset + 30 + name_length + extra_length
        header = io.BytesIO(raw[start : start + min(info.file_size, 65_536)].tobytes())
        version = np.lib.format.read_magic(header)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read_header(header)
        if dtype.hasobject:
            raise ValueError(f"member {info.filename} holds Python objects")
        offset = start + header.tell()
        if offset + int(np.prod(shape)) * dtype.itemsize > raw.size:
            raise ValueError(f"member {info.filename} is truncated")
        members[info.filename.removesuffix(".npy")] = np.ndarray(
            shape, dtype, buffer=raw, offset=offset,
            order="F" if fortran else "C",
        )
    return members


def pair_name(i: int, j: int) -> str:
    return f"{i:05d}_{j:05d}.npz"


# The flow folder ------------------------------------------------------------------------------


class FlowCache:
    """Reads and writes the per-pair files of one flow folder.

    Args:
        root: the flow folder (``.../flow-<key>``).
        height: H of the frames.
        width: W of the frames.
    """

    def __init__(self, root: Path, height: int, width: int) -> None:
        self.root = Path(root)
        self.shape = (height, width)
        self.direct_dir = self.root / "direct"
        self.chain_dir = self.root / "chain"
        self.manifest_path = self.root / "manifest.json"
        self.counts_path = self.root / "counts.npz"
        self.count_maps_path = self.root / "count_maps.npy"

    # direct flows
    def direct_path(self, i: int, j: int) -> Path:
        return self.direct_dir / pair_name(i, j)

    def write_direct(self, i: int, j: int, pair: DirectFlow) -> None:
        save_npz(
            self.direct_path(i, j),
            flow=np.asarray(pair.flow, np.float32),
            cycle_valid=pack(pair.cycle_valid),
            occluded_reliable=pack(pair.occluded_reliable),
        )

    def read_direct(self, i: int, j: int, flow: bool = True) -> DirectFlow:
        """The stored direct flow; ``flow=False`` reads only the masks (flow is then None)."""
        path = self.direct_path(i, j)
        with reading(path), np.load(path) as data:
            return DirectFlow(
                flow=np.asarray(data["flow"]) if flow else None,  # type: ignore[arg-type]
                cycle_valid=unpack(data["cycle_valid"], self.shape),
                occluded_reliable=unpack(data["occluded_reliable"], self.shape),
            )

    def direct_at(
        self, i: int, j: int, pixels: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The stored direct flow at flat ``pixels`` (int [N]), read without loading the pair.

        Returns:
            flow float32 [N, 2], cycle_valid bool [N], occluded_reliable bool [N].
        """
        path = self.direct_path(i, j)
        with reading(path):
            data = npz_members(path)
            flow = np.array(data["flow"].reshape(-1, 2)[pixels], np.float32)
            return (flow, bits_at(data["cycle_valid"], pixels),
                    bits_at(data["occluded_reliable"], pixels))

    # chained flows
    def chain_path(self, i: int, j: int) -> Path:
        return self.chain_dir / pair_name(i, j)

    def write_chain(self, i: int, j: int, chained: ChainedFlow) -> None:
        save_npz(
            self.chain_path(i, j),
            valid=pack(chained.valid),
            replaced=pack(chained.replaced),
            values=np.asarray(chained.values, np.float32).reshape(-1, 2),
        )

    def read_chain(self, i: int, j: int, values: bool = True) -> ChainedFlow:
        path = self.chain_path(i, j)
        with reading(path), np.load(path) as data:
            return ChainedFlow(
                valid=unpack(data["valid"], self.shape),
                replaced=unpack(data["replaced"], self.shape),
                values=np.asarray(data["values"]) if values else np.zeros((0, 2), np.float32),
            )

    def chain_at(
        self, i: int, j: int, pixels: np.ndarray, flow: np.ndarray
    ) -> np.ndarray:
        """The chain's validity at flat ``pixels`` (int [N]); ``flow`` (float32 [N, 2], the
        direct flow there, zeros for a chained-only pair) gets the chained values where the
        chain replaced it, in place. Same values as ``read_chain(i, j).flow(direct)``.

        Returns:
            valid bool [N], the chain mask V at the pixels.
        """
        path = self.chain_path(i, j)
        with reading(path):
            data = npz_members(path)
            replaced = bits_at(data["replaced"], pixels)
            rows = rank_at(data["replaced"], pixels[replaced])
            flow[replaced] = data["values"][rows]
            return bits_at(data["valid"], pixels)


def readable(path: Path) -> bool:
    """Whether an npz file opens and lists its members (a truncated file does not)."""
    try:
        with np.load(path) as data:
            data.files  # noqa: B018 - reading the zip directory is the check
        return True
    except (OSError, ValueError, zipfile.BadZipFile, EOFError):
        return False


# Matches --------------------------------------------------------------------------------------


def write_matches(path: Path, matches: Matches, flow_consistent: np.ndarray) -> None:
    save_npz(
        path,
        xy_i=matches.xy_i,
        xy_j=matches.xy_j,
        score=matches.score,
        flow_consistent=np.asarray(flow_consistent, bool),
    )


def read_matches(path: Path) -> tuple[Matches, np.ndarray]:
    with reading(path), np.load(path) as data:
        return (
            Matches(data["xy_i"], data["xy_j"], data["score"]),
            np.asarray(data["flow_consistent"], bool),
        )
