"""``murso-edge export``: the folder a user copies to the board, for one deploy backend.

The bundle contract, shared by every backend (:mod:`murso_edge.export.backends`): ``preprocess.json``,
``decoding.json`` (the bins' quaternions and the position encoding, for runtimes that decode themselves),
``pil_resize.py`` for a model fed the authors' way, and ``manifest.json`` (sha256 of every file, the model card's
metrics, the backend and arch, the target profile, tool and library versions, the bundle digest and, with
``--sign-key``, an Ed25519 signature of it). The backend writes the model files (onnxruntime: the ONNX graphs and
``run.py``; ncnn: ``model.ncnn.param``/``.bin`` and ``ncnn.json``). Written to a staging folder and renamed into
place; the signing key is read and checked, and the backend/arch pair refused, before anything is built.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from murso_edge.board import runtime as board
from murso_edge.errors import UserError
from murso_edge.export.artifacts import REPORT_JSON, sha256_file, versions
from murso_edge.export.backends import ExportJob, check_backend_arch, deploy_defaults, load_backend
from murso_edge.export.decode_graph import SQUARINGS
from murso_edge.export.onnx_graph import get_meta
from murso_edge.export.signing import load_signing_key, manifest_text, signed
from murso_edge.io import staged_dir
from murso_edge.pipeline.report import load_report, select_candidate
from murso_edge.precision import Precision

CARD_KEYS = ("esa", "e_q_deg", "e_t_rel", "e_t_m", "n_images")


def _card(block: Any, path: Path, where: str) -> dict[str, Any]:
    """The model card's figures from one report section (a report is untrusted: a missing key is one line)."""
    if not isinstance(block, dict) or not all(k in block for k in CARD_KEYS):
        raise UserError(f"{path}: malformed report: '{where}' lacks one of {', '.join(CARD_KEYS)}")
    return {k: block[k] for k in CARD_KEYS}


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
    backend: str | None = None,
    arch: str | None = None,
) -> dict[str, Any]:
    """Bundle one candidate of a run (default: the report's final one; ``fp32`` for the float twin) for ``backend``
    (default: the one the target profile names, else onnxruntime) and ``arch``; with ``sign_key``, sign it (the key
    is read first: a missing or malformed key costs no build)."""
    default_backend, default_arch = deploy_defaults(target)
    if backend is None:
        backend = default_backend
    if arch is None and backend == default_backend:
        arch = default_arch
    check_backend_arch(backend, arch)
    key = load_signing_key(sign_key) if sign_key is not None else None
    report = load_report(report_path)
    cand = select_candidate(report, report_path, candidate)
    art = report_path.parent / cand["file"]
    if not art.is_file() or sha256_file(art) != cand["sha256"]:
        raise UserError(f"{art}: missing or not the artifact the report describes (re-run quantize)")
    try:
        numerics = Precision.of_candidate(cand)
    except ValueError as err:
        raise UserError(f"{report_path}: field 'candidates.{cand['name']}.precision': {err}") from None
    precision = numerics.label
    this_bundle = _card(cand["metrics"], report_path, f"candidates.{cand['name']}.metrics")
    float_card = _card(report.get("float"), report_path, "float")
    proto = onnx.load(str(art))
    meta = get_meta(proto)
    if meta is None:
        raise UserError(f"{art}: no murso_edge metadata")
    profile = None
    if target:
        from murso_edge.budget.targets import load_target

        profile = load_target(target).model_dump()
    job = ExportJob(report_path, cand, art, proto, meta, numerics, arch)
    builder = load_backend(backend)
    if hasattr(builder, "check"):  # refusals that need the candidate (ncnn: asymmetric activations) cost no staging
        builder.check(job)

    inputs = [report_path.parent, report_path, *([sign_key] if sign_key is not None else [])]
    with staged_dir(out, inputs=inputs, kind="bundle") as stage:
        built = builder.build(job, stage)
        pre = meta.preprocessing
        _write_json(
            stage / board.PREPROCESS_FILE,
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
            "in_graph": built.decoding_in_graph,
            "position_encoding": meta.model.position_encoding,
            "bins": meta.model.bins,
            "quaternion_convention": "scalar-first Hamilton, q_vbs2tango (SPEED)",
        }
        if built.decoding_in_graph:
            dec["power_iteration_squarings"] = SQUARINGS
        ob = meta.model.orientation_bins()
        if ob is not None:
            dec["bin_quaternions"] = np.round(ob.quaternions, 9).tolist()
            dec["redundant_bins"] = np.flatnonzero(ob.redundant).tolist()
            dec["bin_grid_indices"] = ob.indices.tolist()  # each output's index into the bins^3 grid
        _write_json(stage / "decoding.json", dec)
        if pre.resize == "pil_bilinear":
            from murso_edge.data import pil_resize

            shutil.copyfile(pil_resize.__file__, stage / board.PIL_RESIZE_FILE)
        files = {p.name: {"bytes": p.stat().st_size, "sha256": sha256_file(p)} for p in sorted(stage.iterdir())}
        manifest = {
            "format": board.BUNDLE_FORMAT,
            "format_version": board.BUNDLE_FORMAT_VERSION,
            "backend": backend,
            "arch": arch,
            **built.manifest,
            "precision": precision,
            "numerics": numerics.record(),
            "files": files,
            "model_card": {
                "source_model": report.get("model"),
                "evaluated_on": report.get("data"),
                "float": float_card,
                "candidate": cand["name"],
                "this_bundle": this_bundle,
                **({"int8": this_bundle} if precision == "int8" else {}),
                "degradation": cand["degradation"],
                "training": meta.training.get("data", ""),
            },
            "quantize_report_sha256": sha256_file(report_path),
            "target": profile,
            "requirements": built.requirements,
            "versions": versions(),
        }
        # bundle_digest: the hash of the manifest's content, which hashes every file; the signature signs that digest
        manifest = signed(manifest, key) if key is not None else board.seal_manifest(manifest)
        (stage / board.MANIFEST).write_text(manifest_text(manifest))
    return manifest
