"""Which of the paper's variants fit a target's L2 and on-chip memory once quantized to int8 (a planning table)."""

from __future__ import annotations

from murso_edge.budget.graph import GraphReport, analyse, estimate_int8
from murso_edge.budget.targets import TargetProfile, available_targets, load_target
from murso_edge.compress.fold import fold_batchnorm
from murso_edge.errors import UserError
from murso_edge.export.onnx_graph import export_onnx
from murso_edge.model import VARIANTS, MobileURSONet, count_parameters
from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing
from murso_edge.precision import INT8

MIN_SIDE, MAX_SIDE = 32, 4096  # MobileNet-v2 downsamples 32x; larger inputs are far beyond any Zynq target


def variant_fit(width: int, height: int, targets: list[str] | None = None) -> tuple[list[dict], list[TargetProfile]]:
    if not (MIN_SIDE <= width <= MAX_SIDE and MIN_SIDE <= height <= MAX_SIDE):
        raise UserError(f"--input-size {width}x{height}: each side must be in [{MIN_SIDE}, {MAX_SIDE}] pixels")
    profiles = [load_target(t) for t in (targets or available_targets())]
    rows = []
    for name, cfg in VARIANTS.items():
        model = MobileURSONet.from_config(cfg)
        meta = CheckpointMeta(model=cfg, preprocessing=Preprocessing(input_width=width, input_height=height))
        rep = analyse(export_onnx(fold_batchnorm(model), meta))
        pbytes, act = estimate_int8(rep)
        head_bytes, _ = estimate_int8(GraphReport(layers=[x for x in rep.layers if x.module.startswith("ori")]))
        fit = {}
        for p in profiles:
            fit[p.name] = {
                "fits_l2": pbytes <= p.l2_bytes,
                "fits_ocm": pbytes <= p.ocm_bytes,
                "fits_model_memory": pbytes + act <= p.model_memory_bytes,
                "head_fits_l2": head_bytes <= p.l2_bytes,
                "head_fits_ocm": head_bytes <= p.ocm_bytes,
                "activations_fit_l2": act <= p.l2_bytes,
                "est_latency_ms_int8": p.estimate_latency_ms(rep.macs, INT8),
            }
        rows.append(
            {
                "variant": name,
                "params": count_parameters(model),
                "int8_param_bytes": pbytes,
                "int8_orientation_head_bytes": head_bytes,
                "int8_peak_activation_bytes": act,
                "macs": rep.macs,
                "fit": fit,
            }
        )
    return rows, profiles
