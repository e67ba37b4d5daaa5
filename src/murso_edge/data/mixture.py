"""A training or validation stream that draws each image's scene from a seeded mixture of scene presets.

Why: fine-tuning on the broad renderer alone made the models worse on the look they were first trained on (v1 test
ESA 0.265 -> 0.338 for 8 bins, docs/robustness.md). Keeping a share of the original scene in the stream is the
plain replay remedy for that forgetting. The image index still fixes the pose (:func:`render_sample` draws it from
``(seed, index)`` before any appearance), so only the appearance changes with the scene a draw picks.
"""

from __future__ import annotations

import numpy as np

from murso_edge.data.geometry import Camera
from murso_edge.data.synthetic import SceneSpec, SyntheticDataset

_MIX_STREAM = 13  # RNG stream id of the scene draw, apart from the render's own streams


class MixedSceneDataset(SyntheticDataset):
    """``n`` images of split ``seed``; image ``i`` uses scene ``k`` with probability ``weights[k]``.

    The draw is a pure function of ``(seed, i)``, so the same recipe and seed give the same images in any order
    and after a resume.
    """

    def __init__(
        self, seed: int, n: int, camera: Camera, scenes: list[SceneSpec], weights: list[float], offset: int = 0
    ) -> None:
        super().__init__(seed, n, camera, scenes[0], offset)
        if len(scenes) != len(weights) or not scenes:
            raise ValueError("scene mixture: one weight per scene")
        w = np.asarray(weights, float)
        if (w < 0).any() or w.sum() <= 0:
            raise ValueError("scene mixture: weights must be >= 0 and not all 0")
        self.scenes = list(scenes)
        self.cum = np.cumsum(w / w.sum())

    def scene_index(self, i: int) -> int:
        u = np.random.default_rng([self.seed, i, _MIX_STREAM]).random()
        return int(min(np.searchsorted(self.cum, u, side="right"), len(self.scenes) - 1))

    def spec_at(self, i: int) -> SceneSpec:
        return self.scenes[self.scene_index(i)]
