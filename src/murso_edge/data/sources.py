"""Open a dataset by name: ``synthetic`` (a seeded split rendered on demand) or a SPEED / SPEED+ folder."""

from __future__ import annotations

from pathlib import Path

from murso_edge.data.geometry import Camera
from murso_edge.data.synthetic import SPLIT_SEEDS, SceneSpec, SyntheticDataset
from murso_edge.errors import UserError
from murso_edge.model.checkpoint import CheckpointMeta

SYNTHETIC = "synthetic"
DEFAULT_SYNTHETIC_IMAGES = 500


def scene_of(meta: CheckpointMeta) -> SceneSpec:
    """The scene a model was trained on (so its synthetic evaluation matches), or the SPEED-like default."""
    scene = meta.training.get("recipe", {}).get("data", {}).get("scene")
    return SceneSpec(**scene) if scene else SceneSpec()


def open_dataset(
    data: str, split: str, meta: CheckpointMeta, n: int | None = None, seed: int | None = None, offset: int = 0
):
    """A ``PoseDataset`` for ``--data``/``--split``; synthetic splits render at the model's input size. ``offset``:
    the split's first image taken (images scored elsewhere, e.g. a search's, are skipped)."""
    if data == SYNTHETIC:
        if split not in SPLIT_SEEDS and seed is None:
            raise UserError(f"--split {split!r}: unknown synthetic split (expected one of {', '.join(SPLIT_SEEDS)})")
        cam = Camera.speed().resized(meta.preprocessing.input_width, meta.preprocessing.input_height)
        return SyntheticDataset(
            SPLIT_SEEDS.get(split, 0) if seed is None else seed,
            n or DEFAULT_SYNTHETIC_IMAGES,
            cam,
            scene_of(meta),
            offset=offset,
        )
    from murso_edge.data.speed import SpeedDataset, Subset

    ds = SpeedDataset(Path(data), split)
    if offset or (n is not None and n < len(ds)):
        import numpy as np

        return Subset(ds, np.arange(min(offset, len(ds)), min(offset + (n or len(ds)), len(ds))))
    return ds
