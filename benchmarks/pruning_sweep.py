"""Pruning sweep: bins, head input features and low-rank factoring, alone and composed -> parameters, bytes, ESA.

    python benchmarks/pruning_sweep.py --model models/reference-8bins.pt [--n 500] [--calib 256] [--verify]
        [--point "8-bin int8:3149843:0.2528"] [--out out/pruning-sweep/8bins] [--plot docs/pruning-pareto.png]

No fine-tuning: every point is the pruned model as the stage functions leave it. The backbone runs once on the test
and calibration images: every method here leaves the backbone up to its last 1x1 conv untouched, and deleting a
channel of that conv (conv -> BN -> ReLU6 -> average pool work channel by channel) deletes exactly that column of
the pooled features, so each point is scored by running its own heads on the cached features, with the toolkit's
decoding and ESA. ``--verify`` re-scores one model per method end to end (``evaluate_predictor`` on images) and
fails if the ESA differs. Writes ``<out>/pareto.csv``, ``<out>/pareto.md`` and the plot (fp32 parameter bytes vs
ESA; ``--point LABEL:BYTES:ESA`` adds measured artifacts such as the int8 models, more than one ``--model`` adds
one curve family per model).
"""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from murso_edge.budget.graph import analyse, estimate_int8
from murso_edge.data.preprocess import to_input
from murso_edge.data.sources import open_dataset
from murso_edge.evaluate import evaluate_predictor, torch_predictor
from murso_edge.export.onnx_graph import export_onnx
from murso_edge.metrics.esa import esa_score
from murso_edge.model.checkpoint import CheckpointMeta, load_checkpoint
from murso_edge.model.ursonet import MobileURSONet, count_parameters, decode_orientation, decode_position
from murso_edge.prune.bins import keep_outputs, select_outputs
from murso_edge.prune.features import prune_features
from murso_edge.prune.head import FeatureStats, pooled_features
from murso_edge.prune.importance import feature_importance
from murso_edge.prune.low_rank import factor_head


@dataclass
class Split:
    """Pooled head inputs (N, F) of a split and its labels."""

    feats: torch.Tensor
    q: np.ndarray
    t: np.ndarray


@dataclass
class Point:
    method: str
    setting: str
    model: MobileURSONet
    features: np.ndarray | None  # positions of the original head inputs the model keeps (None: all)


def load_split(model: MobileURSONet, meta: CheckpointMeta, split: str, n: int, batch: int = 64) -> tuple[Split, object]:
    data = open_dataset("synthetic", split, meta, n)
    samples = [data[i] for i in range(len(data))]
    x = np.stack([to_input(s.image, meta.preprocessing) for s in samples])
    feats = pooled_features(model, (torch.from_numpy(x[i : i + batch]) for i in range(0, len(x), batch)))
    return Split(feats, np.stack([s.q for s in samples]), np.stack([s.t for s in samples])), data


@torch.no_grad()
def score(p: Point, split: Split) -> dict:
    f = split.feats if p.features is None else split.feats[:, torch.from_numpy(p.features)]
    pos, ori = p.model.eval().forward_head(f)
    q = decode_orientation(ori, p.model.bins).numpy()
    t = decode_position(pos, p.model.config.position_encoding).numpy()
    return esa_score(split.q, split.t, q, t)


def _keep_features(model: MobileURSONet, kind: str, keep: int, cal: Split) -> np.ndarray:
    s = feature_importance(model, kind, cal.feats, torch.from_numpy(cal.q), torch.from_numpy(cal.t))
    return np.sort(np.argsort(-s, kind="stable")[:keep])


def _feature_point(model: MobileURSONet, kind: str, keep: int, cal: Split, compensate: str) -> Point:
    idx = _keep_features(model, kind, keep, cal)
    m = prune_features(model, idx, FeatureStats.of(cal.feats), compensate)  # type: ignore[arg-type]
    return Point(f"features-{kind}-{compensate}", f"keep {keep}", m, idx)


def points(model: MobileURSONet, cal: Split, quick: bool) -> Iterator[Point]:
    """The sweep's grid; every point derives from ``model`` through the stage functions."""
    f = model.num_features
    yield Point("baseline", "-", model, None)
    red = keep_outputs(model, select_outputs(model, redundant=True))
    yield Point("bins", "redundant", red, None)
    k_red = red.config.ori_outputs
    for frac in (0.75, 0.5):
        top = max(1, round(frac * k_red))
        sel = select_outputs(model, redundant=True, keep_top=top, feats=cal.feats)
        yield Point("bins", f"redundant + top {top}", keep_outputs(model, sel), None)
    for frac in (0.1, 0.25, 0.5):  # thresholds relative to the uniform mass 1 / K
        sel = select_outputs(model, redundant=True, min_mass=frac / k_red, feats=cal.feats)
        yield Point("bins", f"redundant + mass >= {frac:g}/K", keep_outputs(model, sel), None)
    stats = FeatureStats.of(cal.feats)
    ranks = [r for r in (512, 384, 256, 192, 128, 96, 64, 48, 32, 16) if r < min(f, k_red)]
    for r in ranks:
        yield Point("low_rank-svd", f"rank {r}", factor_head(model, r), None)
        yield Point("low_rank-whitened", f"rank {r}", factor_head(model, r, stats), None)
    kinds = ("l2", "variance") if quick else ("l1", "l2", "activation", "variance", "taylor")
    for keep in (1024, 768, 640, 512, 384, 256):
        for kind in kinds:
            yield _feature_point(model, kind, keep, cal, "mean")
        yield _feature_point(model, "l2", keep, cal, "none")
        for kind in ("l2", "variance"):
            yield _feature_point(model, kind, keep, cal, "regression")
    # composed: redundant bins -> features (regression compensation) -> whitened low rank on the kept features
    for keep in (1280, 768, 512):
        idx = _keep_features(red, "l2", keep, cal) if keep < f else np.arange(f)
        fm = prune_features(red, idx, stats, "regression") if keep < f else red
        for r in (r for r in ranks if r <= 256):
            yield Point("bins+features+low_rank", f"F {keep}, rank {r}", factor_head(fm, r, stats.subset(idx)), idx)


def int8_bytes(model: MobileURSONet, meta: CheckpointMeta, cache: dict) -> int:
    """Parameter bytes once quantized like murso-edge's QDQ artifacts (budget.graph.estimate_int8), per shape."""
    c = model.config
    key = (c.num_features, c.ori_rank, c.ori_outputs)
    if key not in cache:
        cache[key] = estimate_int8(analyse(export_onnx(model, meta)))[0]
    return cache[key]


def verify(pts: list[Point], rows: list[dict], data, meta: CheckpointMeta) -> None:
    """End-to-end check of the feature-cache shortcut: one model per method, scored on images."""
    seen: set[str] = set()
    for p, row in zip(pts, rows):
        if p.method in seen or p.method == "baseline":
            continue
        seen.add(p.method)
        res, _ = evaluate_predictor(torch_predictor(p.model), data, meta.preprocessing, 64)
        diff = abs(res["esa"] - row["esa"])
        print(f"verify {p.method} {p.setting}: ESA images {res['esa']:.6f} vs cached {row['esa']:.6f}", flush=True)
        if diff > 1e-5:
            raise SystemExit(f"verify failed for {p.method} {p.setting}: |dESA| = {diff:.2e}")


def run_model(path: Path, a: argparse.Namespace) -> list[dict]:
    torch.manual_seed(0)
    model, meta = load_checkpoint(path)
    test, data = load_split(model, meta, "test", a.n)
    cal, _ = load_split(model, meta, "calib", a.calib)
    label = f"{model.config.bins}-bin"
    base_params = count_parameters(model)
    rows, pts, cache = [], [], {}
    for p in points(model, cal, a.quick):
        res = score(p, test)
        n = count_parameters(p.model)
        head = sum(x.numel() for x in p.model.ori.parameters())
        rows.append(
            {
                "model": label,
                "method": p.method,
                "setting": p.setting,
                "parameters": n,
                "head_parameters": head,
                "fp32_bytes": 4 * n,
                "int8_bytes_est": int8_bytes(p.model, meta, cache),
                "esa": res["esa"],
                "e_q_deg": res["e_q_deg"],
                "e_t_rel": res["e_t_rel"],
                "n_images": res["n_images"],
            }
        )
        pts.append(p)
        r, base = rows[-1], rows[0]
        r["esa_rel"] = r["esa"] / base["esa"] - 1.0
        r["head_compression"] = base["head_parameters"] / r["head_parameters"]
        r["saved_parameters"] = base_params - r["parameters"]
        print(
            f"{label} {r['method']:<26} {r['setting']:<26} {r['parameters']:>9,} {r['esa']:.5f} "
            f"{100 * r['esa_rel']:+8.3f} %",
            flush=True,
        )
    if a.verify:
        verify(pts, rows, data, meta)
    return rows


COLUMNS = (
    "model",
    "method",
    "setting",
    "parameters",
    "saved_parameters",
    "head_parameters",
    "head_compression",
    "fp32_bytes",
    "int8_bytes_est",
    "esa",
    "esa_rel",
    "e_q_deg",
    "e_t_rel",
    "n_images",
    "pareto",
)


def mark_pareto(rows: list[dict]) -> None:
    """A point is on the front when no point of the same model has fewer (or equal) bytes and a lower ESA."""
    for r in rows:
        r["pareto"] = not any(
            o["model"] == r["model"]
            and o["fp32_bytes"] <= r["fp32_bytes"]
            and o["esa"] < r["esa"]
            and (o["fp32_bytes"] < r["fp32_bytes"] or o["esa"] < r["esa"])
            for o in rows
        )


def write_tables(rows: list[dict], out: Path, meta_line: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with (out / "pareto.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({c: r[c] for c in COLUMNS})
    lines = [
        meta_line,
        "",
        "| model | method | setting | params | head params | head x | fp32 bytes | int8 bytes (est.) | ESA | "
        "ESA vs base | e_q deg | Pareto |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|:-:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['method']} | {r['setting']} | {r['parameters']:,} | {r['head_parameters']:,} | "
            f"{r['head_compression']:.1f} | {r['fp32_bytes']:,} | {r['int8_bytes_est']:,} | {r['esa']:.5f} | "
            f"{100 * r['esa_rel']:+.2f} % | {r['e_q_deg']:.2f} | {'*' if r['pareto'] else ''} |"
        )
    (out / "pareto.md").write_text("\n".join(lines) + "\n")


def plot(rows: list[dict], extra: list[tuple[str, int, float]], path: Path) -> None:
    """Every point faint, coloured by method family; each model's Pareto front as a line; baselines as stars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5.5))
    families = sorted({r["method"].split("-")[0] for r in rows if r["method"] != "baseline"})
    colours = dict(zip(families, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    markers = {m: mk for m, mk in zip(sorted({r["model"] for r in rows}), "os^v")}
    for (fam, model), rs in _groups(rows).items():
        ax.scatter(
            [r["fp32_bytes"] / 1e6 for r in rs],
            [r["esa"] for r in rs],
            s=12,
            alpha=0.45,
            color=colours.get(fam, "k"),
            marker=markers[model],
            label=f"{model} {fam}",
        )
    for model in markers:
        front = sorted((r for r in rows if r["model"] == model and r["pareto"]), key=lambda r: r["fp32_bytes"])
        ax.plot([r["fp32_bytes"] / 1e6 for r in front], [r["esa"] for r in front], "k-", lw=1.0)
        base = next(r for r in rows if r["model"] == model and r["method"] == "baseline")
        ax.plot([base["fp32_bytes"] / 1e6], [base["esa"]], "r*", ms=11)
        ax.annotate(
            f"{model} float",
            (base["fp32_bytes"] / 1e6, base["esa"]),
            textcoords="offset points",
            xytext=(-20, 8),
            fontsize=8,
        )
    for label, nbytes, esa in extra:
        ax.plot([nbytes / 1e6], [esa], "kD", ms=6)
        ax.annotate(label, (nbytes / 1e6, esa), textcoords="offset points", xytext=(5, 5), fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("parameter bytes, MB (points: fp32, 4 x parameters; diamonds: measured artifacts)")
    ax.set_ylabel("ESA on 500 synthetic test images (lower is better)")
    lowest = min([r["esa"] for r in rows] + [e for _, _, e in extra])
    ax.set_ylim(0.97 * lowest, 1.5 * min(r["esa"] for r in rows))
    title = "Head pruning without fine-tuning: all points, each model's Pareto front (line)"
    if extra:
        title += "; diamonds: recipe runs (fine-tuned, int8)"
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)


def _groups(rows: list[dict]) -> dict[tuple[str, str], list[dict]]:
    out: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        if r["method"] != "baseline":
            out.setdefault((r["method"].split("-")[0], r["model"]), []).append(r)
    return out


def _point(s: str) -> tuple[str, int, float]:
    label, nbytes, esa = s.rsplit(":", 2)
    return label, int(nbytes), float(esa)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, action="append", help="checkpoint(s); default models/reference-8bins.pt")
    ap.add_argument("--n", type=int, default=500, help="synthetic test images")
    ap.add_argument("--calib", type=int, default=256, help="synthetic calibration images (split 'calib')")
    ap.add_argument("--out", type=Path, default=Path("out/pruning-sweep"))
    ap.add_argument("--plot", type=Path, default=Path("docs/pruning-pareto.png"))
    ap.add_argument("--point", action="append", default=[], type=_point, help="LABEL:BYTES:ESA of an artifact")
    ap.add_argument("--quick", action="store_true", help="feature importances l2 and variance only")
    ap.add_argument("--verify", action="store_true", help="re-score one model per method end to end")
    ap.add_argument("--merge", type=Path, nargs="+", help="only re-tabulate and re-plot earlier pareto.json files")
    a = ap.parse_args()
    torch.set_num_threads(min(2, torch.get_num_threads()))
    if a.merge:
        rows = [r for p in a.merge for r in json.loads(p.read_text())]
        meta_line = f"Merged from {', '.join(str(p) for p in a.merge)} (see each run's pareto.md for its settings)."
    else:
        rows = [r for m in (a.model or [Path("models/reference-8bins.pt")]) for r in run_model(m, a)]
        meta_line = (
            f"Models: {', '.join(str(m) for m in a.model or ['models/reference-8bins.pt'])}; synthetic test "
            f"split, {a.n} images; calibration: {a.calib} images of the synthetic 'calib' split; no fine-tuning."
        )
    mark_pareto(rows)
    write_tables(rows, a.out, meta_line)
    (a.out / "pareto.json").write_text(json.dumps(rows, indent=1))
    plot(rows, a.point, a.plot)
    print(f"wrote {a.out / 'pareto.md'}, {a.out / 'pareto.csv'}, {a.plot}")


if __name__ == "__main__":
    main()
