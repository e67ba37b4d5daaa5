"""``murso-edge export``: the folder a user copies to the board.

Contents: ``model.qdq.onnx`` (``model.float.onnx`` in an fp32 bundle; the int8 QDQ artifact with pose decoding
appended, so the graph maps an image to ``position`` and ``quaternion``; standard ONNX operators, the input for TVM
or another runtime), ``model.onnx`` (the same graph as onnxruntime fuses it, saved offline without x86-only
rewrites: what ``run.py`` runs, with graph optimisations off, so that x86 and ARM execute the same kernels; see
``export/ort_optimize.py``), ``preprocess.json``, ``decoding.json`` (the bins' quaternions, for runtimes that would
rather decode themselves), ``run.py`` (the torch-free board runtime) and ``manifest.json`` (sha256 of every file,
the model card's metrics, the target profile, tool and library versions). Written to a staging folder and renamed
into place.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnxruntime import __version__ as ort_version

from murso_edge.budget.gate import select_candidate
from murso_edge.errors import UserError
from murso_edge.export.artifacts import REPORT_JSON, sha256_file, versions
from murso_edge.export.decode_graph import SQUARINGS, append_decoding
from murso_edge.export.onnx_graph import get_meta, save_onnx_atomic, set_meta
from murso_edge.export.ort_optimize import HOST_ONLY_OPTIMIZERS, optimize_offline
from murso_edge.io import staged_dir
from murso_edge.runtime import board

BUNDLE_FORMAT = "murso-edge-bundle"
CARD_KEYS = ("esa", "e_q_deg", "e_t_rel", "e_t_m", "n_images")


def _candidate_metrics(report: dict[str, Any], name: str) -> dict[str, Any]:
    if report.get("format_version") == 2:
        return report["candidates"][name]["metrics"]
    return report["int8"]


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def report_of(output: Path | str) -> Path:
    return Path(output) / REPORT_JSON


def export_bundle(
    report_path: Path,
    out: Path,
    target: str | None = None,
    candidate: str | None = None,
    sign_key: Path | None = None,
) -> dict[str, Any]:
    """Bundle one candidate of a run (default: the report's final one; ``fp32`` for the float twin)."""
    if not report_path.is_file():
        raise UserError(f"{report_path}: no report; run 'murso-edge quantize --recipe ...' first")
    try:
        report = json.loads(report_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:  # RecursionError: nested too deeply
        raise UserError(f"{report_path}: malformed report ({type(exc).__name__})") from None
    if not isinstance(report, dict):
        raise UserError(f"{report_path}: malformed report: not a JSON object")
    cand = select_candidate(report, report_path, candidate)
    art = report_path.parent / cand["file"]
    if not art.is_file() or sha256_file(art) != cand["sha256"]:
        raise UserError(f"{art}: missing or not the artifact the report describes (re-run quantize)")
    precision = cand["precision"] if cand["precision"] in ("int8", "fp32") else "fp32"
    metrics = _candidate_metrics(report, cand["name"])
    proto = onnx.load(str(art))
    meta = get_meta(proto)
    if meta is None:
        raise UserError(f"{art}: no murso_edge metadata")
    profile = None
    if target:
        from murso_edge.budget.targets import load_target

        profile = load_target(target).model_dump()

    decoded = append_decoding(proto, meta.model.orientation_bins(), meta.model.position_encoding)
    set_meta(decoded, meta)

    with staged_dir(out, inputs=[report_path.parent, report_path], kind="bundle") as stage:
        portable = "model.qdq.onnx" if precision == "int8" else "model.float.onnx"
        save_onnx_atomic(decoded, stage / portable)
        optimize_offline(stage / portable, stage / "model.onnx")
        pre = meta.preprocessing
        _write_json(
            stage / "preprocess.json",
            {
                "input_name": "image",
                "layout": "NCHW",
                "dtype": "float32",
                "batch": "dynamic",
                "input_width": pre.input_width,
                "input_height": pre.input_height,
                "grayscale_to_rgb": pre.grayscale_to_rgb,
                "scale": 1.0 / 255.0,
                "mean": list(pre.mean),
                "std": list(pre.std),
                "resize_method": pre.resize,
                "resize": "cv2.INTER_AREA when shrinking, cv2.INTER_LINEAR when enlarging"
                if pre.resize == "area"
                else "Pillow's antialiased bilinear (pil_resize.py, bit-exact), then x / 255 (torchvision ToTensor)",
                "camera_note": "the network was trained on the SPEED camera (fx = fy = 3003.41 px at 1920x1200); "
                "feed full frames, resized as a whole",
            },
        )
        dec: dict[str, Any] = {
            "in_graph": True,
            "position_encoding": meta.model.position_encoding,
            "bins": meta.model.bins,
            "power_iteration_squarings": SQUARINGS,
            "quaternion_convention": "scalar-first Hamilton, q_vbs2tango (SPEED)",
        }
        ob = meta.model.orientation_bins()
        if ob is not None:
            dec["bin_quaternions"] = np.round(ob.quaternions, 9).tolist()
            dec["redundant_bins"] = np.flatnonzero(ob.redundant).tolist()
            dec["bin_grid_indices"] = ob.indices.tolist()  # each output's index into the bins^3 grid
        _write_json(stage / "decoding.json", dec)
        shutil.copyfile(board.__file__, stage / "run.py")
        if pre.resize == "pil_bilinear":
            from murso_edge.data import pil_resize

            shutil.copyfile(pil_resize.__file__, stage / "pil_resize.py")
        files = {p.name: {"bytes": p.stat().st_size, "sha256": sha256_file(p)} for p in sorted(stage.iterdir())}
        manifest = {
            "format": BUNDLE_FORMAT,
            "format_version": 1,
            "model": "model.onnx",
            "graph": {
                "pre_optimized": True,
                "optimized_by": f"onnxruntime {ort_version} (ORT_ENABLE_ALL without {', '.join(HOST_ONLY_OPTIMIZERS)})",
                "load_with": "graph optimizations disabled (ORT_DISABLE_ALL)",
                "portable_model": portable,
            },
            "precision": precision,
            "runtime": "run.py",
            "inputs": {"image": ["batch", 3, pre.input_height, pre.input_width]},
            "outputs": {"position": ["batch", 3], "quaternion": ["batch", 4]},
            "files": files,
            "model_card": {
                "source_model": report.get("model"),
                "evaluated_on": report.get("data"),
                "float": {k: report["float"][k] for k in CARD_KEYS},
                "candidate": cand["name"],
                "this_bundle": {k: metrics[k] for k in CARD_KEYS},
                **({"int8": {k: metrics[k] for k in CARD_KEYS}} if precision == "int8" else {}),
                "degradation": cand["degradation"],
                "training": meta.training.get("data", ""),
            },
            "quantize_report_sha256": sha256_file(report_path),
            "target": profile,
            "requirements": ["numpy", "onnxruntime", "opencv-python-headless"],
            "versions": versions(),
        }
        manifest = board.seal_manifest(manifest)  # records bundle_digest: the hash of the manifest's content
        _write_json(stage / "manifest.json", manifest)
        if sign_key is not None:
            board.sign_manifest(stage / "manifest.json", sign_key)
            manifest = json.loads((stage / "manifest.json").read_text())
    return manifest
