"""``murso-edge gate``: check a report's candidate artifact (int8 or fp32) against a budget on a target; fail closed.

Exit codes: 0 every check passes, 1 a budget is exceeded, 2 the gate could not evaluate (missing or malformed
report, artifact whose hash does not match the report, unknown target, bad budget file). Measured values come
from ``report.json`` (ESA degradation, measured on the artifact) and from the static analysis of the artifact
itself (parameter bytes, peak activation bytes, MACs -> estimated latency on the target profile).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape

from pydantic import BaseModel, ConfigDict, field_validator

from murso_edge.budget.graph import analyse
from murso_edge.budget.targets import TargetProfile
from murso_edge.config import load_config
from murso_edge.deploy_targets import activation_format, deploy_verdict
from murso_edge.errors import UserError
from murso_edge.io import atomic_write
from murso_edge.pipeline.report import is_staged, load_report, select_candidate
from murso_edge.pipeline.report_shift import shift_checks
from murso_edge.precision import INT8, Precision

Limit = float | int | str | None


class Limits(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    esa_rel_max: float | None = None
    esa_abs_max: float | None = None
    param_bytes_max: Limit = None
    peak_activation_bytes_max: Limit = None
    latency_ms_max: float | None = None
    # shifted sets (report v3, eval.shift): the worst set's relative ESA degradation, the mean of E_shift / E_in
    max_esa_rel_shift: float | None = None
    max_g_factor: float | None = None
    # FPGA dataflow (issue 26): packed parameters + FINN's sliding-window line buffers in PL block RAM (e.g. `bram`)
    pl_memory_bytes_max: Limit = None

    @field_validator("*")
    @classmethod
    def _finite_non_negative(cls, v: Limit) -> Limit:
        # A NaN or negative limit can never be met: that is a broken budget (exit 2), not an exceeded one (exit 1).
        if isinstance(v, bool):
            raise ValueError("expected a number, a memory name or null, not a boolean")
        if isinstance(v, (int, float)) and (not math.isfinite(v) or v < 0):
            raise ValueError(f"a limit must be a finite number >= 0, got {v}")
        return v


class Budget(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    description: str = ""
    defaults: Limits = Limits()
    targets: dict[str, Limits] = {}

    def limits_for(self, target: str) -> Limits:
        merged = self.defaults.model_dump()
        if target in self.targets:
            merged.update(self.targets[target].model_dump(exclude_none=True))
        return Limits(**merged)


CHECKS = (
    # (check id, limit field, unit, description)
    ("esa_degradation_rel", "esa_rel_max", "ratio", "relative ESA degradation of the candidate vs the float input"),
    ("esa_degradation_abs", "esa_abs_max", "ESA", "absolute ESA degradation of the candidate vs the float input"),
    ("param_bytes", "param_bytes_max", "B", "parameter memory at deployed precision"),
    ("peak_activation_bytes", "peak_activation_bytes_max", "B", "peak activation memory of one inference"),
    ("latency_ms_estimate", "latency_ms_max", "ms", "ESTIMATED latency on the target (MACs / calibrated rate)"),
)


def _artifact(report_path: Path, cand: dict[str, Any]) -> Path:
    from murso_edge.export.artifacts import sha256_file

    art = report_path.parent / cand["file"]
    if not art.is_file():
        raise UserError(f"{art}: artifact of candidate {cand['name']!r} named in the report not found")
    if cand["sha256"] != sha256_file(art):
        raise UserError(f"{art}: sha256 differs from the report's (artifact changed after the run?)")
    return art


def _resolve_limit(value: Limit, target: TargetProfile, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, str):
        try:
            return float(target.memory(value))
        except UserError as exc:
            raise UserError(f"budget field '{name}': {exc}") from None
    return float(value)


def _pl_memory_check(graph, limits: Limits, target: TargetProfile) -> list[dict[str, Any]]:
    """PL block RAM of a FINN dataflow design: packed parameters + line buffers (``GraphReport.pl_memory_bytes``),
    against ``pl_memory_bytes_max``; no row when the budget does not set it (older gate outputs stay as they were)."""
    if limits.pl_memory_bytes_max is None:
        return []
    limit = _resolve_limit(limits.pl_memory_bytes_max, target, "pl_memory_bytes_max")
    value = float(graph.pl_memory_bytes)
    return [{
        "id": "pl_memory_bytes",
        "description": "PL block RAM: packed parameters + FINN sliding-window line buffers",
        "unit": "B", "value": value, "limit": limit, "limit_spec": limits.pl_memory_bytes_max,
        "margin": limit - value, "status": "pass" if value <= limit else "fail",
        "line_buffer_bits": graph.line_buffer_bits, "param_bytes_packed": graph.param_bytes_packed,
    }]  # fmt: skip


def verify_measurement(report_path: Path, rep: dict[str, Any], cand: dict[str, Any], art: Path) -> dict[str, float]:
    """Re-measure the candidate artifact (onnxruntime) and the float baseline (torch) on the report's evaluation
    data, and refuse a report whose ESA figures differ: the only check that catches figures edited consistently.
    Returns the re-measured degradation."""
    from murso_edge.data.sources import open_dataset
    from murso_edge.evaluate import evaluate_predictor, torch_predictor
    from murso_edge.model.checkpoint import load_checkpoint
    from murso_edge.runtime.ort import OrtPosePredictor

    if not is_staged(rep):
        raise UserError(f"{report_path}: --verify needs a format v2 or v3 report (re-run quantize)")
    recipe = rep.get("recipe") if isinstance(rep.get("recipe"), dict) else {}
    ev, model = recipe.get("eval", {}), recipe.get("model", {})
    if not isinstance(ev, dict) or not isinstance(model, dict) or "path" not in model:
        raise UserError(f"{report_path}: --verify: the report's recipe does not name its model and evaluation data")
    for key in ("n", "seed"):
        if ev.get(key) is not None and (not isinstance(ev[key], int) or isinstance(ev[key], bool) or ev[key] < 0):
            raise UserError(f"{report_path}: field 'recipe.eval.{key}': expected a non-negative integer")
    pred = OrtPosePredictor(art)
    data = open_dataset(ev.get("data", "synthetic"), ev.get("split", "test"), pred.meta, ev.get("n"), ev.get("seed"))
    pre, bs = pred.meta.preprocessing, int(ev.get("batch_size", 32))
    got, _ = evaluate_predictor(pred, data, pre, bs, progress="verify candidate")
    base_model, base_meta = load_checkpoint(model["path"])
    base, _ = evaluate_predictor(
        torch_predictor(base_model), data, base_meta.preprocessing, bs, progress="verify float"
    )
    stated_c = rep["candidates"][cand["name"]]["metrics"]["esa"]
    stated_b = rep["baseline"]["esa"]
    for what, measured, stated in (("candidate", got["esa"], stated_c), ("baseline", base["esa"], stated_b)):
        if abs(measured - stated) > 1e-6 * max(1.0, abs(stated)):
            raise UserError(
                f"{report_path}: --verify: the {what}'s ESA re-measured on {ev.get('data')}:{ev.get('split')} is "
                f"{measured:.6f}, the report says {stated:.6f}"
            )
    return {"esa_rel": (got["esa"] - base["esa"]) / base["esa"], "esa_abs": got["esa"] - base["esa"]}


def candidate_precision(rep: dict[str, Any], path: Path, name: str) -> Precision:
    """The typed precision the report declares for candidate ``name`` (report v1: its one int8 candidate)."""
    if not is_staged(rep):
        return INT8
    try:
        return Precision.of_candidate(rep["candidates"][name])
    except ValueError as exc:
        raise UserError(f"{path}: malformed report: field 'candidates.{name}.numerics': {exc}") from None


def evaluate_gate(
    report_path: Path, target: TargetProfile, budget: Budget, candidate: str | None = None, verify: bool = False
) -> dict[str, Any]:
    rep = load_report(report_path)
    cand = select_candidate(rep, report_path, candidate)
    precision = candidate_precision(rep, report_path, cand["name"])
    art = _artifact(report_path, cand)
    if verify:
        cand["degradation"] = verify_measurement(report_path, rep, cand, art)
    graph = analyse(art)  # memory and MACs from the artifact itself, not from the report
    # the report's precision picks the latency rate, so it must be the artifact's: quantized activations are what
    # QuantizeLinear nodes make; a float or weight-only graph has none
    if (precision.activations is not None) != graph.quantized:
        raise UserError(
            f"{report_path}: field 'candidates.{cand['name']}.precision': the report says {precision.name} but "
            f"{art.name} {'quantizes' if graph.quantized else 'does not quantize'} its activations (edited report?)"
        )
    try:
        acts = activation_format(art)
    except ValueError as exc:
        raise UserError(f"{art}: {exc}") from None
    deploy = deploy_verdict(target.name, target.deploy, precision, acts)
    measured = {
        "esa_degradation_rel": cand["degradation"]["esa_rel"],
        "esa_degradation_abs": cand["degradation"]["esa_abs"],
        # mixed precision (issue 26): weights at their real bit widths, packed (budget.graph.analyse)
        "param_bytes": graph.param_bytes_packed if precision.label == "mixed" else graph.param_bytes,
        "peak_activation_bytes": graph.peak_activation_bytes,
        "latency_ms_estimate": target.estimate_latency_ms(graph.macs, precision),
    }
    limits = budget.limits_for(target.name)
    checks = []
    for cid, field, unit, desc in CHECKS:
        limit = _resolve_limit(getattr(limits, field), target, field)
        value = float(measured[cid])
        if limit is None:
            status, margin = "skipped", None
        else:
            status = "pass" if value <= limit else "fail"
            margin = limit - value
        checks.append(
            {
                "id": cid,
                "description": desc,
                "unit": unit,
                "value": value,
                "limit": limit,
                "limit_spec": getattr(limits, field),
                "margin": margin,
                "status": status,
            }
        )
    checks += _pl_memory_check(graph, limits, target)  # a row only where the budget sets pl_memory_bytes_max
    checks += shift_checks(rep, report_path, cand["name"], limits)  # rows only where the report has shift sets
    return {
        "report": str(report_path),
        "candidate": cand["name"],
        "precision": precision.label,
        "numerics": precision.record(),
        "verified": verify,
        "artifact": str(art),
        "target": target.name,
        "target_description": target.description,
        "passed": all(c["status"] != "fail" for c in checks) and deploy["status"] == "pass",
        "deploy": deploy,
        "checks": checks,
        "graph": {"macs": graph.macs, "params": graph.params, "precision": precision.label},
        "note": "latency is an estimate from the target profile's calibrated MAC rate, not a board measurement",
    }


def default_budget_path() -> Path:
    """``recipes/budgets/default.yaml`` of the current project if it has one, else the shipped default: a gate run
    from another folder (a CI job's checkout of the flight software) must not fail on a relative default path."""
    from murso_edge.budget.targets import TARGETS_DIR

    here = Path("recipes") / "budgets" / "default.yaml"
    return here if here.is_file() else TARGETS_DIR.parent / "budgets" / "default.yaml"


def load_budget(path: Path, overrides: list[str], also_known: tuple[str, ...] | list[str] = ()) -> Budget:
    """The budget at ``path``; a ``targets:`` key that names no known profile is refused, since its limits would
    never apply (a ``zu3egg`` typo let a failing model pass on the defaults). Known: the profiles found by name
    (``available_targets``) and ``also_known`` (the name of a profile the gate was given by path)."""
    from difflib import get_close_matches

    from murso_edge.budget.targets import available_targets

    budget = load_config(Budget, path, overrides)
    known = sorted({*available_targets(), *also_known})
    for name in budget.targets:
        if name not in known:
            near = get_close_matches(name, known, n=1)
            hint = f"did you mean '{near[0]}'? " if near else ""
            raise UserError(
                f"{path}: field 'targets.{name}': no target profile of that name ({hint}known: {', '.join(known)})"
            )
    return budget


def _fmt(v: float | None, unit: str) -> str:
    if v is None:
        return "-"
    if unit == "B":
        return f"{v:,.0f} B"
    if unit == "ratio":
        return f"{100 * v:+.3f} %"
    if unit == "ms":
        return f"{v:.1f} ms"
    if unit == "factor":
        return f"{v:.3f}"
    return f"{v:+.5f}"


ROW_HEADER = ("check", "status", "measured", "limit", "margin")
STATUS = {"pass": "PASS", "fail": "FAIL", "skipped": "skip"}


def gate_rows(g: dict[str, Any]) -> list[tuple[str, str, str, str, str]]:
    """The gate's checks as formatted cells (:data:`ROW_HEADER`): the one rendering the Markdown summary and the
    command's terminal table share."""
    return [
        (c["description"], STATUS[c["status"]], _fmt(c["value"], c["unit"]), _fmt(c["limit"], c["unit"]),
         _fmt(c["margin"], c["unit"]))
        for c in g["checks"]
    ]  # fmt: skip


def _deploy_label(g: dict[str, Any]) -> str:
    d = g.get("deploy") or {}
    return f"{d['backend']}/{d['arch']}" if d.get("backend") else "no backend"


def gate_title(g: dict[str, Any]) -> str:
    return (
        f"gate on {g['target']} ({_deploy_label(g)}), candidate {g['candidate']} ({g['precision']}): "
        f"{'PASSED' if g['passed'] else 'FAILED'}"
    )


def deploy_line(g: dict[str, Any]) -> str:
    """One line: which backend deploys the target, or why none can (then the gate fails)."""
    d = g["deploy"]
    if d["status"] == "fail":
        return f"no backend deploys {g['target']} for candidate {g['candidate']}: {d['reason']}"
    line = f"deployed on {g['target']} by {d['backend']} ({d['arch']}): {d['runs_on_board']}"
    alts = [f"{a['backend']}/{a['arch']}" + ("" if a["status"] == "pass" else " (cannot: " + a["reason"] + ")")
            for a in d["alternatives"]]  # fmt: skip
    return line + (f"; alternatives: {', '.join(alts)}" if alts else "")


def gate_markdown(g: dict[str, Any]) -> str:
    lines = [
        f"### murso-edge gate: {'PASSED' if g['passed'] else 'FAILED'} on `{g['target']}` ({g['target_description']})",
        "",
        f"Deploy backend: {deploy_line(g)}.",
        "",
        "| " + " | ".join(ROW_HEADER) + " |",
        "|" + "---|" * len(ROW_HEADER),
        *("| " + " | ".join(row) + " |" for row in gate_rows(g)),
        "",
        f"Artifact `{g['artifact']}`, {g['graph']['macs']:,} MACs per frame. {g['note']}.",
        "",
    ]
    return "\n".join(lines)


def gate_junit(g: dict[str, Any]) -> str:
    fails = sum(c["status"] == "fail" for c in g["checks"]) + (g["deploy"]["status"] == "fail")
    skipped = sum(c["status"] == "skipped" for c in g["checks"])
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<testsuite name="murso-edge-gate.{escape(g["target"])}" tests="{len(g["checks"]) + 1}" failures="{fails}" '
        f'skipped="{skipped}" errors="0">',
        f'  <testcase classname="murso_edge.gate.{escape(g["target"])}" name="deploy_backend">',
    ]
    line = escape(deploy_line(g), {chr(34): "&quot;"})
    if g["deploy"]["status"] == "fail":
        out.append(f'    <failure message="{line}">no backend can deploy the candidate on the target</failure>')
    out += [f"    <system-out>{escape(deploy_line(g))}</system-out>", "  </testcase>"]
    for c in g["checks"]:
        out.append(f'  <testcase classname="murso_edge.gate.{escape(g["target"])}" name="{escape(c["id"])}">')
        text = f"measured {_fmt(c['value'], c['unit'])}, limit {_fmt(c['limit'], c['unit'])}"
        if c["status"] == "fail":
            out.append(
                f'    <failure message="{escape(text, {chr(34): "&quot;"})}">{escape(c["description"])}</failure>'
            )
        elif c["status"] == "skipped":
            out.append("    <skipped/>")
        out.append(f"    <system-out>{escape(text)}</system-out>")
        out.append("  </testcase>")
    out.append("</testsuite>")
    return "\n".join(out) + "\n"


def write_gate_outputs(g: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"gate.json": json.dumps(g, indent=2) + "\n", "gate.md": gate_markdown(g), "junit.xml": gate_junit(g)}
    paths = {}
    for name, text in files.items():
        with atomic_write(out_dir / name) as f:
            f.write(text)
        paths[name] = out_dir / name
    return paths
