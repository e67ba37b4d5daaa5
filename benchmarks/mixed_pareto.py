"""The bytes-vs-ESA plot of docs/mixed-precision.md: measured candidates from report.json files, plus points quoted
with their source (``--point label:bytes:esa``), and the authors' relative degradations (issue 26) as a panel of
their own, since their model (240x240, their bins) has no byte count of ours.

    python benchmarks/mixed_pareto.py --report out/mixed-1mb/report.json \
        --point "8-bin int8 PTQ (docs/pruning.md):3149843:0.26586" --out docs/mixed-pareto.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

AUTHORS = {"FP32": 0.1771, "int8 QAT (Brevitas)": 0.2056, "mixed W3/A4 (by hand)": 0.3478}  # issue 26


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--report", action="append", default=[], help="report.json; every candidate is a point")
    ap.add_argument("--point", action="append", default=[], help="label:param_bytes:esa (a figure quoted elsewhere)")
    ap.add_argument("--budget", type=float, action="append", default=[1_000_000, 950_000])
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [2.2, 1]})
    ours = []
    for rp in args.report:
        rep = json.loads(Path(rp).read_text())
        for c in rep["candidates"].values():
            nbytes = c.get("param_bytes_packed", c["param_bytes"])
            d = c["degradation"]
            # the output folder names the run: runs of one recipe with other --set values share its name
            label = f"{Path(rp).parent.name}:{c['name']}"
            ours.append((label, nbytes, c["metrics"]["esa"], d["esa_rel"], d.get("esa_rel_se")))
    # points at the same bytes (runs of one plan): their labels stacked above the group's highest point
    top: dict[int, float] = {}
    for _, nbytes, esa, _, _ in ours:
        top[nbytes] = max(top.get(nbytes, esa), esa)
    seen: dict[int, int] = {}
    for label, nbytes, esa, rel, se in ours:
        k = seen[nbytes] = seen.get(nbytes, -1) + 1
        ax.errorbar(nbytes, esa, yerr=(se or 0) * esa / max(1 + rel, 1e-9), fmt="o", ms=6)
        ax.annotate(f"{label} {100 * rel:+.1f} %", (nbytes, esa), fontsize=7, textcoords="data",
                    xytext=(nbytes * 1.06, top[nbytes] + 0.006 + 0.011 * k),
                    arrowprops={"arrowstyle": "-", "lw": 0.4, "color": "0.5"})  # fmt: skip
    for p in args.point:
        label, nbytes, esa = p.rsplit(":", 2)
        ax.plot(float(nbytes), float(esa), "s", color="grey")
        ax.annotate(label, (float(nbytes), float(esa)), fontsize=7, xytext=(4, -10), textcoords="offset points")
    for b in args.budget:
        ax.axvline(b, color="k", lw=0.6, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("parameter bytes (packed at the real bit widths; float at 4 B)")
    ax.set_ylabel("ESA (test images, onnxruntime)")
    ax.set_title("This toolkit: measured artifacts (dashed: 1.00 MB, ZU3EG BRAM 0.95 MB)")
    names = list(AUTHORS)[1:] + [x[0] for x in ours if x[3] != 0]
    vals = [100 * (AUTHORS[k] / AUTHORS["FP32"] - 1) for k in list(AUTHORS)[1:]] + [100 * x[3] for x in ours if x[3]]
    bx.barh(range(len(names)), vals, color=["C7"] * 2 + ["C0"] * (len(names) - 2))
    bx.set_yticks(range(len(names)), [f"authors: {n}" if i < 2 else n for i, n in enumerate(names)], fontsize=7)
    bx.set_xlabel("ESA degradation vs own float model (%)")
    bx.set_title("Against the authors' FPGA-SpacePose figures")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)


if __name__ == "__main__":
    main()
