"""``report.json`` and ``report.md`` of the quantize stage: the same figures, for scripts and for people."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def _row(name: str, m: dict[str, Any]) -> str:
    return (
        f"| {name} | {m['esa']:.5f} | {m['e_q_deg']:.3f} | {m['e_q_deg_median']:.3f} | {m['e_t_rel']:.5f} "
        f"| {m['e_t_m']:.4f} | {m['n_images']} |"
    )


def render_markdown(r: dict[str, Any]) -> str:
    d, p, lat = r["degradation"], r["params"], r["latency_ms"]
    onoff = {True: "on", False: "off"}
    lines = [
        f"# Quantization report: {r['recipe']['name']}",
        "",
        f"Model `{r['model']['path']}` (bins {r['model']['bins']}, input {r['model']['input_size'][0]}x"
        f"{r['model']['input_size'][1]}), evaluated on `{r['data']['eval']}` ({r['data']['n_images']} images), "
        f"calibrated on `{r['data']['calibration']}` ({r['data']['calibration_images']} images, "
        f"method {r['recipe']['quantize']['calibration']['method']}, equalisation "
        f"{onoff[r['steps']['equalize']]}, bias correction {onoff[r['steps']['bias_correction']]}).",
        "",
        "## Accuracy (same images, same decoding)",
        "",
        "| model | ESA | e_q mean (deg) | e_q median (deg) | e_t (rel) | e_t (m) | images |",
        "|---|---|---|---|---|---|---|",
        _row("float (torch)", r["float"]),
        _row("fp32 ONNX (onnxruntime)", r["float_onnx"]),
    ]
    if "float_prepared" in r:
        lines.append(_row("float after CLE/bias correction", r["float_prepared"]))
    lines += [
        _row("int8 QDQ ONNX (onnxruntime)", r["int8"]),
        "",
        f"**ESA degradation: {100 * d['esa_rel']:+.3f} % relative ({d['esa_abs']:+.5f} absolute)**; "
        f"e_q {d['e_q_deg_abs']:+.3f} deg, e_t {d['e_t_rel_abs']:+.5f}.",
        "",
        "## Size",
        "",
        "| | value |",
        "|---|---|",
        f"| parameters | {p['count']:,} |",
        f"| stored tensors, fp32 model | {p['bytes_fp32']:,} B |",
        f"| stored tensors, int8 model | {p['bytes_int8']:,} B |",
    ]
    for name, f in r["files"].items():
        lines.append(f"| `{name}` | {f['bytes']:,} B, sha256 `{f['sha256'][:16]}...` |")
    lines += [
        "",
        f"## Latency (this machine, onnxruntime CPU, batch 1, {lat['threads']} thread(s), median of {lat['runs']} "
        "interleaved runs; not a board figure)",
        "",
        "| model | median (ms) |",
        "|---|---|",
        f"| fp32 | {lat['fp32_ort']:.2f} |",
        f"| int8 | {lat['int8_ort']:.2f} |",
        f"| ratio int8 / fp32 | {lat['ratio_int8_fp32']:.3f} |",
        "",
        "## Versions",
        "",
        ", ".join(f"{k} {v}" for k, v in r["versions"].items()),
        "",
    ]
    return "\n".join(lines)


def write_reports(folder: Path, report: dict[str, Any]) -> None:
    (folder / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (folder / "report.md").write_text(render_markdown(report))
