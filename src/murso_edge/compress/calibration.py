"""Calibration sets: which images set the int8 activation ranges.

A calibration set is a small YAML file under ``calibration/``: either a seeded synthetic split
(``kind: synthetic``) or an explicit list of SPEED image filenames (``kind: speed_list``), usually chosen
stratified by distance with ``murso-edge calib-list`` so that near and far targets both set the ranges.
The quantizer sees it through onnxruntime's ``CalibrationDataReader`` protocol.

A set holds at most ``MAX_CALIBRATION_IMAGES`` images: ranges settle after a few hundred, and the histogram
calibrators keep every activation of every image in memory, so a typo of ``n: 100000000`` is refused up front
instead of running for days. Progress goes through :mod:`murso_edge.progress`: a tqdm bar on a terminal, a plain
line on stderr now and then where there is none (a CI log).
"""

from __future__ import annotations

import posixpath
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from onnxruntime.quantization import CalibrationDataReader
from pydantic import BaseModel, ConfigDict, Field, model_validator

from murso_edge.data.preprocess import to_input
from murso_edge.data.synthetic import SPLIT_SEEDS, SceneSpec
from murso_edge.errors import UserError
from murso_edge.io import atomic_write
from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing
from murso_edge.progress import Progress

MAX_CALIBRATION_IMAGES = 10_000


class CalibrationSet(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    kind: Literal["synthetic", "speed_list"]
    n: int | None = Field(None, ge=0, le=MAX_CALIBRATION_IMAGES)  # synthetic: number of images
    split: str = "calib"
    seed: int | None = None  # synthetic: overrides the split's seed
    scene: SceneSpec | None = None  # synthetic: default = the model's training scene
    root: str | None = None  # speed_list
    files: list[str] | None = Field(None, max_length=MAX_CALIBRATION_IMAGES)  # speed_list
    description: str = ""

    @model_validator(mode="after")
    def _check(self) -> CalibrationSet:
        if self.kind == "synthetic":
            if self.n is None:
                raise ValueError("'n' is required for kind synthetic")
            if self.seed is None and self.split not in SPLIT_SEEDS:
                raise ValueError(f"unknown synthetic split {self.split!r}")
        elif not self.root or self.files is None:
            raise ValueError("'root' and 'files' are required for kind speed_list")
        else:
            # 'a.jpg' and './a.jpg' are one image: it would weigh twice in the ranges
            seen: dict[str, str] = {}
            for f in self.files:
                key = posixpath.normpath(f)
                if key in seen:
                    same = "more than once" if seen[key] == f else f"twice, as {seen[key]!r} and {f!r}"
                    raise ValueError(f"'files' lists {key!r} {same}")
                seen[key] = f
        return self

    @property
    def size(self) -> int:
        return int(self.n if self.kind == "synthetic" else len(self.files or []))

    def dataset(self, meta: CheckpointMeta):
        from murso_edge.data.geometry import Camera
        from murso_edge.data.sources import scene_of
        from murso_edge.data.synthetic import SyntheticDataset

        if self.kind == "synthetic":
            cam = Camera.speed().resized(meta.preprocessing.input_width, meta.preprocessing.input_height)
            seed = self.seed if self.seed is not None else SPLIT_SEEDS[self.split]
            return SyntheticDataset(seed, int(self.n or 0), cam, self.scene or scene_of(meta))
        from murso_edge.data.speed import SpeedDataset, Subset, normalised_name

        ds = SpeedDataset(Path(self.root or ""), self.split)
        # the label file holds each image once (SpeedDataset refuses two spellings of one file), so matching
        # normalised names maps each listed image to its one entry
        index = {normalised_name(name): i for i, (name, _, _) in enumerate(ds.entries)}
        missing = [f for f in self.files or [] if normalised_name(f) not in index]
        if missing:
            raise UserError(f"calibration file list: {missing[0]!r} is not in {ds.labels_path}")
        return Subset(ds, np.array([index[normalised_name(f)] for f in self.files or []], dtype=np.int64))


class PoseCalibrationReader(CalibrationDataReader):
    """Feeds calibration batches to onnxruntime's calibrators (``get_next`` -> {"image": batch} or None).

    ``progress`` counts the images read (:class:`murso_edge.progress.Progress`); None: one named ``calibrate``."""

    def __init__(self, data, pre: Preprocessing, batch_size: int = 16, progress: Progress | None = None) -> None:
        if batch_size < 1:
            raise UserError(f"calibration batch size {batch_size}: must be >= 1")
        self.data, self.pre, self.batch_size, self.progress = data, pre, batch_size, progress
        self.rewind()

    def rewind(self) -> None:
        self._start = 0

    def _report(self, done: int) -> None:
        if self.progress is None:
            self.progress = Progress("calibrate", len(self.data))
        self.progress.update(done - self._start)
        if done == len(self.data):
            self.progress.close()

    def batches(self):
        for start in range(0, len(self.data), self.batch_size):
            idx = range(start, min(len(self.data), start + self.batch_size))
            yield np.stack([to_input(self.data[i].image, self.pre) for i in idx])

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self._start >= len(self.data):
            return None
        end = min(len(self.data), self._start + self.batch_size)
        x = np.stack([to_input(self.data[i].image, self.pre) for i in range(self._start, end)])
        self._report(end)
        self._start = end
        return {"image": x}


def stratified_speed_list(root: Path, split: str, n: int, seed: int = 0) -> CalibrationSet:
    """Pick ``n`` labelled images spread evenly over distance: one random image from each of n distance quantiles."""
    from murso_edge.data.speed import SpeedDataset

    ds = SpeedDataset(root, split)
    if not ds.labelled:
        raise UserError(f"{ds.labels_path}: a stratified list needs labelled images")
    if not 0 < n <= min(len(ds), MAX_CALIBRATION_IMAGES):
        raise UserError(
            f"--n {n}: must be between 1 and {min(len(ds), MAX_CALIBRATION_IMAGES)} "
            f"(images in split {split!r}: {len(ds)}; a calibration set holds at most {MAX_CALIBRATION_IMAGES})"
        )
    dist = np.array([np.linalg.norm(t) for _, _, t in ds.entries])
    order = np.argsort(dist, kind="stable")
    rng = np.random.default_rng(seed)
    picks = [int(rng.choice(stratum)) for stratum in np.array_split(order, n)]
    files = [ds.entries[i][0] for i in sorted(picks)]
    return CalibrationSet(
        kind="speed_list",
        root=str(root),
        split=split,
        files=files,
        description=f"{n} images of {split} stratified by distance (seed {seed})",
    )


def write_calibration_set(cs: CalibrationSet, path: Path) -> None:
    with atomic_write(path) as f:
        yaml.safe_dump(cs.model_dump(exclude_none=True), f, sort_keys=False)
