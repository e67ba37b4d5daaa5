"""ESA in-domain vs mean ESA over the shifted sets, one point per model or candidate (docs/robustness.png).

Points come from measured files only: ``benchmarks/shift_eval.py`` output (JSON lines, named by the file),
model cards written by ``murso-edge release --scenes`` (in-domain = the v1
test split, the scene every earlier figure used; shifted = the mean over the card's ``shift-*`` presets) and
compression reports with ``eval.shift`` (in-domain = the recipe's eval split; shifted = ``shift_summary``'s mean).
Error bars are the standard errors of the in-domain ESA and, for cards, of the shifted mean (per-set SEs combined as
independent sets). The dotted lines are G = 1, 2 and 5.

    python benchmarks/robustness_plot.py docs/robustness.png models/reference-8bins.card.json \
        models/broad-16bins.card.json out/int8/report.json out/int8-armv7/report.json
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


def report_points(path: Path) -> list[tuple[str, float, float, float, float]]:
    r = json.loads(path.read_text())
    s = r.get("shift_summary")
    if not s:
        raise SystemExit(f"{path}: no shift_summary (a report v3 with eval.shift)")
    ses = s.get("in_domain_esa_se", {})
    name = r.get("name", path.parent.name)
    pts = [(f"{name}: float", r["baseline"]["esa"], ses.get("baseline", 0.0), s["baseline"]["mean_esa"], 0.0)]
    for c, e in r["candidates"].items():
        if c == "fp32":
            continue
        pts.append(
            (
                f"{name}: {c}",
                e["metrics"]["esa"],
                ses.get("candidates", {}).get(c, 0.0),
                s["candidates"][c]["mean_esa"],
                0.0,
            )
        )
    return pts


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, files = Path(sys.argv[1]), [Path(a) for a in sys.argv[2:]]
    pts = []
    for f in files:
        if f.name.endswith(".card.json"):
            pts += card_point(f)
        elif f.suffix == ".jsonl":
            pts += jsonl_point(f)
        else:
            pts += report_points(f)
    fig, ax = plt.subplots(figsize=(7, 5))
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
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
