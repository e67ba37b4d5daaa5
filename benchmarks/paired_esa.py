"""ESA of two murso-edge ONNX artifacts on the same synthetic test images, with the paired SE of their difference.

Used for recipes/int8-armv7.yaml (symmetric int8 activations, what ncnn carries) against recipes/int8.yaml
(onnxruntime's asymmetric uint8 default), both run by onnxruntime as the quantize report scores them:

    nice python benchmarks/paired_esa.py out/int8/model_int8.onnx out/int8-armv7/model_int8.onnx 2000

A fourth argument picks another split (``val`` to compare fine-tuning variants without touching the test images),
a fifth the split's first image (``256``: the validation images after a mixed_precision sensitivity's 256).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from murso_edge.data.sources import open_dataset
from murso_edge.evaluate import evaluate_predictor
from murso_edge.pipeline.report import paired_se_rel
from murso_edge.runtime.ort import OrtPosePredictor


def main() -> None:
    a, b, n = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    split = sys.argv[4] if len(sys.argv) > 4 else "test"
    first = int(sys.argv[5]) if len(sys.argv) > 5 else 0
    pa, pb = OrtPosePredictor(a, threads=1), OrtPosePredictor(b, threads=1)
    data = open_dataset("synthetic", split, pa.meta, n, offset=first)
    ra, _ = evaluate_predictor(pa, data, pa.meta.preprocessing, 50)
    rb, _ = evaluate_predictor(pb, data, pb.meta.preprocessing, 50)
    sa, sb = ra["per_image"]["score"], rb["per_image"]["score"]
    print(
        json.dumps(
            {
                "a": str(a),
                "b": str(b),
                "split": split,
                "first_image": first,
                "n_images": ra["n_images"],
                "esa_a": ra["esa"],
                "esa_b": rb["esa"],
                "esa_rel_b_vs_a": (rb["esa"] - ra["esa"]) / ra["esa"],
                "esa_rel_se": paired_se_rel(sb, sa),
                "e_q_deg": [ra["e_q_deg"], rb["e_q_deg"]],
                "e_t_rel": [ra["e_t_rel"], rb["e_t_rel"]],
            }
        )
    )


if __name__ == "__main__":
    main()
