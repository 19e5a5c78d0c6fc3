"""The tool-motion estimate on hand-built scenes with known rigid motion."""

from __future__ import annotations

import numpy as np
import pytest

from tapkit.errors import DataError
from tapkit.tools import similarity as sim
from tapkit.tools.config import ToolMotionConfig
from tapkit.tools.motion import FLOW, OUTLINE, estimate_tool_motion

from .scenes import apply, pose, scene, tool_mask

T = 8


def moving_tool(dx: float, dy: float, turn: float, x0: float = 70.0, y0: float = 45.0):
    return [pose(0.2 + turn * t, x0 + dx * t, y0 + dy * t) for t in range(T)]


def carried_error(motion, poses, local, query_frame):
    """Max error (px) of a point given in tool-local coordinates, carried from query_frame."""
    xy = apply(poses[query_frame], local[None])
    instance = motion.instance_at(np.array([query_frame]), xy)[0]
    assert instance > 0, "the query is on the tool but no instance was found under it"
    carried, present = motion.carry(int(instance), query_frame, xy)
    truth = np.stack([apply(p, local[None])[0] for p in poses])
    return np.abs(carried[0] - truth)[present].max(), present


class TestSimilarity:
    def test_outline_alignment_recovers_a_rigid_step(self):
        a_pose, b_pose = pose(0.2, 60, 45), pose(0.26, 66, 48)
        a, b = tool_mask(a_pose), tool_mask(b_pose)
        truth = b_pose @ np.linalg.inv(a_pose)
        field_b, grad_b = sim.distance_field(b, 32.0)
        tip_shift = sim.translation(sim.tip(b) - sim.tip(a))
        found = sim.refine_on_outline(tip_shift, sim.outline_points(a, 3, 300), field_b,
                                      grad_b, 3, 30)
        probe = np.array([[60.0, 45.0], [75.0, 48.0]])
        assert np.abs(apply(found, probe) - apply(truth, probe)).max() < 1.0

    def test_implausible_transforms_cost_the_truncation(self):
        a = tool_mask(pose(0.2, 60, 45))
        field, _ = sim.distance_field(a, 8.0)
        points = sim.outline_points(a, 3, 300)
        shrink = np.diag([0.01, 0.01, 1.0])  # maps the whole tool onto one pixel
        assert sim.chamfer_cost(shrink, points, field, points, field, 3) == pytest.approx(8.0)
        assert sim.chamfer_cost(np.eye(3), points, field, points, field, 3) < 0.1

    def test_flow_fit_is_exact_on_exact_flow(self):
        poses = moving_tool(3.0, 1.0, 0.02)
        masks, forward, backward, _ = scene([poses], textured_flow=True)
        fit, share = sim.fit_flow_similarity(masks[0], forward[0], backward[0], 2, 2, 1.0)
        truth = poses[1] @ np.linalg.inv(poses[0])
        assert share > 0.9
        np.testing.assert_allclose(fit[:2], truth[:2], atol=0.02)


class TestToolMotion:
    def test_textured_tool_follows_its_flow(self):
        poses = moving_tool(3.0, 1.0, 0.02)
        masks, forward, backward, _ = scene([poses], textured_flow=True)
        motion = estimate_tool_motion(masks, forward, backward, ToolMotionConfig())
        assert len(motion.masks) == 1
        assert (motion.source[1][1:] == FLOW).all()
        error, present = carried_error(motion, poses, np.array([-15.0, 3.0]), 3)
        assert present.all() and error < 0.5

    def test_blurred_fast_tool_follows_its_silhouette(self):
        # Zero flow everywhere: the flow missed a smeared tool moving ~9 px per frame.
        poses = moving_tool(-8.0, 4.0, 0.04, x0=100.0, y0=30.0)
        masks, forward, backward, _ = scene([poses], textured_flow=False)
        motion = estimate_tool_motion(masks, forward, backward, ToolMotionConfig())
        assert (motion.source[1][1:] == OUTLINE).all()
        for local in (np.array([10.0, 0.0]), np.array([-25.0, -4.0])):
            error, present = carried_error(motion, poses, local, 0)
            assert present.all() and error < 4.0, error  # measured 3.4: ~0.5 px per chained step
        assert np.isfinite(motion.uncertainty[1]).all()

    def test_tool_entering_at_the_border_is_carried_both_ways(self):
        # Enters through the left border at 7 px per frame; queried at a later frame, its
        # tip is carried back to its first visible frame and forwards to the last.
        poses = [pose(0.0, -6.0 + 7.0 * t, 50.0) for t in range(T)]
        masks, forward, backward, _ = scene([poses], textured_flow=False)
        motion = estimate_tool_motion(masks, forward, backward, ToolMotionConfig())
        (instance,) = motion.masks
        first = int(np.flatnonzero(motion.present(instance))[0])
        assert first <= 2
        error, present = carried_error(motion, poses, np.array([10.0, 0.0]), 4)
        assert present[first:].all() and error < 2.5, error

    def test_an_instrument_entering_as_slivers_owns_them(self):
        # Frame 0 shows only the tip, cut in two (two jaws): each piece is under the noise
        # floor, so the instance starts at frame 1. A point queried on a sliver at frame 0 --
        # its first visible frame, where a benchmark queries it -- must still be on the
        # instrument and carried with it, not left to the tissue chain.
        poses = [pose(0.0, -6.0 + 7.0 * t, 50.0) for t in range(T)]
        masks, forward, backward, _ = scene([poses], textured_flow=False)
        masks[0, 49:51] = False
        local = np.array([12.0, -4.0])  # on the upper jaw, 3 px inside the frame at frame 0
        xy = apply(poses[0], local[None])
        assert masks[0, int(round(xy[0, 1])), int(round(xy[0, 0]))]
        config = ToolMotionConfig(min_area_fraction=0.005)  # 61 px: both slivers are below
        without = estimate_tool_motion(masks, forward, backward,
                                       ToolMotionConfig(min_area_fraction=0.005,
                                                        claim_backwards=False))
        assert without.instance_at(np.array([0]), xy)[0] == 0, "the scene must need the claim"
        motion = estimate_tool_motion(masks, forward, backward, config)
        (instance,) = motion.masks
        assert motion.present(instance).all()
        assert motion.masks[instance][0].sum() == masks[0].sum()  # both slivers
        error, present = carried_error(motion, poses, local, 0)
        assert present.all() and error < 2.5, error

    def test_crossing_tools_keep_their_identities(self):
        motion, front, back = self._crossing()
        assert len(motion.masks) == 2
        for k in motion.masks:
            assert motion.present(k).all()

    def test_crossing_tools_are_carried_through_the_crossing(self):
        motion, front, back = self._crossing()
        for poses, local in ((front, np.array([10.0, 0.0])), (back, np.array([12.0, 0.0]))):
            error, present = carried_error(motion, poses, local, 0)
            assert present.all() and error < 3.0, error

    @staticmethod
    def _crossing():
        # The front tool sweeps down over the tip of the back one, which stands still
        # (pointing up from the bottom border): apart in frames 0-2, one component from 3 on.
        front = [pose(0.0, 75.0, 10.0 + 9.0 * t) for t in range(T)]
        back = [pose(-np.pi / 2, 95.0, 55.0) for _ in range(T)]
        masks, forward, backward, visible = scene([front, back], textured_flow=True)
        assert any(_touch(visible[:, t]) for t in range(T)), "the scene must make the tools touch"
        return estimate_tool_motion(masks, forward, backward, ToolMotionConfig()), front, back

    def test_a_blurred_fast_crossing_is_split_by_each_tools_own_step(self):
        # Textureless tools (zero flow) and a fast front tool (12 px a frame) sweeping over
        # the still back one: the first split, by loose predictions (the velocity and the
        # zero-flow fit together), hands the front instance pixels of the back tool, more
        # with every frame of the crossing; split again by each tool's own step, the front
        # instance keeps exactly its own pixels. (In this clean scene the position stays
        # exact either way; on the synthetic suite the swollen mask is what drags an
        # instance along with the other tool: docs/results.md.)
        num = 8  # the front tool leaves the view after frame 7
        front = [pose(0.0, 75.0 + 1.0 * t, 5.0 + 12.0 * t) for t in range(num)]
        back = [pose(-np.pi / 2, 95.0, 55.0) for _ in range(num)]
        masks, forward, backward, visible = scene([front, back], textured_flow=False)
        local = np.array([10.0, 0.0])
        taken = {}
        for resplit in (False, True):
            config = ToolMotionConfig(resplit_shared=resplit)
            motion = estimate_tool_motion(masks, forward, backward, config)
            xy = apply(front[0], local[None])
            k = int(motion.instance_at(np.array([0]), xy)[0])
            taken[resplit] = int((motion.masks[k] & ~visible[0]).sum())  # not the front's
            error, present = carried_error(motion, front, local, 0)
            assert present.all() and error < 1.0, error
        assert taken[True] == 0 and taken[False] > 400, taken

    def test_carry_refuses_a_frame_without_the_instance(self):
        poses = [pose(0.0, -6.0 + 7.0 * t, 50.0) for t in range(T)]
        masks, forward, backward, _ = scene([poses], textured_flow=False)
        masks[0] = False
        motion = estimate_tool_motion(masks, forward, backward, ToolMotionConfig())
        with pytest.raises(DataError, match="not in view at frame 0"):
            motion.carry(1, 0, np.zeros((1, 2)))

    def test_mismatched_shapes_are_a_clear_error(self):
        with pytest.raises(DataError, match="do not match"):
            estimate_tool_motion(np.zeros((4, 10, 10), bool), np.zeros((2, 10, 10, 2)),
                                 np.zeros((2, 10, 10, 2)), ToolMotionConfig())


def _touch(visible: np.ndarray) -> bool:
    import cv2

    grown = cv2.dilate(visible[0].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return bool((grown & visible[1]).any())
