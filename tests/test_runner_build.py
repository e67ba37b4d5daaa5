"""``murso-edge build-runner``'s checks that need no compiler: missing tools, a source archive that is not the pinned
one, an unknown architecture, and where the exporter finds (or does not find) a built program."""

from __future__ import annotations

import contextlib
import io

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
