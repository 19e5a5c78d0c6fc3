"""Test-time optimisation as a tracker (component ``tracker=tto``): OmniMotion and SurgMotion.

:meth:`TTOTracker.track` runs the whole method on what the run hands it
(:class:`~tapkit.components.tracker.TrackInputs`): the cached supervision (flows, matches,
tool masks), the built deformation model, rigidity prior and loss terms. It fits them with the
engine (:func:`tapkit.engine.fit.fit`: Lightning, checkpoints, resume) and tracks the queries
with :func:`~tapkit.engine.inference.track_points`; the tool masks may add occlusion
(``mask_occlusion``) and choose each query's depth layer (``layered_lift``). A finished run
resumed is not trained again: only inference runs.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from tapkit.components.tracker import Tracker, TrackInputs
from tapkit.engine.config import RenderConfig
from tapkit.engine.finite import check_finite_tracks
from tapkit.errors import ConfigError
from tapkit.trackers.config import TTOConfig
from tapkit.types import Queries, Tracks

log = logging.getLogger(__name__)


class TTOTracker(Tracker):
    """Test-time optimisation of a quasi-3-D canonical volume, then point tracking.

    Args:
        config: :class:`~tapkit.trackers.config.TTOConfig` (occlusion threshold, query batch).
    """

    #: The ``mask_occlusion`` modes.
    MASK_OCCLUSION = ("off", "tissue", "all")
    #: The ``window_steps`` rules.
    WINDOW_STEPS = ("owned", "window")

    uses = ("deformation", "rigidity", "loss")
    needs_supervision = True

    def __init__(self, config: TTOConfig) -> None:
        super().__init__(config)
        if config.mask_occlusion not in self.MASK_OCCLUSION:
            raise ConfigError(
                f"tracker.mask_occlusion={config.mask_occlusion!r} is not a mode",
                hint=f"choose one of {', '.join(self.MASK_OCCLUSION)}",
            )
        if config.window is not None and not (
                int(config.window) >= 3 and 1 <= int(config.window_overlap) <= int(config.window) - 2):
            raise ConfigError(
                f"tracker.window={config.window} with tracker.window_overlap="
                f"{config.window_overlap}: a window needs at least 3 frames and an overlap of "
                "1 .. window - 2 frames",
                hint="e.g. tracker.window=40 tracker.window_overlap=8, or tracker.window=null "
                "(the whole clip at once)")
        if config.window_steps not in self.WINDOW_STEPS:
            raise ConfigError(
                f"tracker.window_steps={config.window_steps!r} is not a rule",
                hint=f"choose one of {', '.join(self.WINDOW_STEPS)}",
            )
        if int(config.mask_occlusion_px) < 0:
            raise ConfigError(
                f"tracker.mask_occlusion_px={config.mask_occlusion_px} must be >= 0 (pixels)"
            )
        #: Extra Lightning callbacks for the next :meth:`track` (tests use it to interrupt).
        self.callbacks: list[Any] = []
        #: The trained module of the last :meth:`track` (for inspection and tests).
        self.module: Any = None
        #: The optimisation steps the last :meth:`track` trained to.
        self.trained_steps = 0

    def track(self, inputs: TrackInputs, queries: Queries) -> Tracks:
        """Train on ``inputs.clip`` and track ``queries`` (working-resolution pixels): as one
        clip, or, with ``window`` set and a longer clip, window by window, stitched
        (:mod:`tapkit.trackers.windows`)."""
        from tapkit.trackers.windows import plan_windows

        supervision, render = inputs.supervision, inputs.settings.render
        plan = plan_windows(int(supervision.num_frames), self.config.window,
                            int(self.config.window_overlap))
        layers = self._query_layers(queries, supervision, render)
        if len(plan.windows) == 1:
            model, trained = self._fit_clip(inputs, supervision, inputs.clip.frames,
                                            inputs.components["deformation"], inputs.run_dir)
            with inputs.stage("inference"):
                xy, score = self._infer(model, queries, supervision, render, inputs.device,
                                        layers, progress=inputs.progress)
        else:
            xy, score, trained = self._track_windows(inputs, queries, plan, layers)
        check_finite_tracks(xy, score, step=self.trained_steps, steps=trained,
                            precision=str(inputs.runtime["precision"]["ran"]))
        score = self._out_of_frame(xy, score, supervision)
        occluded = score > self.config.occlusion_threshold
        occluded |= self._mask_occlusion(xy, queries, supervision)
        return Tracks(xy=xy, occluded=occluded, occlusion_score=score)

    def _fit_clip(self, inputs: TrackInputs, supervision: Any, frames: np.ndarray,
                  deformation: Any, run_dir: Any, window: tuple[int, int] | None = None,
                  train: Any = None) -> tuple[Any, int]:
        """Fit ``deformation`` to ``supervision`` (the clip's, or a window's) and its
        ``frames`` (with ``train``, else the run's ``train`` node); returns the trained model
        (on the run's device, eval mode) and the steps the run was to train (``steps: null``
        resolved for these frames)."""
        from tapkit.engine.checkpoint import clip_content_hash
        from tapkit.engine.fit import fit

        s = inputs.settings
        loss_record = self._prepare_terms(inputs, supervision, frames)
        identity = {
            **{kind: s.components.get(kind) for kind in
               ("deformation", "rigidity", "flow", "matcher", "mask")},
            "preprocess": s.preprocess,
            "clip_content": clip_content_hash(supervision, inputs.clip),
        }
        if window is not None:  # a window's checkpoint is that window's only
            identity["window"] = list(window)
        result = fit(
            deformation, inputs.components["rigidity"], inputs.components["loss"],
            supervision, frames, train=train or s.train, render=s.render, run_dir=run_dir,
            drop_max=s.drop_max, device=inputs.device, trainer=s.trainer,
            cache_dir=s.cache_dir, progress=inputs.progress, callbacks=self.callbacks,
            stage=inputs.stage,
            # What else the training depends on: a checkpoint made otherwise is refused.
            identity=identity,
        )
        inputs.runtime.update(result.runtime)
        if loss_record:
            inputs.runtime["loss"] = loss_record
        self.module, self.trained_steps = result.module, result.steps
        trained = result.train or train or s.train  # steps resolved (steps: null)
        return result.module.model.to(inputs.device).eval(), int(trained.steps)

    def _track_windows(self, inputs: TrackInputs, queries: Queries, plan: Any,
                       layers: tuple[np.ndarray, float] | None,
                       ) -> tuple[np.ndarray, np.ndarray, int]:
        """Fit each window of ``plan`` in turn (a fresh deformation model of the window's
        frames, seeded as the clip's), keep the trained models, then stitch the queries'
        tracks through them (:func:`~tapkit.trackers.windows.stitch_tracks`).

        Returns:
            xy float32 [N, T, 2], occlusion score float32 [N, T], and the steps per window.
        """
        import copy
        import gc
        import time
        from dataclasses import replace

        from tapkit.engine.fit import supervision_record
        from tapkit.pipeline.stages import seed_everything
        from tapkit.preprocess.window import SupervisionWindow
        from tapkit.progress import Progress, format_duration
        from tapkit.trackers.windows import stitch_tracks

        supervision, render, s = inputs.supervision, inputs.settings.render, inputs.settings
        template = inputs.components["deformation"]
        views, models, fits = [], [], []
        started = time.perf_counter()
        bar = Progress(len(plan.windows), "windows", "window", enabled=inputs.progress)
        steps = 0
        with bar:
            for k, (start, stop) in enumerate(plan.windows):
                train = None
                if s.train.steps is None and self.config.window_steps == "owned":
                    first, last = plan.owned(k)
                    train = replace(s.train, steps=max(1, round(
                        float(s.train.steps_per_frame) * (last - first))))
                view = SupervisionWindow(supervision, start, stop)
                seed_everything(s.seed)  # every window starts as a clip of its frames would
                fresh = type(template)(template.config, num_frames=stop - start)
                model, steps = self._fit_clip(
                    inputs, view, inputs.clip.frames[start:stop], fresh,
                    inputs.run_dir / "windows" / f"{start:05d}-{stop:05d}", (start, stop),
                    train)
                # Kept on the CPU until the stitching needs it: one window's model on the
                # device at a time.
                models.append(copy.deepcopy(model).cpu())
                views.append(view)
                fits.append({"frames": [start, stop], "steps": int(self.trained_steps)})
                if k + 1 < len(plan.windows):
                    # The trainer, its sampler and the window's preloaded flows (about 1 GB for
                    # 40 frames at 320x256) are reference cycles: freed now, not whenever the
                    # collector next runs, or each window's flows would pile up.
                    del model, fresh
                    self.module = None
                    gc.collect()
                bar.update()
                elapsed = time.perf_counter() - started
                log.info("window %d/%d (frames %d-%d) fitted; %s elapsed, about %s to go",
                         k + 1, len(plan.windows), start, stop - 1, format_duration(elapsed),
                         format_duration(elapsed / (k + 1) * (len(plan.windows) - k - 1)))
        inputs.runtime["windows"] = {
            "window": int(self.config.window), "overlap": int(self.config.window_overlap),
            "steps_rule": ("explicit" if s.train.steps is not None
                           else f"{self.config.window_steps}: steps_per_frame "
                           f"{s.train.steps_per_frame:g} x "
                           + ("the frames each window owns" if self.config.window_steps == "owned"
                              else "the window's frames")),
            "count": len(plan.windows), "fits": fits,
            "seams": [int(seam) for seam in plan.seams[:-1]],
        }
        # What the clip was given (each window trained on its part of it).
        inputs.runtime["supervision"] = supervision_record(supervision)

        def infer(k: int, rows: np.ndarray, t: np.ndarray, xy: np.ndarray):
            model = models[k].to(inputs.device)
            part = Queries(t=t.astype(np.int64), xy=xy.astype(np.float32),
                           group=queries.group[rows])
            part_layers = None if layers is None else (layers[0][rows], layers[1])
            xy_w, score_w = self._infer(model, part, views[k], render, inputs.device,
                                        part_layers)
            models[k] = model.cpu()
            # Out of the frame counts as hidden for the hand-offs too: a point is never handed
            # on from outside the image.
            return xy_w, self._out_of_frame(xy_w, score_w, views[k])

        with inputs.stage("inference"):
            xy, score = stitch_tracks(
                plan, queries.t, queries.xy, infer, float(self.config.occlusion_threshold),
                frame_size=((int(supervision.width), int(supervision.height))
                            if self.config.out_of_frame else None))
        return xy, score, steps

    def _prepare_terms(self, inputs: TrackInputs, supervision: Any,
                       frames: np.ndarray) -> dict[str, Any]:
        """Let every enabled loss term precompute from the supervision (e.g. the tool-motion
        estimate of ``loss.tool_motion``) before a fit; what each did, for metrics.json's
        ``runtime.loss``."""
        terms = [term for term in inputs.components["loss"] if term.enabled()]
        with inputs.stage("prepare_terms"):
            done = {term.name: term.prepare(supervision, frames) for term in terms}
        return {name: record for name, record in done.items() if record is not None}

    def _out_of_frame(self, xy: np.ndarray, score: np.ndarray, supervision: Any) -> np.ndarray:
        """``score`` float [N, T] with 2 (occluded) where ``xy`` [N, T, 2] lies more than half
        a pixel outside the frame, when ``out_of_frame`` is on (flow_chain's rule)."""
        from tapkit.engine.occlusion import OUT_OF_FRAME_SCORE, outside_frame

        if not self.config.out_of_frame:
            return score
        outside = outside_frame(xy, int(supervision.width), int(supervision.height))
        return np.where(outside, np.maximum(score, OUT_OF_FRAME_SCORE), score).astype(score.dtype)

    def _mask_occlusion(self, xy: np.ndarray, queries: Queries, supervision: Any) -> np.ndarray:
        """bool [N, T]: what ``mask_occlusion`` adds (all False when it is off)."""
        from tapkit.engine.occlusion import mask_occlusion

        mode = self.config.mask_occlusion
        if mode == "off" or len(queries) == 0:
            return np.zeros(xy.shape[:2], bool)
        masks = getattr(supervision, "masks", None)
        if masks is None:
            raise ConfigError(
                f"tracker.mask_occlusion={mode} needs tool masks, but this run has none "
                "(mask=none)",
                hint="choose a mask provider (mask=files, mask=color, mask=sam) or set "
                "tracker.mask_occlusion=off",
            )
        return mask_occlusion(xy, queries.xy, queries.t, masks,
                              tolerance=int(self.config.mask_occlusion_px), tools=mode == "all")

    def _query_layers(self, queries: Queries, supervision: Any,
                      render: RenderConfig) -> tuple[np.ndarray, float] | None:
        """(layer int [N]: 1 tool, -1 tissue; split depth) for ``layered_lift``, else None."""
        from tapkit.engine.occlusion import query_on_tool

        if not self.config.layered_lift or len(queries) == 0:
            return None
        masks = getattr(supervision, "masks", None)
        if masks is None:
            raise ConfigError(
                "tracker.layered_lift=true needs tool masks, but this run has none (mask=none)",
                hint="choose a mask provider (mask=files, mask=color, mask=sam) or set "
                "tracker.layered_lift=false",
            )
        on_tool = query_on_tool(queries.xy, queries.t, masks)
        return np.where(on_tool, 1, -1).astype(np.int64), render.layer_split_depth()

    def _infer(self, model, queries: Queries, supervision, render: RenderConfig, device: str,
               layers: tuple[np.ndarray, float] | None = None, progress: bool = False):
        import torch

        from tapkit.engine.inference import track_points

        if len(queries) == 0:
            t = int(supervision.num_frames)
            return np.zeros((0, t, 2), np.float32), np.zeros((0, t), np.float32)
        xy, score = track_points(
            model,
            torch.as_tensor(queries.xy, dtype=torch.float32, device=device),
            torch.as_tensor(queries.t, dtype=torch.long, device=device),
            int(supervision.num_frames), int(supervision.height), int(supervision.width),
            render, occlusion_threshold=self.config.occlusion_threshold,
            batch_size=int(self.config.query_batch),
            query_layer=None if layers is None else torch.as_tensor(layers[0], device=device),
            layer_split=None if layers is None else layers[1],
            progress=progress,
        )
        return xy.cpu().numpy(), score.cpu().numpy()

    def describe(self) -> dict[str, Any]:
        return {"name": self.config.name, "occlusion_threshold": self.config.occlusion_threshold,
                "out_of_frame": self.config.out_of_frame,
                "mask_occlusion": self.config.mask_occlusion,
                "mask_occlusion_px": self.config.mask_occlusion_px,
                "layered_lift": self.config.layered_lift, "window": self.config.window,
                "window_overlap": self.config.window_overlap,
                "window_steps": self.config.window_steps}
