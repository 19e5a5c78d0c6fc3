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

    uses = ("deformation", "rigidity", "loss")
    needs_supervision = True

    def __init__(self, config: TTOConfig) -> None:
        super().__init__(config)
        if config.mask_occlusion not in self.MASK_OCCLUSION:
            raise ConfigError(
                f"tracker.mask_occlusion={config.mask_occlusion!r} is not a mode",
                hint=f"choose one of {', '.join(self.MASK_OCCLUSION)}",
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
        """Train on ``inputs.clip`` and track ``queries`` (working-resolution pixels)."""
        import torch

        from tapkit.engine.checkpoint import clip_content_hash
        from tapkit.engine.fit import fit

        s, supervision = inputs.settings, inputs.supervision
        train, render = s.train, s.render
        components = s.components
        self._prepare_terms(inputs)
        result = fit(
            inputs.components["deformation"], inputs.components["rigidity"],
            inputs.components["loss"], supervision, inputs.clip.frames,
            train=train, render=render, run_dir=inputs.run_dir, drop_max=s.drop_max,
            device=inputs.device, trainer=s.trainer, cache_dir=s.cache_dir,
            progress=inputs.progress, callbacks=self.callbacks, stage=inputs.stage,
            # What else the training depends on: a checkpoint made otherwise is refused.
            identity={
                **{kind: components.get(kind) for kind in
                   ("deformation", "rigidity", "flow", "matcher", "mask")},
                "preprocess": s.preprocess,
                "clip_content": clip_content_hash(supervision, inputs.clip),
            },
        )
        inputs.runtime.update(result.runtime)
        self.module, self.trained_steps = result.module, result.steps
        model = result.module.model.to(inputs.device).eval()
        with inputs.stage("inference"), torch.no_grad():
            xy, score = self._infer(model, queries, supervision, render, inputs.device,
                                    self._query_layers(queries, supervision, render),
                                    progress=inputs.progress)
        trained = result.train or train  # steps resolved for the clip (steps: null)
        check_finite_tracks(xy, score, step=self.trained_steps, steps=int(trained.steps),
                            precision=str(result.runtime["precision"]["ran"]))
        occluded = score > self.config.occlusion_threshold
        occluded |= self._mask_occlusion(xy, queries, supervision)
        return Tracks(xy=xy, occluded=occluded, occlusion_score=score)

    @staticmethod
    def _prepare_terms(inputs: TrackInputs) -> None:
        """Let every enabled loss term precompute from the supervision (e.g. the tool-motion
        estimate of ``loss.tool_motion``), once, and record what each did in metrics.json's
        ``runtime.loss``."""
        terms = [term for term in inputs.components["loss"] if term.enabled()]
        with inputs.stage("prepare_terms"):
            done = {term.name: term.prepare(inputs.supervision, inputs.clip.frames)
                    for term in terms}
        done = {name: record for name, record in done.items() if record is not None}
        if done:
            inputs.runtime["loss"] = done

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
                "mask_occlusion": self.config.mask_occlusion,
                "mask_occlusion_px": self.config.mask_occlusion_px,
                "layered_lift": self.config.layered_lift}
