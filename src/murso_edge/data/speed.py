"""Readers for SPEED (2019) and SPEED+ (2021) folders, and the Kelvins submission CSV writer.

Labels are user input: every entry is validated when the split is opened, so a missing key, a non-unit quaternion
or a missing image file is reported once, as one line naming the file and the entry, before any work starts.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np

from murso_edge.data.base import PoseSample
from murso_edge.data.geometry import Camera
from murso_edge.errors import UserError
from murso_edge.io import atomic_write

SPEED_SPLITS = ("train", "test", "real", "real_test")
SPEEDPLUS_SPLITS = ("synthetic/train", "synthetic/validation", "lightbox/test", "sunlamp/test")
Q_KEYS = ("q_vbs2tango", "q_vbs2tango_true")
T_KEY = "r_Vo2To_vbs_true"
UNIT_TOLERANCE = 1e-3


def is_speedplus(root: Path) -> bool:
    return (root / "camera.json").is_file()


def _speedplus_camera(path: Path) -> Camera:
    try:
        c = json.loads(path.read_text())
        return Camera(
            int(c["Nu"]),
            int(c["Nv"]),
            float(c["fx"]),
            float(c["fy"]),
            float(c["ppx"]),
            float(c["ppy"]),
            tuple(float(v) for v in np.ravel(c.get("distCoeffs", []))),
        )
    except (KeyError, ValueError, TypeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: bad camera file ({exc.__class__.__name__}: {exc})") from None


def _split_paths(root: Path, split: str) -> tuple[Path, Path, Camera]:
    """(label json, image folder, camera) of a split, for either dataset layout."""
    if is_speedplus(root):
        if split not in SPEEDPLUS_SPLITS:
            raise UserError(f"{root}: unknown SPEED+ split {split!r} (expected one of {', '.join(SPEEDPLUS_SPLITS)})")
        domain, name = split.split("/")
        return root / domain / f"{name}.json", root / domain / "images", _speedplus_camera(root / "camera.json")
    if split not in SPEED_SPLITS:
        raise UserError(f"{root}: unknown SPEED split {split!r} (expected one of {', '.join(SPEED_SPLITS)})")
    return root / f"{split}.json", root / "images" / split, Camera.speed()


def _parse_entries(
    path: Path, images: Path, labelled: bool | None
) -> list[tuple[str, np.ndarray | None, np.ndarray | None]]:
    try:
        entries = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON (line {exc.lineno})") from None
    if not isinstance(entries, list) or not entries:
        raise UserError(f"{path}: expected a non-empty list of entries")
    if labelled is None:  # decide from the first entry: SPEED's test files carry filenames only
        labelled = isinstance(entries[0], dict) and any(k in entries[0] for k in (*Q_KEYS, T_KEY))
    out = []
    for i, e in enumerate(entries):
        where = f"{path}: entry {i}"
        if not isinstance(e, dict) or "filename" not in e:
            raise UserError(f"{where}: missing key 'filename'")
        where += f" ({e['filename']})"
        img = images / str(e["filename"])
        if not img.is_file():
            raise UserError(f"{where}: image file not found: {img}")
        q = t = None
        if labelled:
            qk = next((k for k in Q_KEYS if k in e), None)
            if qk is None:
                raise UserError(f"{where}: missing key '{Q_KEYS[0]}' (or '{Q_KEYS[1]}')")
            if T_KEY not in e:
                raise UserError(f"{where}: missing key '{T_KEY}'")
            try:
                q = np.asarray(e[qk], dtype=np.float64).reshape(4)
                t = np.asarray(e[T_KEY], dtype=np.float64).reshape(3)
            except (ValueError, TypeError):
                raise UserError(f"{where}: '{qk}' must be 4 numbers and '{T_KEY}' 3 numbers") from None
            if abs(np.linalg.norm(q) - 1.0) > UNIT_TOLERANCE:
                raise UserError(f"{where}: '{qk}' is not a unit quaternion (norm {np.linalg.norm(q):.6f})")
            if t[2] <= 0:
                raise UserError(f"{where}: '{T_KEY}' has z <= 0 (target behind the camera)")
        out.append((str(e["filename"]), q, t))
    return out


class SpeedDataset:
    """One split of a SPEED or SPEED+ folder (layout in speed-format.md); implements ``PoseDataset``."""

    def __init__(self, root: Path | str, split: str, labelled: bool | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise UserError(f"{self.root}: dataset folder not found")
        self.split = split
        self.labels_path, self.image_dir, self.camera = _split_paths(self.root, split)
        if not self.labels_path.is_file():
            raise UserError(f"{self.labels_path}: label file of split {split!r} not found")
        self.entries = _parse_entries(self.labels_path, self.image_dir, labelled)

    @property
    def labelled(self) -> bool:
        return self.entries[0][1] is not None

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> PoseSample:
        name, q, t = self.entries[index]
        path = self.image_dir / name
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise UserError(f"{path}: not a readable image")
        return PoseSample(name, img, q, t)


class Subset:
    """Indices into another dataset (a seeded split), same interface."""

    def __init__(self, base, indices: np.ndarray) -> None:
        self.base, self.indices, self.camera = base, np.asarray(indices), base.camera

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> PoseSample:
        return self.base[int(self.indices[index])]


def split_train_val(data, seed: int = 0, val_fraction: float = 0.15) -> tuple[Subset, Subset]:
    """The common seeded 85 % / 15 % split of SPEED's train.json (10200 / 1800 of 12000)."""
    perm = np.random.default_rng(seed).permutation(len(data))
    n_val = int(round(len(data) * val_fraction))
    return Subset(data, np.sort(perm[n_val:])), Subset(data, np.sort(perm[:n_val]))


def write_submission(path: Path | str, names: list[str], q: np.ndarray, t: np.ndarray) -> None:
    """Kelvins submission CSV: no header, ``filename, qw, qx, qy, qz, x, y, z`` per row (written atomically)."""
    with atomic_write(path, newline="") as f:
        w = csv.writer(f)
        for n, qi, ti in zip(names, q, t):
            w.writerow([n, *(f"{v:.8f}" for v in qi), *(f"{v:.6f}" for v in ti)])


def write_speed_folder(out: Path | str, samples, split: str = "train", quality: int = 95, ext: str = "jpg") -> Path:
    """Write samples as a SPEED-format folder (``<split>.json`` + ``images/<split>/``), readable by SpeedDataset.

    ``ext="png"`` stores pixels losslessly, so a folder run through the board runtime sees exactly the images
    that the in-memory evaluation saw.
    """
    out = Path(out)
    img_dir = out / "images" / split
    img_dir.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == "jpg" else []
    labels = []
    for s in samples:
        name = str(Path(s.name).with_suffix(f".{ext}"))
        ok, buf = cv2.imencode(f".{ext}", s.image, params)
        if not ok:
            raise RuntimeError(f"could not encode {name}")
        (img_dir / name).write_bytes(buf.tobytes())
        labels.append(
            {"filename": name, "q_vbs2tango": [float(v) for v in s.q], "r_Vo2To_vbs_true": [float(v) for v in s.t]}
        )
    with atomic_write(out / f"{split}.json") as f:
        json.dump(labels, f, indent=1)
    return out
