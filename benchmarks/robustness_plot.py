"""ESA in-domain vs mean ESA over the shifted sets, one point per model or candidate (docs/robustness.png).

Points come from measured files only: ``benchmarks/shift_eval.py`` output (JSON lines, named by the file),
model cards written by ``murso-edge release --scenes`` (in-domain = the v1
test split, the scene every earlier figure used; shifted = the mean over the card's ``shift-*`` presets) and
compression reports with ``eval.shift`` (in-domain = the recipe's eval split; shifted = ``shift_summary``'s mean).
Error bars are the standard errors of the in-domain ESA and of the shifted mean (per-set SEs combined as
independent sets). The dotted lines are G = 1, 2 and 5.

    python benchmarks/robustness_plot.py docs/robustness.png models/reference-8bins.card.json \
        models/broad-16bins.card.json out/int8/report.json out/int8-armv7/report.json

``rows OUT.jsonl REPORT...`` keeps what the robustness table needs from compression reports (out/ is not committed):
one JSON line per model of each report (the baseline and every candidate but ``fp32``, which is kept where the
recipe saves its working model: the pruned float model), with the in-domain ESA and
degradation, every set's ESA and degradation (paired SEs), the shifted mean and G; it prints the markdown table of
docs/robustness.md. Such a rows file is then a plot input like a report (one point per line):

    python benchmarks/robustness_plot.py rows docs/robustness/compression-broad.jsonl out/robustness/*/report.json
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path


def scenes_point(name: str, scenes: dict, where: Path) -> tuple[str, float, float, float, float]:
    """(name, v1 ESA, its SE, mean ESA over the ``shift-*`` scenes, its SE as independent sets) of per-scene rows."""
    if "v1" not in scenes:
        raise SystemExit(f"{where}: no v1 scene (measure v1 with the shift-* presets)")
    shifted = [r for k, r in scenes.items() if k.startswith("shift-")]
    if not shifted:
        raise SystemExit(f"{where}: no shift-* scene")
    mean = sum(r["esa"] for r in shifted) / len(shifted)
    se = math.sqrt(sum(r["esa_se"] ** 2 for r in shifted)) / len(shifted)
    return name, scenes["v1"]["esa"], scenes["v1"]["esa_se"], mean, se


def card_point(path: Path) -> list[tuple[str, float, float, float, float]]:
    """A model card written by ``murso-edge release --scenes ...``."""
    scenes = json.loads(path.read_text()).get("scenes") or {}
    return [scenes_point(path.name.removesuffix(".card.json"), scenes, path)]


def jsonl_point(path: Path) -> list[tuple[str, float, float, float, float]]:
    """Rows of ``benchmarks/shift_eval.py`` (one JSON per scene), named by the file's stem."""
    rows = {r["scene"]: r for r in map(json.loads, path.read_text().splitlines()) if r}
    return [scenes_point(path.stem, rows, path)]


def report_rows(path: Path) -> list[dict]:
    """One row per model of a compression report with shifted sets: the baseline (``candidate: float``) and every
    candidate but ``fp32`` (the float model again, in onnxruntime), unless the recipe saves the model it made
    (``save_model``: ``fp32`` is then the pruned and fine-tuned float model, the recipe's product)."""
    r = json.loads(path.read_text())
    s = r.get("shift_summary")
    if not s:
        raise SystemExit(f"{path}: no shift_summary (a report v3 with eval.shift)")
    ses = s.get("in_domain_esa_se", {})
    shift = r["shift"]
    base = {
        "esa": r["baseline"]["esa"],
        "esa_se": ses.get("baseline"),
        "n_images": r["baseline"].get("n_images"),
        "sets": {k: {"esa": v["baseline"]["esa"], "esa_se": v["baseline"]["esa_se"],
                     "n_images": v["baseline"]["n_images"], "g": v["g_factor"]["baseline"]}
                 for k, v in shift.items()},
    }  # fmt: skip
    rows = [{"recipe": (r.get("recipe") or {}).get("name", path.parent.name), "candidate": "float", **base}]
    for c, e in r["candidates"].items():
        if c == "fp32" and "saved_model" not in r:
            continue  # the input model again (folded, or bias-corrected), unless the recipe's product (pruned)
        d = e["degradation"]
        sets = {}
        for k, v in shift.items():
            m = v["candidates"][c]
            sets[k] = {"esa": m["esa"], "esa_se": m["esa_se"], "n_images": m["n_images"],
                       "esa_rel": m["degradation"]["esa_rel"], "esa_rel_se": m["degradation"].get("esa_rel_se"),
                       "g": v["g_factor"]["candidates"][c]}  # fmt: skip
        sc = s["candidates"][c]
        rows.append({
            "recipe": rows[0]["recipe"], "candidate": c, "esa": e["metrics"]["esa"],
            "esa_se": ses.get("candidates", {}).get(c), "n_images": e["metrics"].get("n_images"),
            "esa_rel": d["esa_rel"], "esa_rel_se": d.get("esa_rel_se"), "sets": sets,
            "worst_set": sc["worst_set"], "worst_esa_rel": sc["worst_esa_rel"],
            "worst_esa_rel_se": sc["worst_esa_rel_se"],
        })  # fmt: skip
    for row in rows:
        es = [v["esa"] for v in row["sets"].values()]
        row["mean_shift_esa"] = sum(es) / len(es)
        row["mean_shift_esa_se"] = math.sqrt(sum(v["esa_se"] ** 2 for v in row["sets"].values())) / len(es)
        row["mean_g"] = sum(v["g"] for v in row["sets"].values()) / len(es)
    return rows


def row_point(row: dict) -> tuple[str, float, float, float, float]:
    return (f"{row['recipe']}: {row['candidate']}", row["esa"], row["esa_se"] or 0.0, row["mean_shift_esa"],
            row["mean_shift_esa_se"])  # fmt: skip


def report_points(path: Path) -> list[tuple[str, float, float, float, float]]:
    return [row_point(r) for r in report_rows(path)]


def rows_points(path: Path) -> list[tuple[str, float, float, float, float]]:
    """A rows file written by ``rows``; a line with ``"plot": false`` is kept out of the plot."""
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [row_point(r) for r in rows if r.get("plot", True)]


def _pct(v: float | None, se: float | None) -> str:
    return "" if v is None else f"{100 * v:+.2f} %" + ("" if se is None else f" +/- {100 * se:.2f}")


def table(rows: list[dict]) -> str:
    """The markdown table of docs/robustness.md from rows: degradations against each recipe's float input."""
    sets = list(rows[0]["sets"])
    out = [
        "| recipe | candidate | in-domain ESA | in-domain degr. | mean shifted ESA | worst set: degr. | "
        + " | ".join(f"`{k}` degr." for k in sets)
        + " | mean G |",
        "|---" * (7 + len(sets)) + "|",
    ]
    for r in rows:
        worst = "" if "worst_set" not in r else f"`{r['worst_set']}` {_pct(r['worst_esa_rel'], r['worst_esa_rel_se'])}"
        out.append(
            f"| `{r['recipe']}` | `{r['candidate']}` | {r['esa']:.4f} +/- {r['esa_se']:.4f} | "
            f"{_pct(r.get('esa_rel'), r.get('esa_rel_se'))} | "
            f"{r['mean_shift_esa']:.4f} +/- {r['mean_shift_esa_se']:.4f} | "
            f"{worst} | " + " | ".join(_pct(r["sets"][k].get("esa_rel"), r["sets"][k].get("esa_rel_se")) for k in sets)
            + f" | {r['mean_g']:.2f} |"
        )  # fmt: skip
    return "\n".join(out)


def write_rows(out: Path, reports: list[Path]) -> None:
    rows = [row for p in reports for row in report_rows(p)]
    seen = set()
    for row in rows:  # a float input that an earlier row already is (same model, same images): one point
        key = (round(row["esa"], 4), round(row["mean_shift_esa"], 4))
        if row["candidate"] == "float" and key in seen:
            row["plot"] = False
        seen.add(key)
    out.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))
    print(table(rows))
    print(f"wrote {out}")


def main() -> None:
    if sys.argv[1:2] == ["rows"]:
        write_rows(Path(sys.argv[2]), [Path(a) for a in sys.argv[3:]])
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, files = Path(sys.argv[1]), [Path(a) for a in sys.argv[2:]]
    pts = []
    for f in files:
        if f.name.endswith(".card.json"):
            pts += card_point(f)
        elif f.suffix == ".jsonl" and '"candidate"' in f.read_text():
            pts += rows_points(f)
        elif f.suffix == ".jsonl":
            pts += jsonl_point(f)
        else:
            pts += report_points(f)
    cols = 1 + len(pts) // 24  # a legend column per 24 points, and the figure as tall as one column needs
    fig, ax = plt.subplots(figsize=(8 + 5.2 * cols, max(5.0, 0.16 * -(-len(pts) // cols) + 1.0)))
    for i, (label, x, xe, y, ye) in enumerate(pts):
        ax.errorbar(x, y, xerr=xe, yerr=ye, fmt="o", color=f"C{i % 10}", label=f"{label}: {x:.3f} / {y:.3f}")
        print(f"{label}\tin-domain {x:.4f} +- {xe:.4f}\tshifted mean {y:.4f} +- {ye:.4f}\tG {y / x:.2f}")
    lo = min(p[1] for p in pts) * 0.8
    hi = max(p[1] for p in pts) * 1.2
    for g in (1, 2, 5):
        ax.plot([lo, hi], [g * lo, g * hi], ":", color="grey", lw=0.8)
        ax.annotate(f"G={g}", (hi, g * hi), fontsize=8, color="grey")
    ax.set(
        xlabel="in-domain ESA (synthetic v1 / the recipe's test split)",
        ylabel="mean ESA over the shift sets",
        title="Robustness: in-domain vs shifted ESA (lower is better)",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), ncol=cols)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
