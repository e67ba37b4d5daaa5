"""Readers for SPEED (2019) and SPEED+ (2021) folders, and the Kelvins submission CSV writer.

Labels are user input: every entry is validated when the split is opened, so a missing key, a non-unit or
non-finite (NaN/Inf) pose, a file name that is absolute or climbs out of the split's image folder, a duplicate or
a missing image file, or one image listed twice under two spellings, is reported once, as one line naming the file
and the entry, before any work starts. Images are checked when read: one whose header declares more pixels than
``board.runtime.MAX_IMAGE_PIXELS`` or a side under ``MIN_IMAGE_SIDE`` is refused before it is decoded; an empty,
truncated (JPEG without its end marker, PNG without IEND) or undecodable file is refused with its path.
"""

from __future__ import annotations

import csv
import json
import os
import posixpath
import re
import shutil
import stat
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from murso_edge.board.runtime import ImageError, ImageHeaderError, check_image_size, decode_image
from murso_edge.data.base import PoseSample
from murso_edge.data.geometry import Camera
from murso_edge.errors import BadDataError, UserError
from murso_edge.io import atomic_write, current_version, guard_output_file, note_input, staged_dir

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


def check_filename(name: Any, where: str) -> str:
    """A label's image name, confined to the split's image folder: relative, no '..', no drive, no NUL."""
    if not isinstance(name, str) or not name.strip():
        raise BadDataError(f"{where}: 'filename' must be a non-empty string, got {name!r}")
    parts = re.split(r"[\\/]", name)
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name) or ".." in parts or "\x00" in name:
        raise BadDataError(f"{where}: 'filename' {name!r} is absolute or leaves the image folder")
    return name


def normalised_name(name: str) -> str:
    """A label's file name as a path inside the image folder, so that 'a.jpg', './a.jpg' and 'x/../a.jpg' compare
    equal (backslashes are kept: on POSIX they are part of a file name)."""
    return posixpath.normpath(name)


def label_pose(e: dict[str, Any], where: str) -> tuple[np.ndarray, np.ndarray]:
    """(q, t) of one labelled entry: 4 and 3 finite numbers, q of unit norm, t in front of the camera.

    Finiteness is tested first and explicitly: ``abs(nan - 1) > tol`` is False, so a NaN passes a norm test.
    """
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
    for key, v in ((qk, q), (T_KEY, t)):
        if not np.isfinite(v).all():
            raise BadDataError(f"{where}: '{key}' is not finite ({v.tolist()})")
    if abs(np.linalg.norm(q) - 1.0) > UNIT_TOLERANCE:
        raise UserError(f"{where}: '{qk}' is not a unit quaternion (norm {np.linalg.norm(q):.6f})")
    if t[2] <= 0:
        raise UserError(f"{where}: '{T_KEY}' has z <= 0 (target behind the camera)")
    return q, t


def read_label_entries(path: Path) -> list:
    try:
        entries = json.loads(path.read_bytes().decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a JSON text file (binary or not UTF-8)") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON (line {exc.lineno})") from None
    except RecursionError:
        raise UserError(f"{path}: JSON nested too deeply") from None
    if not isinstance(entries, list) or not entries:
        raise UserError(f"{path}: expected a non-empty list of entries")
    return entries


def _parse_entries(
    path: Path, images: Path, labelled: bool | None
) -> list[tuple[str, np.ndarray | None, np.ndarray | None]]:
    entries = read_label_entries(path)
    if labelled is None:  # decide from the first entry: SPEED's test files carry filenames only
        labelled = isinstance(entries[0], dict) and any(k in entries[0] for k in (*Q_KEYS, T_KEY))
    out: list[tuple[str, np.ndarray | None, np.ndarray | None]] = []
    seen: dict[object, int] = {}  # normalised name or (device, inode) -> entry index
    for i, e in enumerate(entries):
        where = f"{path}: entry {i}"
        if not isinstance(e, dict) or "filename" not in e:
            raise UserError(f"{where}: missing key 'filename'")
        name = check_filename(e["filename"], where)
        where += f" ({name})"
        img = images / name
        try:
            st = img.stat()
        except OSError:
            st = None
        if st is None or not stat.S_ISREG(st.st_mode):
            raise UserError(f"{where}: image file not found: {img}")
        # one image under two spellings ('a.jpg', './a.jpg', a symlink, another case on a case-insensitive disk)
        # would count twice: compare the normalised name and the file itself (device and inode)
        for key in (normalised_name(name), (st.st_dev, st.st_ino)):
            if key in seen:
                j = seen[key]
                raise UserError(f"{where}: duplicate of entry {j} ({entries[j]['filename']!r}): the same image file")
            seen[key] = i
        q = t = None
        if labelled:
            q, t = label_pose(e, where)
        out.append((name, q, t))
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
        note_input(self.root)
        self.entries = _parse_entries(self.labels_path, self.image_dir, labelled)

    @property
    def labelled(self) -> bool:
        return self.entries[0][1] is not None

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> PoseSample:
        name, q, t = self.entries[index]
        path = self.image_dir / name
        try:
            check_image_size(path)  # before decoding: a small file can declare a huge image
            img = decode_image(path, grayscale=True)
        except (ImageError, ImageHeaderError) as exc:
            raise BadDataError(str(exc)) from None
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
    """Kelvins submission CSV: no header, ``filename, qw, qx, qy, qz, x, y, z`` per row (written atomically).

    A non-finite pose is refused (with the image named) rather than written as ``nan`` for a scorer to trip on.
    """
    path = guard_output_file(path)
    q, t = np.asarray(q, np.float64), np.asarray(t, np.float64)
    bad = ~(np.isfinite(q).all(axis=-1) & np.isfinite(t).all(axis=-1))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise BadDataError(
            f"{path}: the predicted pose of {names[i]} is not finite ({q[i].tolist()}, {t[i].tolist()}); "
            f"{int(bad.sum())} such images (NaN/Inf in the model's weights or input?)"
        )
    with atomic_write(path, newline="") as f:
        w = csv.writer(f)
        for n, qi, ti in zip(names, q, t):
            w.writerow([n, *(f"{v:.8f}" for v in qi), *(f"{v:.6f}" for v in ti)])


def _link_or_copy(src: str, dst: str) -> None:
    """Hard link (instant, no space) where possible: carried-over files are never written in place."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _carry_over(out: Path, stage: Path, split: str) -> None:
    """Copy the other splits of an existing synthetic folder into the stage, so adding a split keeps them."""
    current = current_version(out)
    if current is None:
        return
    skip = {current / "images" / split, current / f"{split}.json"}
    shutil.copytree(
        current,
        stage,
        symlinks=True,
        dirs_exist_ok=True,
        copy_function=_link_or_copy,
        ignore=lambda d, names: [n for n in names if Path(d) / n in skip],
    )


def write_speed_folder(
    out: Path | str, samples: Iterable, split: str = "train", quality: int = 95, ext: str = "jpg"
) -> Path:
    """Write samples as a SPEED-format folder (``<split>.json`` + ``images/<split>/``), readable by SpeedDataset.

    The folder is published atomically (``murso_edge.io.staged_dir``): an interrupted run leaves the previous
    folder or nothing, never half a split; the other splits of a folder this function wrote before are kept.
    ``ext="png"`` stores pixels losslessly, so a folder run through the board runtime sees exactly the images
    that the in-memory evaluation saw.
    """
    out = Path(out)
    check_filename(split, "split")
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == "jpg" else []
    with staged_dir(out, kind="dataset") as stage:
        _carry_over(out, stage, split)
        img_dir = stage / "images" / split
        img_dir.mkdir(parents=True, exist_ok=True)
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
        with atomic_write(stage / f"{split}.json") as f:
            json.dump(labels, f, indent=1)
    return out
