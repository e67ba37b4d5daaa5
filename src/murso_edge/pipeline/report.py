"""Report v3 (``report.json`` and ``report.md``): the same figures, for scripts and for people.

``format_version: 3`` is v2 plus ``shift`` and ``shift_summary``: every model's figures on the shifted sets of
``eval.shift`` (``pipeline/report_shift.py``; ``shift`` is ``{}`` and ``shift_summary`` null without sets).
Everything below holds for v2 and v3 alike, and readers take both (:data:`STAGED_VERSIONS`).

``format_version: 2``: ``baseline`` (the input float model), ``stages`` (after each stage: parameters, bytes, ESA
where the stage changed the model), ``candidates`` (every artifact: precision, file, sha256, onnxruntime metrics,
degradation against the baseline), ``final`` (the candidate gate and export take by default). The final
candidate's metric keys (``esa``, ``e_q_deg``, ``e_t_rel``, ``e_t_m``, ``n_images``) and ``degradation.esa_rel``
sit at the top level, as in report v1; v1's ``float``, ``float_onnx``, ``int8`` sections are kept.

Reading one back is here too (:func:`load_report`, :func:`select_candidate`): ``gate`` and ``export`` take a
candidate from a report the same way, with the same checks.

A candidate's ``precision`` is the label of its typed precision (``fp32``, ``int8``, ``w8a32``, ``mixed``) and
``numerics`` its whole record (``murso_edge.precision``); ``numerics`` was added within v2, so readers take a v2
report without it by the label alone.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from murso_edge.errors import UserError
from murso_edge.export.artifacts import REPORT_JSON, REPORT_MD

REPORT_FORMAT = "murso-edge-report"
REPORT_VERSION = 3
STAGED_VERSIONS = (2, 3)  # report formats with a stage list and candidates (v1: one int8 section)
METRIC_KEYS = ("esa", "e_q_deg", "e_q_deg_median", "e_t_rel", "e_t_m", "n_images")


def metrics_of(res: dict[str, Any]) -> dict[str, Any]:
    """The report's metric block from an :func:`murso_edge.evaluate.score_predictions` result."""
    out = {k: res[k] for k in METRIC_KEYS}
    for k in METRIC_KEYS[:-1]:
        if not math.isfinite(out[k]):
            raise ValueError(f"metric {k} is not finite ({out[k]}): refusing to report it")
    out["by_distance"] = res["by_distance"]
    return out


def degradation(
    m: dict[str, Any],
    base: dict[str, Any],
    scores: np.ndarray | None = None,
    base_scores: np.ndarray | None = None,
) -> dict[str, float]:
    """Degradation of ``m`` against ``base``; with both models' per-image scores on the same images, also
    ``esa_rel_se``, the standard error of ``esa_rel`` as an estimate for other images of the same kind."""
    out = {
        "esa_rel": (m["esa"] - base["esa"]) / base["esa"],
        "esa_abs": m["esa"] - base["esa"],
        "e_q_deg_abs": m["e_q_deg"] - base["e_q_deg"],
        "e_t_rel_abs": m["e_t_rel"] - base["e_t_rel"],
    }
    se = paired_se_rel(scores, base_scores) if scores is not None and base_scores is not None else None
    if se is not None:
        out["esa_rel_se"] = se
    return out


def paired_se_rel(scores: np.ndarray, base_scores: np.ndarray) -> float | None:
    """Standard error of the relative ESA degradation from per-image scores of two models on the same images.

    Why: on this task a few percent of images have a bimodal orientation, and a small change flips one of them
    by up to pi, so the degradation over 2000 images moves by about +/-1 % between image sets (docs/qat.md, eight
    sets of 2000: this estimate from one set, 1.16 %, against 1.19 % measured across sets for the pow2 artifact).
    A budget of 1 % judged on one set must be read with it. Paired: the per-image differences, so what both models
    get wrong alike cancels. None when it cannot be estimated (fewer than two images, a non-positive baseline)."""
    s, b = np.asarray(scores, np.float64), np.asarray(base_scores, np.float64)
    if s.shape != b.shape or s.ndim != 1 or len(s) < 2 or not b.mean() > 0:
        return None
    d = s - b
    return float(d.std(ddof=1) / math.sqrt(len(d)) / b.mean())


def _pct_se(d: dict[str, Any]) -> str:
    se = d.get("esa_rel_se")
    return f"{100 * d['esa_rel']:+.3f} %" + (f" +/- {100 * se:.2f}" if isinstance(se, float) else "")


def _row(name: str, m: dict[str, Any], extra: str = "") -> str:
    return (
        f"| {name} | {m['esa']:.5f} | {m['e_q_deg']:.3f} | {m['e_q_deg_median']:.3f} | {m['e_t_rel']:.5f} "
        f"| {m['e_t_m']:.4f} | {m['n_images']} |{extra}"
    )


def render_markdown(r: dict[str, Any]) -> str:
    lines = [
        f"# Compression report: {r['recipe']['name']}",
        "",
        f"Model `{r['model']['path']}` (bins {r['model']['bins']}, input {r['model']['input_size'][0]}x"
        f"{r['model']['input_size'][1]}), evaluated on `{r['data']['eval']}` ({r['data']['n_images']} images); "
        f"calibration `{r['data']['calibration']}` ({r['data']['calibration_images']} images). "
        f"Stages: {' -> '.join(s['name'] for s in r['stages'])}. Final candidate: `{r['final']}`.",
        "",
        "## Stages (torch, after each stage)",
        "",
        "| # | stage | parameters | bytes (fp32) | ESA | e_q mean (deg) | e_t (rel) | seconds | candidates |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| - | baseline (input model) | {r['params']['count']:,} | {4 * r['params']['count']:,} | "
        f"{r['baseline']['esa']:.5f} | {r['baseline']['e_q_deg']:.3f} | {r['baseline']['e_t_rel']:.5f} | | |",
    ]
    for s in r["stages"]:
        m = s["metrics"]
        skipped = "(not scored: eval.after_stages false) | | " if s.get("changed") else "(unchanged) | | "
        figs = f"{m['esa']:.5f} | {m['e_q_deg']:.3f} | {m['e_t_rel']:.5f}" if m else skipped
        lines.append(
            f"| {s['index']} | {s['name']} | {s['params']:,} | {s['param_bytes']:,} | {figs} | {s['seconds']} "
            f"| {', '.join(s['candidates'])} |"
        )
    lines += [
        "",
        "## Candidates (onnxruntime, same images, same decoding)",
        "",
        "| candidate | precision | ESA | e_q mean (deg) | e_q median (deg) | e_t (rel) | e_t (m) | images "
        "| ESA vs baseline | parameter bytes | file bytes | latency (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in r["candidates"].values():
        lines.append(
            _row(
                f"`{c['name']}`" + (" (final)" if c["name"] == r["final"] else ""),
                c["metrics"],
                f" {_pct_se(c['degradation'])} | {c['param_bytes']:,} | {c['bytes']:,} | {c['latency_ms']:.2f} |",
            ).replace(f"| `{c['name']}`", f"| `{c['name']}` | {c['precision']}", 1)
        )
    parity = [c for c in r["candidates"].values() if "parity_esa_rel" in c]
    if parity:
        lines += [
            "",
            "Torch (fake-quant) vs onnxruntime: "
            + "; ".join(
                f"`{c['name']}` {c['torch_metrics']['esa']:.5f} vs {c['metrics']['esa']:.5f} "
                f"({100 * c['parity_esa_rel']:+.3f} %)"
                for c in parity
            ),
        ]
    from murso_edge.pipeline.report_shift import shift_markdown

    lines += shift_markdown(r)
    d = r["degradation"]
    lines += [
        "",
        f"**Final candidate `{r['final']}`: ESA {r['esa']:.5f}, degradation {_pct_se(d)} relative "
        f"({d['esa_abs']:+.5f} absolute)**; e_q {d['e_q_deg_abs']:+.3f} deg, e_t {d['e_t_rel_abs']:+.5f}."
        + (
            " (+/-: standard error over images; other images of the same kind may differ by that much.)"
            if "esa_rel_se" in d
            else ""
        ),
        "",
        "Files: " + ", ".join(f"`{n}` sha256 `{f['sha256'][:16]}...`" for n, f in r["files"].items()),
        "",
        f"Latency: this machine, onnxruntime CPU, batch 1, {r['latency_ms']['threads']} thread(s), median of "
        f"{r['latency_ms']['runs']} interleaved runs; not a board figure.",
        "",
        "## Versions",
        "",
        ", ".join(f"{k} {v}" for k, v in r["versions"].items()),
        "",
    ]
    return "\n".join(lines)


def write_reports(folder: Path, report: dict[str, Any]) -> None:
    (folder / REPORT_JSON).write_text(json.dumps(report, indent=2) + "\n")
    (folder / REPORT_MD).write_text(render_markdown(report))


# ------------------------------------------------------------------------------------------------ reading


def load_report(path: Path) -> dict[str, Any]:
    """``report.json`` as a dict, or one line naming the file (a report is untrusted input: gate and export read
    reports they did not write)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: report not found; run 'murso-edge quantize --recipe ...' first")
    try:
        rep = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError, RecursionError) as exc:
        raise UserError(f"{path}: malformed report ({type(exc).__name__})") from None
    if not isinstance(rep, dict):
        raise UserError(f"{path}: malformed report: not a JSON object")
    return rep


def is_staged(rep: dict[str, Any]) -> bool:
    """Whether a report has v2's layout (``baseline``, ``candidates``, ``final``): format v2 or v3."""
    return rep.get("format_version") in STAGED_VERSIONS


def _number(v: Any, path: Path, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise UserError(f"{path}: malformed report: '{field}' is not a finite number")
    return float(v)


def select_candidate(rep: dict[str, Any], path: Path, name: str | None) -> dict[str, Any]:
    """The candidate to gate or export: ``name``, else the report's final one (report v2 and v3); v1 reports have
    one, ``int8``.

    Returns ``{name, file, sha256, precision, metrics, degradation}`` (and ``numerics`` where the report has it).
    The degradation is re-derived from the
    candidate's and the baseline's ESA, and a report whose stated degradation disagrees with its own figures is refused.
    """
    if is_staged(rep):
        cands = rep.get("candidates")
        if not isinstance(cands, dict) or not cands:
            raise UserError(f"{path}: malformed report: missing section 'candidates'")
        name = name or rep.get("final")
        if name not in cands:
            raise UserError(f"{path}: no candidate {name!r} (candidates: {', '.join(sorted(cands))})")
        c = cands[name]
        base = rep.get("baseline")
        if not isinstance(c, dict) or not isinstance(base, dict) or not isinstance(c.get("metrics"), dict):
            raise UserError(f"{path}: malformed report: candidate {name!r} or 'baseline' incomplete")
        esa = _number(c["metrics"].get("esa"), path, f"candidates.{name}.metrics.esa")
        base_esa = _number(base.get("esa"), path, "baseline.esa")
        stated = c.get("degradation") if isinstance(c.get("degradation"), dict) else {}
        file, sha, precision, metrics = c.get("file"), c.get("sha256"), c.get("precision"), c["metrics"]
        where = f"candidates.{name}.degradation"
    else:
        if name not in (None, "int8"):
            raise UserError(f"{path}: a format v1 report has one candidate, 'int8'")
        name = "int8"
        for sect in ("float", "int8", "degradation", "files"):
            if not isinstance(rep.get(sect), dict):
                raise UserError(f"{path}: malformed report: missing section '{sect}'")
        esa = _number(rep["int8"].get("esa"), path, "int8.esa")
        base_esa = _number(rep["float"].get("esa"), path, "float.esa")
        stated, file, precision, metrics = rep["degradation"], "model_int8.onnx", "int8", rep["int8"]
        sha = rep["files"].get(file, {}).get("sha256") if isinstance(rep["files"].get(file), dict) else None
        where = "degradation"
    if base_esa <= 0:
        raise UserError(f"{path}: malformed report: baseline ESA {base_esa} is not positive")
    if not isinstance(file, str) or "/" in file or "\\" in file or file.startswith(".") or not isinstance(sha, str):
        raise UserError(f"{path}: malformed report: candidate {name!r} has no valid file name and sha256")
    derived = {"esa_rel": (esa - base_esa) / base_esa, "esa_abs": esa - base_esa}
    checks = [(where, stated)]
    if is_staged(rep) and name == rep.get("final") and isinstance(rep.get("degradation"), dict):
        checks.append(("degradation", rep["degradation"]))  # the top-level copy scripts read must agree too
    for where, stated in checks:
        _agrees(path, where, stated, derived)
    return {
        "name": name,
        "file": file,
        "sha256": sha,
        "precision": precision,
        "metrics": metrics,
        "degradation": derived,
        # the typed precision's record (report v2 after it was added, v3): export and gate read it, not the label
        **({"numerics": c["numerics"]} if is_staged(rep) and "numerics" in c else {}),
    }


def _agrees(path: Path, where: str, stated: dict[str, Any], derived: dict[str, float]) -> None:
    for k, v in derived.items():
        got = _number(stated.get(k), path, f"{where}.{k}")
        if abs(got - v) > 1e-9 + 1e-6 * abs(v):
            raise UserError(
                f"{path}: field '{where}.{k}' ({got:.6g}) disagrees with the report's own ESA figures ({v:.6g}): "
                "edited report?"
            )
