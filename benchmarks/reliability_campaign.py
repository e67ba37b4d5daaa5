"""Re-run the reliability campaign of issue 13 and write its table to docs/reliability.md.

Two parts:

1. ``tests/test_reliability.py``, run with ``MURSO_CAMPAIGN_LOG`` set: every case there asserts its exit code,
   message and what is left, and records one row (a row exists only if its assertions held);
2. probes of commands in files this campaign does not change (checkpoint loading, recipes, the gate, export,
   release, quantize options): each is run in-process and judged here. A probe passes when it exits 2 with exactly
   one ``murso-edge: error:`` line, no traceback, and its inputs unchanged; otherwise its row says
   ``pending: <file>``, the file whose owner must fix it.

Usage: ``python benchmarks/reliability_campaign.py [--out docs/reliability.md]`` (about two minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Row:
    group: str
    case: str
    code: int | str
    message: str
    left: str
    status: str


def run_tests(log: Path) -> tuple[list[Row], str]:
    env = {**os.environ, "MURSO_CAMPAIGN_LOG": str(log)}
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-o",
        "addopts=",
        "-q",
        "-p",
        "no:cacheprovider",
        "tests/test_reliability.py",
    ]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    found = [ln for ln in p.stdout.splitlines() if " passed" in ln or " failed" in ln]
    summary = found[-1].strip("= ") if found else "(no summary)"
    rows = []
    for line in log.read_text().splitlines() if log.exists() else []:
        r = json.loads(line)
        rows.append(Row(r["group"].removeprefix("test_"), r["case"], r["code"], r["message"], r["left"], "ok"))
    return rows, summary


# ----------------------------------------------------------------------------------------------- probes


def _digest(paths: list[Path]) -> dict[str, str]:
    out = {}
    for p in paths:
        files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p] if p.exists() else []
        for f in files:
            out[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def _invoke(args: list[str]) -> tuple[int, str, bool]:
    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    r = CliRunner().invoke(app, [str(a) for a in args])
    crashed = r.exception is not None and not isinstance(r.exception, SystemExit)
    return r.exit_code, r.output, crashed


def probe(case: str, owner: str, args: list[str], protect: list[Path], accept: Callable[[int], bool] | None = None):
    """Run one command; it passes with exit 2 (or ``accept``), one error line, no traceback, inputs unchanged."""
    before = _digest(protect)
    code, out, crashed = _invoke(args)
    lines = [ln for ln in out.splitlines() if ln.startswith("murso-edge: error:")]
    intact = _digest(protect) == before
    ok_code = accept(code) if accept else code == 2
    ok = ok_code and not crashed and (len(lines) == 1 or (accept is not None and code != 2)) and intact
    msg = lines[0].removeprefix("murso-edge: error: ") if lines else ("traceback" if crashed else out.strip()[-90:])
    msg = msg.replace(os.getcwd() + "/", "").replace(os.getcwd(), ".")
    left = "inputs intact" if intact else "INPUT CHANGED"
    return Row("probe", case, code, msg[:140], left, "ok" if ok else f"pending: {owner}")


def _tiny_model(d: Path) -> Path:
    import torch

    from murso_edge.model import MobileURSONet
    from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing, save_checkpoint

    torch.manual_seed(0)
    m = MobileURSONet(bins=4, position_encoding="uv_logz").eval()
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=64, input_height=40))
    save_checkpoint(m, meta, d / "tiny.pt")
    return d / "tiny.pt"


def _bad_checkpoints(d: Path, good: Path) -> dict[str, Path]:
    import torch

    ck = torch.load(good, weights_only=True)
    out = {}

    def save(name: str, obj) -> None:
        out[name] = d / f"{name}.pt"
        torch.save(obj, out[name])

    save("missing state_dict", {k: v for k, v in ck.items() if k != "state_dict"})
    save("state_dict a list", {**ck, "state_dict": list(ck["state_dict"].values())})
    bad_bins = json.loads(json.dumps(ck["meta"]))
    bad_bins["model"]["bins"] = "eight"
    save("bins 'eight'", {**ck, "meta": bad_bins})
    neg = json.loads(json.dumps(ck["meta"]))
    neg["preprocessing"]["input_width"] = -64
    save("negative input_width", {**ck, "meta": neg})
    nan_sd = {k: (v.clone().fill_(float("nan")) if v.is_floating_point() else v) for k, v in ck["state_dict"].items()}
    save("NaN weights", {**ck, "state_dict": nan_sd})
    return out


def probes(d: Path) -> list[Row]:
    import yaml

    model = _tiny_model(d)
    cal = d / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 4}))
    out = d / "int8"
    rec = d / "int8.yaml"
    rec.write_text(
        yaml.safe_dump({"model": {"path": str(model)}, "eval": {"n": 4}, "calibration": str(cal), "output": str(out)})
    )
    rows: list[Row] = []
    code, text, _ = _invoke(["quantize", "--recipe", rec])  # setup, not a case: the gate and export probes need it
    print(f"setup quantize: exit {code}" + ("" if code == 0 else f": {text.strip()[-200:]}"), file=sys.stderr)
    protect = [model, cal, rec]
    for name, path in _bad_checkpoints(d, model).items():
        rows.append(
            probe(
                f"evaluate a checkpoint with {name}",
                "model/checkpoint.py",
                ["evaluate", "--model", path, "--n", "2"],
                [path],
            )
        )
    nan = d / "NaN weights.pt"
    rec_nan = d / "nan.yaml"
    rec_nan.write_text(rec.read_text().replace(str(model), str(nan)).replace(str(out), str(d / "nan-out")))
    rows.append(
        probe("quantize a model with NaN weights", "model/checkpoint.py", ["quantize", "--recipe", rec_nan], [nan])
    )
    rows.append(
        probe(
            "quantize --set quantize.opset=99",
            "compress/ptq.py, export/onnx_graph.py",
            ["quantize", "--recipe", rec, "--set", "quantize.opset=99"],
            [*protect, out],
        )
    )
    binary = d / "binary.yaml"
    binary.write_bytes(bytes(range(256)))
    rows.append(probe("quantize --recipe a binary file", "config.py", ["quantize", "--recipe", binary], [binary]))
    rows.append(probe("quantize --recipe a folder", "config.py", ["quantize", "--recipe", d], []))
    huge = d / "huge.yaml"
    huge.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 100_000_000}))
    rec_huge = d / "huge-rec.yaml"
    rec_huge.write_text(rec.read_text().replace(str(cal), str(huge)))
    rows.append(
        probe(
            "quantize with a 100,000,000-image calibration set",
            "compress/calibration.py",
            ["quantize", "--recipe", rec_huge],
            [*protect, out],
        )
    )
    if (out / "report.json").is_file():
        rows += gate_probes(d, out)
        rows.append(
            probe(
                "export --out the quantize output itself",
                "export/bundle.py",
                ["export", "--recipe", rec, "--out", out],
                [out],
            )
        )
        rows.append(
            probe(
                "export --out the folder holding the quantize output",
                "export/bundle.py",
                ["export", "--recipe", rec, "--out", d],
                [out, model],
            )
        )
    rows += issue23_probes(d, model, rec, out)
    rows.append(
        probe(
            "evaluate --submission names the model",
            "data/speed.py",
            ["evaluate", "--model", model, "--n", "2", "--submission", model],
            [model],
        )
    )
    rows.append(
        probe(
            "evaluate --json inside a file",
            "cli/common.py",
            ["evaluate", "--model", model, "--n", "2", "--json", model / "m.json"],
            [model],
        )
    )
    rows.append(probe("evaluate --n -5", "cli/main.py", ["evaluate", "--model", model, "--n", "-5"], [model]))
    rows.append(
        probe(
            "evaluate --batch-size 0",
            "cli/main.py, evaluate.py",
            ["evaluate", "--model", model, "--n", "2", "--batch-size", "0"],
            [model],
        )
    )
    rows.append(
        probe("evaluate --data a file", "data/sources.py", ["evaluate", "--model", model, "--data", cal], [cal])
    )
    rows.append(
        probe(
            "release --out names the (untrained) checkpoint",
            "train/release.py",
            ["release", "--checkpoint", model, "--out", model, "--n", "2"],
            [model],
        )
    )
    rows.append(probe("inspect a binary file", "cli/main.py", ["inspect", binary], [binary]))
    rows.append(probe("fit-table --input-size 0x0", "budget/fit.py", ["fit-table", "--input-size", "0x0"], []))
    rows.append(
        probe(
            "score --submission a YAML file", "metrics/submission.py", ["score", "--submission", cal, "--labels", d], []
        )
    )
    rows.append(
        probe(
            "synth --scene a binary file",
            "config.py",
            ["synth", "--out", d / "syn", "--n", "1", "--size", "64x40", "--scene", binary],
            [binary],
        )
    )
    return rows


def issue23_probes(d: Path, model: Path, rec: Path, out: Path) -> list[Row]:
    """Issue 23 on the real quantize output: file outputs over inputs, the gate's folder, nesting, copies."""
    import shutil
    import subprocess

    rows: list[Row] = []
    budget = ["--budget", ROOT / "recipes" / "budgets" / "default.yaml"]
    docs = d / "docs"
    docs.mkdir()
    (docs / "gate.md").write_text("# how we gate\n")
    if (out / "report.json").is_file():
        report = out / "report.json"
        gate = ["gate", "--report", report, "--target", "zu3eg", *budget]
        rows.append(probe("gate --out-dir docs (a user's folder)", "cli/main.py", [*gate, "--out-dir", docs], [docs]))
        rows.append(probe("gate --out-dir the quantize output", "cli/main.py", [*gate, "--out-dir", out], [out]))
        code, text, _ = _invoke([*gate, "--set", "defaults.esa_rel_max=100", "--set", "defaults.esa_abs_max=100"])
        code2, text2, _ = _invoke(["quantize", "--recipe", rec])
        ok = code in (0, 1) and code2 == 0 and (out / "report.json").is_file()
        rows.append(
            Row(
                "probe",
                "gate into the default folder inside the output, then quantize again",
                code2,
                "-" if ok else (text + text2).strip()[-140:],
                "new output complete" if ok else "BROKEN",
                "ok" if ok else "pending: io.py",
            )
        )
        for tool, cmd in (
            ("cp -r", ["cp", "-r", str(out), str(d / "copy-cp")]),
            ("rsync -a", ["rsync", "-a", str(out), str(d / "copy-rs")]),
            (
                "tar",
                [
                    "sh",
                    "-c",
                    f"mkdir -p '{d}/copy-tar' && tar cf - -C '{out.parent}' '{out.name}' | tar xf - -C '{d}/copy-tar'",
                ],
            ),
        ):
            if shutil.which(cmd[0]) is None:
                rows.append(Row("probe", f"{tool} of the quantize output", "-", f"{cmd[0]} not installed", "-", "ok"))
                continue
            subprocess.run(cmd, capture_output=True)
            copy = {"cp -r": d / "copy-cp", "rsync -a": d / "copy-rs" / out.name, "tar": d / "copy-tar" / out.name}[
                tool
            ]
            rep = json.loads((copy / "report.json").read_text()) if (copy / "report.json").is_file() else {"files": {}}
            good = (
                bool(rep["files"])
                and not copy.is_symlink()
                and all(
                    (copy / n).is_file() and hashlib.sha256((copy / n).read_bytes()).hexdigest() == f["sha256"]
                    for n, f in rep["files"].items()
                )
            )
            rows.append(
                Row(
                    "probe",
                    f"{tool} of the quantize output",
                    0,
                    "-",
                    f"{len(rep['files'])} files, sha256 as in report.json" if good else "BROKEN COPY",
                    "ok" if good else "pending: io.py",
                )
            )
    two = d / "m2.pt"
    rows.append(
        probe(
            "release --out m2.pt --card-md m2.pt",
            "cli/main.py",
            ["release", "--checkpoint", model, "--out", two, "--card-md", two, "--n", "2"],
            [model],
        )
    )
    deep = d / "deep.yaml"
    deep.write_text("stages: " + "[" * 5000 + "]" * 5000 + "\n")
    rows.append(probe("quantize --recipe nested 5000 levels", "config.py", ["quantize", "--recipe", deep], [deep]))
    nested = d / "nested" / "report.json"
    nested.parent.mkdir()
    nested.write_text('{"files": ' + "[" * 100_000 + "]" * 100_000 + "}")
    rows.append(
        probe(
            "export --report nested 100,000 levels",
            "export/bundle.py",
            ["export", "--report", nested, "--out", d / "b-nested"],
            [nested],
        )
    )
    return rows


def gate_probes(d: Path, out: Path) -> list[Row]:
    """The gate on edited reports and bad budgets (budget/gate.py is being rewritten by its owner)."""
    import shutil

    rows = []
    budget = ["--budget", ROOT / "recipes" / "budgets" / "default.yaml"]
    edited = d / "edited"
    shutil.copytree(out, edited)
    report = json.loads((edited / "report.json").read_text())
    deg = report.get("degradation", {})
    if isinstance(deg, dict):
        deg["esa_rel"] = 0.001
    (edited / "report.json").write_text(json.dumps(report))
    rows.append(
        probe(
            "gate on a report whose degradation was edited",
            "budget/gate.py",
            ["gate", "--report", edited / "report.json", "--target", "zu3eg", "--out-dir", d / "g1", *budget],
            [edited],
            accept=lambda c: c in (1, 2),
        )
    )
    art = edited / "model_int8.onnx"
    if art.is_file():
        art.write_bytes(art.read_bytes() + b"\x00")
        rows.append(
            probe(
                "gate on a report whose artifact changed",
                "budget/gate.py",
                ["gate", "--report", edited / "report.json", "--target", "zu3eg", "--out-dir", d / "g2", *budget],
                [edited],
            )
        )
    for case, value in (("negative", "-5"), ("NaN", ".nan")):
        rows.append(
            probe(
                f"gate with a {case} latency budget",
                "budget/gate.py",
                [
                    "gate",
                    "--report",
                    out / "report.json",
                    "--target",
                    "zu3eg",
                    "--out-dir",
                    d / "g3",
                    "--set",
                    f"defaults.latency_ms_max={value}",
                    *budget,
                ],
                [out],
            )
        )
    return rows


# ----------------------------------------------------------------------------------------------- report


def _cell(v: object) -> str:
    return str(v).replace("|", "\\|").replace("\n", " ")


def markdown(rows: list[Row], summary: str, seconds: float) -> str:
    ok = sum(r.status == "ok" for r in rows)
    pending = [r for r in rows if r.status != "ok"]
    owners = sorted({r.status.removeprefix("pending: ") for r in pending})
    lines = [
        "## Campaign table (generated)",
        "",
        f"Generated by `python benchmarks/reliability_campaign.py` on {time.strftime('%Y-%m-%d')} in {seconds:.0f} s. "
        f"tests/test_reliability.py: {summary}.",
        "",
        f"**{len(rows)} cases: {ok} handled, {len(pending)} pending** (in files this campaign does not own: "
        f"{', '.join(owners) or 'none'}).",
        "",
        "| # | group | case | exit | message | left | status |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows, 1):
        lines.append(
            f"| {i} | {_cell(r.group)} | {_cell(r.case)} | {_cell(r.code)} | {_cell(r.message)} | {_cell(r.left)} "
            f"| {_cell(r.status)} |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "reliability.md")
    a = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        rows, summary = run_tests(Path(tmp) / "log.jsonl")
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            rows += probes(Path(tmp))
        finally:
            os.chdir(cwd)
    table = markdown(rows, summary, time.perf_counter() - t0)
    doc = a.out.read_text() if a.out.exists() else ""
    marker = "## Campaign table (generated)"
    head = doc.split(marker)[0] if marker in doc else doc
    a.out.write_text(head + table)
    print(table.splitlines()[4])
    return 0


if __name__ == "__main__":
    sys.exit(main())
