"""PTQ sweep: calibration method x cross-layer equalisation (x bias correction) -> measured ESA degradation.

    python benchmarks/ptq_sweep.py --recipe recipes/int8.yaml [--bias-correction] [--out out/sweep]

Each cell is a full ``murso-edge quantize`` run (same images, same seed); the table is printed as Markdown and
written to ``<out>/sweep.json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

from murso_edge.compress.pipeline import run_quantize

from murso_edge.compress.recipe import QuantizeRecipe
from murso_edge.config import load_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", type=Path, default=Path("recipes/int8.yaml"))
    ap.add_argument("--out", type=Path, default=Path("out/sweep"))
    ap.add_argument("--methods", nargs="+", default=["minmax", "percentile", "entropy"])
    ap.add_argument("--bias-correction", action="store_true", help="also sweep bias correction on/off")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra recipe override")
    a = ap.parse_args()
    rows = []
    bcs = (False, True) if a.bias_correction else (False,)
    for method, cle, bc in itertools.product(a.methods, (False, True), bcs):
        name = f"{method}-cle{int(cle)}-bc{int(bc)}"
        sets = [
            *a.sets,
            f"quantize.calibration.method={method}",
            f"quantize.equalize.enabled={str(cle).lower()}",
            f"quantize.bias_correction={str(bc).lower()}",
            f"output={a.out / name}",
            f"name={name}",
        ]
        rep = run_quantize(load_config(QuantizeRecipe, a.recipe, sets))
        rows.append(
            {
                "method": method,
                "equalize": cle,
                "bias_correction": bc,
                "float_esa": rep["float"]["esa"],
                "int8_esa": rep["int8"]["esa"],
                "esa_rel": rep["degradation"]["esa_rel"],
                "e_q_deg_abs": rep["degradation"]["e_q_deg_abs"],
                "float_prepared_esa": rep.get("float_prepared", {}).get("esa"),
                "sha256": rep["files"]["model_int8.onnx"]["sha256"],
            }
        )
        print(
            f"{name}: ESA {rep['float']['esa']:.5f} -> {rep['int8']['esa']:.5f} "
            f"({100 * rep['degradation']['esa_rel']:+.3f} %)",
            flush=True,
        )
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "sweep.json").write_text(json.dumps(rows, indent=2))
    print("\n| calibration | CLE | bias corr. | float ESA | float ESA after CLE/BC | int8 ESA | degradation |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        prep = f"{r['float_prepared_esa']:.5f}" if r["float_prepared_esa"] is not None else "-"
        print(
            f"| {r['method']} | {'on' if r['equalize'] else 'off'} | {'on' if r['bias_correction'] else 'off'} | "
            f"{r['float_esa']:.5f} | {prep} | {r['int8_esa']:.5f} | {100 * r['esa_rel']:+.3f} % |"
        )


if __name__ == "__main__":
    main()
