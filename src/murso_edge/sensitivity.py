"""Layer sensitivity to low bit widths: the ESA change when *one* layer's weights go to 4, 3 or 2 bits (or its input
activation to 4 bits), everything else float, on a validation split, paired per image with its standard error.

What it simulates, and why this way:

- On the deployable float model (BatchNorm folded, Dropout removed: ``qat.prepare.deployable_float``), the network
  the QAT stage quantizes. Weights: per-output-channel symmetric, narrow range (``qat.scheme.weight_range``:
  2^b - 1 levels, scale max|w| / (2^(b-1) - 1)), no retraining: a ranking for the search, not an accuracy claim.
  Input activations: per-tensor asymmetric over 2^b codes, range = min/max of that layer's float input on the
  scored images (what MinMax calibration would set). Plain torch (no PT2E): one forward per (layer, setting).
- Orientation flips (docs/qat.md): a perturbed model sends a few images to another orientation mode (a change
  of > 0.5 rad from the float model's own prediction); each is worth ~1 ESA point at n = 300 and they come and go
  under *any* perturbation, so they drown the ranking of small effects. The table therefore reports, per setting,
  the change on the images that did not flip (``rest``: the smooth quantization error) and the flip count
  separately; the search ranks by ``rest`` plus the measured flips' cost (:func:`score`). The split-half
  reliability (rank correlation of the layer scores on even vs odd images) of both figures is written alongside,
  so whether excluding flips helps is measured, not assumed.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from murso_edge.metrics.esa import esa_score, orientation_error
from murso_edge.model.ursonet import MobileURSONet
from murso_edge.progress import say

FLIP_RAD = 0.5  # an orientation change from the float model's own prediction larger than this is a flip


class SensitivitySettings(BaseModel):
    """What one sensitivity run measures (``mixed_precision.sensitivity`` in a recipe, the CLI's defaults)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    split: str = "val"
    seed: int | None = 1
    n: int = Field(256, ge=8)
    batch_size: int = Field(64, ge=1)
    weight_bits: list[int] = [4, 3, 2]
    input_bits: list[int] = [4]


@dataclass
class Images:
    """The scored images, pre-processed once, with their labels."""

    x: np.ndarray  # (N, 3, H, W) float32
    q: np.ndarray
    t: np.ndarray


def load_images(data, pre, n: int) -> Images:
    from murso_edge.data.preprocess import to_input

    samples = [data[i] for i in range(min(n, len(data)))]
    x = np.stack([to_input(s.image, pre) for s in samples]).astype(np.float32)
    return Images(x, np.stack([s.q for s in samples]), np.stack([s.t for s in samples]))


def quantize_weight(w: torch.Tensor, bits: int) -> torch.Tensor:
    """Per-output-channel symmetric narrow-range fake quantization (the QAT scheme's weight grid at ``bits``)."""
    qmax = 2 ** (bits - 1) - 1
    s = w.detach().abs().flatten(1).amax(1).clamp(min=1e-12) / qmax
    shape = (-1,) + (1,) * (w.dim() - 1)
    return torch.clamp(torch.round(w / s.view(shape)), -qmax, qmax) * s.view(shape)


class _InputQuant:
    """Forward pre-hook: per-tensor asymmetric fake quantization of a layer's input to ``bits`` over [lo, hi]."""

    def __init__(self, lo: float, hi: float, bits: int) -> None:
        lo, hi = min(lo, 0.0), max(hi, 0.0)
        self.levels = 2**bits - 1
        self.scale = max(hi - lo, 1e-12) / self.levels
        self.zp = round(-lo / self.scale)

    def __call__(self, module, args):
        x = args[0]
        q = torch.clamp(torch.round(x / self.scale) + self.zp, 0, self.levels)
        return ((q - self.zp) * self.scale,)


def layers_of(model: torch.nn.Module) -> list[str]:
    return [n for n, m in model.named_modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]


@torch.no_grad()
def _predict(model: MobileURSONet, images: Images, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    qs, ts = [], []
    for i in range(0, len(images.x), batch_size):
        q, t = model.predict(torch.from_numpy(images.x[i : i + batch_size]))
        qs.append(q.numpy().astype(np.float64))
        ts.append(t.numpy().astype(np.float64))
    return np.concatenate(qs), np.concatenate(ts)


def block_of(layer: str, n_blocks: int) -> int:
    """The ``features`` block a layer sits in (``features.5.conv.0.0`` -> 5); the heads come after the last."""
    parts = layer.split(".")
    return int(parts[1]) if parts[0] == "features" else n_blocks


@torch.no_grad()
def _run_from(model: MobileURSONet, start: int, x: torch.Tensor, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Decoded poses from block ``start`` on, given that block's float input ``x`` (all images): a layer's change
    only moves what comes after it, so the blocks before it are run once per block, not once per setting."""
    from murso_edge.model.ursonet import decode_orientation, decode_position

    qs, ts = [], []
    for i in range(0, len(x), batch_size):
        h = x[i : i + batch_size]
        if start < len(model.features):
            for blk in model.features[start:]:
                h = blk(h)
            h = torch.flatten(torch.nn.functional.adaptive_avg_pool2d(h, 1), 1)
        pos, ori = model.forward_head(h)
        qs.append(decode_orientation(ori, model.bins).numpy().astype(np.float64))
        ts.append(decode_position(pos, model.config.position_encoding).numpy().astype(np.float64))
    return np.concatenate(qs), np.concatenate(ts)


@torch.no_grad()
def _advance(model: MobileURSONet, k: int, x: torch.Tensor, batch_size: int) -> torch.Tensor:
    """Block ``k``'s float output (the pooled features after the last block)."""
    out = []
    for i in range(0, len(x), batch_size):
        h = model.features[k](x[i : i + batch_size])
        if k == len(model.features) - 1:
            h = torch.flatten(torch.nn.functional.adaptive_avg_pool2d(h, 1), 1)
        out.append(h)
    return torch.cat(out)


@torch.no_grad()
def input_ranges(model: MobileURSONet, images: Images, batch_size: int) -> dict[str, tuple[float, float]]:
    """Min and max of every Conv/Linear layer's float input over the images."""
    ranges: dict[str, list[float]] = {}
    hooks = []
    for name, m in model.named_modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)):

            def hook(mod, args, name=name):
                lo, hi = float(args[0].min()), float(args[0].max())
                r = ranges.setdefault(name, [lo, hi])
                r[0], r[1] = min(r[0], lo), max(r[1], hi)

            hooks.append(m.register_forward_pre_hook(hook))
    try:
        _predict(model, images, batch_size)
    finally:
        for h in hooks:
            h.remove()
    return {k: (v[0], v[1]) for k, v in ranges.items()}


def paired(base: np.ndarray, new: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """Relative ESA change of ``new`` against ``base`` (per-image scores), with the paired standard error:
    (mean(new - base) / mean(base), SE of that ratio's numerator over the same denominator)."""
    if mask is not None:
        base, new = base[mask], new[mask]
    d = new - base
    m = float(base.mean())
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
    return {"esa_rel": float(d.mean()) / m, "esa_rel_se": se / m, "n": int(len(d))}


def score(entry: dict[str, Any]) -> float:
    """The figure the search ranks a setting by: the relative ESA change of the non-flipped images plus the flips'
    own measured share of the whole change (so a layer that flips many images is not called harmless)."""
    return entry["rest"]["esa_rel"] + entry["flip_share"]


def measure(model: MobileURSONet, images: Images, cfg: SensitivitySettings, layers: list[str] | None = None,
            progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """One row per (layer, setting): the ESA change of all images and of the non-flipped ones, with SE."""
    from murso_edge.qat.prepare import deployable_float

    t0 = time.time()
    base_model = deployable_float(model)
    q0, t0_ = _predict(base_model, images, cfg.batch_size)
    base = esa_score(images.q, images.t, q0, t0_)["per_image"]["score"]
    ranges = input_ranges(base_model, images, cfg.batch_size)
    n_blocks = len(base_model.features)
    layers = sorted(layers or layers_of(base_model), key=lambda p: block_of(p, n_blocks))  # stable: graph order
    modules = dict(base_model.named_modules())
    rows = []
    settings = [("weights", b) for b in cfg.weight_bits] + [("input", b) for b in cfg.input_bits]
    x, at = torch.from_numpy(images.x), 0  # ``x``: the float input of block ``at``
    for k, layer in enumerate(layers):
        blk = block_of(layer, n_blocks)
        while at < blk:
            x, at = _advance(base_model, at, x, cfg.batch_size), at + 1
        mod = modules[layer]
        for what, bits in settings:
            if what == "weights":
                saved = mod.weight.data.clone()
                mod.weight.data.copy_(quantize_weight(saved, bits))
                try:
                    q, t = _run_from(base_model, at, x, cfg.batch_size)
                finally:
                    mod.weight.data.copy_(saved)
            else:
                h = mod.register_forward_pre_hook(_InputQuant(*ranges[layer], bits))
                try:
                    q, t = _run_from(base_model, at, x, cfg.batch_size)
                finally:
                    h.remove()
            s = esa_score(images.q, images.t, q, t)["per_image"]["score"]
            flip = orientation_error(q0, q) > FLIP_RAD
            d = s - base
            rows.append({
                "layer": layer, "what": what, "bits": bits, "params": int(mod.weight.numel()),
                "all": paired(base, s), "rest": paired(base, s, ~flip), "flips": int(flip.sum()),
                "flip_share": float(d[flip].sum() / base.sum()),
                "split_half": [paired(base[h::2], s[h::2], ~flip[h::2])["esa_rel"] for h in (0, 1)],
                "split_half_all": [paired(base[h::2], s[h::2])["esa_rel"] for h in (0, 1)],
            })  # fmt: skip
        if progress:
            say(f"sensitivity: {k + 1}/{len(layers)} layers ({layer}), {time.time() - t0:.0f} s")
    return {
        "format_version": 1,
        "n_images": int(len(base)),
        "float_esa": float(base.mean()),
        "settings": cfg.model_dump(),
        "flip_rad": FLIP_RAD,
        "rows": rows,
        "reliability": reliability(rows),
        "wall_s": round(time.time() - t0, 1),
    }


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def reliability(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Split-half rank correlation (even vs odd images) of the layers' changes per setting, for the ESA change of
    all images and of the non-flipped ones: the higher, the more a ranking on one half predicts the other."""
    out: dict[str, dict[str, float]] = {}
    for key in sorted({(r["what"], r["bits"]) for r in rows}):
        sel = [r for r in rows if (r["what"], r["bits"]) == key]
        if len(sel) < 3:
            continue
        rest = np.array([r["split_half"] for r in sel])
        full = np.array([r["split_half_all"] for r in sel])
        out[f"{key[0]}_{key[1]}"] = {
            "rest": _spearman(rest[:, 0], rest[:, 1]),
            "all": _spearman(full[:, 0], full[:, 1]),
        }
    return out


def table_markdown(result: dict[str, Any]) -> str:
    """The sensitivity table: one line per layer, each setting's non-flip change (SE) and flips."""
    keys = [("weights", b) for b in result["settings"]["weight_bits"]] + [
        ("input", b) for b in result["settings"]["input_bits"]
    ]
    by = {(r["layer"], r["what"], r["bits"]): r for r in result["rows"]}
    layers = list(dict.fromkeys(r["layer"] for r in result["rows"]))
    names = [f"{'W' if w == 'weights' else 'A'}{b} rest % (SE), flips" for w, b in keys]
    head = "| layer | params | " + " | ".join(names)
    lines = [head + " |", "|---|---:|" + "---:|" * len(keys)]
    for layer in layers:
        cells = []
        for w, b in keys:
            r = by.get((layer, w, b))
            cells.append(
                ""
                if r is None
                else f"{100 * r['rest']['esa_rel']:+.2f} ({100 * r['rest']['esa_rel_se']:.2f}), {r['flips']}"
            )
        lines.append(f"| {layer} | {by[(layer, *keys[0])]['params']:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(result: dict[str, Any], path: Path) -> None:
    """docs/sensitivity.png: per layer, the non-flip ESA change of each setting (log scale), flips marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layers = list(dict.fromkeys(r["layer"] for r in result["rows"]))
    fig, ax = plt.subplots(figsize=(14, 5))
    x = np.arange(len(layers))
    for w, b, color in [("weights", 2, "C3"), ("weights", 3, "C1"), ("weights", 4, "C0"), ("input", 4, "C2")]:
        by = {r["layer"]: r for r in result["rows"] if (r["what"], r["bits"]) == (w, b)}
        if not by:
            continue
        y = np.array([100 * by[k]["rest"]["esa_rel"] for k in layers])
        e = np.array([100 * by[k]["rest"]["esa_rel_se"] for k in layers])
        ax.errorbar(x, y, yerr=e, fmt="o", ms=3, color=color, label=f"{'W' if w == 'weights' else 'A'}{b}")
    ax.set_yscale("symlog", linthresh=0.5)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xticks(x, layers, rotation=90, fontsize=6)
    ax.set_ylabel("ESA change, non-flipped images (%)")
    ax.set_title(f"One layer at a time below 8 bits, others float ({result['n_images']} val images, paired SE)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(result: dict[str, Any], out: Path) -> list[Path]:
    """``sensitivity.json`` and ``sensitivity.md`` into ``out`` (written whole or not at all)."""
    from murso_edge.io import atomic_write

    out.mkdir(parents=True, exist_ok=True)
    j, m = out / "sensitivity.json", out / "sensitivity.md"
    with atomic_write(j) as f:
        f.write(json.dumps(result, indent=1, sort_keys=True) + "\n")
    with atomic_write(m) as f:
        f.write(table_markdown(result))
    return [j, m]


def copy_model(model: MobileURSONet) -> MobileURSONet:
    return copy.deepcopy(model)
