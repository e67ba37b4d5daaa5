"""``murso-edge build-runner``'s checks that need no compiler: missing tools, a source archive that is not the pinned
one, an unknown architecture, and where the exporter finds (or does not find) a built program."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

from murso_edge import runner_build
from murso_edge.errors import UserError


def test_a_missing_cross_compiler_is_one_line_naming_the_package(monkeypatch, tmp_path):
    real_which = runner_build.shutil.which
    monkeypatch.setattr(
        runner_build.shutil, "which", lambda n: None if n == "arm-linux-gnueabihf-g++" else real_which(n)
    )
    with pytest.raises(UserError) as err:
        runner_build.build_runner("armv7", root=tmp_path)
    msg = str(err.value)
    assert "\n" not in msg and "arm-linux-gnueabihf-g++ (apt install g++-arm-linux-gnueabihf)" in msg
    assert not any(tmp_path.iterdir())  # refused before fetching or configuring anything


def test_an_unknown_arch_is_refused():
    with pytest.raises(UserError, match="must be one of armv7, aarch64, x86_64"):
        runner_build.runner_binary("riscv64")


def test_runner_binary_is_none_until_built(tmp_path):
    assert runner_build.runner_binary("armv7", root=tmp_path) is None
    (tmp_path / "runner-armv7").mkdir()
    (tmp_path / "runner-armv7" / "murso-run").write_bytes(b"\x7fELF")
    assert runner_build.runner_binary("armv7", root=tmp_path) == tmp_path / "runner-armv7" / "murso-run"


def test_a_source_archive_that_is_not_the_pinned_one_is_refused(monkeypatch, tmp_path):
    monkeypatch.setattr(runner_build, "_sdist_url", lambda: "https://example.invalid/ncnn.tar.gz")
    monkeypatch.setattr(
        runner_build.urllib.request, "urlopen", lambda *a, **k: contextlib.closing(io.BytesIO(b"not ncnn"))
    )
    with pytest.raises(UserError, match="is not the pinned"):
        runner_build.fetch_ncnn_source(tmp_path)
    assert list(tmp_path.iterdir()) == []  # neither the download nor a tree is kept


def _fake_sdist(cache, monkeypatch, text: str = "int x = 1;\n") -> None:
    """A stand-in for ncnn's sdist (its layout: ncnn-VERSION/src/...), pinned as if it were the real one."""
    import hashlib
    import tarfile

    cache.mkdir(parents=True, exist_ok=True)
    top = f"ncnn-{runner_build.NCNN_VERSION}"
    archive = cache / runner_build.NCNN_SDIST
    with tarfile.open(archive, "w:gz") as tf:
        for name, data in {f"{top}/src/net.h": b"// net\n", f"{top}/src/layer/a.cpp": text.encode()}.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    monkeypatch.setattr(runner_build, "NCNN_SDIST_SHA256", hashlib.sha256(archive.read_bytes()).hexdigest())


PATCH = """what it fixes, in words (patch skips this)

--- a/src/layer/a.cpp
+++ b/src/layer/a.cpp
@@ -1 +1 @@
-int x = 1;
+int x = 2;
"""


@pytest.mark.skipif(runner_build.shutil.which("patch") is None, reason="patch is not installed (apt install patch)")
def test_our_patches_apply_after_the_check_and_an_edited_patch_re_unpacks(monkeypatch, tmp_path):
    patches = tmp_path / "patches"
    patches.mkdir()
    (patches / "0001-x.patch").write_text(PATCH)
    monkeypatch.setattr(runner_build, "PATCH_DIR", patches)
    _fake_sdist(tmp_path / "cache", monkeypatch)
    tree = runner_build.fetch_ncnn_source(tmp_path / "cache")
    assert (tree / "src" / "layer" / "a.cpp").read_text() == "int x = 2;\n"
    # unpacked files carry the time of unpacking, not the archive's (1970 here), so make rebuilds from them
    assert (tree / "src" / "net.h").stat().st_mtime > 1e9
    stamp = json.loads((tmp_path / "cache" / f"ncnn-{runner_build.NCNN_VERSION}.unpacked").read_text())
    assert stamp["sdist_sha256"] == runner_build.NCNN_SDIST_SHA256 and list(stamp["patches"]) == ["0001-x.patch"]
    assert runner_build.fetch_ncnn_source(tmp_path / "cache") == tree  # up to date: not patched twice
    assert (tree / "src" / "layer" / "a.cpp").read_text() == "int x = 2;\n"
    (patches / "0001-x.patch").write_text(PATCH.replace("int x = 2;", "int x = 3;"))
    runner_build.fetch_ncnn_source(tmp_path / "cache")  # the pristine source again, then the edited patch
    assert (tree / "src" / "layer" / "a.cpp").read_text() == "int x = 3;\n"


@pytest.mark.skipif(runner_build.shutil.which("patch") is None, reason="patch is not installed (apt install patch)")
def test_a_patch_that_does_not_apply_is_one_line_and_leaves_no_tree(monkeypatch, tmp_path):
    patches = tmp_path / "patches"
    patches.mkdir()
    (patches / "0001-x.patch").write_text(PATCH)
    monkeypatch.setattr(runner_build, "PATCH_DIR", patches)
    _fake_sdist(tmp_path / "cache", monkeypatch, text="int y = 1;\n")  # another source than the patch was made for
    with pytest.raises(UserError) as err:
        runner_build.fetch_ncnn_source(tmp_path / "cache")
    assert "\n" not in str(err.value) and "0001-x.patch: does not apply" in str(err.value)
    assert not (tmp_path / "cache" / f"ncnn-{runner_build.NCNN_VERSION}").exists()
    assert not (tmp_path / "cache" / f"ncnn-{runner_build.NCNN_VERSION}.unpacked").exists()


def test_the_shipped_patches_apply_to_the_pinned_source():
    """runner/patches against the real sdist, where build/ncnn-src caches it (no download here)."""
    archive = runner_build.BUILD_ROOT / "ncnn-src" / runner_build.NCNN_SDIST
    if not archive.is_file() or runner_build.shutil.which("patch") is None:
        pytest.skip(f"needs ncnn's sdist cached at {archive} and patch (murso-edge build-runner caches it)")
    assert runner_build.ncnn_patches(), "runner/patches holds the cross-ISA parity fixes"
    import subprocess
    import tarfile
    import tempfile

    with tempfile.TemporaryDirectory() as d, tarfile.open(archive, "r:gz") as tf:
        tf.extractall(d, filter="data")
        tree = f"{d}/ncnn-{runner_build.NCNN_VERSION}"
        for p in runner_build.ncnn_patches():
            r = subprocess.run(
                ["patch", "-p1", "--forward", "--batch", "--dry-run", "-d", tree, "-i", str(p)],
                capture_output=True,
                text=True,
            )
            assert r.returncode == 0, f"{p.name}: {r.stdout}{r.stderr}"
