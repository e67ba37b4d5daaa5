"""Which deploy backends exist, which CPU architectures each one builds for, and which numerics each one runs.

One table, read by three commands: a target profile's ``deploy:`` section is checked against it when the profile
loads (an unknown backend or arch is a broken profile, exit 2), ``gate`` asks it whether the profile's backend can
deploy the candidate on that arch (if not, the target does not pass: exit 1), and ``export`` asks
:func:`deploy_of` which backend and arch to build when the user names a target but no backend.

Why a table and not a property of each backend module: the gate must answer without importing the backends (ncnn,
onnxruntime, torch), and a profile must fail to load on a typo before anything is built.

Facts behind the table (issue 24): onnxruntime publishes aarch64 and x86_64 wheels, none for 32-bit ARM; ncnn
builds for armv7 (VFPv3 + NEON: the Cortex-A9), aarch64 and x86_64 with int8 kernels on each, and its int8 layers
take **symmetric int8 activations** (zero point 0, one scale per blob), so an onnxruntime PTQ candidate with
asymmetric uint8 activations does not map onto it exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, field_validator

from murso_edge.errors import UserError
from murso_edge.precision import Precision

ARCHES = ("armv7", "aarch64", "x86_64")


@dataclass(frozen=True)
class Backend:
    """A deploy backend: the arches it builds for, those where it runs int8 layers on integer kernels (elsewhere an
    int8 model would not be faster than fp32), and the activation formats its int8 layers take."""

    name: str
    arches: tuple[str, ...]
    int8_arches: tuple[str, ...]
    activation_formats: tuple[str, ...] | None  # "int8-symmetric", "uint8-asymmetric"; None: any QDQ format
    runs_on_board: str  # what the board needs, for the gate's line and docs/deploy.md


BACKENDS: dict[str, Backend] = {
    "onnxruntime": Backend(
        "onnxruntime",
        arches=("aarch64", "x86_64"),
        int8_arches=("aarch64", "x86_64"),
        activation_formats=None,  # QLinear kernels with any zero point, uint8 or int8
        runs_on_board="Python 3 + numpy + the onnxruntime wheel, bundle/run.py",
    ),
    "ncnn": Backend(
        "ncnn",
        arches=("armv7", "aarch64", "x86_64"),
        int8_arches=("armv7", "aarch64", "x86_64"),
        activation_formats=("int8-symmetric",),
        runs_on_board="the static murso-run executable (no Python, no shared libraries)",
    ),
}

# the recipe settings that make a candidate whose activations ncnn's int8 layers take
SYMMETRIC_INT8_SETTING = (
    "activations: {dtype: int8, symmetric: true} in the ptq stage (a QAT stage: scheme.activations: int8)"
)


def _known(value: str, table: tuple[str, ...] | list[str], what: str) -> str:
    if value not in table:
        raise ValueError(f"unknown {what} {value!r} (known: {', '.join(table)})")
    return value


class DeployOption(BaseModel):
    """One way to deploy a target: a backend and the arch it is built for."""

    model_config = ConfigDict(extra="forbid")

    backend: str
    arch: str

    @field_validator("backend")
    @classmethod
    def _backend(cls, v: str) -> str:
        return _known(v, list(BACKENDS), "backend")

    @field_validator("arch")
    @classmethod
    def _arch(cls, v: str) -> str:
        return _known(v, ARCHES, "arch")

    @property
    def label(self) -> str:
        return f"{self.backend}/{self.arch}"


class DeploySpec(DeployOption):
    """A target profile's ``deploy:`` section: the default backend and arch (what ``export --target`` builds and
    ``gate`` checks), and ``alternatives`` the board can also run (``export --backend`` picks one)."""

    alternatives: list[DeployOption] = []


def deploy_of(profile: Any) -> tuple[str, str]:
    """(backend, arch) that deploy a target profile (a ``TargetProfile``) by default: what ``export --target``
    builds when no ``--backend`` is given. A profile without ``deploy:`` is a user error (one line, exit 2): guessing
    a backend for it would build a bundle the board may not run."""
    spec = getattr(profile, "deploy", None)
    if spec is None:
        raise UserError(
            f"target profile {getattr(profile, 'name', '?')!r} names no deploy backend: add "
            "deploy: {backend: ..., arch: ...} to it (backends: " + ", ".join(BACKENDS) + ")"
        )
    return spec.backend, spec.arch


def builds_for(backend: str, arch: str) -> bool:
    return backend in BACKENDS and arch in BACKENDS[backend].arches


def runs_int8(backend: str, arch: str) -> bool:
    """Whether ``backend`` runs int8 layers on integer kernels on ``arch`` (what the int8 latency rate assumes)."""
    return builds_for(backend, arch) and arch in BACKENDS[backend].int8_arches


@dataclass(frozen=True)
class ActivationFormat:
    """How a QDQ artifact stores its quantized activations: the zero points' dtype, and ``symmetric`` when every
    one is an int8 0 (a uint8 zero point of 128 is still an offset: ncnn's int8 blobs have none to carry it).
    ``dtype`` None: no quantized activation (a float or weight-only graph)."""

    dtype: str | None
    symmetric: bool

    @property
    def name(self) -> str | None:
        if self.dtype is None:
            return None
        return f"{self.dtype}-{'symmetric' if self.symmetric else 'asymmetric'}"


def activation_format(model: Any) -> ActivationFormat:
    """Read the activation format from the artifact itself (a path or ModelProto): its non-constant
    QuantizeLinear nodes' zero points. The artifact is hash-checked against the report; the report's free-text
    ``scheme`` is not what runs, so it is not what decides."""
    import numpy as np
    import onnx
    from onnx import numpy_helper

    proto = model if isinstance(model, onnx.ModelProto) else onnx.load(str(Path(model)), load_external_data=False)
    g = proto.graph
    consts = {t.name: t for t in g.initializer}
    for n in g.node:
        if n.op_type == "Constant" and n.output:
            val = next((a.t for a in n.attribute if a.name == "value"), None)
            if val is not None:
                consts[n.output[0]] = val
    dtypes, symmetric = set(), True
    for n in g.node:
        if n.op_type != "QuantizeLinear" or n.input[0] in consts:
            continue  # a weight quantized in the graph is not an activation
        if len(n.input) < 3 or not n.input[2]:
            dtypes.add("uint8")  # ONNX's default zero point: uint8 0
            symmetric = False
            continue
        zp = consts.get(n.input[2])
        if zp is None:
            raise ValueError(f"QuantizeLinear {n.name!r}: zero point {n.input[2]!r} is not a constant")
        arr = numpy_helper.to_array(zp)
        dtypes.add(str(arr.dtype))
        if arr.dtype != np.int8 or np.any(arr != 0):
            symmetric = False
    if not dtypes:
        return ActivationFormat(None, True)
    dtype = "uint8" if "uint8" in dtypes else sorted(dtypes)[0]
    return ActivationFormat(dtype, symmetric and dtypes == {"int8"})


def numerics_refusal(backend: str, arch: str, precision: Precision, acts: ActivationFormat) -> str | None:
    """Why ``backend`` on ``arch`` cannot run a candidate of these numerics exactly, or None when it can.

    The backend must run the candidate's own integers and scales: a mismatch is refused, never re-calibrated."""
    if backend not in BACKENDS:
        return f"unknown backend {backend!r}"
    b = BACKENDS[backend]
    if arch not in b.arches:
        return f"{backend} has no {arch} build (it builds for {', '.join(b.arches)})"
    if precision.activations is None:
        return None  # float compute (fp32, or weight-only int8 dequantized to float): every backend runs it
    if backend == "ncnn":
        if precision.activations != 8:
            return f"ncnn's int8 layers take 8-bit activations, the candidate has {precision.activations}-bit ones"
        wide = [b_ for b_ in (precision.weights, *(x for _, x in precision.layers)) if b_ is not None and b_ > 8]
        if wide:
            return f"ncnn's int8 layers take weights of at most 8 bits, the candidate has {max(wide)}-bit ones"
    if acts.name is not None and b.activation_formats is not None and acts.name not in b.activation_formats:
        return (
            f"{backend}'s int8 layers take {' or '.join(f.replace('-', ' ') for f in b.activation_formats)} "
            f"activations, the candidate's are {acts.name.replace('-', ' ')}: quantize with {SYMMETRIC_INT8_SETTING}"
        )
    return None


def deploy_verdict(target: str, spec: DeploySpec | None, precision: Precision, acts: ActivationFormat) -> dict:
    """The gate's ``deploy`` entry: which backend and arch deploy ``target`` (its profile's ``deploy``), whether that
    backend runs this candidate's numerics (``status`` pass/fail, ``reason`` the one line when not), and the same for
    each alternative (information: the gate passes or fails on the default, which is what ``export`` builds)."""
    if spec is None:
        return {
            "backend": None,
            "arch": None,
            "status": "fail",
            "reason": f"target profile {target!r} names no deploy backend: add deploy: {{backend: ..., arch: ...}}",
            "activations": acts.name,
            "alternatives": [],
        }

    def one(opt: DeployOption) -> dict:
        reason = numerics_refusal(opt.backend, opt.arch, precision, acts)
        return {"backend": opt.backend, "arch": opt.arch, "status": "pass" if reason is None else "fail",
                "reason": reason}  # fmt: skip

    main = one(spec)
    main["runs_on_board"] = BACKENDS[spec.backend].runs_on_board
    return main | {"activations": acts.name, "alternatives": [one(a) for a in spec.alternatives]}
