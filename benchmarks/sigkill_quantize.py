"""SIGKILL a real ``murso-edge quantize`` and ``murso-edge export`` at random times and check what is left.

A tiny untrained model (64x40, 4 bins) keeps one run at a few seconds. After every kill the output must be a
complete, hash-consistent real folder (the previous one or the new one), never missing, partial or a link; after
the next clean run nothing but the lock and the output's listing may remain in its state folder (issues 13, 23).

    python benchmarks/sigkill_quantize.py [--runs 20] [--seed 7] [--work DIR] [--commands quantize,export]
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
    """'missing', 'link', 'partial' or a digest prefix of a complete, hash-consistent output folder.

    A quantize output is checked against its report.json, a bundle against its manifest.json (every listed file
    present with its sha256, and nothing else).
    """
    if not out.exists():
        return "missing"
    if out.is_symlink():
        return "link"
    index = out / "report.json" if (out / "report.json").is_file() else out / "manifest.json"
    if not index.is_file():
        return "partial"
    doc = json.loads(index.read_text())
    for name, f in doc["files"].items():
        p = out / name
        if not p.is_file() or hashlib.sha256(p.read_bytes()).hexdigest() != f["sha256"]:
            return "partial"
    if index.name == "manifest.json" and sorted(p.name for p in out.iterdir()) != sorted([*doc["files"], index.name]):
        return "partial"
    return hashlib.sha256(index.read_bytes()).hexdigest()[:12]


def kill_loop(cmd: list[str], out: Path, runs: int, rng: random.Random) -> int:
    """Run ``cmd`` to completion twice (timing the second), then SIGKILL it ``runs`` times; returns the broken count."""
    subprocess.run(cmd, capture_output=True, check=True)
    t0 = time.time()
    subprocess.run(cmd, capture_output=True, check=True)
    dur = time.time() - t0
    print(f"{cmd[3]}: one run {dur:.1f} s")
    broken = 0
    for i in range(runs):
        before = state(out)
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t = rng.uniform(0.5, 1.05 * dur)
        time.sleep(t)
        p.send_signal(signal.SIGKILL)
        p.wait()
        after = state(out)
        broken += after in ("missing", "link", "partial")
        print(f"  kill {i + 1}: at {t:.1f} s: before {before}, after {after}")
    r = subprocess.run(cmd, capture_output=True)
    inner = sorted(
        "out-*.json" if p.name.startswith("out-") else p.name
        for p in (out.parent / f".{out.name}.murso-edge").iterdir()
    )
    print(
        f"{cmd[3]}: {runs} kills, {broken} left a missing, partial or link output; next clean run exit {r.returncode}, "
        f"output {state(out)} (a real folder: {out.is_dir() and not out.is_symlink()}); its state folder: {inner}"
    )
    return broken


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--work", type=Path, default=Path("/tmp/murso-sigkill"))
    ap.add_argument("--commands", default="quantize,export")
    a = ap.parse_args()
    rec, out = setup(a.work), a.work / "out"
    rng, broken, kills = random.Random(a.seed), 0, 0
    for command in a.commands.split(","):
        if command == "quantize":
            cmd, target = [*MURSO, "quantize", "--recipe", str(rec)], out
        elif command == "export":
            if state(out) in ("missing", "partial", "link"):
                subprocess.run([*MURSO, "quantize", "--recipe", str(rec)], capture_output=True, check=True)
            cmd, target = [*MURSO, "export", "--recipe", str(rec), "--out", str(a.work / "bundle")], a.work / "bundle"
        else:
            raise SystemExit(f"unknown command {command!r}: expected quantize or export")
        broken += kill_loop(cmd, target, a.runs, rng)
        kills += a.runs
    beside = sorted(p.name for p in a.work.iterdir() if p.name not in ("recipe.yaml", "tiny.pt", "cal.yaml"))
    print(f"total: {kills} kills, {broken} left a missing, partial or link output; in the work folder: {beside}")


if __name__ == "__main__":
    main()
