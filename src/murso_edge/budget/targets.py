"""Target profiles (``recipes/targets/*.yaml``): the onboard computer's memories and a calibrated throughput.

Latency here is an **estimate**: multiply-accumulates per frame divided by an effective MAC rate, calibrated from
published MobileNet-v2 latencies (~300 M MACs at 224x224) and scaled linearly with the clock. It says whether a
model is in the right range for a core, not what it will measure on the board. Users add a profile by dropping
a YAML file next to the shipped ones (or passing its path); no code changes.

A profile also names what deploys it (``deploy: {backend, arch, alternatives}``, checked against
:mod:`murso_edge.deploy_targets`): the int8 rate applies only where that backend runs int8 layers on integer
kernels on that arch, and a profile may give a backend its own measured rates (``throughput.backends``).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator

from murso_edge.config import load_config
from murso_edge.deploy_targets import BACKENDS, DeploySpec, runs_int8
from murso_edge.errors import UserError
from murso_edge.precision import Precision

# Shipped profiles live in the project's recipes/targets/ (next to src/ in a checkout or editable install).
TARGETS_DIR = Path(__file__).resolve().parents[3] / "recipes" / "targets"


def _targets_dirs() -> list[Path]:
    """Where profiles are looked up by name: the current project's recipes/targets/ first, then the shipped ones."""
    cwd = Path.cwd() / "recipes" / "targets"
    return [cwd, TARGETS_DIR] if cwd.resolve() != TARGETS_DIR.resolve() else [TARGETS_DIR]


class BackendRate(BaseModel):
    """A backend's own effective rates on this core (at the profile's ``reference_clock_mhz``), where measured: a
    figure left out falls back to the profile's generic one."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    fp32_gmacs: float | None = Field(None, gt=0)
    int8_gmacs: float | None = Field(None, gt=0)
    calibration: str  # where the figures come from


class Throughput(BaseModel):
    """Effective multiply-accumulates per second of the whole CPU cluster at ``reference_clock_mhz``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    fp32_gmacs: float = Field(gt=0)
    int8_gmacs: float = Field(gt=0)
    reference_clock_mhz: float = Field(gt=0)
    calibration: str  # where the figures come from (published latency, assumption for int8)
    backends: dict[str, BackendRate] = {}

    @field_validator("backends")
    @classmethod
    def _known_backends(cls, v: dict[str, BackendRate]) -> dict[str, BackendRate]:
        for name in v:
            if name not in BACKENDS:
                raise ValueError(f"unknown backend {name!r} (known: {', '.join(BACKENDS)})")
        return v


class TargetProfile(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str
    description: str = ""
    cpu: str
    cores: int = Field(ge=1)
    clock_mhz: float = Field(gt=0)
    l2_bytes: int = Field(gt=0)
    ocm_bytes: int = Field(gt=0)
    ddr_bytes: int = Field(gt=0)
    model_ddr_share: float = Field(gt=0, le=1)  # fraction of DDR the flight software grants the model
    simd: str = ""
    bram_bytes: int | None = Field(None, gt=0)  # on-chip RAM of the programmable logic (FPGA parts), issue 26
    throughput: Throughput
    deploy: DeploySpec | None = None  # None: nothing deploys this target, and the gate does not pass it
    sources: str = ""

    @property
    def model_memory_bytes(self) -> int:
        return int(self.ddr_bytes * self.model_ddr_share)

    def arch_for(self, backend: str) -> str | None:
        """The arch this profile deploys ``backend`` on (its default or one of its alternatives), else None."""
        if self.deploy is None:
            return None
        for opt in (self.deploy, *self.deploy.alternatives):
            if opt.backend == backend:
                return opt.arch
        return None

    def rate_gmacs(self, precision: Precision, backend: str | None = None) -> float:
        """Effective GMAC/s at this profile's clock for a model of ``precision`` run by ``backend`` (default: the
        profile's deploying backend): the integer rate where layers compute on integers (weights and activations
        quantized; sub-8-bit weights run on the same int8 kernels, no faster) *and* the backend runs int8 kernels
        on this profile's arch, else the float rate (a weight-only quantized model dequantizes and computes in
        float). The backend's own figure from ``throughput.backends`` where the profile gives one."""
        if backend is None and self.deploy is not None:
            backend = self.deploy.backend
        integer = precision.integer_compute
        arch = self.arch_for(backend) if backend is not None else None
        if integer and arch is not None:
            integer = runs_int8(backend, arch)
        own = self.throughput.backends.get(backend) if backend is not None else None
        if integer:
            rate = own.int8_gmacs if own and own.int8_gmacs else self.throughput.int8_gmacs
        else:
            rate = own.fp32_gmacs if own and own.fp32_gmacs else self.throughput.fp32_gmacs
        return rate * self.clock_mhz / self.throughput.reference_clock_mhz

    def estimate_latency_ms(self, macs: int, precision: Precision | str, backend: str | None = None) -> float:
        """Estimated latency of one frame (ms) at this profile's clock; ``precision`` typed, or its name."""
        if isinstance(precision, str):
            precision = Precision.parse(precision)
        return macs / (self.rate_gmacs(precision, backend) * 1e9) * 1e3

    def memory(self, field: str) -> int:
        """A memory size by name, for budget limits written as ``l2``, ``ocm`` or ``model_memory``."""
        table = {
            "l2": self.l2_bytes,
            "ocm": self.ocm_bytes,
            "ddr": self.ddr_bytes,
            "model_memory": self.model_memory_bytes,
            **({"bram": self.bram_bytes} if self.bram_bytes else {}),
        }
        if field not in table:
            raise UserError(f"unknown memory name {field!r} (expected one of {', '.join(table)})")
        return table[field]


def available_targets() -> list[str]:
    return sorted({p.stem for d in _targets_dirs() for p in d.glob("*.yaml")})


def load_target(name_or_path: str) -> TargetProfile:
    """A shipped profile by name (``zu3eg``) or any profile YAML by path."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return load_config(TargetProfile, p)
    for d in _targets_dirs():
        if (d / f"{name_or_path}.yaml").is_file():
            return load_config(TargetProfile, d / f"{name_or_path}.yaml")
    raise UserError(f"unknown target {name_or_path!r} (known: {', '.join(available_targets())}; or a YAML path)")
