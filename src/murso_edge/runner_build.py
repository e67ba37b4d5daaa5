"""``murso-edge build-runner``: build ``murso-run``, the static board program (ncnn + ``runner/murso_run.cpp``).

Why a build step rather than a shipped binary: third-party code is never committed, so ncnn's source is fetched at
build time from the registry's sdist of ``ncnn`` (it holds the library's ``src/``), checked against the sha256
pinned here, and unpacked into ``build/ncnn-src`` (git-ignored). The sdist is fetched as a file (the registry's JSON
API names its URL) rather than with pip, which refuses it: its ``setup.py`` stamps today's date into the version.

Each architecture is one CMake build tree, ``build/runner-<arch>``, reused by later builds (a second build of the
same tree compiles nothing). The cross toolchain files are ``runner/toolchains/*.toolchain.cmake``: armv7 is the
Zynq-7000's Cortex-A9 (VFPv3 + NEON, no VFPv4), aarch64 the Zynq UltraScale+'s Cortex-A53 (ARMv8.0).

Our own patches of ncnn, ``runner/patches/*.patch`` (each says what it fixes), apply to the unpacked tree after the
sha256 check, in name order, with ``patch -p1``; the stamp beside the tree records the archive's hash and each patch's,
so an edited, added or removed patch re-unpacks the pristine source. They make the ARM builds compute the same
floats as the x86_64 build, the host's reference (docs/deploy.md section 3.5, "Cross-ISA parity").
:func:`runner_binary` is what the exporter calls to copy a built program into a bundle.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tarfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urljoin

from murso_edge.errors import UserError

NCNN_VERSION = "1.0.20261020"
NCNN_SDIST = f"ncnn-{NCNN_VERSION}.tar.gz"
NCNN_SDIST_SHA256 = "ad8cdd63e9755cfa8e23b9b6d9ce46156077d80298a89e7c3ba325ffccfca200"
NCNN_SDIST_BYTES = 5485264
REGISTRY_JSON = ("https://pypi.org/pypi/ncnn/{version}/json", "https://pypi.org/pypi/ncnn/json")
REPO_ROOT = Path(__file__).resolve().parents[2]
RUNNER_SOURCE = REPO_ROOT / "runner"
PATCH_DIR = RUNNER_SOURCE / "patches"
BUILD_ROOT = REPO_ROOT / "build"
PROGRAM = "murso-run"


@dataclass(frozen=True)
class Arch:
    """One target: its compilers, the Debian packages that provide them, and the toolchain file (None: native)."""

    name: str
    triplet: str
    cxx: str
    packages: str
    toolchain: str | None


ARCHES = {
    "armv7": Arch(
        "armv7",
        "arm-linux-gnueabihf",
        "arm-linux-gnueabihf-g++",
        "g++-arm-linux-gnueabihf libsodium-dev:armhf",
        "armv7-cortex-a9.toolchain.cmake",
    ),
    "aarch64": Arch(
        "aarch64",
        "aarch64-linux-gnu",
        "aarch64-linux-gnu-g++",
        "g++-aarch64-linux-gnu libsodium-dev:arm64",
        "aarch64-cortex-a53.toolchain.cmake",
    ),
    "x86_64": Arch("x86_64", "x86_64-linux-gnu", "g++", "g++ libsodium-dev", None),
}


def _arch(name: str) -> Arch:
    if name not in ARCHES:
        raise UserError(f"--arch {name!r}: must be one of {', '.join(ARCHES)}")
    return ARCHES[name]


def build_dir(arch: str, root: Path | None = None) -> Path:
    return (root or BUILD_ROOT) / f"runner-{_arch(arch).name}"


def runner_binary(arch: str, root: Path | None = None) -> Path | None:
    """The built ``murso-run`` for ``arch`` (``armv7``, ``aarch64``, ``x86_64``), or None if it was not built.

    The exporter copies this file into an ncnn bundle; build it first with ``murso-edge build-runner --arch ARCH``.
    """
    p = build_dir(arch, root) / PROGRAM
    return p if p.is_file() else None


def missing_tools(arch: str) -> list[str]:
    """What this host lacks to build for ``arch``, as one apt-able hint each (empty: ready)."""
    a = _arch(arch)
    missing = []
    if shutil.which("cmake") is None:
        missing.append("cmake (apt install cmake)")
    if shutil.which(a.cxx) is None:
        missing.append(f"{a.cxx} (apt install {a.packages.split()[0]})")
    if not Path("/usr/include/nlohmann/json.hpp").is_file():
        missing.append("nlohmann/json.hpp (apt install nlohmann-json3-dev)")
    if ncnn_patches() and shutil.which("patch") is None:
        missing.append("patch (apt install patch)")
    if not (Path("/usr/lib") / a.triplet / "libsodium.a").is_file():
        missing.append(f"libsodium.a for {a.triplet} (apt install {a.packages.split()[-1]})")
    return missing


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def ncnn_patches() -> list[Path]:
    """Our patches of ncnn's source (``runner/patches/*.patch``), in the order they apply."""
    return sorted(PATCH_DIR.glob("*.patch")) if PATCH_DIR.is_dir() else []


def source_stamp(patches: list[Path] | None = None) -> str:
    """What an unpacked tree must have been made from: the sdist's pinned sha256 and each applied patch's sha256."""
    patches = ncnn_patches() if patches is None else patches
    return json.dumps(
        {"sdist_sha256": NCNN_SDIST_SHA256, "patches": {p.name: _sha256(p) for p in patches}}, sort_keys=True
    )


def _sdist_url() -> str:
    """The sdist's URL from the registry's JSON API (relative URLs, as a mirror serves them, resolved)."""
    last: Exception | None = None
    for template in REGISTRY_JSON:
        api = template.format(version=NCNN_VERSION)
        try:
            with urllib.request.urlopen(api, timeout=60) as r:
                doc = json.load(r)
        except OSError as exc:  # urllib's HTTPError / URLError are OSErrors
            last = exc
            continue
        files = doc.get("urls") if "{version}" in template else doc.get("releases", {}).get(NCNN_VERSION)
        for f in files or []:
            if f.get("filename") == NCNN_SDIST:
                return urljoin(api, f["url"])
    raise UserError(f"the registry does not list {NCNN_SDIST} (ncnn's source) or cannot be reached: {last}")


def fetch_ncnn_source(cache: Path | None = None) -> Path:
    """ncnn's source tree, unpacked from the pinned sdist into ``cache`` (default ``build/ncnn-src``).

    The archive is kept beside the tree and re-checked on every call; a tree is only used if a stamp file says it was
    unpacked from the archive with the pinned hash and patched with exactly today's ``runner/patches`` (else it is
    unpacked again). Unpacking uses tarfile's ``data`` filter (no links out of the tree, no absolute paths, no device
    files).
    """
    cache = cache or BUILD_ROOT / "ncnn-src"
    cache.mkdir(parents=True, exist_ok=True)
    tree = cache / f"ncnn-{NCNN_VERSION}"
    stamp = cache / f"ncnn-{NCNN_VERSION}.unpacked"
    patches = ncnn_patches()
    want = source_stamp(patches)
    if tree.is_dir() and stamp.is_file() and stamp.read_text().strip() == want:
        return tree
    archive = cache / NCNN_SDIST
    if not archive.is_file() or _sha256(archive) != NCNN_SDIST_SHA256:
        url = _sdist_url()
        part = archive.with_suffix(".part")
        try:
            with urllib.request.urlopen(url, timeout=300) as r, part.open("wb") as f:
                shutil.copyfileobj(r, f)
        except OSError as exc:
            part.unlink(missing_ok=True)
            raise UserError(f"{url}: download failed ({exc})") from None
        got = _sha256(part)
        if got != NCNN_SDIST_SHA256:
            part.unlink()
            raise UserError(f"{url}: sha256 {got} is not the pinned {NCNN_SDIST_SHA256}; refusing ncnn's source")
        os.replace(part, archive)
    shutil.rmtree(tree, ignore_errors=True)
    stamp.unlink(missing_ok=True)
    with tarfile.open(archive, "r:gz") as tf:
        tf.extractall(cache, filter="data")
    if not (tree / "src" / "net.h").is_file():
        raise UserError(f"{archive}: does not unpack to ncnn-{NCNN_VERSION}/src (not ncnn's sdist?)")
    # the archive's own mtimes are older than objects a build tree may hold from a since-removed patch: stamp every
    # file with now, so that make recompiles from the source as it is
    for f in tree.rglob("*"):
        if f.is_file():
            os.utime(f)
    for p in patches:
        r = subprocess.run(
            ["patch", "-p1", "--forward", "--batch", "-d", str(tree), "-i", str(p)], capture_output=True, text=True
        )
        if r.returncode != 0:
            shutil.rmtree(tree, ignore_errors=True)  # never leave a half-patched tree behind
            why = (r.stdout + r.stderr).strip().splitlines()[-1:] or [""]
            raise UserError(f"{p}: does not apply to ncnn {NCNN_VERSION}'s source: {why[0][:200]}")
    stamp.write_text(want + "\n")
    return tree


def _run(cmd: list[str], log: Path) -> None:
    with log.open("a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        tail = log.read_text(errors="replace").strip().splitlines()[-1:] or [""]
        raise UserError(f"{cmd[0]} failed (exit {rc}); see {log}: {tail[0][:200]}")


def build_runner(arch: str, jobs: int | None = None, root: Path | None = None) -> tuple[Path, float]:
    """Configure and build ``murso-run`` for ``arch``; returns (the binary, seconds it took)."""
    a = _arch(arch)
    missing = missing_tools(arch)
    if missing:
        raise UserError(f"building murso-run for {arch} needs {'; '.join(missing)}")
    if not (RUNNER_SOURCE / "CMakeLists.txt").is_file():
        raise UserError(f"{RUNNER_SOURCE}: runner sources not found (build-runner needs a murso-edge source checkout)")
    t0 = time.perf_counter()
    root = (root or BUILD_ROOT).resolve()  # cmake resolves relative paths against its own folders, not ours
    src = fetch_ncnn_source(root / "ncnn-src")
    out = build_dir(arch, root)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "build.log"
    log.write_text("")
    configure = [
        "cmake",
        "-S",
        str(RUNNER_SOURCE),
        "-B",
        str(out),
        "-DCMAKE_BUILD_TYPE=Release",
        f"-DNCNN_SOURCE_DIR={src}",
        f"-DMURSO_ARCH={a.name}",
    ]
    if a.toolchain:
        configure.append(f"-DCMAKE_TOOLCHAIN_FILE={RUNNER_SOURCE / 'toolchains' / a.toolchain}")
    _run(configure, log)
    # what this tree is built from, beside the program: the pinned sdist and the patches applied to it
    (out / "ncnn-source.json").write_text(json.dumps(json.loads(source_stamp()), indent=2) + "\n")
    _run(["cmake", "--build", str(out), "--target", PROGRAM, "-j", str(jobs or os.cpu_count() or 1)], log)
    binary = runner_binary(arch, root)
    if binary is None:
        raise UserError(f"{out}: the build finished without {PROGRAM}; see {log}")
    return binary, time.perf_counter() - t0
