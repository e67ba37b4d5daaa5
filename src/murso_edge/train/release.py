"""Release a trained checkpoint as a shippable model: weights + metadata only, a measured model card, a curve.

The card's figures are measured here, on the held-out synthetic test split (seed 3, never used in training or
validation), by the same evaluator as ``murso-edge evaluate`` — so ``evaluate`` reproduces them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from murso_edge.data.sources import open_dataset
from murso_edge.data.synthetic import SPLIT_SEEDS
from murso_edge.errors import UserError
from murso_edge.evaluate import evaluate_predictor, torch_predictor
from murso_edge.io import atomic_write
from murso_edge.metrics import summary
from murso_edge.model.checkpoint import load_checkpoint, save_checkpoint
from murso_edge.model.ursonet import count_parameters

_LOG_KEYS = ("images_seen", "epoch", "lr", "val_esa", "val_e_q_deg", "val_e_q_deg_median", "val_e_t_rel")


def training_log(path: Path) -> list[dict[str, Any]]:
    """The run's validation rows: from a resumable state (``last.pt``), else from the ``log.json`` the trainer writes
    beside ``model.pt`` (a finished run's weights-only checkpoint has no ``train_state``; releasing it used to give
    a card without a learning curve). The file is untrusted input: rows without the plotted keys are refused."""
    obj = torch.load(path, map_location="cpu", weights_only=True)
    log = list(obj.get("train_state", {}).get("log", [])) if isinstance(obj, dict) else []
    side = Path(path).parent / "log.json"
    if log or not side.is_file():
        return log
    try:
        rows = json.loads(side.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{side}: not a readable training log ({type(exc).__name__})") from None
    if not isinstance(rows, list) or not all(
        isinstance(r, dict) and all(isinstance(r.get(k), int | float) for k in _LOG_KEYS) for r in rows
    ):
        raise UserError(f"{side}: field 'log': each row needs the numbers {', '.join(_LOG_KEYS)}")
    return rows


def plot_curve(log: list[dict[str, Any]], out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seen = [r["images_seen"] / 1000 for r in log]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(seen, [r["val_e_q_deg"] for r in log], "o-", label="mean")
    ax[0].plot(seen, [r["val_e_q_deg_median"] for r in log], "s--", label="median")
    ax[0].axhline(20, color="grey", lw=0.8, ls=":")
    ax[0].set(xlabel="training images seen (thousands)", ylabel="validation e_q (deg)", title="orientation")
    ax[0].legend()
    ax[1].plot(seen, [r["val_esa"] for r in log], "o-", color="C2")
    ax[1].set(xlabel="training images seen (thousands)", ylabel="validation ESA score", title="ESA (lower is better)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    try:
        with atomic_write(out, "wb") as f:  # never half a PNG, never over an input (murso_edge.io)
            fig.savefig(f, dpi=110, format="png")
    finally:
        plt.close(fig)


SHIFT_PREFIX = "shift-"


def scene_figures(model: torch.nn.Module, meta: Any, names: list[str], n: int) -> dict[str, Any]:
    """ESA +- SE of ``model`` on each scene preset (its own seed, else the test split's), and the shift summary.

    Why on the card: a model is trusted on images unlike its training set only as far as it was measured there.
    Each preset renders ``n`` images at the model's input size, as ``murso-edge evaluate --scene NAME --n N`` does.
    The summary's G divides the mean over the ``shift-*`` presets by the in-domain ESA of the v1 test split (the
    scene every earlier figure was measured on) and, where measured, of the broad test split.
    """
    import numpy as np

    from murso_edge.data.geometry import Camera
    from murso_edge.data.scenes import load_scene
    from murso_edge.data.synthetic import SyntheticDataset

    cam = Camera.speed().resized(meta.preprocessing.input_width, meta.preprocessing.input_height)
    out: dict[str, Any] = {}
    for name in names:
        preset = load_scene(name, "--scenes")
        seed = preset.seed if preset.seed is not None else SPLIT_SEEDS["test"]
        data = SyntheticDataset(seed, n, cam, preset.scene)
        res, _ = evaluate_predictor(torch_predictor(model), data, meta.preprocessing, 64, progress=f"evaluate {name}")
        score = np.asarray(res["per_image"]["score"], dtype=np.float64)
        row = {k: v for k, v in summary(res).items() if k != "by_distance"}
        row.update(seed=seed, esa_se=float(score.std(ddof=1) / np.sqrt(len(score))))
        out[preset.name] = row
    shifted = [r["esa"] for k, r in out.items() if k.startswith(SHIFT_PREFIX)]
    if shifted:
        mean = float(np.mean(shifted))
        summ: dict[str, Any] = {"mean_shift_esa": mean, "sets": [k for k in out if k.startswith(SHIFT_PREFIX)]}
        for ref in ("v1", "broad"):
            if ref in out:
                summ[f"g_factor_vs_{ref}"] = mean / out[ref]["esa"]
        out["shift_summary"] = summ
    return out


def release(
    src: Path,
    out: Path,
    n_test: int = 500,
    curve: Path | None = None,
    scenes: list[str] | None = None,
    n_scene: int = 500,
) -> dict[str, Any]:
    model, meta = load_checkpoint(src)
    log = training_log(src)
    if not meta.training:
        raise UserError(f"{src}: checkpoint has no training metadata; release expects a murso-edge training run")
    save_checkpoint(model, meta, out)
    test = open_dataset("synthetic", "test", meta, n_test)
    res, _ = evaluate_predictor(torch_predictor(model), test, meta.preprocessing, 64, progress="evaluate test")
    rec = meta.training.get("recipe", {})
    card = {
        "model": str(out),
        "variant": {
            "bins": meta.model.bins,
            "width_mult": meta.model.width_mult,
            "position_encoding": meta.model.position_encoding,
            "parameters": count_parameters(model),
        },
        "input_size": [meta.preprocessing.input_width, meta.preprocessing.input_height],
        "training": {
            "data": "synthetic Tango renderer (murso_edge.data.synthetic), rendered on the fly, seed "
            f"{rec.get('data', {}).get('train_seed', SPLIT_SEEDS['train'])}",
            "scene": rec.get("data", {}).get("scene", {}),
            "optimizer": rec.get("optim", {}),
            "batch_size": rec.get("batch_size"),
            "planned_images": rec.get("total_images"),
            "images_seen": meta.training.get("images_seen"),
            "epochs_of_10200": meta.training.get("epochs"),
            "wall_time_h": round(meta.training.get("wall_s", 0.0) / 3600, 2),
            "device": meta.training.get("device"),
            "threads": meta.training.get("threads"),
            "complete": meta.training.get("images_seen") == rec.get("total_images"),
            # how the run started and what taught it besides the labels (warm start, scene mixture, distillation)
            "init": rec.get("init"),
            "scene_mix": rec.get("data", {}).get("scene_mix") or {},
            "scene_augment": sorted(rec.get("data", {}).get("scene_augment") or {}),
            "distill": rec.get("distill"),
        },
        "test": {"split": f"synthetic:test (seed {SPLIT_SEEDS['test']})", **summary(res)},
        "learning_curve": log,
        "command": f"murso-edge evaluate --model {out} --data synthetic --split test --n {n_test}",
    }
    if scenes:
        model.eval()
        card["scenes"] = scene_figures(model, meta, scenes, n_scene)
        card["scenes_command"] = f"murso-edge evaluate --model {out} --scene NAME --n {n_scene}"
    with atomic_write(out.with_suffix(".card.json")) as f:
        f.write(json.dumps(card, indent=2) + "\n")
    if curve is not None and log:
        plot_curve(log, curve, f"{out.stem}: validation (synthetic val split, {len(log)} points)")
    return card


def scene_lines(card: dict[str, Any]) -> list[str]:
    """The card's scene table: in-domain and shifted presets, ESA +- SE, and the generalisation factor G."""
    sc = card["scenes"]
    lines = [
        "## Scenes: in-domain and shifted (synthetic presets, ESA +- standard error)",
        "",
        "| scene | seed | images | ESA | e_q mean (deg) | e_t (rel) |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in sc.items():
        if name == "shift_summary":
            continue
        lines.append(
            f"| {name} | {r['seed']} | {r['n_images']} | {r['esa']:.4f} +- {r['esa_se']:.4f} | {r['e_q_deg']:.2f} "
            f"| {r['e_t_rel']:.4f} |"
        )
    s = sc.get("shift_summary")
    if s:
        g = ", ".join(f"G vs {k.removeprefix('g_factor_vs_')} = {v:.2f}" for k, v in s.items() if k.startswith("g_"))
        lines += ["", f"Mean ESA over the {len(s['sets'])} shift sets: {s['mean_shift_esa']:.4f} ({g})."]
    lines += ["", f"Reproduce: `{card['scenes_command']}`", ""]
    return lines


def _num(value: Any, spec: str) -> str:
    """A card number in ``spec``, or "unknown" where the checkpoint's training metadata did not record it."""
    return format(value, spec) if isinstance(value, int | float) else "unknown"


def _method_lines(tr: dict[str, Any]) -> list[str]:
    """Warm start, scene mixture and distillation of the run, one line each where the recipe had them."""
    lines = []
    if tr.get("init"):
        lines.append(
            f"- Warm start: `{tr['init']['from_model']}` (orientation head: {tr['init']['orientation_head']})."
        )
    if tr.get("scene_mix"):
        mix = ", ".join(f"{name} {100 * w:.0f} %" for name, w in tr["scene_mix"].items())
        own = f"; own augmentation for {', '.join(tr['scene_augment'])}" if tr.get("scene_augment") else ""
        lines.append(f"- Scene mixture: {mix} of the images, the rest the scene above{own}.")
    if tr.get("distill"):
        d = tr["distill"]
        lines.append(f"- Distillation (learning without forgetting): the {d['scene']} images from `{d['from_model']}`.")
    return lines


def card_markdown(card: dict[str, Any], curve_png: str | None = None) -> str:
    """The model card as Markdown, every figure taken from the measured card."""
    tr, te = card["training"], card["test"]
    sc = tr["scene"]
    lines = [
        f"# Model card: `{card['model']}`",
        "",
        f"Mobile-URSONet, MobileNet-v2 width {card['variant']['width_mult']}, soft classification with "
        f"{card['variant']['bins']} bins per Euler angle ({card['variant']['parameters']:,} parameters), position "
        f"head predicting `{card['variant']['position_encoding']}`. Input {card['input_size'][0]}x"
        f"{card['input_size'][1]} (the paper uses 384x240; two CPU cores set this one).",
        "",
        "## Training",
        "",
        f"- Data: {tr['data']}; distances {sc.get('distance_min')}-{sc.get('distance_max')} m (log-normal, "
        f"median {sc.get('distance_median')} m), Earth behind {100 * sc.get('earth_probability', 0):.0f} % of images.",
        f"- Optimiser: {tr['optimizer'].get('name')} lr {tr['optimizer'].get('lr')}, {tr['optimizer'].get('schedule')} "
        f"schedule, warm-up {tr['optimizer'].get('warmup_images')} images, weight decay "
        f"{tr['optimizer'].get('weight_decay')}; batch {tr['batch_size']}.",
        *_method_lines(tr),
        f"- Images seen: {_num(tr['images_seen'], ',')} of {_num(tr['planned_images'], ',')} planned "
        f"({_num(tr['epochs_of_10200'], '.1f')} SPEED-sized epochs of 10,200); wall time {tr['wall_time_h']} h on "
        f"{tr['device']} ({tr['threads']} threads). Training {'complete' if tr['complete'] else 'NOT complete'}.",
        "",
        f"## Held-out test ({te['split']}, {te['n_images']} images)",
        "",
        "| ESA | e_q mean (deg) | e_q median (deg) | e_t (rel) | e_t (m) |",
        "|---|---|---|---|---|",
        f"| {te['esa']:.4f} | {te['e_q_deg']:.2f} | {te['e_q_deg_median']:.2f} | {te['e_t_rel']:.4f} "
        f"| {te['e_t_m']:.3f} |",
        "",
        "| distance (m) | images | ESA | e_q (deg) | e_t (rel) |",
        "|---|---|---|---|---|",
    ]
    for r in te.get("by_distance", []):
        lo, hi = r["range_m"]
        lines.append(f"| {lo:g}-{hi:g} | {r['n_images']} | {r['esa']:.4f} | {r['e_q_deg']:.2f} | {r['e_t_rel']:.4f} |")
    lines += ["", f"Reproduce: `{card['command']}`", ""]
    if card.get("scenes"):
        lines += scene_lines(card)
    lines += ["## Learning curve (validation split, seed 1)", ""]
    if curve_png:
        lines += [f"![learning curve]({curve_png})", ""]
    lines += [
        "| images seen | epoch | lr | val ESA | val e_q mean (deg) | val e_q median (deg) | val e_t (rel) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in card["learning_curve"]:
        lines.append(
            f"| {r['images_seen']:,} | {r['epoch']:.1f} | {r['lr']:.2e} | {r['val_esa']:.4f} | "
            f"{r['val_e_q_deg']:.2f} | {r['val_e_q_deg_median']:.2f} | {r['val_e_t_rel']:.4f} |"
        )
    return "\n".join(lines) + "\n"
