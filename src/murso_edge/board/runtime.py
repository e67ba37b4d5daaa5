"""murso-edge board runtime: run a deploy bundle on a folder of images (numpy + onnxruntime + opencv only).

This file is self-contained on purpose: ``murso-edge export`` copies it into every bundle as ``run.py``, so the
board needs no torch and no murso-edge install; it imports nothing from murso_edge (the package
``murso_edge.board`` is a leaf, and a test holds it to that). It

1. isolates its imports before any other statement: Python puts the script's folder first on ``sys.path``, so a
   ``numpy.py`` or ``cv2.py`` dropped next to ``run.py`` would be imported instead of the real package (what
   ``python -P`` does, done here so that the plain ``python run.py`` is safe too). Code a bundle carries
   (``pil_resize.py``) is executed from its verified bytes, never imported from the bundle folder;
2. checks ``manifest.json``: every listed file against its sha256 and size, the model it runs and
   ``preprocess.json`` among them, and the manifest itself against its ``bundle_digest`` (sha256 of the manifest's
   canonical JSON without the digest and the signature). It prints the bundle digest: compare it with the one
   published with the bundle, or pin it with ``--digest``. With ``--trust`` or ``--verify-only`` a file or folder
   in the bundle that the manifest does not list is refused by name (nothing runs beside the signed files);
3. with ``--trust KEY.pub``, requires a valid Ed25519 signature of that digest by the matching private key
   (``murso-edge keygen`` makes the pair, ``murso-edge export --sign-key`` or ``murso-edge sign`` signs); the board
   holds only the public key, which cannot sign. ``cryptography`` is imported only then;
4. bounds each image by its header before decoding it (JPEG, PNG or BMP, at most ``MAX_IMAGE_PIXELS``, each side
   at least ``MIN_IMAGE_SIDE``: the toolkit's own limits, this file is where they live), then pre-processes it
   exactly as ``preprocess.json`` says (the same function the toolkit trains with);
5. runs the model (the verified bytes, not a second read of the file), whose graph already decodes the pose, and
   writes the Kelvins submission CSV ``filename, qw, qx, qy, qz, x, y, z``; optionally per-image wall times. An
   output never replaces a file the run reads or trusts (the key, the manifest, any bundle file, an image, this
   script), compared after resolving links and ``..`` and by inode, and is never written into the bundle folder.

What each check protects against: the hashes and the digest detect **corruption** (a bad copy, a flipped bit, a
truncated file) of the listed files; anyone who can edit the bundle can also rewrite them. The **signature**
establishes **origin** (the holder of the private key made this manifest, so a changed file or a rewritten hash is
refused), but only if this ``run.py`` is itself a trusted copy: run the one installed on the board
(``python3 -I /opt/murso/run.py --bundle B --trust KEY.pub ...``), not the one inside an unchecked bundle. The
**unlisted-file refusal** catches code dropped beside the signed files; the **import isolation** keeps such a file
from hijacking even an unsigned run.

Every expected failure (a bad bundle, image, option or path, an interrupt) is one ``run.py: error: ...`` line on
stderr and exit code 2 (130 for Ctrl-C, 143 for SIGTERM); nothing half written is left.

Usage on the board::

    python3 -I /opt/murso/run.py --bundle /opt/murso/bundle --trust /etc/murso/board.pub \\
        --images /data/speed/images/test --out submission.csv [--timing timing.csv]
    python3 -I /opt/murso/run.py --bundle /opt/murso/bundle --verify-only [--trust board.pub] [--digest sha256:...]
"""

# ruff: noqa: E402 - the isolation below must run before every other import, including the standard library's

import sys

if __name__ == "__main__":
    # Unless -P / -I already did it, sys.path[0] is this script's folder (or '' under -c): drop it before the
    # first import that searches sys.path. Only ``sys`` (built in) has been touched so far.
    if sys.path and not (sys.flags.isolated or getattr(sys.flags, "safe_path", False)):
        del sys.path[0]

import os

if __name__ == "__main__":
    _HERE = os.path.dirname(os.path.realpath(__file__))
    sys.path[:] = [p for p in sys.path if os.path.realpath(p or os.curdir) != _HERE]  # also via PYTHONPATH or cwd
    sys.dont_write_bytecode = True  # nothing imported here may leave a __pycache__ beside the signed files

import argparse
import contextlib
import csv
import hashlib
import io
import json
import math
import secrets
import signal
import struct
import time
import types
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
BUNDLE_FORMAT = "murso-edge-bundle"
# 1: HMAC-SHA256 signatures (retired: whoever could verify could sign); 2: Ed25519 signatures
BUNDLE_FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
SIGNATURE_ALG = "ed25519"
LEGACY_SIGNATURE_ALG = "hmac-sha256"
SIGNATURE_CONTEXT = b"murso-edge bundle digest, ed25519 v2\n"
MAX_KEY_FILE_BYTES = 64 << 10
MAX_IMAGE_BYTES = 256 << 20
TMP_SUFFIX = ".murso-tmp"
UNSIGNED_FIELDS = ("bundle_digest", "signature")
MANIFEST = "manifest.json"
PREPROCESS_FILE = "preprocess.json"
PIL_RESIZE_FILE = "pil_resize.py"
NEEDS = ("numpy", "onnxruntime", "opencv-python-headless")
RESIGN_HINT = (
    "re-sign it with an Ed25519 key: 'murso-edge keygen --out KEY' once, then 'murso-edge sign --bundle BUNDLE "
    "--key KEY' (or 'murso-edge export ... --sign-key KEY'), and give the board KEY.pub"
)


class BundleError(Exception):
    """A bundle or input problem, reported as one line and exit code 2."""


class ImageError(ValueError):
    """An image file that cannot be what it claims (empty, truncated, undecodable) or is outside the size limits."""


class ImageHeaderError(ImageError):
    """The header is missing, malformed, or declares an image outside the limits (message names the file)."""


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that temp files are removed on the way out."""


# ------------------------------------------------------------------------------------------------ pre-processing


RESIZE_METHODS = ("area", "pil_bilinear")
Resize = Callable[[np.ndarray, tuple[int, int]], np.ndarray]


def preprocess(
    image: np.ndarray, width: int, height: int, mean, std, resize: str = "area", pil_resize: Resize | None = None
) -> np.ndarray:
    """uint8 grayscale (H, W) or RGB (H, W, 3) image -> float32 (3, height, width), normalised.

    ``resize="area"`` (murso-edge's models): shrink with area averaging (cv2.INTER_AREA), enlarge bilinearly.
    ``resize="pil_bilinear"`` (the authors' checkpoints): Pillow's antialiased bilinear resize, bit-exact, then
    ``x / 255`` exactly as torchvision's ``ToTensor``; ``pil_resize`` is that function (the toolkit passes
    ``murso_edge.data.pil_resize.pil_resize``, the board the bundle's verified copy of it: this package may not
    import the toolkit). Grayscale is replicated to three channels after resizing (the same values, a third of the
    work); values are scaled to [0, 1] and normalised per channel.
    """
    if resize == "pil_bilinear":
        if image.shape[:2] != (height, width):
            if pil_resize is None:
                raise ValueError("resize 'pil_bilinear' needs the pil_resize function")
            image = pil_resize(image, (width, height))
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


# ------------------------------------------------------------------------------------------------ image bounds
#
# A file's size says nothing about its pixels: a 389 KB PNG of one colour decodes to 20000 x 20000 (400 MB grey,
# 1.2 GB as colour) and was scored. The decoder allocates the whole frame before it can fail, so the bound is
# checked on the header: PNG's IHDR, JPEG's SOF segment, BMP's info header. Those three are the formats read
# (SPEED and SPEED+ are JPEG; ``murso-edge synth`` writes JPEG or PNG); any other file is refused, because its size
# could not be checked first. The toolkit reads its data sets through these same functions (docs/data.md):
#
# - at most ``MAX_IMAGE_PIXELS`` = 4096 x 4096 = 16.8 M pixels, 7.3x a 1920 x 1200 SPEED frame (50 MB decoded as
#   colour); a SPEED+ or SPEED frame, or anything a camera of that class takes, fits.
# - each side at least ``MIN_IMAGE_SIDE`` = 16 pixels, the smallest side the renderer draws: the 0.74 m body spans
#   13 % of the width at SPEED's median 9 m (0.74 / 9 x 3003 px of 1920), 2 pixels of a 16-pixel side and less
#   further out, so a smaller image (a 1 x 1 placeholder, a thumbnail) cannot show the target, and scaling it up to
#   the network input would only score an invented pose.

MAX_IMAGE_PIXELS = 4096 * 4096
MIN_IMAGE_SIDE = 16
FORMATS = ("JPEG", "PNG", "BMP")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers: C0-CF except DHT (C4), JPG (C8) and DAC (CC), which share the range
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# markers without a length field: TEM, RST0-7, SOI (EOI ends the scan for us)
_STANDALONE = frozenset([0x01, *range(0xD0, 0xD9)])


def _read(f: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise ImageHeaderError(f"{path}: truncated {what}")
    return data


def _jpeg_size(f: BinaryIO, path: Path) -> tuple[int, int]:
    """Walk the marker segments after SOI up to the first SOF, skipping each by its length (no pixel data read)."""
    while True:
        byte = _read(f, 1, path, "JPEG header (no frame header before the end of the file)")
        if byte != b"\xff":
            raise ImageHeaderError(f"{path}: malformed JPEG header (expected a marker, got byte {byte.hex()})")
        marker = byte[0]
        while marker == 0xFF:  # fill bytes before a marker
            marker = _read(f, 1, path, "JPEG header")[0]
        if marker in _STANDALONE:
            continue
        if marker in (0xD9, 0xDA):  # EOI or start of scan before any frame header
            raise ImageHeaderError(f"{path}: malformed JPEG (no frame header before the image data)")
        (length,) = struct.unpack(">H", _read(f, 2, path, "JPEG segment"))
        if length < 2:
            raise ImageHeaderError(f"{path}: malformed JPEG segment length {length}")
        if marker in _SOF:
            _precision, height, width = struct.unpack(">BHH", _read(f, 5, path, "JPEG frame header"))
            if height == 0:  # the height would come later in a DNL segment: nothing decodes those here
                raise ImageHeaderError(f"{path}: JPEG frame header without a height (DNL) is not supported")
            return width, height
        f.seek(length - 2, 1)


def _header_size(f: BinaryIO, path: Path) -> tuple[str, int, int]:
    """(format, width, height) from the start of an open file or buffer; ``path`` only names it in errors."""
    head = f.read(26)
    if not head:
        raise ImageHeaderError(f"{path}: empty image file")
    if head[:3] == b"\xff\xd8\xff":
        f.seek(2)
        return ("JPEG", *_jpeg_size(f, path))
    if head[:8] == _PNG_SIGNATURE:
        if len(head) < 24 or head[12:16] != b"IHDR":
            raise ImageHeaderError(f"{path}: malformed PNG (no IHDR chunk first)")
        width, height = struct.unpack(">II", head[16:24])
        return "PNG", width, height
    if head[:2] == b"BM" and len(head) >= 26:
        (dib,) = struct.unpack("<I", head[14:18])
        if dib == 12:  # BITMAPCOREHEADER: 16-bit sizes
            width, height = struct.unpack("<HH", head[18:22])
        elif dib >= 40:
            width, height = struct.unpack("<ii", head[18:26])
        else:
            raise ImageHeaderError(f"{path}: malformed BMP (info header of {dib} bytes)")
        return "BMP", abs(width), abs(height)  # a negative height is a top-down bitmap
    raise ImageHeaderError(f"{path}: not a readable image (not a {', '.join(FORMATS[:-1])} or {FORMATS[-1]} file)")


def image_size(path: Path | str) -> tuple[str, int, int]:
    """(format, width, height) from the header of a JPEG, PNG or BMP file, reading a few hundred bytes at most
    (plus seeks over JPEG metadata segments). Raises :class:`ImageHeaderError` for anything else."""
    path = Path(path)
    with path.open("rb") as f:
        return _header_size(f, path)


def _within_limits(fmt: str, width: int, height: int, path: Path, max_pixels: int, min_side: int) -> tuple[int, int]:
    """(width, height) if within the limits; :class:`ImageHeaderError` naming the file and the limit if not."""
    if width * height > max_pixels:
        raise ImageHeaderError(
            f"{path}: {fmt} image of {width} x {height} = {width * height} pixels, more than the {max_pixels} "
            "an image may have (it would be decoded in full before anything could refuse it)"
        )
    if min(width, height) < min_side:
        raise ImageHeaderError(
            f"{path}: {fmt} image of {width} x {height} pixels, a side below the minimum of {min_side} "
            "(too small to show the target)"
        )
    return width, height


def check_image_size(
    path: Path | str, max_pixels: int = MAX_IMAGE_PIXELS, min_side: int = MIN_IMAGE_SIDE
) -> tuple[int, int]:
    """(width, height) of the image at ``path`` if it is within the limits; :class:`ImageHeaderError` if not."""
    path = Path(path)
    return _within_limits(*image_size(path), path, max_pixels, min_side)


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
    """Read and decode one image file, refusing empty, truncated and undecodable ones, and one whose header is
    outside the limits (:class:`ImageError` names the file). The header checked is that of the bytes decoded, so a
    file replaced between the check and the read cannot slip past it."""
    import cv2

    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise ImageError(f"{path}: empty image file")
    if size > MAX_IMAGE_BYTES:
        raise ImageError(f"{path}: {size} bytes, more than the {MAX_IMAGE_BYTES} an image may have here")
    data = path.read_bytes()
    _check_complete(data, path)
    _within_limits(*_header_size(io.BytesIO(data), path), path, MAX_IMAGE_PIXELS, MIN_IMAGE_SIDE)  # before decoding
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
        and name not in ("", ".", "..", MANIFEST)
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
    man_path = bundle / MANIFEST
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
    version = manifest.get("format_version", 1)
    if version not in READABLE_FORMAT_VERSIONS or isinstance(version, bool):
        raise BundleError(
            f"{man_path}: format_version {version!r} is not one this run.py reads ({READABLE_FORMAT_VERSIONS}); "
            "use the run.py of the murso-edge that exported it"
        )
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


def unlisted_entries(bundle: Path, manifest: dict[str, Any]) -> list[str]:
    """Names in the bundle folder that the manifest does not list: files, folders (``__pycache__`` too), links.

    This runtime never writes into the bundle (its outputs may not go there, it imports nothing from there and
    keeps Python from writing byte code), so anything unlisted came from elsewhere and is refused, not skipped.
    """
    listed = set(manifest["files"]) | {MANIFEST}
    return sorted(e.name for e in bundle.iterdir() if e.name not in listed)


def verify_bundle(
    bundle: Path,
    key: Any | None = None,
    expect_digest: str | None = None,
    strict: bool = False,
) -> dict[str, Any]:
    """Check the manifest, every listed file, with ``strict`` that nothing else is there, and (with ``key``, an
    Ed25519 public key from :func:`read_public_key`) the signature; returns the manifest."""
    manifest = read_manifest(bundle)
    if strict or key is not None:
        extra = unlisted_entries(bundle, manifest)
        if extra:
            raise BundleError(
                f"{bundle}: {', '.join(extra)}: not listed in the manifest (dropped into the bundle after it was "
                "made); refusing to run beside unlisted files: remove them or re-export"
            )
    for name in manifest["files"]:
        read_verified(bundle, manifest, name)
    digest = bundle_digest(manifest)
    if expect_digest is not None and expect_digest.removeprefix("sha256:") != digest.removeprefix("sha256:"):
        raise BundleError(f"{bundle}: bundle digest {digest} is not the expected {expect_digest}")
    if key is not None:
        check_signature(manifest, key, bundle / MANIFEST)
    return manifest


def load_bundle_module(bundle: Path, manifest: dict[str, Any], name: str) -> types.ModuleType:
    """Execute a Python file the bundle carries from its verified bytes, as a private module.

    Never an import from the bundle folder: what runs is exactly what was hashed (and, under ``--trust``, signed),
    and the folder never joins ``sys.path``.
    """
    data = read_verified(bundle, manifest, name)
    mod = types.ModuleType(f"_murso_bundle_{name.removesuffix('.py')}")
    mod.__file__ = str(bundle / name)
    code = compile(data, str(bundle / name), "exec", dont_inherit=True)
    sys.modules[mod.__name__] = mod
    try:
        exec(code, mod.__dict__)  # noqa: S102 - verified bytes of the bundle, the point of this function
    except Exception as exc:  # noqa: BLE001 - a broken file inside a bundle whose hash matched
        sys.modules.pop(mod.__name__, None)
        raise BundleError(f"{bundle / name}: cannot be loaded ({type(exc).__name__}: {exc})") from None
    return mod


# ------------------------------------------------------------------------------------------------ signatures


def _ed25519() -> Any:
    """``cryptography``'s Ed25519 module, imported only when a signature is checked (a board may not have it)."""
    try:
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError:
        raise BundleError(
            "--trust needs the Python package 'cryptography' to check Ed25519 signatures "
            "(pip install cryptography); nothing was run"
        ) from None
    return ed25519


def signed_message(digest: str) -> bytes:
    """What is signed: a fixed context line (no other murso-edge signature can be replayed as this) and the digest."""
    return SIGNATURE_CONTEXT + digest.encode("ascii")


def raw_public_key(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def public_key_sha256(key: Any) -> str:
    """The public name of a key pair: sha256 (hex) of the 32 raw bytes of its Ed25519 public key."""
    return sha256_bytes(raw_public_key(key))


def read_public_key(path: Path) -> Any:
    """An Ed25519 public key file (PEM, as ``murso-edge keygen`` writes ``KEY.pub``), checked before anything runs."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"{path}: public key file not found")
    if path.stat().st_size > MAX_KEY_FILE_BYTES:
        raise BundleError(f"{path}: {path.stat().st_size} bytes, not a public key file")
    data = path.read_bytes()
    if b"PRIVATE KEY" in data:
        raise BundleError(
            f"{path}: a private key; the board needs only the public key (KEY.pub from murso-edge keygen), "
            "and the private key should stay on the signing host"
        )
    ed25519 = _ed25519()
    from cryptography.exceptions import UnsupportedAlgorithm
    from cryptography.hazmat.primitives import serialization

    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError, UnsupportedAlgorithm):
        raise BundleError(
            f"{path}: not an Ed25519 public key in PEM form (what 'murso-edge keygen --out KEY' writes as KEY.pub); "
            "an HMAC key from the old 'run.py --new-key' is no longer accepted"
        ) from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise BundleError(f"{path}: a {type(key).__name__.removeprefix('_')}, not an Ed25519 public key")
    return key


def check_signature(manifest: dict[str, Any], key: Any, man_path: Path) -> None:
    """Refuse an unsigned bundle, one signed with HMAC (retired) or by another key, and a mismatched signature."""
    sig = manifest.get("signature")
    if sig is None:
        raise BundleError(f"{man_path}: the bundle is not signed, and --trust requires a signed bundle")
    if isinstance(sig, dict) and sig.get("alg") == LEGACY_SIGNATURE_ALG:
        raise BundleError(f"{man_path}: signed with HMAC-SHA256, which this run.py no longer trusts; {RESIGN_HINT}")
    fields = ("algorithm", "public_key_sha256", "value")
    if (
        not isinstance(sig, dict)
        or sig.get("algorithm") != SIGNATURE_ALG
        or not all(isinstance(sig.get(k), str) for k in fields)
    ):
        raise BundleError(
            f"{man_path}: unsupported or malformed signature (expected {{algorithm: {SIGNATURE_ALG!r}, "
            "public_key_sha256, value}})"
        )
    mine = public_key_sha256(key)
    if sig["public_key_sha256"] != mine:
        raise BundleError(
            f"{man_path}: signed with key {sig['public_key_sha256'][:16]}..., not with the trusted key {mine[:16]}..."
        )
    try:
        value = bytes.fromhex(sig["value"])
    except ValueError:
        value = b""
    from cryptography.exceptions import InvalidSignature

    try:
        if len(value) != 64:
            raise InvalidSignature
        key.verify(value, signed_message(bundle_digest(manifest)))
    except InvalidSignature:
        raise BundleError(f"{man_path}: signature does not match the bundle digest (tampered bundle)") from None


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


def _file_id(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def check_outputs(outputs: dict[str, Path | None], inputs: Iterable[tuple[str, Path]], bundle: Path) -> None:
    """Refuse an output that would replace a file this run reads or trusts, land in the bundle, or repeat another.

    Compared after resolving links and ``..`` (``os.path.realpath``) and by device and inode (a hard link to the
    key is the key). Outside the toolkit, so this is its own small copy of ``murso_edge.io``'s rule.
    """
    by_path: dict[str, str] = {}
    by_id: dict[tuple[int, int], str] = {}
    for role, p in inputs:
        by_path.setdefault(os.path.realpath(p), f"{role} {p}")
        fid = _file_id(p)
        if fid is not None:
            by_id.setdefault(fid, f"{role} {p}")
    named = {what: Path(path) for what, path in outputs.items() if path is not None}
    for what, path in named.items():
        hit = by_path.get(os.path.realpath(path)) or by_id.get(_file_id(path) or (-1, -1))
        if hit is not None:
            raise BundleError(f"{path}: {what} would overwrite the input {hit}; choose another file")
    bundle_real = os.path.realpath(bundle)
    seen: dict[str, str] = {}
    for what, path in named.items():
        real = os.path.realpath(path)
        if real in seen:
            raise BundleError(f"{path}: {what} and {seen[real]} name the same file")
        seen[real] = what
        if path.is_dir():
            raise BundleError(f"{path}: {what} is an existing folder; give a file name")
        if real.startswith(bundle_real + os.sep):
            raise BundleError(
                f"{path}: {what} lies inside the bundle folder, where an unlisted file makes a later --trust run "
                "refuse the bundle; write it elsewhere"
            )
        if path.parent.exists() and not path.parent.is_dir():
            raise BundleError(f"{path}: {path.parent} is not a folder")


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
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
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


def _resize_fn(bundle: Path, manifest: dict[str, Any], pre: dict[str, Any]) -> Resize | None:
    """The bundle's own Pillow-exact resize for ``pil_bilinear`` models, from its verified bytes."""
    if pre.get("resize_method", "area") != "pil_bilinear":
        return None
    if PIL_RESIZE_FILE not in manifest["files"]:
        raise BundleError(
            f"{bundle / PREPROCESS_FILE}: resize_method 'pil_bilinear' needs {PIL_RESIZE_FILE}, "
            "which the manifest does not list"
        )
    fn = getattr(load_bundle_module(bundle, manifest, PIL_RESIZE_FILE), "pil_resize", None)
    if not callable(fn):
        raise BundleError(f"{bundle / PIL_RESIZE_FILE}: defines no pil_resize function")
    return fn


def open_session(bundle: Path, manifest: dict[str, Any], threads: int | None):
    """An onnxruntime session over the verified model bytes; a model onnxruntime cannot load is a bundle error."""
    import onnxruntime as ort

    backend = manifest.get("backend", "onnxruntime")  # bundles before the key existed are onnxruntime ones
    if backend != "onnxruntime":
        runner = manifest.get("runtime", "its runner")
        raise BundleError(f"{bundle}: a {backend!r} bundle: run it with {runner}, not run.py")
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


def _image_input(p: Path, pre: dict[str, Any], resize_fn: Resize | None) -> np.ndarray:
    import cv2

    try:
        img = decode_image(p, pre["grayscale_to_rgb"])
    except ImageError as exc:
        raise BundleError(str(exc)) from None
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    w, h, resize = pre["input_width"], pre["input_height"], pre.get("resize_method", "area")
    return preprocess(img, w, h, pre["mean"], pre["std"], resize, resize_fn)[None]


def run(
    bundle: Path,
    images: Path,
    out: Path,
    timing: Path | None = None,
    threads: int | None = None,
    key: Any | None = None,
    expect_digest: str | None = None,
    trusted_key_file: Path | None = None,
) -> int:
    manifest = verify_bundle(bundle, key, expect_digest, strict=key is not None)
    print(f"bundle digest: {bundle_digest(manifest)} ({'signature valid' if key else 'not signature-checked'})")
    files = list_images(images)
    inputs = [
        *(("bundle file", bundle / n) for n in manifest["files"]),
        ("bundle manifest", bundle / MANIFEST),
        ("script (this run.py)", Path(os.path.abspath(__file__))),
        *((("trusted key", trusted_key_file),) if trusted_key_file is not None else ()),
        *(("image", p) for p in files),
    ]
    check_outputs({"--out": out, "--timing": timing}, inputs, bundle)
    pre = read_preprocess(read_verified(bundle, manifest, PREPROCESS_FILE), bundle / PREPROCESS_FILE)
    resize_fn = _resize_fn(bundle, manifest, pre)
    sess = open_session(bundle, manifest, threads)
    in_name = sess.get_inputs()[0].name
    rows, times = [], []
    for p in files:
        t0 = time.perf_counter()
        q, t = _predict(sess, in_name, _image_input(p, pre, resize_fn), p)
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
    ap.add_argument("--trust", type=Path, metavar="KEY.pub", help="require a valid signature by this public key")
    ap.add_argument("--digest", metavar="SHA256", help="require this bundle digest (as printed by a trusted run)")
    # the HMAC-era signing options: signing moved to the host (murso-edge keygen / sign), the board only verifies
    ap.add_argument("--sign", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--new-key", type=Path, help=argparse.SUPPRESS)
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
    if a.sign is not None or a.new_key is not None:
        raise BundleError(
            "run.py no longer signs or makes keys (a board holds only a public key): on the signing host use "
            "'murso-edge keygen --out KEY' and 'murso-edge sign --bundle BUNDLE --key KEY'"
        )
    if a.threads is not None and a.threads < 1:
        raise BundleError(f"--threads {a.threads}: must be >= 1")
    key = read_public_key(a.trust) if a.trust is not None else None
    if a.verify_only:
        man = verify_bundle(a.bundle, key, a.digest, strict=True)
        signed = "signature valid" if key else "hashes only: detects corruption, not tampering (use --trust KEY.pub)"
        print(f"{a.bundle}: all {len(man['files'])} files match the manifest, no others; digest {bundle_digest(man)}")
        print(f"{a.bundle}: {signed}")
        return 0
    if a.images is None or a.out is None:
        raise BundleError("--images and --out are required (or use --verify-only)")
    return run(a.bundle, a.images, a.out, a.timing, a.threads, key, a.digest, a.trust)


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
