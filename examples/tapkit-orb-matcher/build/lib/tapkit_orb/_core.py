"""The matcher itself (imported only when a run builds it)."""

from __future__ import annotations

import cv2
import numpy as np

from tapkit.components.matcher import Matcher
from tapkit.types import Matches
from tapkit_orb.config import ORBConfig


class ORBMatcher(Matcher):
    """ORB matches between two frames; score = 1 - Hamming distance / 256."""

    def __init__(self, config: ORBConfig, device: str = "cpu") -> None:
        super().__init__(config, device)
        self._orb = cv2.ORB_create(nfeatures=config.max_features)
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)  # mutual nearest

    def __call__(self, image_i: np.ndarray, image_j: np.ndarray) -> Matches:
        gray_i = cv2.cvtColor(image_i, cv2.COLOR_RGB2GRAY)
        gray_j = cv2.cvtColor(image_j, cv2.COLOR_RGB2GRAY)
        kp_i, desc_i = self._orb.detectAndCompute(gray_i, None)
        kp_j, desc_j = self._orb.detectAndCompute(gray_j, None)
        if desc_i is None or desc_j is None:
            return Matches.empty()
        pairs = [m for m in self._bf.match(desc_i, desc_j) if m.distance <= self.config.max_hamming]
        if not pairs:
            return Matches.empty()
        xy_i = np.array([kp_i[m.queryIdx].pt for m in pairs], np.float32)
        xy_j = np.array([kp_j[m.trainIdx].pt for m in pairs], np.float32)
        score = 1.0 - np.array([m.distance for m in pairs], np.float32) / 256.0
        return Matches(xy_i, xy_j, score)
