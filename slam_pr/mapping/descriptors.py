"""Stage 3: a place-recognition descriptor for each finished sub-map, through ``pr_model``.

``model`` names any model of :func:`pr_model.models.build_model`. ``weights`` is a checkpoint
(``pr-model train`` writes them); for ``spvsoap3d`` without ``weights`` the default model that
ships with ``pr_model`` is used (:func:`pr_model.checkpoint.load_pretrained`), and a learned
model with neither is an error rather than a silent untrained network, unless ``untrained`` is
set (for measuring what training buys). The model describes the sub-map's descriptor cloud
(keyframe scan or merged sub-map, :mod:`slam_pr.mapping.submaps`) in the keypose frame.

Threads: one torch thread by default. ``slam-pr`` sets ``OMP_WAIT_POLICY=PASSIVE`` so that
small_gicp's and torch's OpenMP threads do not spin against KISS-ICP; then every parallel region
pays a wake-up, and the sparse convolution has about a thousand small ones per cloud. The default
SPVSoAP3D of 2026-12-13 took 72 ms per VLP-32 scan on one thread and 450 ms on two; the current
one takes 97 ms on one thread (2026-12-17, OpenMP's default wait policy).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field

from slam_pr.config_io import StrictModel
from slam_pr.errors import ConfigError

MIN_POINTS = 50  # a cloud with fewer points gets no descriptor (it cannot be a loop)


class DescriptorParams(StrictModel):
    model: str = Field("spvsoap3d", description="pr_model model name (spvsoap3d, logg3d, scancontext, ...)")
    weights: Path | None = Field(None, description="checkpoint; None = the shipped default (spvsoap3d) or none")
    untrained: bool = Field(False, description="allow a learned model without weights (ablation only)")
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:N or auto (cuda if available)")
    threads: int = Field(
        1, ge=0, le=256,
        description="torch threads; 0 = leave torch's setting. One cloud at a time under OMP_WAIT_POLICY=PASSIVE "
        "(which slam-pr sets) is fastest on one: a second thread's wake-ups cost more than it gains",
    )


class Describer:
    """The configured model, loaded once: ``describe(cloud) -> (d,) float32 | None``. ``source``
    says where its weights came from (a checkpoint's path, the shipped default weights,
    hand-crafted, untrained)."""

    def __init__(self, params: DescriptorParams = DescriptorParams()) -> None:
        from pr_model.checkpoint import PRETRAINED, load_model
        from pr_model.device import resolve_device
        from pr_model.errors import PRModelError
        from pr_model.models import build_model, model_class

        try:
            device = resolve_device(params.device)
            cls = model_class(params.model)
            if params.weights is not None:
                model, self.source = load_model(params.weights, device), str(params.weights)
                if model.name != params.model:
                    raise ConfigError(f"{params.weights}: holds a {model.name} model, not {params.model}")
            elif not cls.trainable or params.untrained:
                model = build_model(params.model).to(device)
                self.source = "untrained" if cls.trainable else "hand-crafted"
            elif params.model == "spvsoap3d" and PRETRAINED.is_file():
                model, self.source = load_model(PRETRAINED, device), "the shipped default weights"
            else:
                raise ConfigError(
                    f"descriptor.model {params.model} needs descriptor.weights (a checkpoint from pr-model train)"
                    + (f"; the default weights {PRETRAINED} are not installed" if params.model == "spvsoap3d" else "")
                )
        except PRModelError as e:
            raise ConfigError(f"descriptor: {e}") from e
        self.params = params
        self.model = model.eval()

    def describe(self, cloud: np.ndarray) -> np.ndarray | None:
        if len(cloud) < MIN_POINTS:
            return None
        if not self.params.threads:
            return self._checked(self.model.describe(cloud), len(cloud))
        import torch

        # Only for this call: the thread count is process-wide, and the caller's is not ours to keep.
        before = torch.get_num_threads()
        torch.set_num_threads(self.params.threads)
        try:
            return self._checked(self.model.describe(cloud), len(cloud))
        finally:
            torch.set_num_threads(before)

    def _checked(self, descriptor: np.ndarray, points: int) -> np.ndarray:
        if not np.isfinite(descriptor).all():
            raise ConfigError(f"descriptor: {self.params.model} ({self.source}) gave a non-finite descriptor for a "
                              f"cloud of {points} points; are the weights intact?")
        return descriptor

    def distance(self, query: np.ndarray, database: np.ndarray) -> np.ndarray:
        """(M,) distances of one query descriptor to (M, d) database descriptors."""
        return self.model.distance(query[None], database)[0]

    @property
    def euclidean(self) -> bool:
        """Whether the model's distance is plain Euclidean (then faiss can search it)."""
        from pr_model.models.base import PlaceRecognitionModel

        return type(self.model).distance is PlaceRecognitionModel.distance
