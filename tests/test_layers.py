"""Each module in its layer: the PTQ code (``murso_edge.compress``) does not need torchao, QAT's library."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# every module of murso_edge.compress, found by walking the package (a module added later is covered too), each
# imported in one fresh interpreter; then which of them pulled torchao in
_PROBE = """
import importlib, json, pkgutil, sys
import murso_edge.compress as pkg
names = sorted(m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."))
culprits = []
for name in names:
    before = "torchao" in sys.modules
    importlib.import_module(name)
    if not before and "torchao" in sys.modules:
        culprits.append(name)
print(json.dumps({"modules": names, "torchao": "torchao" in sys.modules, "culprits": culprits}))
"""


def test_no_compress_module_imports_torchao():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    # the walk found the package's modules, the power-of-two rewrite among them (it moved here from qat/)
    assert {"murso_edge.compress.ptq", "murso_edge.compress.pow2", "murso_edge.compress.stages"} <= set(got["modules"])
    assert got["torchao"] is False, f"torchao imported by {got['culprits']}"


def test_the_onnx_graph_index_does_not_import_torch():
    """The graph index serves torch-free code (the PTQ rewrite, the budget analysis, the artifact check). The
    package's ``__init__`` imports torch (the model), so the file is loaded on its own, as a bundle would."""
    path = SRC / "murso_edge" / "export" / "onnx_index.py"
    probe = (
        "import importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('onnx_index', {str(path)!r})\n"
        "mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)\n"
        "print(mod.GraphIndex.__name__, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["GraphIndex", "False"]
