"""Fixtures of the preprocessing tests: translation clips and fake, counting components."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from tapkit.components.flow import FlowSupervisor
from tapkit.components.matcher import Matcher
from tapkit.types import Clip, Matches


def translation_frames(
    num_frames: int = 8, height: int = 40, width: int = 56, velocity=(1.5, -0.5), seed: int = 0
) -> np.ndarray:
    """uint8 [T, H, W, 3]: a smooth texture whose content moves by ``velocity`` px per frame."""
    rng = np.random.default_rng(seed)
    pad = 64
    big = rng.random((height + 2 * pad, width + 2 * pad, 3)).astype(np.float32)
    big = cv2.GaussianBlur(big, (0, 0), 2.0)
    big = (big - big.min()) / (big.max() - big.min())
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    frames = []
    for t in range(num_frames):
        frame = cv2.remap(
            big, xs + pad - t * velocity[0], ys + pad - t * velocity[1], cv2.INTER_LINEAR
        )
        frames.append(np.clip(frame * 255 + 0.5, 0, 255).astype(np.uint8))
    return np.stack(frames)


class TranslationFlow(FlowSupervisor):
    """The exact flow of :func:`translation_frames`, (j - i) * velocity, found by matching
    each frame pair against the clip (so that it works batched like a real supervisor).

    Args:
        frames: the clip, to recover frame indices from the images it is given.
        velocity: px per frame.
        wrong_beyond: intervals above this get flow that is 6 px off in x in both directions,
            so that it fails the cycle check everywhere (12 px round trip).
        fail_after: raise RuntimeError once this many pairs have been computed.
    """

    def __init__(self, frames, velocity=(1.5, -0.5), wrong_beyond=None, fail_after=None):
        super().__init__(config=None, device="cpu")
        self.index = {frame.tobytes(): t for t, frame in enumerate(frames)}
        self.velocity = np.asarray(velocity, np.float32)
        self.wrong_beyond = wrong_beyond
        self.fail_after = fail_after
        self.pairs: list[tuple[int, int]] = []

    def _index(self, image: torch.Tensor) -> int:
        return self.index[image.cpu().numpy().tobytes()]

    def __call__(self, images_i, images_j):
        out = []
        for a, b in zip(images_i, images_j):
            if self.fail_after is not None and len(self.pairs) >= self.fail_after:
                raise RuntimeError("interrupted")
            i, j = self._index(a), self._index(b)
            self.pairs.append((i, j))
            height, width = a.shape[:2]
            motion = (j - i) * self.velocity
            if self.wrong_beyond is not None and abs(i - j) > self.wrong_beyond:
                motion = motion + np.array([6.0, 0.0], np.float32)
            flow = np.broadcast_to(motion, (height, width, 2)).astype(np.float32)
            out.append(torch.from_numpy(flow))
        return torch.stack(out).to(self.device)

    def describe(self):
        return {
            "name": "translation",
            "velocity": self.velocity.tolist(),
            "wrong_beyond": self.wrong_beyond,
        }


class TranslationMatcher(Matcher):
    """Matches on a grid moving with the translation, plus deliberate wrong ones."""

    def __init__(self, frames, velocity=(1.5, -0.5), wrong: int = 3, fail_after=None):
        super().__init__(config=None)
        self.index = {frame.tobytes(): t for t, frame in enumerate(frames)}
        self.fail_after = fail_after
        self.velocity = np.asarray(velocity, np.float32)
        self.wrong = wrong
        self.calls = 0

    def __call__(self, image_i, image_j):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise KeyboardInterrupt  # what Ctrl-C raises
        self.calls += 1
        i, j = self.index[image_i.tobytes()], self.index[image_j.tobytes()]
        height, width = image_i.shape[:2]
        ys, xs = np.mgrid[8 : height - 8 : 6, 8 : width - 8 : 6]
        xy_i = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
        xy_j = xy_i + (j - i) * self.velocity
        xy_j[: self.wrong] += np.array([15.0, 0.0], np.float32)  # the first ones are wrong
        return Matches(xy_i, xy_j, np.full(len(xy_i), 0.9))

    def describe(self):
        return {"name": "translation-matcher", "wrong": self.wrong}


@pytest.fixture
def frames():
    return translation_frames()


@pytest.fixture
def clip(frames):
    masks = np.zeros(frames.shape[:3], bool)
    masks[:, 5:15, 5:20] = True
    return Clip(name="translation", frames=frames, masks=masks)


@pytest.fixture
def make_flow():
    return TranslationFlow


@pytest.fixture
def make_matcher():
    return TranslationMatcher
