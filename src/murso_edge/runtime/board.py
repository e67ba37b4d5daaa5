"""murso-edge board runtime: run a deploy bundle on a folder of images (numpy + onnxruntime + opencv only).

This file is self-contained on purpose: ``murso-edge export`` copies it into every bundle as ``run.py``, so the
board needs no torch and no murso-edge install. It

1. checks ``manifest.json``: every listed file against its sha256 and size, the model it runs and
   ``preprocess.json`` among them (no file outside the list is ever read), and the manifest itself against its
   ``bundle_digest`` (sha256 of the manifest's canonical JSON without the digest and the signature). It prints the
   bundle digest: compare it with the one published with the bundle, or pin it with ``--digest``;
2. with ``--trust KEY``, requires a valid signature of that digest (HMAC-SHA256 with a provisioned key; see
   below), so that a bundle changed by someone who also rewrote the hashes is refused;
3. pre-processes each image exactly as ``preprocess.json`` says (the same function the toolkit trains with);
4. runs the model (the verified bytes, not a second read of the file), whose graph already decodes the pose, and
   writes the Kelvins submission CSV ``filename, qw, qx, qy, qz, x, y, z``; optionally per-image wall times.

What each check protects against: the hashes and the digest detect **corruption** (a bad copy, a flipped bit, a
truncated file); anyone who can edit the bundle can also rewrite its hashes and digest. Only the **signature**
detects **tampering**, and only if the key is secret and this ``run.py`` is itself a trusted copy (run the one
installed on the board, not the one inside an unchecked bundle). HMAC is symmetric: whoever holds the key can
sign, so provision it only to the signing host and the boards.

Every expected failure (a bad bundle, image, option or path, an interrupt) is one ``run.py: error: ...`` line on
stderr and exit code 2 (130 for Ctrl-C, 143 for SIGTERM); nothing half written is left.

Usage on the board::

    python3 run.py --bundle . --images /data/speed/images/test --out submission.csv [--timing timing.csv]
    python3 run.py --bundle . --verify-only [--trust board.key] [--digest sha256:...]

On the signing host::

    python3 run.py --new-key signing.key           # 32 random bytes, hex, mode 0600
    python3 run.py --bundle bundle --sign signing.key
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import hashlib
import hmac
import io
import json
import math
import os
import secrets
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
BUNDLE_FORMAT = "murso-edge-bundle"
SIGNATURE_ALG = "hmac-sha256"
SIGNATURE_CONTEXT = b"murso-edge bundle digest v1\n"
MIN_KEY_BYTES = 32
MAX_IMAGE_BYTES = 256 << 20
TMP_SUFFIX = ".murso-tmp"
UNSIGNED_FIELDS = ("bundle_digest", "signature")
PREPROCESS_FILE = "preprocess.json"
NEEDS = ("numpy", "onnxruntime", "opencv-python-headless")


class BundleError(Exception):
    """A bundle or input problem, reported as one line and exit code 2."""


class ImageError(ValueError):
    """An image file that cannot be what it claims: empty, truncated or undecodable."""


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that temp files are removed on the way out."""


# ------------------------------------------------------------------------------------------------ pre-processing


RESIZE_METHODS = ("area", "pil_bilinear")


@functools.lru_cache(maxsize=1)
def _pil_resize_fn():
    """Pillow-exact antialiased bilinear resize (pure numpy): the bundle's own copy when run from a bundle, else the
    toolkit's. Sibling first, so a board with murso-edge installed does not import torch."""
    try:
        from pil_resize import pil_resize  # type: ignore[import-not-found]
    except ImportError:
        from murso_edge.data.pil_resize import pil_resize
    return pil_resize


def preprocess(image: np.ndarray, width: int, height: int, mean, std, resize: str = "area") -> np.ndarray:
    """uint8 grayscale (H, W) or RGB (H, W, 3) image -> float32 (3, height, width), normalised.

    ``resize="area"`` (murso-edge's models): shrink with area averaging (cv2.INTER_AREA), enlarge bilinearly.
    ``resize="pil_bilinear"`` (the authors' checkpoints): Pillow's antialiased bilinear resize, bit-exact, then
    ``x / 255`` exactly as torchvision's ``ToTensor``. Grayscale is replicated to three channels after resizing
    (the same values, a third of the work); values are scaled to [0, 1] and normalised per channel.
    """
    if resize == "pil_bilinear":
        if image.shape[:2] != (height, width):
            image = _pil_resize_fn()(image, (width, height))
        x = image.astype(np.float32) / np.float32(255.0)
    else:
        import cv2

        if image.shape[:2] != (height, width):
            interp = cv2.INTER_AREA if image.shape[1] > width else cv2.INTER_LINEAR
            image = cv2.resize(image, (width, height), interpolation=interp)
        x = image.astype(np.float32) * (1.0 / 255.0)
    x = np.repeat(x[None], 3, axis=0) if x.ndim == 2 else np.ascontiguousarray(x.transpose(2, 0, 1))
    m = np.asarray(mean, np.float32)[:, None, None]
    s = np.asarray(std, np.float32)[:, None, None]
    return (x - m) / s


def _check_complete(data: bytes, path: Path) -> None:
    """Refuse a truncated JPEG or PNG: decoders fill the missing rows with grey and only warn.

    A JPEG must end with its EOI marker (FF D9; trailing padding of zero bytes is tolerated), a PNG with its IEND
    chunk. Other formats are left to the decoder, which returns nothing for a file it cannot read.
    """
    if data[:3] == b"\xff\xd8\xff":
        if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
            raise ImageError(f"{path}: truncated JPEG (no end-of-image marker)")
    elif data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-12:]:
        raise ImageError(f"{path}: truncated PNG (no IEND chunk)")


def decode_image(path: Path, grayscale: bool) -> np.ndarray:
    """Read and decode one image file, refusing empty, truncated and undecodable ones (ImageError names the file)."""
    import cv2

    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise ImageError(f"{path}: empty image file")
    if size > MAX_IMAGE_BYTES:
        raise ImageError(f"{path}: {size} bytes, more than the {MAX_IMAGE_BYTES} an image may have here")
    data = path.read_bytes()
    _check_complete(data, path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ImageError(f"{path}: not a readable image (the decoder could not read it)")
    return img


# ------------------------------------------------------------------------------------------------ hashes, manifest


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def canonical_manifest(manifest: dict[str, Any]) -> bytes:
    """The bytes the bundle digest is taken of: the manifest without digest and signature, keys sorted, compact."""
    body = {k: v for k, v in manifest.items() if k not in UNSIGNED_FIELDS}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def bundle_digest(manifest: dict[str, Any]) -> str:
    """``sha256:<hex>`` of :func:`canonical_manifest`: one value that stands for every byte of the bundle."""
    return "sha256:" + sha256_bytes(canonical_manifest(manifest))


def seal_manifest(manifest: dict[str, Any]) -> dict[str, Any]:
    """The manifest with its ``bundle_digest`` set (for the exporter to write); an old signature is dropped."""
    body = {k: v for k, v in manifest.items() if k not in UNSIGNED_FIELDS}
    return {**body, "bundle_digest": bundle_digest(body)}


def _plain_name(name: Any) -> bool:
    """A file name inside the bundle folder itself: no folders, no climbing out, not the manifest."""
    return (
        isinstance(name, str)
        and name not in ("", ".", "..", "manifest.json")
        and "/" not in name
        and "\\" not in name
        and "\x00" not in name
    )


def _check_entry(name: Any, entry: Any, man_path: Path) -> None:
    if not _plain_name(name):
        raise BundleError(f"{man_path}: file name {name!r} is not a plain file name inside the bundle")
    if not isinstance(entry, dict):
        raise BundleError(f"{man_path}: files[{name!r}] must be a mapping with 'sha256' and 'bytes'")
    digest = entry.get("sha256")
    if not (isinstance(digest, str) and len(digest) == 64 and all(c in "0123456789abcdef" for c in digest)):
        raise BundleError(f"{man_path}: files[{name!r}].sha256 is not a sha256 hex digest")
    size = entry.get("bytes")
    if size is not None and (not isinstance(size, int) or isinstance(size, bool) or size < 0):
        raise BundleError(f"{man_path}: files[{name!r}].bytes must be a non-negative integer")


def read_manifest(bundle: Path) -> dict[str, Any]:
    """Parse and check the manifest's structure and self-digest (not yet the files)."""
    man_path = bundle / "manifest.json"
    if not man_path.is_file():
        raise BundleError(f"{man_path}: manifest not found (not a murso-edge bundle?)")
    try:
        manifest = json.loads(man_path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise BundleError(f"{man_path}: malformed manifest (not JSON)") from None
    if not isinstance(manifest, dict):
        raise BundleError(f"{man_path}: malformed manifest (expected a JSON object)")
    if manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{man_path}: format {manifest.get('format')!r} is not {BUNDLE_FORMAT!r}")
    files = manifest.get("files")
    if not isinstance(files, dict) or not files:
        raise BundleError(f"{man_path}: 'files' lists nothing to verify (a manifest must hash the bundle's files)")
    for name, entry in files.items():
        _check_entry(name, entry, man_path)
    model = manifest.get("model", "model.onnx")
    for role, name in (("model", model), ("pre-processing", PREPROCESS_FILE)):
        if name not in files:
            raise BundleError(f"{man_path}: the {role} file {name!r} is not among the hashed files")
    recorded = manifest.get("bundle_digest")
    if recorded is not None and recorded != bundle_digest(manifest):
        raise BundleError(f"{man_path}: bundle_digest does not match the manifest's content (corrupted manifest)")
    return manifest


def read_verified(bundle: Path, manifest: dict[str, Any], name: str) -> bytes:
    """The bytes of one listed file, checked against the manifest: what is used is exactly what was hashed."""
    p = bundle / name
    if not p.is_file():
        raise BundleError(f"{p}: listed in the manifest but missing")
    data = p.read_bytes()
    entry = manifest["files"][name]
    if entry.get("bytes") is not None and len(data) != entry["bytes"]:
        raise BundleError(f"{p}: {len(data)} bytes, the manifest says {entry['bytes']} (corrupted or replaced file)")
    if sha256_bytes(data) != entry["sha256"]:
        raise BundleError(f"{p}: sha256 does not match the manifest (corrupted or replaced file)")
    return data


def verify_bundle(bundle: Path, key: bytes | None = None, expect_digest: str | None = None) -> dict[str, Any]:
    """Check the manifest, every listed file, and (with ``key``) the signature; returns the manifest."""
    manifest = read_manifest(bundle)
    for name in manifest["files"]:
        read_verified(bundle, manifest, name)
    digest = bundle_digest(manifest)
    if expect_digest is not None and expect_digest.removeprefix("sha256:") != digest.removeprefix("sha256:"):
        raise BundleError(f"{bundle}: bundle digest {digest} is not the expected {expect_digest}")
    if key is not None:
        check_signature(manifest, key, bundle / "manifest.json")
    return manifest


# ------------------------------------------------------------------------------------------------ signing


def key_id(key: bytes) -> str:
    """A public name for a key (not the key): the first 16 hex digits of its sha256."""
    return sha256_bytes(b"murso-edge key id\n" + key)[:16]


def read_key(path: Path) -> bytes:
    """A provisioned key file: 64+ hex digits (what ``--new-key`` writes) or 32+ raw bytes."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"{path}: key file not found")
    raw = path.read_bytes()
    text = raw.strip()
    try:
        key = bytes.fromhex(text.decode("ascii")) if len(text) >= 2 * MIN_KEY_BYTES else raw
    except (UnicodeDecodeError, ValueError):
        key = raw
    if len(key) < MIN_KEY_BYTES:
        raise BundleError(f"{path}: a key needs at least {MIN_KEY_BYTES} bytes (or {2 * MIN_KEY_BYTES} hex digits)")
    return key


def signature_of(digest: str, key: bytes) -> str:
    return hmac.new(key, SIGNATURE_CONTEXT + digest.encode(), hashlib.sha256).hexdigest()


def check_signature(manifest: dict[str, Any], key: bytes, man_path: Path) -> None:
    """Refuse an unsigned bundle, one signed with another key, and one whose signature does not match."""
    sig = manifest.get("signature")
    if sig is None:
        raise BundleError(f"{man_path}: the bundle is not signed, and --trust requires a signed bundle")
    if not isinstance(sig, dict) or sig.get("alg") != SIGNATURE_ALG or not isinstance(sig.get("value"), str):
        raise BundleError(f"{man_path}: unsupported or malformed signature (expected alg {SIGNATURE_ALG!r})")
    if sig.get("key_id") != key_id(key):
        raise BundleError(f"{man_path}: signed with key {sig.get('key_id')!r}, not with the trusted key {key_id(key)}")
    if not hmac.compare_digest(sig["value"], signature_of(bundle_digest(manifest), key)):
        raise BundleError(f"{man_path}: signature does not match the bundle digest (tampered bundle)")


def sign_manifest(manifest_path: Path | str, key_path: Path | str) -> str:
    """Seal and sign a bundle's manifest in place (atomically), after checking every file; returns the digest."""
    manifest_path = Path(manifest_path)
    manifest = seal_manifest(verify_bundle(manifest_path.parent))
    key = read_key(Path(key_path))
    digest = manifest["bundle_digest"]
    manifest["signature"] = {"alg": SIGNATURE_ALG, "key_id": key_id(key), "value": signature_of(digest, key)}
    _atomic_write_bytes(manifest_path, (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    return digest


def new_key(path: Path) -> str:
    """Write a fresh random key (hex, mode 0600), never over an existing file; returns its key id."""
    key = secrets.token_bytes(MIN_KEY_BYTES)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise BundleError(f"{path}: exists; a key is never overwritten") from None
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key_id(key)


# ------------------------------------------------------------------------------------------------ outputs


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    """Temp file beside ``path`` (``.NAME.PID-RANDOM.murso-tmp``), renamed over it; removed on any failure."""
    tmp = path.parent / f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}{TMP_SUFFIX}"
    mask = os.umask(0)
    os.umask(mask)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 & ~mask)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _csv_bytes(rows: list[list]) -> bytes:
    buf = io.StringIO(newline="")
    csv.writer(buf).writerows(rows)
    return buf.getvalue().encode()


def check_output(path: Path, forbidden: list[Path], what: str) -> None:
    """An output file may not be a folder, one of the input images, or a bundle file."""
    if path.is_dir():
        raise BundleError(f"{path}: {what} is an existing folder; give a file name")
    real = Path(os.path.realpath(path))
    for p in forbidden:
        if real == Path(os.path.realpath(p)):
            raise BundleError(f"{path}: {what} would overwrite the input {p}; choose another file")
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise BundleError(f"{path}: {parent} is not a folder")


# ------------------------------------------------------------------------------------------------ running


def list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise BundleError(f"{folder}: image folder not found")
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not images:
        raise BundleError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return images


def _finite_numbers(v: Any, n: int) -> bool:
    return (
        isinstance(v, list)
        and len(v) == n
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    )


def read_preprocess(data: bytes, where: Path) -> dict[str, Any]:
    """Parse and check ``preprocess.json`` (already verified against the manifest)."""
    try:
        pre = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise BundleError(f"{where}: malformed pre-processing file (not JSON)") from None
    if not isinstance(pre, dict):
        raise BundleError(f"{where}: malformed pre-processing file (expected a JSON object)")
    for k in ("input_width", "input_height"):
        v = pre.get(k)
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 16384:
            raise BundleError(f"{where}: '{k}' must be an integer between 1 and 16384, got {v!r}")
    if not isinstance(pre.get("grayscale_to_rgb"), bool):
        raise BundleError(f"{where}: 'grayscale_to_rgb' must be true or false")
    for k in ("mean", "std"):
        if not _finite_numbers(pre.get(k), 3):
            raise BundleError(f"{where}: '{k}' must be three finite numbers, got {pre.get(k)!r}")
    if any(s <= 0 for s in pre["std"]):
        raise BundleError(f"{where}: every 'std' value must be > 0")
    if pre.get("resize_method", "area") not in RESIZE_METHODS:
        raise BundleError(f"{where}: 'resize_method' must be one of {RESIZE_METHODS}, got {pre.get('resize_method')!r}")
    return pre


def open_session(bundle: Path, manifest: dict[str, Any], threads: int | None):
    """An onnxruntime session over the verified model bytes; a model onnxruntime cannot load is a bundle error."""
    import onnxruntime as ort

    name = manifest.get("model", "model.onnx")
    data = read_verified(bundle, manifest, name)
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    opts.log_severity_level = 3
    if isinstance(manifest.get("graph"), dict) and manifest["graph"].get("pre_optimized"):
        # The bundle holds onnxruntime's already-fused, ISA-neutral graph: run exactly that graph, so an ARM core and
        # an x86 host execute the same kernels (and agree bit for bit on every int8 tensor).
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    try:
        sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime's load errors have no common public base class
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise BundleError(
            f"{bundle / name}: onnxruntime cannot load the model ({type(exc).__name__}: {first})"
        ) from None
    outputs = {o.name for o in sess.get_outputs()}
    if not {"position", "quaternion"} <= outputs or not sess.get_inputs():
        raise BundleError(f"{bundle / name}: the model has no 'position' and 'quaternion' outputs")
    return sess


def _predict(sess, in_name: str, x: np.ndarray, path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        position, quaternion = sess.run(["position", "quaternion"], {in_name: x})
    except Exception as exc:  # noqa: BLE001 - a shape or type mismatch between bundle files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise BundleError(f"{path}: inference failed ({type(exc).__name__}: {first})") from None
    q, t = np.asarray(quaternion[0], np.float64), np.asarray(position[0], np.float64)
    if q.shape != (4,) or t.shape != (3,) or not (np.isfinite(q).all() and np.isfinite(t).all()):
        raise BundleError(f"{path}: the model produced a non-finite or malformed pose ({q.tolist()}, {t.tolist()})")
    return q, t


def _image_input(p: Path, pre: dict[str, Any]) -> np.ndarray:
    import cv2

    try:
        img = decode_image(p, pre["grayscale_to_rgb"])
    except ImageError as exc:
        raise BundleError(str(exc)) from None
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return preprocess(
        img, pre["input_width"], pre["input_height"], pre["mean"], pre["std"], pre.get("resize_method", "area")
    )[None]


def run(
    bundle: Path,
    images: Path,
    out: Path,
    timing: Path | None = None,
    threads: int | None = None,
    key: bytes | None = None,
    expect_digest: str | None = None,
) -> int:
    manifest = verify_bundle(bundle, key, expect_digest)
    print(f"bundle digest: {bundle_digest(manifest)} ({'signature valid' if key else 'not signature-checked'})")
    files = list_images(images)
    forbidden = [*files, *(bundle / n for n in manifest["files"]), bundle / "manifest.json"]
    for path, what in ((out, "--out"), (timing, "--timing")):
        if path is not None:
            check_output(path, forbidden, what)
    if timing is not None and Path(os.path.realpath(timing)) == Path(os.path.realpath(out)):
        raise BundleError(f"{timing}: --timing and --out name the same file")
    pre = read_preprocess(read_verified(bundle, manifest, PREPROCESS_FILE), bundle / PREPROCESS_FILE)
    sess = open_session(bundle, manifest, threads)
    in_name = sess.get_inputs()[0].name
    rows, times = [], []
    for p in files:
        t0 = time.perf_counter()
        q, t = _predict(sess, in_name, _image_input(p, pre), p)
        dt = (time.perf_counter() - t0) * 1e3
        rows.append([p.name, *(f"{v:.8f}" for v in q), *(f"{v:.6f}" for v in t)])
        times.append([p.name, f"{dt:.3f}"])
    out.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(out, _csv_bytes(rows))
    if timing is not None:
        timing.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write_bytes(timing, _csv_bytes([["filename", "ms"], *times]))
    ms = np.array([float(t[1]) for t in times])
    print(
        f"{len(rows)} images -> {out}; per image (preprocess + inference): median {np.median(ms):.2f} ms, "
        f"mean {ms.mean():.2f} ms"
    )
    return 0


# ------------------------------------------------------------------------------------------------ command line


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        """One line, like every other failure (argparse would print the usage first)."""
        print(f"run.py: error: {message} (see --help)", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(description="Run a murso-edge deploy bundle on a folder of images.")
    ap.add_argument("--bundle", type=Path, default=Path(__file__).resolve().parent)
    ap.add_argument("--images", type=Path, help="folder of images")
    ap.add_argument("--out", type=Path, help="Kelvins submission CSV to write")
    ap.add_argument("--timing", type=Path, help="per-image timing CSV to write")
    ap.add_argument("--threads", type=int, help="onnxruntime intra-op threads")
    ap.add_argument("--verify-only", action="store_true", help="only check the manifest, files and signature")
    ap.add_argument("--trust", type=Path, metavar="KEY", help="require a valid signature by this key file")
    ap.add_argument("--digest", metavar="SHA256", help="require this bundle digest (as printed by a trusted run)")
    ap.add_argument("--sign", type=Path, metavar="KEY", help="sign the bundle's manifest with this key file")
    ap.add_argument("--new-key", type=Path, metavar="PATH", help="write a new random signing key")
    return ap


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    def handler(signum: int, _frame: Any) -> None:
        raise _Terminated(signum)

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _dispatch(a: argparse.Namespace) -> int:
    if a.new_key is not None:
        print(f"{a.new_key}: new key, id {new_key(a.new_key)} (keep it secret; provision it to the boards)")
        return 0
    if a.sign is not None:
        print(f"{a.bundle}: signed, bundle digest {sign_manifest(a.bundle / 'manifest.json', a.sign)}")
        return 0
    if a.threads is not None and a.threads < 1:
        raise BundleError(f"--threads {a.threads}: must be >= 1")
    key = read_key(a.trust) if a.trust is not None else None
    if a.verify_only:
        man = verify_bundle(a.bundle, key, a.digest)
        signed = "signature valid" if key else "hashes only: detects corruption, not tampering (use --trust KEY)"
        print(f"{a.bundle}: all {len(man['files'])} files match the manifest; bundle digest {bundle_digest(man)}")
        print(f"{a.bundle}: {signed}")
        return 0
    if a.images is None or a.out is None:
        raise BundleError("--images and --out are required (or use --verify-only)")
    return run(a.bundle, a.images, a.out, a.timing, a.threads, key, a.digest)


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    try:
        with _sigterm_as_interrupt():
            return _dispatch(a)
    except BundleError as exc:
        print(f"run.py: error: {exc}", file=sys.stderr)
    except ModuleNotFoundError as exc:
        print(
            f"run.py: error: Python package {exc.name!r} is not installed (needs {', '.join(NEEDS)})", file=sys.stderr
        )
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename is not None else ""
        print(f"run.py: error: {where}{exc.strerror or exc}", file=sys.stderr)
    except _Terminated:
        print("run.py: interrupted (SIGTERM)", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("run.py: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
