"""Pool ``benchmarks/paired_scenes.py`` rows of one scene over several seeds into one paired figure.

A v1 aim close to its bound (issue 25: 8 bins <= 0.27, 16 bins <= 0.24) must not rest on one seed's images, so the
figure quoted is the pooled one over every seed measured. The seeds are independent image sets, so the pooled
difference is the image-weighted mean of the per-seed differences and its standard error combines the per-seed
paired SEs as independent terms:

    python benchmarks/pool_paired.py docs/robustness/lwf4-8bins-vs-reference-v1-5seeds.jsonl
"""

from __future__ import annotations

import json
import math
import sys
from collections import defaultdict


def pool(rows: list[dict]) -> dict:
    """Image-weighted means of ``esa_a``/``esa_b``; SE of the difference from the independent per-seed SEs.

    The pooled SE of each ESA, too, where the rows carry it (``esa_a_se``, ``esa_b_se``): combined from the
    per-seed SEs the same way (each seed's images an independent sample).
    """
    n = sum(r["n_images"] for r in rows)
    esa_a = sum(r["esa_a"] * r["n_images"] for r in rows) / n
    esa_b = sum(r["esa_b"] * r["n_images"] for r in rows) / n
    diff_se = math.sqrt(sum((r["n_images"] * r["diff_se"]) ** 2 for r in rows)) / n
    extra = {}
    if all("esa_b_se" in r for r in rows):  # rows written before these fields existed lack them
        for key in ("esa_a_se", "esa_b_se"):
            extra[key] = math.sqrt(sum((r["n_images"] * r[key]) ** 2 for r in rows)) / n
    return {
        "scene": rows[0]["scene"],
        "seeds": [r["seed"] for r in rows],
        "n_images": n,
        "esa_a": esa_a,
        "esa_b": esa_b,
        "diff": esa_b - esa_a,
        "diff_se": diff_se,
        "rel": (esa_b - esa_a) / esa_a,
        "rel_se": diff_se / esa_a,
        **extra,
    }


def main() -> None:
    by_scene: dict[str, list[dict]] = defaultdict(list)
    for path in sys.argv[1:]:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip():
                    row = json.loads(line)
                    by_scene[row["scene"]].append(row)
    for rows in by_scene.values():
        print(json.dumps(pool(rows)), flush=True)


if __name__ == "__main__":
    main()
