"""murso-run, the static C++ board program (runner/murso_run.cpp), against independent Python references.

Every test here is ``slow``: the x86_64 program is built once per machine into ``build/runner-x86_64`` (a session
fixture, under a file lock so that xdist workers share one build; a later session compiles nothing) and each test
runs it as a subprocess. They skip, with the reason, where cmake, g++, the headers, libsodium.a or ncnn's source
(network or the ``build/ncnn-src`` cache) are missing; the armv7 test also where the cross compiler or qemu is.

References: the pose CSV is compared with the same ncnn model run through the ``ncnn`` Python wheel on run.py's own
pre-processing (``board.runtime.decode_image`` + ``preprocess``) and a numpy decoding (softmax, ``np.linalg.eigh``);
the Pillow-exact resize with ``data/pil_resize.py``; the area resize with ``cv2.resize`` as run.py calls it.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from murso_edge import runner_build
from murso_edge.board import runtime as board
from murso_edge.data.pil_resize import pil_resize
from murso_edge.errors import UserError

pytestmark = pytest.mark.slow

REFERENCE_MODEL = Path(__file__).resolve().parents[1] / "models" / "reference-8bins.pt"
NCNN_OPTIONS = {
    "use_fp16_packed": False,
    "use_fp16_storage": False,
    "use_fp16_arithmetic": False,
    "use_bf16_storage": False,
    "use_int8_inference": True,
}


@contextlib.contextmanager
def _locked(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def built_runner(arch: str) -> Path:
    """The program for ``arch``, built (or found up to date) under a lock; skips with the reason if it cannot be."""
    missing = runner_build.missing_tools(arch)
    if missing:
        pytest.skip(f"cannot build murso-run for {arch}: needs {'; '.join(missing)}")
    with _locked(runner_build.BUILD_ROOT / f".runner-{arch}.lock"):
        try:
            binary, _seconds = runner_build.build_runner(arch, jobs=2)
        except UserError as exc:
            if "registry" in str(exc) or "download" in str(exc):
                pytest.skip(f"ncnn's source is neither cached in build/ncnn-src nor downloadable: {exc}")
            raise
    return binary


@pytest.fixture(scope="session")
def runner_x86() -> Path:
    return built_runner("x86_64")


def write_bundle(folder: Path, files: dict[str, bytes], extra_manifest: dict | None = None) -> Path:
    """An ncnn bundle in the layout of docs/deploy.md ('ncnn bundle layout'), sealed as the exporter seals it."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    manifest = {
        "format": board.BUNDLE_FORMAT,
        "format_version": board.BUNDLE_FORMAT_VERSION,
        "backend": "ncnn",
        "arch": "x86_64",
        "model": "model.ncnn.param",
        "weights": "model.ncnn.bin",
        "backend_config": "ncnn.json",
        "runtime": "murso-run",
        "precision": "fp32",
        "files": {n: {"bytes": len(d), "sha256": board.sha256_bytes(d)} for n, d in sorted(files.items())},
        "model_card": {"esa": 0.1234, "note": "caf\u00e9 \u2192 ascii-escaped in the digest", "tiny": 1e-07},
        **(extra_manifest or {}),
    }
    (folder / board.MANIFEST).write_text(json.dumps(board.seal_manifest(manifest), indent=2, sort_keys=True) + "\n")
    return folder


def reseal(bundle: Path, name: str, data: bytes) -> None:
    """Replace one file and re-hash it, as someone who can edit the bundle could (the hashes then match again)."""
    (bundle / name).write_bytes(data)
    man = json.loads((bundle / board.MANIFEST).read_text())
    man["files"][name] = {"bytes": len(data), "sha256": board.sha256_bytes(data)}
    (bundle / board.MANIFEST).write_text(json.dumps(board.seal_manifest(man), indent=2, sort_keys=True))


@pytest.fixture(scope="session")
def fp32_bundle(tmp_path_factory) -> Path:
    """The shipped 8-bin model converted with pnnx (fp32), bundled with the files the exporter writes."""
    pnnx = pytest.importorskip("pnnx")
    import torch

    from murso_edge.model.checkpoint import load_checkpoint

    model, meta = load_checkpoint(REFERENCE_MODEL)
    model.eval()
    pre = meta.preprocessing
    work = tmp_path_factory.mktemp("pnnx")
    torch.manual_seed(0)
    pnnx.export(model, str(work / "m.pt"), torch.rand(1, 3, pre.input_height, pre.input_width))
    bins = meta.model.orientation_bins()
    files = {
        "model.ncnn.param": (work / "m.ncnn.param").read_bytes(),
        "model.ncnn.bin": (work / "m.ncnn.bin").read_bytes(),
        "ncnn.json": json.dumps(
            {
                "format": "murso-edge-ncnn",
                "format_version": 1,
                "param": "model.ncnn.param",
                "bin": "model.ncnn.bin",
                "precision": "fp32",
                "input": {"blob": "in0", "shape_chw": [3, pre.input_height, pre.input_width]},
                "outputs": {
                    "position": {"blob": "out0", "length": 3},
                    "orientation": {"blob": "out1", "length": bins.count},
                },
                "options": NCNN_OPTIONS,
            }
        ).encode(),
        "preprocess.json": json.dumps(
            {
                "input_width": pre.input_width,
                "input_height": pre.input_height,
                "grayscale_to_rgb": pre.grayscale_to_rgb,
                "mean": list(pre.mean),
                "std": list(pre.std),
                "resize_method": pre.resize,
            }
        ).encode(),
        "decoding.json": json.dumps(
            {
                "in_graph": False,
                "bins": meta.model.bins,
                "position_encoding": meta.model.position_encoding,
                "bin_quaternions": np.round(bins.quaternions, 9).tolist(),
            }
        ).encode(),
    }
    return write_bundle(tmp_path_factory.mktemp("bundle") / "B", files)


@pytest.fixture(scope="session")
def images(tmp_path_factory) -> Path:
    """Eight rendered PNG frames at 400x250: a non-integer shrink to 192x120 (OpenCV's general area resize)."""
    out = tmp_path_factory.mktemp("synth")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "murso_edge.cli.main",
            "synth",
            "--out",
            str(out),
            "--n",
            "8",
            "--size",
            "400x250",
            "--split",
            "test",
            "--ext",
            "png",
        ],
        check=True,
        capture_output=True,
    )
    return out / "images" / "test"


def _reference_poses(bundle: Path, folder: Path) -> dict[str, np.ndarray]:
    """run.py's pre-processing, the ncnn wheel with the bundle's options, numpy's decoding: one row per image."""
    ncnn = pytest.importorskip("ncnn")
    cfg = json.loads((bundle / "ncnn.json").read_text())
    pre = board.read_preprocess((bundle / "preprocess.json").read_bytes(), bundle / "preprocess.json")
    dec = json.loads((bundle / "decoding.json").read_text())
    h = np.asarray(dec["bin_quaternions"], np.float64)
    net = ncnn.Net()
    for k, v in cfg["options"].items():
        setattr(net.opt, k, v)
    net.opt.num_threads = 1
    net.opt.use_packing_layout = False  # as murso-run on x86: ncnn's packed x86 int8 kernels use an approximate 1/x
    assert net.load_param(str(bundle / "model.ncnn.param")) == 0
    assert net.load_model(str(bundle / "model.ncnn.bin")) == 0
    rows = {}
    for p in board.list_images(folder):
        img = board.decode_image(p, pre["grayscale_to_rgb"])
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        x = board.preprocess(
            img, pre["input_width"], pre["input_height"], pre["mean"], pre["std"], pre["resize_method"]
        )
        ex = net.create_extractor()
        ex.input(cfg["input"]["blob"], ncnn.Mat(np.ascontiguousarray(x)))
        _, pos = ex.extract(cfg["outputs"]["position"]["blob"])
        _, ori = ex.extract(cfg["outputs"]["orientation"]["blob"])
        pos, logits = np.asarray(pos, np.float64).ravel(), np.asarray(ori, np.float64).ravel()
        w = np.exp(logits - logits.max())
        w /= w.sum()
        m = (w[:, None, None] * h[:, :, None] * h[:, None, :]).sum(0)
        q = np.linalg.eigh(m)[1][:, -1]
        q = -q if q[0] < 0 else q
        if dec["position_encoding"] == "uv_logz":
            z = np.exp(np.clip(pos[2], -5, 6))
            pos = np.array([pos[0] * z, pos[1] * z, z])
        rows[p.name] = np.concatenate([q, pos])
    return rows


def _run(runner: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(runner), *args], capture_output=True, text=True, timeout=300)


def test_csv_matches_the_python_ncnn_reference(runner_x86, fp32_bundle, images, tmp_path):
    out = tmp_path / "sub.csv"
    r = _run(runner_x86, "--bundle", str(fp32_bundle), "--images", str(images), "--out", str(out), "--threads", "1")
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    raw = out.read_bytes()
    assert raw.endswith(b"\r\n") and b"filename" not in raw  # csv.writer's line ends, no header: run.py's file
    rows = list(csv.reader(raw.decode().splitlines()))
    assert [r[0] for r in rows] == sorted(p.name for p in images.iterdir())
    for row in rows:  # run.py's formatting: 8 decimals for q, 6 for t
        assert all(len(v.split(".")[1]) == 8 for v in row[1:5]) and all(len(v.split(".")[1]) == 6 for v in row[5:])
    ref = _reference_poses(fp32_bundle, images)
    got = {row[0]: np.array([float(v) for v in row[1:]]) for row in rows}
    diff = max(np.abs(got[k] - ref[k]).max() for k in ref)
    assert diff < 1e-4, f"largest pose component difference {diff:.2e}"
    # the poses are real ones (a constant output would pass a parity test too)
    assert np.ptp(np.stack(list(got.values()))[:, :4], axis=0).max() > 0.05


@pytest.mark.parametrize(
    ("src", "dst"),
    [
        ((1920, 1200), (240, 384)),
        ((37, 23), (17, 11)),
        ((401, 250), (192, 120)),
        ((50, 31), (97, 64)),
        ((640, 17), (64, 40)),
    ],
)
@pytest.mark.parametrize("channels", [1, 3])
def test_pil_bilinear_is_bit_exact(runner_x86, tmp_path, src, dst, channels):
    rng = np.random.default_rng(src[0] * 7 + channels)
    shape = (src[1], src[0]) if channels == 1 else (src[1], src[0], 3)
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    if channels == 3:
        img[..., 0] = np.minimum(255, img[..., 0] // 2 + np.arange(src[0], dtype=np.uint8)[None, :] // 2)  # structure
    path = tmp_path / "in.png"
    cv2.imwrite(str(path), img if channels == 1 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    out = tmp_path / "out.raw"
    r = _run(
        runner_x86,
        "--dump-resize",
        "pil_bilinear",
        "gray" if channels == 1 else "rgb",
        *map(str, dst),
        str(path),
        str(out),
    )
    assert r.returncode == 0, r.stderr
    got = np.frombuffer(out.read_bytes(), np.uint8).reshape(pil_resize(img, dst).shape)
    np.testing.assert_array_equal(got, pil_resize(img, dst))


@pytest.mark.parametrize(
    ("src", "dst"),
    [((1920, 1200), (192, 120)), ((400, 250), (192, 120)), ((384, 240), (192, 120)), ((37, 23), (17, 11))],
)
@pytest.mark.parametrize("channels", [1, 3])
def test_area_resize_matches_opencv(runner_x86, tmp_path, src, dst, channels):
    """Shrinking, as run.py resizes murso-edge's inputs: cv2.INTER_AREA (integer and non-integer factors)."""
    rng = np.random.default_rng(src[1] + channels)
    shape = (src[1], src[0]) if channels == 1 else (src[1], src[0], 3)
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    path = tmp_path / "in.png"
    cv2.imwrite(str(path), img if channels == 1 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR))  # murso-run reads RGB
    out = tmp_path / "out.raw"
    r = _run(
        runner_x86, "--dump-resize", "area", "gray" if channels == 1 else "rgb", *map(str, dst), str(path), str(out)
    )
    assert r.returncode == 0, r.stderr
    want = cv2.resize(img, dst, interpolation=cv2.INTER_AREA)
    got = np.frombuffer(out.read_bytes(), np.uint8).reshape(want.shape)
    np.testing.assert_array_equal(got, want)


def _refused(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("murso-run: error: "), r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.fixture()
def bundle_copy(fp32_bundle, tmp_path) -> Path:
    return Path(shutil.copytree(fp32_bundle, tmp_path / "B"))


def test_refusals_are_one_line_and_exit_2(runner_x86, bundle_copy, images, tmp_path):
    b, out = bundle_copy, tmp_path / "o.csv"

    def run(bundle=b, imgs=images, o=out, *extra):
        return _run(runner_x86, "--bundle", str(bundle), "--images", str(imgs), "--out", str(o), *extra)

    empty = tmp_path / "empty"
    empty.mkdir()
    _refused(run(imgs=empty), "no images")
    _refused(run(o=images / sorted(p.name for p in images.iterdir())[0]), "would overwrite the input image")
    _refused(run(o=b / "manifest.json"), "would overwrite the input bundle manifest")
    (tmp_path / "afile").write_text("x")
    _refused(run(o=tmp_path / "afile" / "o.csv"), "afile is not a folder")
    notimg = tmp_path / "notimg"
    notimg.mkdir()
    (notimg / "a.png").write_text("not a picture\n")
    _refused(run(imgs=notimg), "a.png", "not a readable image")
    trunc = tmp_path / "trunc"
    trunc.mkdir()
    first = sorted(images.iterdir())[0]
    (trunc / "t.png").write_bytes(first.read_bytes()[:-100])
    _refused(run(imgs=trunc), "truncated PNG")
    _refused(
        _run(runner_x86, "--bundle", str(b), "--images", str(images), "--out", str(out), "--threads", "0"), "--threads"
    )
    assert not out.exists()

    # an edited file, a missing one, an unlisted one, a rewritten manifest
    weights = (b / "model.ncnn.bin").read_bytes()
    (b / "model.ncnn.bin").write_bytes(weights[:100] + bytes([weights[100] ^ 1]) + weights[101:])
    _refused(run(), "model.ncnn.bin", "sha256 does not match")
    (b / "model.ncnn.bin").write_bytes(weights)
    (b / "extra.py").write_text("print('hi')\n")
    _refused(run(), "extra.py", "not listed")
    (b / "extra.py").unlink()
    (b / "decoding.json").rename(tmp_path / "decoding.json")
    _refused(run(), "decoding.json", "missing")
    (tmp_path / "decoding.json").rename(b / "decoding.json")
    man = json.loads((b / "manifest.json").read_text())
    man["precision"] = "int8"
    (b / "manifest.json").write_text(json.dumps(man))
    _refused(run(), "bundle_digest does not match")
    assert not out.exists()


@pytest.mark.parametrize(
    ("name", "field", "value", "needle"),
    [
        ("preprocess.json", "std", [0.2, -1.0, 0.2], "'std' value must be > 0"),
        ("preprocess.json", "input_width", 0, "'input_width' must be an integer"),
        ("preprocess.json", "mean", [0.1, "x", 0.2], "'mean' must be three finite numbers"),
        ("preprocess.json", "resize_method", "cubic", "'resize_method' must be one of"),
        ("decoding.json", "bin_quaternions", [[1.0, 0.0, 0.0, 0.0]], "one quaternion per orientation output"),
        ("decoding.json", "position_encoding", "polar", "'position_encoding' must be"),
        (
            "ncnn.json",
            "outputs",
            {"position": {"blob": "nope", "length": 3}, "orientation": {"blob": "out1", "length": 512}},
            "no output blob 'nope'",
        ),
    ],
)
def test_bad_numbers_in_the_json_are_refused(runner_x86, bundle_copy, images, tmp_path, name, field, value, needle):
    doc = json.loads((bundle_copy / name).read_text())
    doc[field] = value
    reseal(bundle_copy, name, json.dumps(doc).encode())
    r = _run(runner_x86, "--bundle", str(bundle_copy), "--images", str(images), "--out", str(tmp_path / "o.csv"))
    _refused(r, name, needle)


def test_trust_checks_the_ed25519_signature(runner_x86, bundle_copy, images, tmp_path):
    pytest.importorskip("cryptography")
    from murso_edge.export.signing import keygen, public_key_path, sign_bundle

    key, other = tmp_path / "k", tmp_path / "other"
    keygen(key)
    keygen(other)
    out = tmp_path / "o.csv"
    args = ("--bundle", str(bundle_copy), "--images", str(images), "--out", str(out))
    _refused(_run(runner_x86, *args, "--trust", str(public_key_path(key))), "not signed")
    sign_bundle(bundle_copy, key)
    r = _run(runner_x86, *args, "--trust", str(public_key_path(key)))
    assert r.returncode == 0, r.stderr
    assert "signature valid" in r.stdout
    _refused(_run(runner_x86, *args, "--trust", str(public_key_path(other))), "not with the trusted key")
    _refused(_run(runner_x86, *args, "--trust", str(key)), "a private key")
    man = json.loads((bundle_copy / "manifest.json").read_text())
    man["model_card"]["esa"] = 0.001  # a forger who re-seals the digest cannot re-sign it
    man = board.seal_manifest(man) | {"signature": man["signature"]}
    (bundle_copy / "manifest.json").write_text(json.dumps(man))
    _refused(_run(runner_x86, *args, "--trust", str(public_key_path(key))), "signature does not match")


def _x86_and_a9_poses(runner_x86: Path, arm: Path, bundle: Path, images: Path, tmp_path: Path) -> dict:
    """Image name -> [x86_64 pose, armv7 pose under qemu -cpu cortex-a9], both runs on one thread."""
    x86, a9 = tmp_path / "x86.csv", tmp_path / "a9.csv"
    common = ("--bundle", str(bundle), "--images", str(images), "--threads", "1")
    assert _run(runner_x86, *common, "--out", str(x86)).returncode == 0
    r = subprocess.run(
        ["qemu-arm-static", "-cpu", "cortex-a9", str(arm), *common, "--out", str(a9)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    rows: dict[str, list[np.ndarray]] = {}
    for path in (x86, a9):
        for row in csv.reader(path.read_text().splitlines()):
            rows.setdefault(row[0], []).append(np.array([float(v) for v in row[1:]]))
    return rows


def test_armv7_build_under_qemu_matches_x86(runner_x86, fp32_bundle, images, tmp_path):
    """The Cortex-A9 build (VFPv3 + NEON), run under qemu-arm -cpu cortex-a9, gives the x86 build's poses."""
    if shutil.which("qemu-arm-static") is None:
        pytest.skip("qemu-arm-static not installed (apt install qemu-user-static)")
    arm = built_runner("armv7")
    attrs = subprocess.run(["readelf", "-A", str(arm)], capture_output=True, text=True).stdout
    assert "Tag_FP_arch: VFPv3" in attrs and "VFPv4" not in attrs
    assert "statically linked" in subprocess.run(["file", str(arm)], capture_output=True, text=True).stdout
    rows = _x86_and_a9_poses(runner_x86, arm, fp32_bundle, images, tmp_path)
    assert len(rows) == 8
    assert max(np.abs(a - b).max() for a, b in rows.values()) < 1e-4


# The seed-3 test images (192x120, the reference model's scene) on which the armv7 build of the unpatched ncnn gave
# other int8 poses than the x86_64 build, by up to 3e-2 in a quaternion component (max |dq| over the 96 images of
# benchmarks/armv7_verify.sh; runner/patches/0001 is the fix), and two on which it agreed.
INT8_SENSITIVE_IMAGES = (88, 77, 40, 21, 0, 1)
# A seed-11 image on which the build with patches 0001-0003 still differed (2.0e-4 in a quaternion component, 2.1 mm):
# the global average pool's last bit (runner/patches/0004 and -fno-associative-math -fno-reciprocal-math are the fix).
INT8_POOL_SENSITIVE_IMAGES = (110,)


@pytest.fixture(scope="session")
def int8_armv7_bundle(tmp_path_factory) -> Path:
    """recipes/int8-armv7.yaml's candidate (its own calibration, so its own scales), exported for armv7 through ncnn."""
    pytest.importorskip("pnnx")
    import yaml

    root = Path(__file__).resolve().parents[1]
    d = tmp_path_factory.mktemp("int8_armv7")
    rec = yaml.safe_load((root / "recipes" / "int8-armv7.yaml").read_text())
    rec["model"]["path"] = str(root / rec["model"]["path"])
    rec["calibration"] = str(root / rec["calibration"])
    rec["eval"] = {"data": "synthetic", "split": "test", "n": 8}  # the report's ESA is not what this test checks
    rec["output"] = str(d / "q")
    (d / "r.yaml").write_text(yaml.safe_dump(rec))
    for cmd in (
        ["quantize", "--recipe", str(d / "r.yaml")],
        ["export", "--recipe", str(d / "r.yaml"), "--backend", "ncnn", "--arch", "armv7", "--out", str(d / "B")],
    ):
        r = subprocess.run([sys.executable, "-m", "murso_edge.cli.main", *cmd], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
    return d / "B"


@pytest.fixture(scope="session")
def sensitive_images(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("syn96")
    root = Path(__file__).resolve().parents[1]
    subprocess.run(
        [sys.executable, "-m", "murso_edge.cli.main", "synth", "--out", str(out), "--n", "96", "--seed", "3"]
        + ["--size", "192x120", "--ext", "png", "--split", "test"]
        + ["--scene-from", str(root / "models" / "reference-8bins.pt")],
        check=True,
        capture_output=True,
    )
    out11 = tmp_path_factory.mktemp("syn11")
    subprocess.run(
        [sys.executable, "-m", "murso_edge.cli.main", "synth", "--out", str(out11), "--n", "111", "--seed", "11"]
        + ["--size", "192x120", "--ext", "png", "--split", "test"]
        + ["--scene-from", str(root / "models" / "reference-8bins.pt")],
        check=True,
        capture_output=True,
    )
    keep = out / "keep"
    keep.mkdir()
    for seed, folder, picks in ((3, out, INT8_SENSITIVE_IMAGES), (11, out11, INT8_POOL_SENSITIVE_IMAGES)):
        for i in picks:
            name = f"syn{seed:03d}_{i:07d}.png"
            shutil.copy(folder / "images" / "test" / name, keep / name)
    return keep


def test_armv7_int8_under_qemu_matches_x86(runner_x86, int8_armv7_bundle, sensitive_images, tmp_path):
    """Issue 24's criterion on the images where the unpatched build failed it: the Cortex-A9 build's int8 poses are
    the x86_64 build's within 1e-4 (same bundle; measured: bit-identical CSVs with runner/patches/0001-0004)."""
    if shutil.which("qemu-arm-static") is None:
        pytest.skip("qemu-arm-static not installed (apt install qemu-user-static)")
    arm = built_runner("armv7")
    rows = _x86_and_a9_poses(runner_x86, arm, int8_armv7_bundle, sensitive_images, tmp_path)
    assert len(rows) == len(INT8_SENSITIVE_IMAGES) + len(INT8_POOL_SENSITIVE_IMAGES)
    diff = {k: float(np.abs(a - b).max()) for k, (a, b) in rows.items()}
    assert max(diff.values()) < 1e-4, diff
    assert np.ptp(np.stack([v[0] for v in rows.values()])[:, :4], axis=0).max() > 0.05  # real, varied poses
