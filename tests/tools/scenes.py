"""Hand-built instrument scenes with known motion for the tool-motion tests.

A tool is a shaft that runs in from far outside the frame plus an asymmetric tip (so motion
along the shaft is observable from the silhouette), posed by a 2-D rigid transform per frame.
"""

from __future__ import annotations

import cv2
import numpy as np

H, W = 96, 128

# Local coordinates: +x towards the tip, the tip's end at x = 18.
_SHAFT = np.array([[-400.0, -6.0], [0.0, -6.0], [0.0, 6.0], [-400.0, 6.0]])
_TIP = np.array([[0.0, -9.0], [18.0, -2.0], [12.0, 4.0], [0.0, 9.0]])


def pose(angle: float, x: float, y: float) -> np.ndarray:
    """[3, 3] local -> frame."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def apply(transform: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return np.asarray(xy, float) @ transform[:2, :2].T + transform[:2, 2]


def tool_mask(transform: np.ndarray) -> np.ndarray:
    """bool [H, W] of a tool at a pose."""
    canvas = np.zeros((H, W), np.uint8)
    for polygon in (_SHAFT, _TIP):
        points = np.rint(apply(transform, polygon) * 16).astype(np.int32)
        cv2.fillPoly(canvas, [points], 1, lineType=cv2.LINE_8, shift=4)
    return canvas.astype(bool)


def scene(poses: list[list[np.ndarray]], textured_flow: bool):
    """Masks and flows of tools at the given poses (tools[k][t]); the first tool is in front.

    Args:
        poses: per tool, its [3, 3] pose in each frame.
        textured_flow: True: the flow on each visible tool pixel is its exact motion (a sharp,
            textured tool); False: zero flow everywhere (the flow missed a blurred tool).

    Returns:
        masks bool [T, H, W] (union), forward and backward float32 [T-1, H, W, 2], and the
        per-tool visible masks bool [K, T, H, W].
    """
    num_frames = len(poses[0])
    visible = np.zeros((len(poses), num_frames, H, W), bool)
    for t in range(num_frames):
        covered = np.zeros((H, W), bool)
        for k, tool in enumerate(poses):
            m = tool_mask(tool[t])
            visible[k, t] = m & ~covered
            covered |= m
    forward = np.zeros((num_frames - 1, H, W, 2), np.float32)
    backward = np.zeros_like(forward)
    if textured_flow:
        ys, xs = np.mgrid[0:H, 0:W]
        grid = np.stack([xs, ys], -1).reshape(-1, 2).astype(float)
        for t in range(num_frames - 1):
            for k in reversed(range(len(poses))):  # front tool written last
                step = poses[k][t + 1] @ np.linalg.inv(poses[k][t])
                moved = (apply(step, grid) - grid).reshape(H, W, 2)
                forward[t][visible[k, t]] = moved[visible[k, t]]
                back = (apply(np.linalg.inv(step), grid) - grid).reshape(H, W, 2)
                backward[t][visible[k, t + 1]] = back[visible[k, t + 1]]
    return visible.any(axis=0), forward, backward, visible


# A jaw hinged at the shaft's end (local (0, 0)), pointing along +x when closed.
_JAW = np.array([[0.0, -7.0], [24.0, -4.0], [24.0, 4.0], [0.0, 7.0]])


def rotation(angle: float) -> np.ndarray:
    """[3, 3] rotation about the local origin (the jaw's pivot)."""
    return pose(angle, 0.0, 0.0)


def articulated_scene(shaft: list[np.ndarray], jaw: list[float]):
    """Masks and exact flows of one tool whose jaw turns about its pivot by ``jaw[t]``.

    Args:
        shaft: the shaft's [3, 3] pose in each frame; jaw: the jaw's angle to the shaft, rad.

    Returns:
        masks bool [T, H, W], forward and backward float32 [T-1, H, W, 2] (each pixel moves
        with the part in front there: the jaw over the shaft), and the jaw's poses [T][3, 3].
    """
    num_frames = len(shaft)
    jaw_poses = [s @ rotation(a) for s, a in zip(shaft, jaw)]
    parts = [[tool_mask(s) for s in shaft], []]
    for p in jaw_poses:
        canvas = np.zeros((H, W), np.uint8)
        points = np.rint(apply(p, _JAW) * 16).astype(np.int32)
        cv2.fillPoly(canvas, [points], 1, lineType=cv2.LINE_8, shift=4)
        parts[1].append(canvas.astype(bool))
    masks = np.array([parts[0][t] | parts[1][t] for t in range(num_frames)])
    ys, xs = np.mgrid[0:H, 0:W]
    grid = np.stack([xs, ys], -1).reshape(-1, 2).astype(float)
    forward = np.zeros((num_frames - 1, H, W, 2), np.float32)
    backward = np.zeros_like(forward)
    for t in range(num_frames - 1):
        for poses, part in ((shaft, parts[0]), (jaw_poses, parts[1])):  # the jaw written last
            step = poses[t + 1] @ np.linalg.inv(poses[t])
            forward[t][part[t]] = (apply(step, grid) - grid).reshape(H, W, 2)[part[t]]
            back = (apply(np.linalg.inv(step), grid) - grid).reshape(H, W, 2)
            backward[t][part[t + 1]] = back[part[t + 1]]
    return masks, forward, backward, jaw_poses
