"""murso-edge board runtime: run a deploy bundle on a folder of images (numpy + onnxruntime + opencv only).

This file is self-contained on purpose: ``murso-edge export`` copies it into every bundle as ``run.py``, so the
board needs no torch and no murso-edge install. It

1. verifies every file of the bundle against the sha256 in ``manifest.json`` (a mismatch exits 2);
2. pre-processes each image exactly as ``preprocess.json`` says (the same function the toolkit trains with);
3. runs ``model.onnx``, whose graph already decodes the pose (softmax, Markley averaging by power iteration,
   position encoding), and writes the Kelvins submission CSV ``filename, qw, qx, qy, qz, x, y, z``;
4. optionally writes per-image wall times.

Usage on the board::

    python3 run.py --bundle . --images /data/speed/images/test --out submission.csv [--timing timing.csv]
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
EXIT_BAD_INPUT = 2


class BundleError(Exception):
    """A bundle or input problem, reported as one line and exit code 2."""


def preprocess(image: np.ndarray, width: int, height: int, mean, std) -> np.ndarray:
    """uint8 grayscale (H, W) or RGB (H, W, 3) image -> float32 (3, height, width), normalised.

    Resizing shrinks with area averaging (cv2.INTER_AREA) and enlarges bilinearly; grayscale is replicated to three
    channels; values are scaled to [0, 1] and normalised per channel.
    """
    import cv2

    if image.shape[:2] != (height, width):
        interp = cv2.INTER_AREA if image.shape[1] > width else cv2.INTER_LINEAR
        image = cv2.resize(image, (width, height), interpolation=interp)
    x = image.astype(np.float32) * (1.0 / 255.0)
    x = np.repeat(x[None], 3, axis=0) if x.ndim == 2 else np.ascontiguousarray(x.transpose(2, 0, 1))
    m = np.asarray(mean, np.float32)[:, None, None]
    s = np.asarray(std, np.float32)[:, None, None]
    return (x - m) / s


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_bundle(bundle: Path) -> dict:
    """Check every file listed in the manifest; returns the manifest."""
    man_path = bundle / "manifest.json"
    if not man_path.is_file():
        raise BundleError(f"{man_path}: manifest not found (not a murso-edge bundle?)")
    try:
        manifest = json.loads(man_path.read_text())
        files = manifest["files"]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise BundleError(f"{man_path}: malformed manifest") from None
    for name, entry in files.items():
        p = bundle / name
        if not p.is_file():
            raise BundleError(f"{p}: listed in the manifest but missing")
        if sha256_file(p) != entry.get("sha256"):
            raise BundleError(f"{p}: sha256 does not match the manifest (corrupted or tampered bundle)")
    return manifest


def list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise BundleError(f"{folder}: image folder not found")
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise BundleError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return images


def _atomic_csv(path: Path, rows: list[list]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w", newline="") as f:
        csv.writer(f).writerows(rows)
    os.replace(tmp, path)


def run(bundle: Path, images: Path, out: Path, timing: Path | None = None, threads: int | None = None) -> int:
    import cv2
    import onnxruntime as ort

    manifest = verify_bundle(bundle)
    pre = json.loads((bundle / "preprocess.json").read_text())
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    opts.log_severity_level = 3
    if manifest.get("graph", {}).get("pre_optimized"):
        # The bundle holds onnxruntime's already-fused, ISA-neutral graph: run exactly that graph, so an ARM core and
        # an x86 host execute the same kernels (and agree bit for bit on every int8 tensor).
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(
        str(bundle / manifest.get("model", "model.onnx")), opts, providers=["CPUExecutionProvider"]
    )
    in_name = sess.get_inputs()[0].name
    rows, times = [], []
    for p in list_images(images):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE if pre["grayscale_to_rgb"] else cv2.IMREAD_COLOR)
        if img is None:
            raise BundleError(f"{p}: not a readable image")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        t0 = time.perf_counter()
        x = preprocess(img, pre["input_width"], pre["input_height"], pre["mean"], pre["std"])[None]
        position, quaternion = sess.run(["position", "quaternion"], {in_name: x})
        dt = (time.perf_counter() - t0) * 1e3
        q, t = quaternion[0].astype(np.float64), position[0].astype(np.float64)
        rows.append([p.name, *(f"{v:.8f}" for v in q), *(f"{v:.6f}" for v in t)])
        times.append([p.name, f"{dt:.3f}"])
    _atomic_csv(out, rows)
    if timing is not None:
        _atomic_csv(timing, [["filename", "ms"], *times])
    ms = np.array([float(t[1]) for t in times])
    print(
        f"{len(rows)} images -> {out}; per image (preprocess + inference): median {np.median(ms):.2f} ms, "
        f"mean {ms.mean():.2f} ms"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Run a murso-edge deploy bundle on a folder of images.")
    ap.add_argument("--bundle", type=Path, default=Path(__file__).resolve().parent)
    ap.add_argument("--images", type=Path, required=True, help="folder of images")
    ap.add_argument("--out", type=Path, required=True, help="Kelvins submission CSV to write")
    ap.add_argument("--timing", type=Path, help="per-image timing CSV to write")
    ap.add_argument("--threads", type=int, help="onnxruntime intra-op threads")
    ap.add_argument("--verify-only", action="store_true", help="only check the manifest hashes")
    a = ap.parse_args(argv)
    try:
        if a.verify_only:
            verify_bundle(a.bundle)
            print(f"{a.bundle}: all files match the manifest")
            return 0
        return run(a.bundle, a.images, a.out, a.timing, a.threads)
    except BundleError as exc:
        print(f"run.py: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
