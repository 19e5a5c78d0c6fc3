"""Synthetic scenes: determinism, shapes, and exactness of the ground truth."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from tapkit.synthetic import SceneConfig, SyntheticScene, difficulty_preset, generate_scene

SMALL = dict(num_frames=8, width=96, height=80)


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear sample of image [H, W, ...] at (x, y) [..., 2], pixel centres at integers."""
    h, w = image.shape[:2]
    x, y = xy[..., 0], xy[..., 1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    x1, y1 = np.clip(x0 + 1, 0, w - 1), np.clip(y0 + 1, 0, h - 1)
    x0, y0 = np.clip(x0, 0, w - 1), np.clip(y0, 0, h - 1)
    if image.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def nearest(xy: np.ndarray) -> np.ndarray:
    return np.floor(xy + 0.5).astype(int)


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    return generate_scene(SceneConfig(seed=0, **SMALL))


@pytest.fixture(scope="module")
def scenes() -> list[SyntheticScene]:
    return [generate_scene(SceneConfig(seed=seed, **SMALL)) for seed in (1, 2, 3)]


@pytest.fixture(scope="module")
def hard_scenes() -> list[SyntheticScene]:
    return [generate_scene(difficulty_preset("hard", seed=seed, **SMALL)) for seed in (0, 1, 2)]


def hidden_by_the_other_instrument(s: SyntheticScene) -> list[tuple[int, int]]:
    """(point, frame) of tool points in view whose pixel shows the other instrument."""
    hits = []
    for n in np.flatnonzero(s.group == 1):
        ix = nearest(s.points_xy[n])
        for t in np.flatnonzero(s.in_view[n]):
            seen = s.instrument_ids[t, ix[t, 1], ix[t, 0]]
            if seen not in (0, s.point_instrument[n]):
                hits.append((int(n), int(t)))
    return hits


class TestConfig:
    def test_presets_set_knobs_and_name(self):
        easy, hard = difficulty_preset("easy", seed=4), difficulty_preset("hard", seed=4)
        assert easy.name == "synthetic_seed4_easy" and hard.name == "synthetic_seed4_hard"
        assert easy.tissue_deformation < SceneConfig().tissue_deformation < hard.tissue_deformation
        assert easy.fast_motion == 0 and not easy.enter_exit and hard.smoke > 0
        assert difficulty_preset("medium") == SceneConfig()

    def test_overrides_win(self):
        assert difficulty_preset("hard", smoke=0.0).smoke == 0.0

    @pytest.mark.parametrize(
        "bad", [dict(num_instruments=3), dict(num_frames=1), dict(width=10), dict(blur_samples=0)]
    )
    def test_invalid_config_raises(self, bad):
        with pytest.raises(ValueError):
            SceneConfig(**bad)

    def test_unknown_level_raises(self):
        with pytest.raises(ValueError, match="difficulty"):
            difficulty_preset("insane")

    def test_folding_deformation_raises(self):
        with pytest.raises(ValueError, match="fold"):
            generate_scene(SceneConfig(tissue_deformation=60.0, **SMALL))


class TestDeterminism:
    def test_same_seed_same_scene(self, scene):
        again = generate_scene(SceneConfig(seed=0, **SMALL))
        for name in (
            "frames",
            "tool_masks",
            "instrument_ids",
            "points_xy",
            "occluded",
            "query_points",
        ):
            np.testing.assert_array_equal(getattr(again, name), getattr(scene, name), name)
        np.testing.assert_array_equal(again.flow(0, 5)[0], scene.flow(0, 5)[0])

    def test_other_seed_other_scene(self, scene, scenes):
        other = scenes[0]
        assert not np.array_equal(other.frames, scene.frames)
        assert not np.allclose(other.points_xy, scene.points_xy)

    def test_no_global_rng(self, scene):
        state = np.random.get_state()  # noqa: NPY002 - the legacy global state must not move
        generate_scene(SceneConfig(seed=0, num_frames=2, width=64, height=48))
        after = np.random.get_state()  # noqa: NPY002
        assert state[1].tolist() == after[1].tolist() and state[2] == after[2]


class TestShapes:
    def test_arrays(self, scene):
        t, h, w = 8, 80, 96
        n = 2 * 5 + 15
        assert scene.frames.shape == (t, h, w, 3) and scene.frames.dtype == np.uint8
        assert scene.tool_masks.shape == (t, h, w) and scene.tool_masks.dtype == bool
        assert scene.instrument_ids.dtype == np.int8 and set(np.unique(scene.instrument_ids)) <= {
            0,
            1,
            2,
        }
        assert scene.points_xy.shape == (n, t, 2) and scene.points_xy.dtype == np.float32
        assert scene.occluded.shape == (n, t) and scene.occluded.dtype == bool
        assert scene.in_view.shape == (n, t) and scene.in_view.dtype == bool
        assert scene.query_points.shape == (n, 3) and scene.query_points.dtype == np.float32
        assert scene.group.dtype == np.int8 and scene.group.tolist() == [1] * 10 + [0] * 15
        assert scene.name == "synthetic_seed0_medium" and scene.fps == 10.0
        np.testing.assert_array_equal(scene.tool_masks, scene.instrument_ids > 0)
        flow, valid = scene.flow(2, 3)
        assert flow.shape == (h, w, 2) and flow.dtype == np.float32
        assert valid.shape == (h, w) and valid.dtype == bool
        flows, valids = scene.forward_flows
        assert flows.shape == (t - 1, h, w, 2) and valids.shape == (t - 1, h, w)

    def test_one_instrument(self):
        one = generate_scene(SceneConfig(seed=5, num_instruments=1, **SMALL))
        assert one.points_xy.shape[0] == 5 + 15 and one.instrument_ids.max() <= 1

    def test_queries_at_first_visible_frame(self, scene):
        for n in range(len(scene.group)):
            t = int(scene.query_points[n, 0])
            assert not scene.occluded[n, t] and scene.occluded[n, :t].all()
            np.testing.assert_allclose(scene.query_points[n, [2, 1]], scene.points_xy[n, t])


class TestGroundTruth:
    def test_consecutive_flow_moves_points(self, scenes):
        """Bilinear lookup of the flow at a visible point lands on its next position."""
        checked = {0: 0, 1: 0}
        for s in scenes:
            _, h, w, _ = s.frames.shape
            for t in range(s.num_frames - 1):
                flow, _ = s.flow(t, t + 1)
                for n in np.flatnonzero(~s.occluded[:, t]):
                    xy = s.points_xy[n, t].astype(np.float64)
                    x0, y0 = np.floor(xy).astype(int)
                    if not (0 <= x0 < w - 1 and 0 <= y0 < h - 1):
                        continue
                    # All four bilinear neighbours must lie on the point's own surface.
                    if not (s.part_ids[t, y0 : y0 + 2, x0 : x0 + 2] == s.point_part[n]).all():
                        continue
                    moved = xy + bilinear(flow.astype(np.float64), xy)
                    np.testing.assert_allclose(moved, s.points_xy[n, t + 1], atol=1e-3)
                    checked[int(s.group[n])] += 1
        assert checked[0] > 100 and checked[1] > 20

    def test_long_range_flow_composes_motion(self, scene):
        """flow(i, j) at pixel centres equals the analytic motion, also backwards in time."""
        _, h, w, _ = scene.frames.shape
        for i, j in [(0, 7), (6, 1), (3, 3)]:
            flow, valid = scene.flow(i, j)
            ys, xs = np.nonzero(scene.part_ids[i] == 0)
            pick = np.arange(0, len(xs), 37)
            grid = np.stack([xs[pick], ys[pick]], -1).astype(np.float64)
            canon = scene.tissue_motion.inverse(i, grid)
            expected = scene.tissue_motion.forward(j, canon) - grid
            np.testing.assert_allclose(flow[ys[pick], xs[pick]], expected, atol=1e-3)
            if i == j:
                assert np.abs(flow).max() < 1e-4 and valid.all()

    def test_flow_validity(self, scene):
        _, h, w, _ = scene.frames.shape
        grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1)
        for i, j in [(0, 1), (0, 7), (5, 2)]:
            flow, valid = scene.flow(i, j)
            target = nearest(grid + flow)
            inside = (target >= 0).all(-1) & (target[..., 0] < w) & (target[..., 1] < h)
            assert not valid[~inside].any()
            tx, ty = target[inside][:, 0], target[inside][:, 1]
            same = scene.part_ids[j][ty, tx] == scene.part_ids[i][inside]
            np.testing.assert_array_equal(valid[inside], same)

    def test_photometric_consistency(self, scenes):
        """A visible tissue point has the colour of the canonical texture (times vignetting)."""
        errors = []
        for s in scenes:
            near_spec = np.stack(
                [cv2.dilate(m.astype(np.uint8), np.ones((5, 5))) for m in s.specular_mask]
            ).astype(bool)
            for n in np.flatnonzero(s.group == 0):
                for t in np.flatnonzero(~s.occluded[n]):
                    xy = s.points_xy[n, t].astype(np.float64)
                    px, py = nearest(xy)
                    if near_spec[t, py, px] or s.blur_mask[t, py, px]:
                        continue
                    canon = s.tissue_motion.inverse(int(t), xy) - s.texture_origin
                    expected = bilinear(s.texture, canon) * bilinear(s.vignette, xy)
                    errors.append(np.abs(bilinear(s.frames[t].astype(np.float64), xy) - expected))
        errors = np.asarray(errors)
        assert len(errors) > 100
        assert errors.mean() < 4.0 and np.median(errors) < 3.0

    def test_warp_reproduces_frame(self, scenes):
        """Frame i+1 sampled along the exact flow reproduces frame i on clean tissue."""
        for s in scenes:
            _, h, w, _ = s.frames.shape
            gx, gy = np.meshgrid(np.arange(w), np.arange(h))
            for t in range(s.num_frames - 1):
                flow, valid = s.flow(t, t + 1)
                mx, my = (
                    (gx + flow[..., 0]).astype(np.float32),
                    (gy + flow[..., 1]).astype(np.float32),
                )
                back = cv2.remap(s.frames[t + 1].astype(np.float32), mx, my, cv2.INTER_LINEAR)
                spec_next = cv2.dilate(s.specular_mask[t + 1].astype(np.uint8), np.ones((3, 3)))
                spec_next = cv2.remap(spec_next, mx, my, cv2.INTER_NEAREST).astype(bool)
                clean = valid & (s.part_ids[t] == 0) & ~s.specular_mask[t] & ~spec_next
                clean &= ~s.blur_mask[t] & ~cv2.remap(
                    s.blur_mask[t + 1].astype(np.uint8), mx, my, cv2.INTER_NEAREST
                ).astype(bool)
                err = np.abs(back - s.frames[t].astype(np.float32))[clean]
                # Sensor noise (std 2 per frame) alone gives a mean absolute difference of ~2.3.
                assert clean.mean() > 0.5 and err.mean() < 3.5

    def test_tissue_occlusion_is_tool_mask(self, scenes):
        for s in scenes:
            _, h, w, _ = s.frames.shape
            tissue = np.flatnonzero(s.group == 0)
            idx = nearest(s.points_xy[tissue])
            inside = (idx >= 0).all(-1) & (idx[..., 0] < w) & (idx[..., 1] < h)
            np.testing.assert_array_equal(inside, s.in_view[tissue])
            cx, cy = np.clip(idx[..., 0], 0, w - 1), np.clip(idx[..., 1], 0, h - 1)
            covered = s.tool_masks[np.arange(s.num_frames)[None], cy, cx]
            np.testing.assert_array_equal(s.occluded[tissue], ~inside | covered)

    @pytest.mark.parametrize("fixture", ["scenes", "hard_scenes"])
    def test_visible_tool_points_on_their_instrument(self, fixture, request):
        """A tool point is visible exactly where its own instrument shows at its pixel; on its
        own part then. In 'hard' scenes the instruments cross, so some points in view are
        hidden by the other instrument (medium scenes may or may not have such frames)."""
        hidden_by_other = 0
        for s in request.getfixturevalue(fixture):
            for n in np.flatnonzero(s.group == 1):
                ix = nearest(s.points_xy[n])
                for t in np.flatnonzero(s.in_view[n]):
                    seen = s.instrument_ids[t, ix[t, 1], ix[t, 0]]
                    assert s.occluded[n, t] == (seen != s.point_instrument[n])
                    if s.occluded[n, t]:
                        hidden_by_other += int(seen != 0)
                        continue
                    assert s.tool_masks[t, ix[t, 1], ix[t, 0]]
                    assert s.part_ids[t, ix[t, 1], ix[t, 0]] == s.point_part[n]
        if fixture == "hard_scenes":
            assert hidden_by_other > 0

    def test_out_of_view_is_occluded(self, scenes):
        for s in scenes:
            assert s.occluded[~s.in_view].all()

    def test_inverse_is_exact(self, scene):
        rng = np.random.default_rng(0)
        u = rng.uniform(0, 96, (50, 2))
        for t in (0, 4, 7):
            np.testing.assert_allclose(
                scene.tissue_motion.inverse(t, scene.tissue_motion.forward(t, u)), u, atol=1e-4
            )


class TestKnobs:
    def test_enter_exit(self, scenes):
        for s in scenes:
            tools = s.group == 1
            assert (s.in_view[tools].any(1) & (~s.in_view[tools]).any(1)).any()

    def test_no_enter_exit_keeps_tips_in_view(self):
        s = generate_scene(SceneConfig(seed=1, enter_exit=False, fast_motion=0.0, **SMALL))
        jaws = np.isin(s.point_part % 4, (3, 0)) & (s.group == 1)  # jaw_a, jaw_b
        assert s.in_view[jaws].all()

    def test_tools_occlude_tissue(self, scenes):
        for s in scenes:
            tissue = s.group == 0
            assert (s.occluded[tissue] & s.in_view[tissue]).any(1).sum() >= 1
            # And dense: some tissue pixels of frame 0 are hidden by a tool in a later frame.
            flow, valid = s.flow(0, s.num_frames - 1)
            _, h, w, _ = s.frames.shape
            target = nearest(np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1) + flow)
            inside = (target >= 0).all(-1) & (target[..., 0] < w) & (target[..., 1] < h)
            assert (~valid & inside & (s.part_ids[0] == 0)).any()

    def test_crossing_instruments_occlude_each_other(self, hard_scenes):
        """'hard' forces one crossing: the front instrument hides points of the back one, and
        the ground truth marks them occluded (still in view); masks cover them."""
        for s in hard_scenes:
            assert s.config.instrument_crossing
            (front,) = [k for k, tool in enumerate(s.instruments, 1) if "crossing" in tool.extra]
            crossing = s.instruments[front - 1].extra["crossing"]
            hits = hidden_by_the_other_instrument(s)
            assert hits, s.name
            for n, t in hits:
                assert s.occluded[n, t] and s.in_view[n, t]
                ix = nearest(s.points_xy[n, t])
                assert s.tool_masks[t, ix[1], ix[0]]
            # At the crossing frame, the back instrument's points under the front one.
            assert any(
                t == crossing["frame"] and s.point_instrument[n] == crossing["over"]
                for n, t in hits
            )

    def test_crossing_is_hard_only_and_changes_only_the_front_instrument(self):
        assert not difficulty_preset("easy").instrument_crossing
        assert not difficulty_preset("medium").instrument_crossing
        hard = difficulty_preset("hard", seed=1, **SMALL)
        crossed = generate_scene(hard)
        plain = generate_scene(dataclasses.replace(hard, instrument_crossing=False))
        np.testing.assert_array_equal(crossed.texture, plain.texture)
        for a, b in zip(crossed.instruments, plain.instruments):
            np.testing.assert_array_equal(a.entry, b.entry)
            assert (a.base_angle, a.depth_mid, a.enter, a.leave) == (
                b.base_angle, b.depth_mid, b.enter, b.leave
            )
        changed = [
            k for k, (a, b) in enumerate(zip(crossed.instruments, plain.instruments))
            if a.fast != b.fast
        ]
        assert len(changed) == 1
        front = changed[0]
        assert crossed.instruments[front].fast[:-1] == plain.instruments[front].fast
        assert hidden_by_the_other_instrument(crossed)

    def test_fast_motion_default_size(self):
        """Fast phases move instruments by more than 10 px a frame at 320x256, with blur."""
        base = dict(num_frames=6, enter_exit=False, specular=False)
        fast = generate_scene(SceneConfig(seed=0, fast_motion=1.0, **base))
        step = np.linalg.norm(np.diff(fast.points_xy[fast.group == 1], axis=1), axis=-1)
        assert step.max() > 10.0
        assert fast.blur_mask.any()
        slow = generate_scene(SceneConfig(seed=0, fast_motion=0.0, motion_blur=False, **base))
        slow_step = np.linalg.norm(np.diff(slow.points_xy[slow.group == 1], axis=1), axis=-1)
        assert slow_step.max() < step.max()

    def test_motion_blur_off(self):
        s = generate_scene(SceneConfig(seed=0, motion_blur=False, fast_motion=1.0, **SMALL))
        assert not s.blur_mask.any()

    def test_specular_and_smoke(self):
        plain = generate_scene(SceneConfig(seed=2, specular=False, **SMALL))
        assert not plain.specular_mask.any()
        hazy = generate_scene(dataclasses.replace(plain.config, smoke=0.5))
        assert hazy.smoke_alpha.max() > 0.2
        np.testing.assert_array_equal(hazy.points_xy, plain.points_xy)

    @pytest.mark.parametrize("level", ["easy", "hard"])
    def test_levels_generate(self, level):
        s = generate_scene(difficulty_preset(level, seed=1, **SMALL))
        assert s.name == f"synthetic_seed1_{level}" and s.frames.std() > 10
