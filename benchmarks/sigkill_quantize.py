"""SIGKILL a real ``murso-edge quantize`` at random times and check what is left (issue 13).

A tiny untrained model (64x40, 4 bins) keeps one run at a few seconds. After every kill the output must be a
complete, hash-consistent version (the previous one or the new one), never missing or partial; after the next
clean run nothing but the lock, one version and its listing may remain beside it.

    python benchmarks/sigkill_quantize.py [--runs 20] [--seed 7] [--work /tmp/murso-sigkill]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

MURSO = [sys.executable, "-m", "murso_edge.cli.main"]


def setup(work: Path) -> Path:
    import torch
    import yaml

    from murso_edge.model import MobileURSONet
    from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing, save_checkpoint

    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    torch.manual_seed(0)
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=64, input_height=40))
    save_checkpoint(MobileURSONet(bins=4, position_encoding="uv_logz").eval(), meta, work / "tiny.pt")
    (work / "cal.yaml").write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 8}))
    rec = work / "recipe.yaml"
    rec.write_text(
        yaml.safe_dump(
            {
                "format_version": 2,
                "model": {"path": str(work / "tiny.pt")},
                "eval": {"n": 8},
                "calibration": str(work / "cal.yaml"),
                "stages": [{"kind": "fold_bn"}, {"kind": "ptq"}],
                "latency": {"runs": 30, "warmup": 0},
                "output": str(work / "out"),
            }
        )
    )
    return rec


def state(out: Path) -> str:
    """'missing', 'partial' or the int8 artifact's sha256 prefix of a complete, hash-consistent output."""
    if not out.exists():
        return "missing"
    rep = out / "report.json"
    if not rep.is_file():
        return "partial"
    r = json.loads(rep.read_text())
    for name, f in r["files"].items():
        p = out / name
        if not p.is_file() or hashlib.sha256(p.read_bytes()).hexdigest() != f["sha256"]:
            return "partial"
    return r["candidates"][r["final"]]["sha256"][:12]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--work", type=Path, default=Path("/tmp/murso-sigkill"))
    a = ap.parse_args()
    rec, out = setup(a.work), a.work / "out"
    cmd = [*MURSO, "quantize", "--recipe", str(rec)]
    subprocess.run(cmd, capture_output=True, check=True)
    t0 = time.time()
    subprocess.run(cmd, capture_output=True, check=True)
    dur = time.time() - t0
    print(f"one run: {dur:.1f} s")
    rng, broken = random.Random(a.seed), 0
    for i in range(a.runs):
        before = state(out)
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t = rng.uniform(0.5, 1.05 * dur)
        time.sleep(t)
        p.send_signal(signal.SIGKILL)
        p.wait()
        after = state(out)
        broken += after in ("missing", "partial")
        print(f"kill {i + 1}: at {t:.1f} s: before {before}, after {after}")
    r = subprocess.run(cmd, capture_output=True)
    beside = sorted(p.name for p in a.work.iterdir() if p.name not in ("out", "recipe.yaml", "tiny.pt", "cal.yaml"))
    inner = sorted(p.name for p in (a.work / ".out.murso-edge").iterdir())
    print(
        f"{a.runs} kills, {broken} left a missing or partial output; next clean run exit {r.returncode}; "
        f"beside the output: {beside}; its state folder: {inner}"
    )


if __name__ == "__main__":
    main()
