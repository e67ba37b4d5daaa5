"""Choosing per-layer bit widths from measured sensitivities: greedy by ESA cost per parameter byte saved.

Why greedy rather than an integer program (HAWQ-V3): the objective is a sum of one-layer-at-a-time measurements
whose own standard errors (0.5-3 % ESA at a few hundred images) are larger than the gap between the greedy and the
exact optimum of such a knapsack; the greedy order is also what the accuracy-control mode walks back (the last
layers lowered are the first raised). Sensitivities are measured before QAT, so their sum overstates the loss
after recovery training; the search uses them to *rank*, and the ESA the stage reports is measured.
"""

from __future__ import annotations

import fnmatch
import math
from dataclasses import dataclass, field
from typing import Any

from murso_edge.sensitivity import score

FLOOR = 1e-4  # a measured change at or below zero still costs something: noise, not a gain


@dataclass
class Plan:
    """Bits per layer (weights; inputs) and the bytes and predicted ESA change they add up to."""

    weight_bits: dict[str, int]
    input_bits: dict[str, int]
    param_bytes: int
    predicted_esa_rel: float
    order: list[tuple[str, int]] = field(default_factory=list)  # (layer, bits) moves, first taken first

    def record(self) -> dict[str, Any]:
        return {
            "weight_bits": dict(self.weight_bits),
            "input_bits": {k: v for k, v in self.input_bits.items() if v != 8},
            "param_bytes_packed_estimate": self.param_bytes,
            "predicted_esa_rel": self.predicted_esa_rel,
            "moves": [list(m) for m in self.order],
        }


def layer_bytes(n_weights: int, out_channels: int, bits: int) -> int:
    """Packed bytes of one layer as the gate counts them (``budget.graph``, ``param_bytes_packed``):
    ceil(n * bits / 8) weights plus per output channel a fp32 weight scale and an int32 bias (8 bytes; zero
    points are 0 and bias scales are s_in * s_w, neither stored)."""
    return math.ceil(n_weights * bits / 8) + 8 * out_channels


def sensitivity_table(result: dict[str, Any]) -> dict[tuple[str, str, int], float]:
    """(layer, 'weights' | 'input', bits) -> the search's cost of that setting (``sensitivity.score``)."""
    return {(r["layer"], r["what"], r["bits"]): max(score(r), FLOOR) for r in result["rows"]}


def greedy(
    shapes: dict[str, tuple[int, int]],
    table: dict[tuple[str, str, int], float],
    choices: list[int],
    budget: float | None,
    max_esa_rel: float | None,
    fixed: list[str] = (),
    input_4bit_max: float | None = None,
) -> Plan:
    """Lower weight bits one step at a time, cheapest predicted ESA per byte saved first, until the packed bytes
    fit ``budget`` (when set) and while the predicted change stays within ``max_esa_rel`` (when set, and no
    budget is still to be met). ``shapes``: layer -> (weights, output channels); ``fixed``: patterns kept at 8."""
    levels = sorted(set(choices), reverse=True)  # 8, 4, 3, 2
    bits = {k: levels[0] for k in shapes}
    movable = [k for k in shapes if not any(fnmatch.fnmatchcase(k, p) for p in fixed)]

    def cost(layer: str, b: int) -> float:
        return 0.0 if b >= 8 else table.get((layer, "weights", b), math.inf)

    total = sum(layer_bytes(n, c, bits[k]) for k, (n, c) in shapes.items())
    predicted = 0.0
    order: list[tuple[str, int]] = []
    while True:
        best = None
        for k in movable:
            i = levels.index(bits[k])
            if i + 1 >= len(levels):
                continue
            nb = levels[i + 1]
            n, c = shapes[k]
            saved = layer_bytes(n, c, bits[k]) - layer_bytes(n, c, nb)
            extra = cost(k, nb) - cost(k, bits[k])
            if saved <= 0 or not math.isfinite(extra):
                continue
            ratio = max(extra, FLOOR) / saved
            if best is None or ratio < best[0]:
                best = (ratio, k, nb, saved, extra)
        if best is None:
            break
        if budget is not None:
            if total <= budget:  # the budget decides; max_esa_rel is then the accuracy control's to enforce
                break
        elif max_esa_rel is None or predicted + best[4] > max_esa_rel:
            break
        _, k, nb, saved, extra = best
        bits[k] = nb
        total -= saved
        predicted += extra
        order.append((k, nb))
    inputs = {k: 8 for k in shapes}
    if input_4bit_max is not None:
        for k in movable:
            c = table.get((k, "input", 4))
            if c is not None and c <= input_4bit_max:
                inputs[k] = 4
                predicted += c
    return Plan({k: b for k, b in bits.items() if b != 8}, inputs, int(total), float(predicted), order)


def minimum_bytes(shapes: dict[str, tuple[int, int]], choices: list[int], fixed: list[str] = ()) -> int:
    """Packed bytes with every movable layer at the lowest choice (fixed layers at 8): the least any plan needs."""
    low = min(choices)
    return sum(
        layer_bytes(n, c, 8 if any(fnmatch.fnmatchcase(k, p) for p in fixed) else low) for k, (n, c) in shapes.items()
    )
