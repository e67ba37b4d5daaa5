"""Deploy backends behind one seam: each turns one report candidate into the model files of a bundle.

A backend is a module with ``build(job, stage) -> BackendFiles``: it writes its files into the staging folder and
says what the manifest must record about them. Everything else a bundle is (pre-processing and decoding specs, the
file hashes, ``bundle_digest``, the signature, the staged write and rename) is :mod:`murso_edge.export.bundle`'s, in
one place. A third backend is one more module and one more ``BACKENDS`` entry.

``deploy_defaults(target)`` is the one lookup of which backend and arch deploy a target profile (its ``deploy``
block when it has one, else onnxruntime): export and gate both call it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import onnx

from murso_edge.deploy_targets import ARCHES
from murso_edge.deploy_targets import BACKENDS as DEPLOY_TABLE
from murso_edge.errors import UserError
from murso_edge.model.checkpoint import CheckpointMeta
from murso_edge.precision import Precision

DEFAULT_BACKEND = "onnxruntime"


@dataclass(frozen=True)
class BackendInfo:
    """What the CLI and the gate may know of a backend without importing it (its module may need a wheel)."""

    name: str
    module: str
    arches: tuple[str, ...]
    why_not: str  # the line for an arch it cannot deploy to


BACKENDS: dict[str, BackendInfo] = {
    "onnxruntime": BackendInfo(
        "onnxruntime",
        "murso_edge.export.backends.onnxruntime",
        DEPLOY_TABLE["onnxruntime"].arches,  # one table of what builds where: murso_edge.deploy_targets
        "the registry has no armv7 wheel of onnxruntime; deploy a Cortex-A9 with --backend ncnn",
    ),
    "ncnn": BackendInfo("ncnn", "murso_edge.export.backends.ncnn", DEPLOY_TABLE["ncnn"].arches, ""),
    # not a CPU backend: a QONNX graph for FINN's programmable-logic flow (no --arch; the gate's `bram` memory check
    # is its budget)
    "qonnx": BackendInfo(
        "qonnx",
        "murso_edge.export.backends.qonnx",
        (),
        "a QONNX graph is built for the FPGA fabric by FINN, not an arch",
    ),
}


@dataclass
class ExportJob:
    """One candidate of a run, checked and loaded: what every backend starts from."""

    report_path: Path
    candidate: dict[str, Any]  # the report's entry: name, file, sha256, precision, metrics, degradation
    artifact: Path  # the candidate's ONNX (QDQ for int8, float for fp32), its sha256 checked against the report
    proto: onnx.ModelProto
    meta: CheckpointMeta
    numerics: Precision
    arch: str | None


@dataclass
class BackendFiles:
    """What a backend wrote: ``manifest`` holds the keys it owns (``model``, ``runtime``, ``inputs``, ``outputs``,
    ``graph`` or ``backend_config``, ...); ``decoding_in_graph`` says whether the model itself decodes the pose."""

    manifest: dict[str, Any]
    decoding_in_graph: bool
    requirements: list[str] = field(default_factory=list)


def backend_info(name: str) -> BackendInfo:
    if name not in BACKENDS:
        raise UserError(f"--backend {name!r}: unknown backend (expected one of {', '.join(BACKENDS)})")
    return BACKENDS[name]


def check_backend_arch(backend: str, arch: str | None) -> None:
    """Refuse a backend/arch pair nothing can deploy (one line naming both)."""
    info = backend_info(backend)
    if arch is None:
        return
    if arch not in ARCHES:
        raise UserError(f"--arch {arch!r}: unknown arch (expected one of {', '.join(ARCHES)})")
    if arch not in info.arches:
        raise UserError(f"--backend {backend} --arch {arch}: not deployable ({info.why_not})")


def load_backend(name: str) -> ModuleType:
    return importlib.import_module(backend_info(name).module)


def _field(obj: Any, key: str) -> Any:
    return obj.get(key) if isinstance(obj, dict) else getattr(obj, key, None)


def deploy_defaults(target: str | Any | None) -> tuple[str, str | None]:
    """``(backend, arch)`` that deploy ``target`` (a profile name, path or loaded profile): the profile's
    ``deploy: {backend, arch}`` when it has one, else ``("onnxruntime", None)``."""
    if target is None:
        return DEFAULT_BACKEND, None
    profile = target
    if isinstance(target, str | Path):
        from murso_edge.budget.targets import load_target

        profile = load_target(str(target))
    deploy = _field(profile, "deploy")
    if deploy is None:
        return DEFAULT_BACKEND, None
    return str(_field(deploy, "backend") or DEFAULT_BACKEND), _field(deploy, "arch")
