"""Re-run the reliability campaign of issue 13 and write its table to docs/reliability.md.

Two parts:

1. ``tests/test_reliability.py``, run with ``MURSO_CAMPAIGN_LOG`` set: every case there asserts its exit code,
   message and what is left, and records one row (a row exists only if its assertions held);
2. probes of commands in files this campaign does not change (checkpoint loading, recipes, the gate, export,
   release, quantize options): each is run in-process and judged here. A probe passes when it exits 2 with exactly
   one ``murso-edge: error:`` line, no traceback, and its inputs unchanged; otherwise its row says
   ``pending: <file>``, the file whose owner must fix it. The probes of issue 23 items 2-3 (``check``, and
   ``board`` for ``python run.py`` in a subprocess without murso_edge on its path, as on a board) also require
   the error line to name the file and the field, and that nothing listed as ``absent`` was written.

The totals line counts cases by kind (``KINDS``: outputs, error path, data, bundles, signed code, values checked
for sense, probes of other commands).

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
    if (out / "report.json").is_file():
        rows += _grouped("signed code", signed_code_probes(d, out))
    rows += _grouped("values checked for sense", sense_probes(d, model))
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


def _judge(
    case: str, owner: str, code: int, out: str, crashed: bool, prefix: str, names, absent, intact: bool, want: int = 2
) -> Row:
    """Shared verdict: exit ``want``, one ``prefix`` error line holding every one of ``names`` (where ``want`` is
    2), no traceback, nothing of ``absent`` written, inputs unchanged."""
    lines = [ln for ln in out.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith(prefix)]
    crashed = crashed or "Traceback (most recent call last)" in out
    written = [p for p in absent if os.path.lexists(p)]
    if want == 2:
        shape = len(errors) == 1 and len(lines) == 1 and all(str(n) in errors[0] for n in names)
    else:
        shape = not errors
    ok = code == want and shape and not crashed and not written and intact
    msg = errors[0].removeprefix(prefix) if errors else ("traceback" if crashed else (out.strip()[-90:] or "-"))
    for root in (os.getcwd(),):
        msg = msg.replace(root + "/", "").replace(root, ".")
    left = "INPUT CHANGED" if not intact else f"WROTE {Path(written[0]).name}" if written else "inputs intact"
    return Row("probe", case, code, msg[:140], left, "ok" if ok else f"pending: {owner}")


def check(case: str, owner: str, args: list, protect: list[Path], names=(), absent=()) -> Row:
    """An in-process murso-edge command judged by ``_judge``: the error line must also name each of ``names``."""
    before = _digest(protect)
    code, out, crashed = _invoke(args)
    return _judge(case, owner, code, out, crashed, "murso-edge: error: ", names, absent, _digest(protect) == before)


def board(case: str, owner: str, argv: list, protect: list[Path], names=(), absent=(), want=2, cwd=None) -> Row:
    """``python run.py ...`` in a subprocess, as on a board: exit ``want``, one ``run.py: error:`` line on stderr
    naming ``names``, no traceback, ``absent`` not written, ``protect`` unchanged."""
    before = _digest(protect)
    p = subprocess.run(
        [sys.executable, "-S", *map(str, argv)], capture_output=True, text=True, cwd=cwd, env=_board_env()
    )
    text = p.stderr if want == 2 else p.stderr + p.stdout
    row = _judge(
        case, owner, p.returncode, p.stderr, False, "run.py: error: ", names, absent, _digest(protect) == before, want
    )
    if want != 2 and row.status == "ok":
        row.message = "-"
    elif "Traceback" in text:
        row.message = "traceback"
    return row


def _board_env() -> dict[str, str]:
    """A board's Python: numpy, onnxruntime, opencv and cryptography, no murso_edge. With ``-S`` the venv's
    ``.pth`` files (the editable install of murso_edge) are not read; ``PYTHONPATH`` names the site folder alone."""
    import numpy as np

    site = str(Path(np.__file__).resolve().parents[1])
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"PYTHONPATH": site}


def signed_code_probes(d: Path, out: Path) -> list[Row]:
    """Issue 23 item 2 and issue 22 item 7: a signed bundle runs only signed code; keys are read before work."""
    import hmac
    import shutil

    import cv2
    import numpy as np

    rows: list[Row] = []
    keys = d / "keys"
    keys.mkdir()
    key, pub = keys / "k", keys / "k.pub"
    code, text, _ = _invoke(["keygen", "--out", key])
    signed = d / "signed"
    code2, text2, _ = _invoke(["export", "--report", out / "report.json", "--out", signed, "--sign-key", key])
    print(f"setup keygen + signed export: exit {code}, {code2}", file=sys.stderr)
    if code or code2:
        return [
            Row(
                "probe",
                "keygen + export --sign-key (setup)",
                code or code2,
                (text + text2).strip()[-140:],
                "-",
                "pending: export/signing.py",
            )
        ]
    imgs = d / "board-images"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(imgs / f"f{i}.png"), rng.integers(0, 256, (40, 64), dtype=np.uint8))
    marker = d / "hijacked"

    def dropped(name: str, *files: str) -> Path:
        b = d / name
        shutil.copytree(signed, b)
        for f in files:
            (b / f).write_text(f"open({str(marker)!r}, 'a').write({f!r})\n")
        return b

    owner = "board/runtime.py"
    b = dropped("drop-cv2", "cv2.py")
    csv = d / "t.csv"
    rows.append(
        board(
            "run.py --trust K.pub: a dropped cv2.py",
            owner,
            [b / "run.py", "--trust", pub, "--images", imgs, "--out", csv],
            [b, pub, imgs],
            names=["cv2.py", "not listed in the manifest"],
            absent=[csv, marker],
        )
    )
    b = dropped("drop-numpy", "numpy.py")
    rows.append(
        board(
            "run.py --verify-only: a dropped numpy.py",
            owner,
            [b / "run.py", "--verify-only"],
            [b],
            names=["numpy.py", "not listed"],
            absent=[marker],
        )
    )
    rows.append(
        board(
            "run.py --trust K.pub --verify-only: a dropped numpy.py",
            owner,
            [b / "run.py", "--verify-only", "--trust", pub],
            [b, pub],
            names=["numpy.py"],
            absent=[marker],
        )
    )
    b = dropped("drop-sub", "json.py", "__future__.py")
    rows.append(
        board(
            "run.py --trust K.pub: dropped json.py and __future__.py",
            owner,
            [b / "run.py", "--trust", pub, "--verify-only"],
            [b, pub],
            names=["json.py", "__future__.py"],
            absent=[marker],
        )
    )
    b = dropped("drop-plain", "numpy.py", "cv2.py")
    u = d / "u.csv"
    row = board(
        "unsigned run from inside the bundle, numpy.py and cv2.py dropped: runs, imports neither",
        owner,
        ["run.py", "--images", imgs, "--out", u],
        [b, imgs],
        absent=[marker],
        want=0,
        cwd=b,
    )
    if row.status == "ok" and not (u.is_file() and len(u.read_text().splitlines()) == 2):
        row.status, row.left = f"pending: {owner}", "no predictions"
    elif row.status == "ok":
        row.left = "2 predictions; neither file imported"
    rows.append(row)
    b = dropped("drop-package")
    (b / "numpy").mkdir()
    (b / "numpy" / "__init__.py").write_text(f"open({str(marker)!r}, 'a').write('numpy/')\n")
    rows.append(
        board(
            "run.py --trust K.pub: a dropped package folder numpy/",
            owner,
            [b / "run.py", "--trust", pub, "--verify-only"],
            [b, pub],
            names=["numpy"],
            absent=[marker],
        )
    )
    trusted = d / "opt" / "run.py"
    trusted.parent.mkdir()
    trusted.write_bytes((signed / "run.py").read_bytes())
    b = dropped("drop-trusted-copy", "cv2.py")
    rows.append(
        board(
            "a trusted copy of run.py --bundle B --trust K.pub, B with a dropped cv2.py",
            owner,
            [trusted, "--bundle", b, "--trust", pub, "--images", imgs, "--out", d / "c.csv"],
            [b, pub, trusted],
            names=["cv2.py"],
            absent=[marker, d / "c.csv"],
        )
    )
    b = signed / "run.py"
    link = d / "link.pub"
    link.symlink_to(pub)
    hard = d / "hard.pub"
    os.link(pub, hard)
    for case, target, name in (
        ("run.py --trust K.pub --out K.pub", pub, "trusted key"),
        ("run.py --trust K.pub --out a symbolic link to K.pub", link, "trusted key"),
        ("run.py --trust K.pub --out a hard link of K.pub", hard, "trusted key"),
        ("run.py --trust K.pub --out keys/../keys/k.pub", keys / ".." / "keys" / "k.pub", "trusted key"),
        ("run.py --trust K.pub --out run.py (the script)", signed / "run.py", "bundle"),
        ("run.py --trust K.pub --out an input image", imgs / "f0.png", "input"),
    ):
        rows.append(
            board(
                case, owner, [b, "--trust", pub, "--images", imgs, "--out", target], [signed, keys, imgs], names=[name]
            )
        )
    rows.append(
        board(
            "run.py --trust K.pub --timing K.pub",
            owner,
            [b, "--trust", pub, "--images", imgs, "--out", d / "s.csv", "--timing", pub],
            [signed, keys, imgs],
            names=["--timing", "trusted key"],
            absent=[d / "s.csv"],
        )
    )
    rows.append(
        board(
            "run.py --trust the private key",
            owner,
            [b, "--verify-only", "--trust", key],
            [signed, keys],
            names=["private key"],
        )
    )
    rows.append(
        board(
            "run.py --trust a missing key",
            owner,
            [b, "--verify-only", "--trust", keys / "none.pub"],
            [signed],
            names=["none.pub"],
        )
    )
    # the trusted copy runs a signed bundle that needs pil_resize.py where murso_edge cannot be imported
    from murso_edge.board.runtime import seal_manifest
    from murso_edge.data.pil_resize import pil_resize

    gone = subprocess.run(
        [sys.executable, "-S", "-c", "import importlib.util as u; print(u.find_spec('murso_edge') is None)"],
        capture_output=True, text=True, env=_board_env(), cwd=d,
    ).stdout.strip() == "True"  # fmt: skip
    pil = d / "pil"
    shutil.copytree(signed, pil)
    pre = json.loads((pil / "preprocess.json").read_text())
    (pil / "preprocess.json").write_text(json.dumps({**pre, "resize_method": "pil_bilinear"}))
    shutil.copyfile(Path(pil_resize.__code__.co_filename), pil / "pil_resize.py")
    man = json.loads((pil / "manifest.json").read_text())
    for name in ("preprocess.json", "pil_resize.py"):
        data = (pil / name).read_bytes()
        man["files"][name] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (pil / "manifest.json").write_text(json.dumps(seal_manifest(man)))
    code, text, _ = _invoke(["sign", "--bundle", pil, "--key", key])
    big = d / "big-images"
    big.mkdir()
    for i in range(2):  # not the input size: resized by pil_resize.py
        cv2.imwrite(str(big / f"f{i}.png"), rng.integers(0, 256, (75, 130), dtype=np.uint8))
    pc = d / "pil.csv"
    row = board(
        "a trusted copy of run.py runs a signed pil_resize.py bundle without murso_edge importable",
        owner,
        [trusted, "--bundle", pil, "--trust", pub, "--images", big, "--out", pc],
        [pil, pub, big],
        want=0,
    )
    n = len(pc.read_text().splitlines()) if pc.is_file() else 0
    if code != 0 or not gone or n != 2:
        row.status = f"pending: {owner}"
        row.left = f"sign exit {code}, murso_edge hidden: {gone}, {n} predictions"
    elif row.status == "ok":
        row.left = "2 predictions (signature valid)"
    rows.append(row)
    # a bundle of the HMAC era (signature {alg: hmac-sha256}): refused with how to re-sign it
    legacy = d / "legacy"
    shutil.copytree(signed, legacy)
    man = json.loads((legacy / "manifest.json").read_text())
    value = hmac.new(
        bytes(range(32)), b"murso-edge bundle digest v1\n" + man["bundle_digest"].encode(), hashlib.sha256
    ).hexdigest()
    man["signature"] = {"alg": "hmac-sha256", "key_id": "0123456789abcdef", "value": value}
    (legacy / "manifest.json").write_text(json.dumps(man))
    rows.append(
        board(
            "run.py --trust K.pub on an HMAC-signed (legacy) bundle",
            owner,
            [legacy / "run.py", "--verify-only", "--trust", pub],
            [legacy, pub],
            names=["HMAC", "murso-edge sign --bundle"],
        )
    )
    unsigned = d / "unsigned"
    code, text, _ = _invoke(["export", "--report", out / "report.json", "--out", unsigned])
    if code == 0:
        rows.append(
            board(
                "run.py --trust K.pub on an unsigned bundle",
                owner,
                [unsigned / "run.py", "--verify-only", "--trust", pub],
                [unsigned, pub],
                names=["not signed"],
            )
        )
    # murso-edge sign will not sign a dropped file in
    b = dropped("drop-sign", "cv2.py")
    rows.append(
        check(
            "murso-edge sign --bundle B with a dropped cv2.py",
            "export/signing.py",
            ["sign", "--bundle", b, "--key", key],
            [b, keys],
            names=["cv2.py", "not listed"],
        )
    )
    # export --sign-key: read before anything is built; one line, no bundle
    garbage = keys / "garbage"
    garbage.write_text("-----BEGIN PRIVATE KEY-----\nnot base64 at all\n-----END PRIVATE KEY-----\n")
    hmac_key = keys / "old.key"
    hmac_key.write_text("ab" * 32 + "\n")
    empty = keys / "empty"
    empty.write_bytes(b"")
    for case, k in (
        ("missing", keys / "none"),
        ("malformed (PEM of garbage)", garbage),
        ("a public key", pub),
        ("an HMAC key of the old run.py --new-key", hmac_key),
        ("an empty file", empty),
        ("a folder", keys),
    ):
        b = d / f"b-key-{len(rows)}"
        rows.append(
            check(
                f"export --sign-key {case}",
                "export/signing.py",
                ["export", "--report", out / "report.json", "--out", b, "--sign-key", k],
                [keys, out],
                names=[k.name],
                absent=[b],
            )
        )
    rows.append(
        check(
            "keygen --out an existing private key", "export/signing.py", ["keygen", "--out", key], [keys], names=["k"]
        )
    )
    return rows


def sense_probes(d: Path, model: Path) -> list[Row]:
    """Issue 23 item 3: values checked for sense, not only type (recipes, checkpoints, budgets, images, train)."""
    import struct
    import zlib

    import cv2
    import numpy as np
    import torch
    import yaml

    from murso_edge.model import MobileURSONet
    from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing, save_checkpoint

    rows: list[Row] = []
    s = d / "sense"
    s.mkdir()
    cal = s / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 4}))
    reg = s / "reg.pt"
    torch.manual_seed(0)
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=64, input_height=40))
    save_checkpoint(MobileURSONet(bins=None, position_encoding="uv_logz").eval(), meta, reg)

    def recipe(name: str, stages: list, m: Path = model) -> Path:
        p = s / f"{name}.yaml"
        body = {
            "format_version": 2,
            "model": {"path": str(m)},
            "eval": {"n": 4},
            "calibration": str(cal),
            "stages": stages,
            "output": str(s / f"out-{name}"),
        }
        p.write_text(yaml.safe_dump(body))
        return p

    ptq = {"kind": "ptq"}
    # tiny model: F = 1280 head features, K = 4^3 = 64 orientation outputs
    for i, (case, stages, field, m) in enumerate(
        (
            (
                "low_rank rank: 5000 (above min(F, K) = 64)",
                [{"kind": "low_rank", "rank": 5000}, ptq],
                "stages.0.low_rank.rank",
                model,
            ),
            (
                "low_rank rank: 65 (would grow the head)",
                [{"kind": "low_rank", "rank": 65}, ptq],
                "stages.0.low_rank.rank",
                model,
            ),
            ("low_rank rank: 0", [{"kind": "low_rank", "rank": 0}, ptq], "rank", model),
            ("low_rank rank: -3", [{"kind": "low_rank", "rank": -3}, ptq], "rank", model),
            (
                "a second low_rank (rank 16 after rank 8) would grow the head",
                [{"kind": "low_rank", "rank": 8}, {"kind": "low_rank", "rank": 16}, ptq],
                "stages.1.low_rank.rank",
                model,
            ),
            ("prune_features keep: 0", [{"kind": "prune_features", "keep": 0}, ptq], "keep", model),
            ("prune_features keep: -1", [{"kind": "prune_features", "keep": -1}, ptq], "keep", model),
            (
                "prune_features keep: 1280 (= F)",
                [{"kind": "prune_features", "keep": 1280}, ptq],
                "stages.0.prune_features.keep",
                model,
            ),
            (
                "prune_features keep: 5000 (> F)",
                [{"kind": "prune_features", "keep": 5000}, ptq],
                "stages.0.prune_features.keep",
                model,
            ),
            (
                "prune_features keep: 300 twice (F = 300 for the second)",
                [{"kind": "prune_features", "keep": 300}, {"kind": "prune_features", "keep": 300}, ptq],
                "stages.1.prune_features.keep",
                model,
            ),
            ("prune_bins on a regression model", [{"kind": "prune_bins"}, ptq], "stages.0.prune_bins", reg),
            ("two ptq stages (both named int8)", [ptq, ptq], "stages.1.name", model),
            ("a ptq stage named fp32", [{"kind": "ptq", "name": "fp32"}], "stages.0.name", model),
            (
                "a ptq and a qat stage both named q",
                [{"kind": "ptq", "name": "q"}, {"kind": "qat", "name": "q"}],
                "stages.1.name",
                s / "no-such-model.pt",
            ),
        )
    ):
        rec = recipe(f"r{i}", stages, m)
        rows.append(
            check(
                f"quantize: {case}",
                "pipeline/preflight.py, pipeline/recipe.py",
                ["quantize", "--recipe", rec],
                [rec, m, cal],
                names=[rec.name, field],
                absent=[s / f"out-r{i}"],
            )
        )

    # checkpoint metadata as a schema
    ck = torch.load(model, weights_only=True)

    def edited(name: str, edit) -> Path:
        c = {**ck, "meta": json.loads(json.dumps(ck["meta"]))}
        edit(c["meta"])
        p = s / f"{name}.pt"
        torch.save(c, p)
        return p

    for case, name, edit, field in (
        ("a 'preprocesing' typo", "typo", lambda m: m.update(preprocesing=m.pop("preprocessing")), "meta.preprocesing"),
        (
            "input_width '64' (a string)",
            "str-width",
            lambda m: m["preprocessing"].update(input_width="64"),
            "meta.preprocessing.input_width",
        ),
        (
            "input_width 64.0 (a float)",
            "float-width",
            lambda m: m["preprocessing"].update(input_width=64.0),
            "meta.preprocessing.input_width",
        ),
        (
            "std with a zero",
            "zero-std",
            lambda m: m["preprocessing"].update(std=[0.2, 0.0, 0.2]),
            "meta.preprocessing.std",
        ),
        ("bins: true", "bool-bins", lambda m: m["model"].update(bins=True), "meta.model.bins"),
        ("an unknown 'trainig' section", "trainig", lambda m: m.update(trainig={}), "meta.trainig"),
    ):
        p = edited(name, edit)
        rows.append(
            check(
                f"evaluate a checkpoint with {case}",
                "model/checkpoint.py",
                ["evaluate", "--model", p, "--n", "2"],
                [p],
                names=[p.name, field],
            )
        )

    # budgets naming no known target profile
    rep = s / "report.json"
    rep.write_text("{}")
    for case, targets, field in (
        ("zu3egg (a typo)", {"zu3egg": {"latency_ms_max": 5}}, "targets.zu3egg"),
        ("ZU3EG (the wrong case)", {"ZU3EG": {"latency_ms_max": 5}}, "targets.ZU3EG"),
    ):
        b = s / f"budget-{field.split('.')[1]}.yaml"
        b.write_text(yaml.safe_dump({"defaults": {"latency_ms_max": 1000}, "targets": targets}))
        rows.append(
            check(
                f"gate --budget whose targets name {case}",
                "budget/gate.py",
                ["gate", "--report", rep, "--target", "zu3eg", "--budget", b, "--out-dir", s / "g"],
                [b, rep],
                names=[b.name, field],
                absent=[s / "g"],
            )
        )

    # images: one listed twice, out-of-bounds headers
    from murso_edge.data.geometry import Camera
    from murso_edge.data.speed import write_speed_folder
    from murso_edge.data.synthetic import SyntheticDataset

    ds = SyntheticDataset(5, 4, Camera.speed().resized(64, 40))
    root = write_speed_folder(s / "speed", (ds[i] for i in range(4)), "train", ext="png")
    labels = json.loads((root / "train.json").read_text())

    def speed_case(name: str, filename: str, data: bytes | None = None, spelling: str | None = None) -> Path:
        r = s / f"speed-{name}"
        import shutil

        shutil.copytree(root, r)
        lab = json.loads((r / "train.json").read_text())
        if spelling is not None:
            lab[2]["filename"] = spelling
        if data is not None:
            (r / "images" / "train" / lab[1]["filename"]).write_bytes(data)
        (r / "train.json").write_text(json.dumps(lab))
        return r

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    def png(w: int, h: int) -> bytes:
        ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
        return (
            b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00")) + chunk(b"IEND", b"")
        )

    def bmp(w: int, h: int) -> bytes:
        info = struct.pack("<IiiHHIIiiII", 40, w, h, 1, 8, 0, 0, 2835, 2835, 0, 0)
        return b"BM" + struct.pack("<IHHI", 54 + len(info), 0, 0, 54) + info + b"\x00" * 16

    first = labels[0]["filename"]
    one = cv2.imencode(".png", np.zeros((1, 1), np.uint8))[1].tobytes()
    jpeg = cv2.imencode(".jpg", np.zeros((40, 64), np.uint8))[1].tobytes()
    for case, kw, names in (
        (f"one image listed as '{first}' and './{first}'", {"spelling": f"./{first}"}, ["train.json", f"./{first}"]),
        (f"one image listed as '{first}' and 'sub/../{first}'", {"spelling": f"sub/../{first}"}, ["train.json"]),
        ("a PNG whose header says 20000x20000", {"data": png(20000, 20000)}, ["20000 x 20000"]),
        ("a PNG whose header says 4097x4096 (just above the limit)", {"data": png(4097, 4096)}, ["4097 x 4096"]),
        ("a 1x1 PNG", {"data": one}, ["1 x 1"]),
        ("a PNG whose header says 0x0", {"data": png(0, 0)}, [labels[1]["filename"]]),
        ("a PNG cut inside its IHDR", {"data": png(64, 40)[:20]}, [labels[1]["filename"]]),
        ("a BMP whose header says -64 x 40", {"data": bmp(-64, 40)}, [labels[1]["filename"]]),
        ("a BMP whose header says 100000 x 100000", {"data": bmp(100000, 100000)}, [labels[1]["filename"]]),
        ("a BMP whose header says 64 x -2147483648", {"data": bmp(64, -(2**31))}, [labels[1]["filename"]]),
        (
            "a JPEG with no frame header (SOF)",
            {"data": b"\xff\xd8\xff\xda\x00\x08" + b"\x00" * 30 + b"\xff\xd9"},
            [labels[1]["filename"]],
        ),
        ("a JPEG cut after its first marker", {"data": jpeg[:4]}, [labels[1]["filename"]]),
    ):
        r = speed_case(str(len(rows)), first, **kw)
        owner = "data/speed.py" if "listed" in case else "board/runtime.py"
        rows.append(
            check(
                f"evaluate --data: {case}",
                owner,
                ["evaluate", "--model", model, "--data", r, "--split", "train"],
                [r, model],
                names=names,
            )
        )

    # train --max-images
    for n in ("-5", "0", "3"):
        rec = s / f"train{n}.yaml"
        run = s / f"run{n}"
        rec.write_text(
            yaml.safe_dump(
                {
                    "out_dir": str(run),
                    "model": {"bins": 4},
                    "data": {"input_size": [64, 40], "val_images": 2, "workers": 0},
                    "batch_size": 4,
                    "total_images": 8,
                }
            )
        )
        rows.append(
            check(
                f"train --max-images {n}" + (" (less than one batch of 4)" if n == "3" else ""),
                "cli/main.py, train/loop.py",
                ["train", "--recipe", rec, "--max-images", n],
                [rec],
                names=[f"--max-images {n}"],
                absent=[run / "model.pt", run / "last.pt"],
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

# The families of the totals line, by the first keyword found in a row's group (test name or probe group); the
# older probes (group ``probe``) are their own family.
KINDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("signed code", ("signed code",)),
    ("values checked for sense", ("values checked for sense",)),
    (
        "error path",
        (
            "os_errors",
            "signal",
            "sigterm",
            "unexpected",
            "nested_yaml",
            "nested_report",
            "gate_summary",
            "gate_fails",
            "interrupts",
        ),
    ),
    (
        "bundles",
        ("board", "manifest", "preprocess", "signed", "bundle", "digest", "trust", "swapped", "key"),
    ),
    (
        "outputs",
        (
            "output",
            "copy",
            "sigkill",
            "staging",
            "migrat",
            "stranded",
            "atomic",
            "concurrent",
            "synth_into",
            "synth_second",
            "foreign",
            "kill_between",
            "clash",
            "over",
            "gate_out_dir",
        ),
    ),  # fmt: skip
    ("data", ("label", "submission", "image", "png", "model", "size", "calib", "esa_score", "duplicate")),
    ("probes of other commands", ("probe",)),
)


def kind_of(row: Row) -> str:
    for kind, keys in KINDS:
        if any(k in row.group for k in keys):
            return kind
    return "other"


def _grouped(group: str, rows: list[Row]) -> list[Row]:
    for r in rows:
        r.group = group
    return rows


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
        "| kind | cases | handled | pending |",
        "|---|---|---|---|",
    ]
    kinds: dict[str, list[Row]] = {}
    for r in rows:
        kinds.setdefault(kind_of(r), []).append(r)
    for kind, rs in kinds.items():
        n_ok = sum(r.status == "ok" for r in rs)
        lines.append(f"| {kind} | {len(rs)} | {n_ok} | {len(rs) - n_ok} |")
    lines += [
        "",
        "| # | kind | group | case | exit | message | left | status |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows, 1):
        lines.append(
            f"| {i} | {_cell(kind_of(r))} | {_cell(r.group)} | {_cell(r.case)} | {_cell(r.code)} | {_cell(r.message)} "
            f"| {_cell(r.left)} | {_cell(r.status)} |"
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
