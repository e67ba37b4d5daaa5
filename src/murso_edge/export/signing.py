"""Ed25519 key pairs and bundle signatures, on the signing host (the board only verifies: ``murso_edge.board``).

Why Ed25519 and not the HMAC-SHA256 of bundle format 1: with a symmetric key, every board that can check a
signature holds what it takes to forge one. Here the private key stays on the signing host and the boards get the
public key, which can only verify. What is signed is the bundle digest (the sha256 of the manifest's canonical
content, which lists the sha256 of every file), under a fixed context line; the manifest records
``signature: {algorithm: "ed25519", public_key_sha256, value}``. ``cryptography`` is needed only here and for
``run.py --trust`` (the ``sign`` extra).

Key files: the private key is PKCS#8 PEM, unencrypted, mode 0600 (protect it like an SSH key); ``KEY.pub`` is the
SubjectPublicKeyInfo PEM. Neither is ever written over an existing file.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any

from murso_edge.board import runtime as board
from murso_edge.errors import UserError
from murso_edge.io import atomic_write

MAX_KEY_FILE_BYTES = 64 << 10


def _crypto() -> Any:
    try:
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError:
        raise UserError(
            "Ed25519 signing needs the Python package 'cryptography': pip install 'murso-edge[sign]'"
        ) from None
    return ed25519


def public_key_path(key: Path | str) -> Path:
    """``KEY`` -> ``KEY.pub``: where :func:`keygen` writes the public half."""
    key = Path(key)
    return key.with_name(key.name + ".pub")


def _create_new(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` only if nothing is there, never half written: a temp file, fsynced, then hard-linked
    to its name (``link`` fails if the name exists, and is atomic); without hard links, an exclusive create."""
    tmp = path.parent / f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.murso-tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)  # the umask may only remove bits; 0600 must be exactly 0600
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise UserError(f"{path}: exists; a key file is never overwritten") from None
        except OSError:  # a file system without hard links (FAT): exclusive create, then write
            fd2 = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
            with os.fdopen(fd2, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
    finally:
        tmp.unlink(missing_ok=True)


def keygen(out: Path | str) -> tuple[Path, Path, str]:
    """Write a new Ed25519 private key to ``out`` (mode 0600) and its public key to ``out.pub``.

    Refuses before writing anything when either exists (a provisioned key is never replaced) or ``out`` has no
    folder. Returns both paths and the public key's sha256 (the ``public_key_sha256`` signatures record).
    """
    ed25519 = _crypto()
    from cryptography.hazmat.primitives import serialization

    out = Path(out)
    pub = public_key_path(out)
    for p in (out, pub):
        if os.path.lexists(p):
            raise UserError(f"{p}: exists; a key file is never overwritten (choose another --out)")
    if not out.parent.is_dir():
        raise UserError(f"{out}: folder {out.parent} does not exist")
    key = ed25519.Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    public_pem = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    _create_new(out, private_pem, 0o600)
    try:
        _create_new(pub, public_pem, 0o644)
    except BaseException:
        out.unlink(missing_ok=True)  # ours: created above, under a name that was free
        raise
    return out, pub, board.public_key_sha256(key.public_key())


def load_signing_key(path: Path | str) -> Any:
    """The Ed25519 private key in ``path``, checked before any work, so a bad key never costs a build."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: a folder, not a signing key file (pass the private key file, e.g. keys/release)")
    if not path.is_file():
        raise UserError(f"{path}: signing key not found (make one with 'murso-edge keygen --out {path}')")
    if path.stat().st_size > MAX_KEY_FILE_BYTES:
        raise UserError(f"{path}: {path.stat().st_size} bytes, not a signing key file")
    data = path.read_bytes()
    if b"PRIVATE KEY" not in data and b"PUBLIC KEY" in data:
        raise UserError(f"{path}: a public key; signing needs the private key (KEY, not KEY.pub)")
    ed25519 = _crypto()
    from cryptography.exceptions import UnsupportedAlgorithm
    from cryptography.hazmat.primitives import serialization

    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise UserError(f"{path}: an encrypted private key; murso-edge reads unencrypted PEM keys only") from None
    except (ValueError, UnsupportedAlgorithm):
        text = data.strip()
        legacy = len(text) >= 64 and all(c in b"0123456789abcdefABCDEF" for c in text)
        raise UserError(
            f"{path}: an HMAC key of the old 'run.py --new-key' (retired); make an Ed25519 key with "
            "'murso-edge keygen --out KEY'"
            if legacy
            else f"{path}: not an Ed25519 private key in PEM form (what 'murso-edge keygen --out KEY' writes)"
        ) from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise UserError(f"{path}: a {type(key).__name__.removeprefix('_')}, not an Ed25519 private key")
    return key


def signature_of(manifest: dict[str, Any], key: Any) -> dict[str, str]:
    """The ``signature`` block for a manifest (its digest is recomputed from its content, not taken from it)."""
    digest = board.bundle_digest(manifest)
    return {
        "algorithm": board.SIGNATURE_ALG,
        "public_key_sha256": board.public_key_sha256(key.public_key()),
        "value": key.sign(board.signed_message(digest)).hex(),
    }


def signed(manifest: dict[str, Any], key: Any) -> dict[str, Any]:
    """The manifest sealed (``bundle_digest``) and signed; any earlier signature is replaced."""
    sealed = board.seal_manifest(manifest)
    return {**sealed, "signature": signature_of(sealed, key)}


def manifest_text(manifest: dict[str, Any]) -> str:
    import json

    return json.dumps(manifest, indent=2, sort_keys=True) + "\n"


def sign_bundle(bundle: Path | str, key_path: Path | str) -> tuple[str, str]:
    """Sign (or re-sign, e.g. a bundle of the HMAC era) an existing bundle in place; returns (digest, key sha256).

    The key is read first; then every listed file is checked and an unlisted one refused, exactly as
    ``run.py --verify-only`` would, so that only what was verified gets signed. The manifest is replaced atomically.
    """
    key = load_signing_key(key_path)
    bundle = Path(bundle)
    try:
        manifest = board.verify_bundle(bundle, strict=True)
    except board.BundleError as exc:
        raise UserError(str(exc)) from None
    new = signed(manifest, key)
    with atomic_write(bundle / board.MANIFEST) as f:
        f.write(manifest_text(new))
    return new["bundle_digest"], new["signature"]["public_key_sha256"]
