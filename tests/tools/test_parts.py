"""Articulating parts (tapkit.tools.parts): a jaw point follows its jaw, not the shaft."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tapkit.errors import DataError
from tapkit.tools.config import ToolMotionConfig
from tapkit.tools.motion import FLOW, estimate_tool_motion
from tapkit.tools.parts import carry_with_parts

from .scenes import apply, articulated_scene, pose

T = 8
PARTS = ToolMotionConfig(parts=True)


def grasper(textured: bool = True):
    """A shaft translating 2.5 px and turning 0.01 rad per frame, its jaw opening by 0.12
    rad per frame (1.9 px per frame at the probe, 16 px from the pivot)."""
    shaft = [pose(0.3 + 0.01 * t, 68.0 + 2.5 * t, 40.0 + 1.0 * t) for t in range(T)]
    masks, forward, backward, jaw = articulated_scene(shaft, [0.12 * t for t in range(T)])
    if not textured:  # the flow missed a blurred tool: zero everywhere
        forward, backward = np.zeros_like(forward), np.zeros_like(backward)
    return shaft, jaw, masks, forward, backward


def carried(motion, poses, local, query_frame, flows=None, config=PARTS):
    """float [T, 2] the carried track and [T, 2] the truth of a part-local point."""
    xy = apply(poses[query_frame], local[None])
    instance = int(motion.instance_at(np.array([query_frame]), xy)[0])
    assert instance > 0, "the query is on the tool but no instance was found under it"
    if flows is None:
        track, _ = motion.carry(instance, query_frame, xy)
    else:
        track, _ = carry_with_parts(motion, instance, query_frame, xy, *flows, config)
    truth = np.stack([apply(p, local[None])[0] for p in poses])
    return track[0], truth


class TestParts:
    def test_jaw_point_follows_its_jaw_both_ways(self):
        shaft, jaw, masks, forward, backward = grasper()
        motion = estimate_tool_motion(masks, forward, backward, PARTS)
        assert (motion.source[1][1:] == FLOW).all()  # the shaft's flow gives the instance step
        probe = np.array([16.0, 1.0])
        with_parts, truth = carried(motion, jaw, probe, 3, (forward, backward))
        assert np.linalg.norm(with_parts - truth, axis=1).max() < 2.0  # measured 0.6
        without, _ = carried(motion, jaw, probe, 3)
        assert np.linalg.norm(without - truth, axis=1).max() > 5.0  # the articulation as error

    def test_shaft_point_still_moves_with_the_instance(self):
        shaft, _, masks, forward, backward = grasper()
        motion = estimate_tool_motion(masks, forward, backward, PARTS)
        probe = np.array([-30.0, 2.0])
        with_parts, truth = carried(motion, shaft, probe, 4, (forward, backward))
        without, _ = carried(motion, shaft, probe, 4)
        # The part's step only corrects what the instance's fit (pulled a little by the jaw)
        # leaves: no drift on a rigid point.
        error = np.linalg.norm(with_parts - truth, axis=1).max()
        assert error < 0.5
        assert error <= np.linalg.norm(without - truth, axis=1).max() + 0.05

    def test_unreliable_part_flow_falls_back_to_the_instance_motion(self):
        # No flow: the instance steps come from the outline, and the jaw point is carried by
        # the instance alone, exactly as without parts.
        _, jaw, masks, forward, backward = grasper(textured=False)
        motion = estimate_tool_motion(masks, forward, backward, PARTS)
        probe = np.array([16.0, 1.0])
        with_parts, _ = carried(motion, jaw, probe, 4, (forward, backward))
        without, _ = carried(motion, jaw, probe, 4)
        np.testing.assert_allclose(with_parts, without, atol=1e-4)

    def test_part_residuals_above_the_step_limit_are_ignored(self):
        # A limit below the jaw's 1.9 px per frame: every articulation is refused.
        _, jaw, masks, forward, backward = grasper()
        config = dataclasses.replace(PARTS, part_max_step_px=0.5)
        motion = estimate_tool_motion(masks, forward, backward, config)
        probe = np.array([16.0, 1.0])
        limited, _ = carried(motion, jaw, probe, 4, (forward, backward), config)
        without, _ = carried(motion, jaw, probe, 4)
        np.testing.assert_allclose(limited, without, atol=1e-4)

    def test_mismatched_flows_are_a_clear_error(self):
        _, _, masks, forward, backward = grasper()
        motion = estimate_tool_motion(masks, forward, backward, PARTS)
        with pytest.raises(DataError, match="do not fit a clip of 8 frames"):
            carry_with_parts(motion, 1, 0, np.zeros((1, 2)), forward[:-1], backward[:-1], PARTS)
