"""Recipe v2 and report v2: stage lists, candidates, the byte-identity of the int8 artifact across the refactor,
gate and export on any candidate."""

import hashlib
import json

import onnx
import pytest
import torch
import yaml
from typer.testing import CliRunner

from murso_edge.cli.main import app
from murso_edge.precision import FP32, INT8, Precision

runner = CliRunner()

# sha256 of the tiny fixture's model_int8.onnx as built by the v1 pipeline before the stages redesign (commit
# d9f78f5, torch 2.13.0, onnx 1.23.2, onnxruntime 1.32.0): the refactor must not change a byte of it.
PINNED = {
    "default": "105b716374af85d7c52f8893a3f9071deb6c26e49fa5f74cec1b9dd8db15e891",
    "keepstem": "bf375b4be425d6b74a073604d95e1febba3ec69b8533cd814367d59f145dbda5",
}


@pytest.fixture(scope="module")
def pinned_ckpt(tmp_path_factory):
    """Exactly the model the pinned hashes were built from (seed 0, 4 bins, 64x40)."""
    from murso_edge.model import MobileURSONet
    from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing, save_checkpoint

    d = tmp_path_factory.mktemp("pinned")
    torch.manual_seed(0)
    m = MobileURSONet(bins=4, position_encoding="uv_logz").eval()
    meta = CheckpointMeta(
        preprocessing=Preprocessing(input_width=64, input_height=40),
        training={"recipe": {"data": {"scene": {"distance_max": 20.0}}}},
    )
    save_checkpoint(m, meta, d / "tiny.pt")
    (d / "cal.yaml").write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 8}))
    return d


def _run(path, *sets):
    args = ["quantize", "--recipe", str(path)]
    for s in sets:
        args += ["--set", s]
    return runner.invoke(app, args)


def _write(d, name, rec):
    p = d / f"{name}.yaml"
    p.write_text(yaml.safe_dump(rec))
    return p


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.mark.slow
@pytest.mark.parametrize("case", ["default", "keepstem"])
def test_int8_artifact_byte_identical_across_the_refactor(pinned_ckpt, tmp_path, case):
    import onnxruntime

    if (onnx.__version__, onnxruntime.__version__, torch.__version__.split("+")[0]) != ("1.23.2", "1.32.0", "2.13.0"):
        pytest.skip("the pinned hashes were recorded with onnx 1.23.2, onnxruntime 1.32.0, torch 2.13.0")
    d = pinned_ckpt
    keep = ["features.0.0"] if case == "keepstem" else []
    common = {
        "model": {"path": str(d / "tiny.pt")},
        "eval": {"n": 12},
        "calibration": str(d / "cal.yaml"),
        "latency": {"runs": 30, "warmup": 0},
    }
    v1 = _write(tmp_path, "v1", {**common, "quantize": {"keep_float": keep}, "output": str(tmp_path / "v1")})
    v2 = _write(
        tmp_path,
        "v2",
        {
            **common,
            "format_version": 2,
            "stages": [{"kind": "fold_bn"}, {"kind": "ptq", "keep_float": keep}],
            "output": str(tmp_path / "v2"),
        },
    )
    for rec, out in ((v1, "v1"), (v2, "v2")):
        r = _run(rec)
        assert r.exit_code == 0, r.output
        assert _sha(tmp_path / out / "model_int8.onnx") == PINNED[case]


@pytest.fixture(scope="module")
def stages_run(pinned_ckpt, tmp_path_factory):
    d = tmp_path_factory.mktemp("stages")
    rec = _write(
        d,
        "stages",
        {
            "format_version": 2,
            "name": "tiny-stages",
            "model": {"path": str(pinned_ckpt / "tiny.pt")},
            "eval": {"n": 8, "batch_size": 8},
            "calibration": str(pinned_ckpt / "cal.yaml"),
            "stages": [
                {"kind": "fold_bn"},
                {"kind": "bias_correction"},
                {"kind": "ptq", "name": "int8"},
                {"kind": "ptq", "name": "int8_pt", "weights": {"per_channel": False}},
            ],
            "latency": {"runs": 30, "warmup": 0},
            "output": str(d / "out"),
        },
    )
    r = _run(rec)
    assert r.exit_code == 0, r.output
    return rec, d / "out", json.loads((d / "out" / "report.json").read_text())


def test_report_v2_structure_and_figures(stages_run):
    _, out, rep = stages_run
    assert rep["format_version"] == 3 and rep["final"] == "int8_pt"  # v3: v2 plus shift (none here)
    assert rep["shift"] == {} and rep["shift_summary"] is None
    assert [s["kind"] for s in rep["stages"]] == ["fold_bn", "bias_correction", "ptq", "ptq"]
    # transform stages are scored, artifact stages leave the model unchanged
    assert rep["stages"][0]["metrics"] is not None and rep["stages"][2]["metrics"] is None
    # folding BatchNorm is exact: the folded model scores as the input model (same images)
    assert rep["stages"][0]["metrics"]["esa"] == pytest.approx(rep["baseline"]["esa"], rel=1e-5)
    # folding removes BatchNorm parameters: 2 per channel of every BN (MobileNet-v2 at width 1: 17,056 channels)
    assert rep["stages"][0]["params"] < rep["params"]["count"]
    assert set(rep["candidates"]) == {"fp32", "int8", "int8_pt"}
    for c in rep["candidates"].values():  # the typed precision each stage declared, and its label for scripts
        assert Precision.of_candidate(c) == (FP32 if c["name"] == "fp32" else INT8)
        assert c["precision"] == ("fp32" if c["name"] == "fp32" else "int8")
        assert c["numerics"]["weights_bits"] == (None if c["name"] == "fp32" else 8)
        assert _sha(out / c["file"]) == c["sha256"] == rep["files"][c["file"]]["sha256"]
        assert c["degradation"]["esa_rel"] == pytest.approx(
            (c["metrics"]["esa"] - rep["baseline"]["esa"]) / rep["baseline"]["esa"]
        )
        assert c["metrics"]["n_images"] == 8
        se = c["degradation"]["esa_rel_se"]  # paired, from the 8 per-image scores
        assert isinstance(se, float) and 0 <= se < 1
    fin = rep["candidates"]["int8_pt"]
    for k in ("esa", "e_q_deg", "e_t_rel", "e_t_m", "n_images"):
        assert rep[k] == fin["metrics"][k]
    assert rep["degradation"] == fin["degradation"]
    # per-tensor weights: every weight DequantizeLinear has a scalar scale; per-channel: vectors on convs
    for name, per_tensor in (("int8", False), ("int8_pt", True)):
        g = onnx.load(str(out / rep["candidates"][name]["file"])).graph
        inits = {i.name: onnx.numpy_helper.to_array(i) for i in g.initializer}
        w_scales = [
            inits[n.input[1]]
            for n in g.node
            if n.op_type == "DequantizeLinear" and n.input[0] in inits and inits[n.input[0]].ndim == 4
        ]
        assert w_scales and all((s.ndim == 0) == per_tensor for s in w_scales)


def test_gate_and_export_take_any_candidate(stages_run, tmp_path):
    _, out, rep = stages_run
    budget = tmp_path / "loose.yaml"
    budget.write_text(yaml.safe_dump({"defaults": {"esa_rel_max": 100.0}}))
    for cand, precision in (("fp32", "fp32"), ("int8", "int8"), (None, "int8")):
        args = ["gate", "--report", str(out / "report.json"), "--target", "zu3eg", "--budget", str(budget)]
        args += ["--out-dir", str(tmp_path / f"g-{cand}")] + (["--candidate", cand] if cand else [])
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
        g = json.loads((tmp_path / f"g-{cand}" / "gate.json").read_text())
        assert g["candidate"] == (cand or "int8_pt") and g["precision"] == precision
    r = runner.invoke(app, ["gate", "--report", str(out / "report.json"), "--target", "zu3eg", "--candidate", "nope"])
    assert r.exit_code == 2 and "nope" in r.output
    r = runner.invoke(
        app, ["export", "--report", str(out / "report.json"), "--candidate", "fp32", "--out", str(tmp_path / "b32")]
    )
    assert r.exit_code == 0, r.output
    man = json.loads((tmp_path / "b32" / "manifest.json").read_text())
    assert man["precision"] == "fp32" and man["model_card"]["candidate"] == "fp32"
    assert (tmp_path / "b32" / "model.float.onnx").is_file()


def test_report_v2_without_numerics_still_gates_and_exports(stages_run, tmp_path):
    """Reports written before candidates carried ``numerics`` (the typed precision) read by their label."""
    _, out, rep = stages_run
    old = tmp_path / "old"
    old.mkdir()
    for f in rep["files"]:
        (old / f).write_bytes((out / f).read_bytes())
    edited = json.loads(json.dumps(rep))
    for c in edited["candidates"].values():
        del c["numerics"]
    (old / "report.json").write_text(json.dumps(edited))
    budget = tmp_path / "loose.yaml"
    budget.write_text(yaml.safe_dump({"defaults": {"esa_rel_max": 100.0}}))
    for cand, precision in (("fp32", "fp32"), ("int8", "int8")):
        args = ["gate", "--report", str(old / "report.json"), "--target", "zu3eg", "--budget", str(budget)]
        r = runner.invoke(app, [*args, "--candidate", cand, "--out-dir", str(tmp_path / f"g-{cand}")])
        assert r.exit_code == 0, r.output
        g = json.loads((tmp_path / f"g-{cand}" / "gate.json").read_text())
        assert g["precision"] == precision and g["numerics"] == (FP32 if cand == "fp32" else INT8).record()
    r = runner.invoke(app, ["export", "--report", str(old / "report.json"), "--out", str(tmp_path / "b")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "b" / "manifest.json").read_text())["precision"] == "int8"


def test_fp32_candidate_follows_the_opset_a_stage_declares(tmp_path):
    from murso_edge.pipeline.recipe import load_recipe
    from murso_edge.pipeline.runner import DEFAULT_OPSET, fp32_opset

    def opset(stages):
        return fp32_opset(load_recipe(_write(tmp_path, "r", {"format_version": 2, "stages": stages})))

    assert opset([{"kind": "fold_bn"}, {"kind": "ptq", "opset": 13}, {"kind": "ptq", "name": "b"}]) == 13
    assert opset([{"kind": "fold_bn"}]) == DEFAULT_OPSET == 17
    assert load_recipe(_write(tmp_path, "v1", {"quantize": {"opset": 15}})).stages[-1].export_opset() == 15


def test_edited_degradation_is_refused(stages_run, tmp_path):
    _, out, rep = stages_run
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in rep["files"]:
        (bad / f).write_bytes((out / f).read_bytes())
    edited = json.loads(json.dumps(rep))
    edited["candidates"]["int8_pt"]["degradation"]["esa_rel"] = 0.001
    (bad / "report.json").write_text(json.dumps(edited))
    r = runner.invoke(app, ["gate", "--report", str(bad / "report.json"), "--target", "zu3eg"])
    assert r.exit_code == 2 and "disagrees" in r.output


def test_set_reaches_into_the_stage_list(stages_run, tmp_path):
    rec, out, rep = stages_run
    r = _run(
        rec,
        "stages.3.calibration.method=percentile",
        "stages.3.calibration.percentile=99",
        f"output={tmp_path / 'ent'}",
    )
    assert r.exit_code == 0, r.output
    rep2 = json.loads((tmp_path / "ent" / "report.json").read_text())
    assert rep2["recipe"]["stages"][3]["calibration"]["method"] == "percentile"
    assert rep2["candidates"]["int8_pt"]["sha256"] != rep["candidates"]["int8_pt"]["sha256"]
    assert rep2["candidates"]["int8"]["sha256"] == rep["candidates"]["int8"]["sha256"]  # same seed, same bytes


def test_eval_after_stages_false_skips_only_the_stage_scores(stages_run, tmp_path):
    rec, out, rep = stages_run
    r = _run(rec, "eval.after_stages=false", f"output={tmp_path / 'ns'}")
    assert r.exit_code == 0, r.output
    rep2 = json.loads((tmp_path / "ns" / "report.json").read_text())
    assert rep["stages"][0]["metrics"] is not None and rep["stages"][0]["changed"] is True
    assert rep2["stages"][0]["metrics"] is None and rep2["stages"][0]["changed"] is True  # fold_bn changed it
    for name, c in rep["candidates"].items():  # the candidates and their figures are the same
        assert rep2["candidates"][name]["sha256"] == c["sha256"]
        assert rep2["candidates"][name]["metrics"]["esa"] == c["metrics"]["esa"]
    md = (tmp_path / "ns" / "report.md").read_text()
    assert "| 0 | fold_bn |" in md and "(not scored: eval.after_stages false)" in md


def test_final_must_name_a_candidate(tmp_path):
    rec = _write(tmp_path, "bad", {"format_version": 2, "stages": [{"kind": "ptq", "name": "a"}], "final": "b",
                                   "output": str(tmp_path / "o")})  # fmt: skip
    r = _run(rec)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "bad.yaml" in lines[0] and "final" in lines[0] and "'a'" in lines[0], r.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "stage, needle",
    [
        ({"kind": "quantise"}, "stages.0"),
        ({"kind": "ptq", "weigths": {}}, "weigths"),
        ({"kind": "ptq", "opset": 99}, "opset"),
        ({"kind": "ptq", "calibration": {"method": "kl"}}, "calibration.method"),
        ({"kind": "ptq", "pow2_rounding": "mse"}, "power_of_two"),
        ({"kind": "qat", "scheme": {"pow2_rounding": "mse"}}, "qat.scheme"),
        ({"kind": "qat", "pow2_rounding": "mse"}, "pow2_rounding"),
        ({"kind": "finetune", "device": "tpu"}, "device"),
        *([({"kind": "qat", "device": "cuda"}, "stages.0.device")] if not torch.cuda.is_available() else []),
        # checked against the loaded model before any stage runs, not when the stage reaches it
        ({"kind": "ptq", "keep_float": ["stem"]}, "stages.0.ptq.keep_float"),
        ({"kind": "qat", "scheme": {"keep_float": ["features.99"]}}, "stages.0.qat.scheme.keep_float"),
        # a schedule point after the run's end, and non-finite numbers
        ({"kind": "qat", "images": 100, "freeze_observers_after_images": 200}, "freeze_observers_after_images"),
        ({"kind": "finetune", "images": 100, "optim": {"warmup_images": 500}}, "warmup_images"),
        ({"kind": "finetune", "optim": {"lr": float("inf")}}, "optim.lr"),
        ({"kind": "finetune", "images": 16}, "less than one batch (batch_size: 32)"),  # no step would be taken
        ({"kind": "qat", "scheme": {"learn_scales": "activations"}, "scale_lr": float("nan")}, "scale_lr"),
        ({"kind": "prune_channels", "blocks": [1], "keep": 0.5}, "blocks"),  # features.1 has no expansion
        ({"kind": "prune_channels", "blocks": [15], "keep": 1.5}, "keep"),
    ],
)
def test_bad_stage_is_one_line_naming_file_and_field(stages_run, tmp_path, stage, needle):
    rec = _write(tmp_path, "bad", {"format_version": 2, "stages": [stage], "output": str(tmp_path / "o")})
    r = _run(rec)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "bad.yaml" in lines[0] and needle in lines[0], r.output
    assert not (tmp_path / "o").exists()


def test_gate_verify_remeasures_and_refuses_consistently_edited_figures(stages_run, tmp_path):
    """Edit the candidate's ESA and both degradations consistently: only --verify, which re-measures the artifact
    on the report's evaluation images, can tell; the honest report passes --verify."""
    _, out, rep = stages_run
    budget = tmp_path / "loose.yaml"
    budget.write_text(yaml.safe_dump({"defaults": {"esa_rel_max": 100.0}}))
    base = ["gate", "--target", "zu3eg", "--budget", str(budget)]
    r = runner.invoke(app, [*base, "--report", str(out / "report.json"), "--verify", "--out-dir", str(tmp_path / "g")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "g" / "gate.json").read_text())["verified"] is True
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in rep["files"]:
        (bad / f).write_bytes((out / f).read_bytes())
    edited = json.loads(json.dumps(rep))
    c = edited["candidates"]["int8_pt"]
    c["metrics"]["esa"] = rep["baseline"]["esa"] * 1.001
    d = {"esa_rel": 0.001, "esa_abs": c["metrics"]["esa"] - rep["baseline"]["esa"]}
    c["degradation"].update(d)
    edited["degradation"].update(d)
    (bad / "report.json").write_text(json.dumps(edited))
    r = runner.invoke(app, [*base, "--report", str(bad / "report.json"), "--out-dir", str(tmp_path / "g2")])
    assert r.exit_code == 0, r.output  # consistent edits pass the cheap checks...
    r = runner.invoke(app, [*base, "--report", str(bad / "report.json"), "--verify", "--out-dir", str(tmp_path / "g3")])
    assert r.exit_code == 2 and "re-measured" in r.output, r.output  # ...but not the re-measurement
