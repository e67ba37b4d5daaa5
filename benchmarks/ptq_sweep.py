"""PTQ sweep: every calibration method, per-tensor weights and bias correction, measured on the same images.

Runs ``recipes/ptq-sweep.yaml`` (one recipe v2 run: the ptq stages branch off the working model) and prints the
candidates as a Markdown table. ``--recipe`` runs another sweep recipe; ``--set`` overrides its fields.

    python benchmarks/ptq_sweep.py [--recipe recipes/ptq-sweep.yaml] [--set output=out/sweep2]
"""

from __future__ import annotations

import argparse

from murso_edge.pipeline.recipe import load_recipe
from murso_edge.pipeline.runner import run_recipe


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default="recipes/ptq-sweep.yaml")
    ap.add_argument("--set", action="append", default=[], dest="sets")
    a = ap.parse_args()
    rep = run_recipe(load_recipe(a.recipe, a.sets), a.recipe)
    b = rep["baseline"]
    print(f"baseline (float, torch): ESA {b['esa']:.5f} on {b['n_images']} images")
    print("| candidate | ESA | degradation | e_q (deg) | e_t (rel) | sha256 |")
    print("|---|---|---|---|---|---|")
    for c in rep["candidates"].values():
        m = c["metrics"]
        print(
            f"| {c['name']} | {m['esa']:.5f} | {100 * c['degradation']['esa_rel']:+.3f} % | {m['e_q_deg']:.3f} "
            f"| {m['e_t_rel']:.5f} | {c['sha256'][:12]} |"
        )


if __name__ == "__main__":
    main()
