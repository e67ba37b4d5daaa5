"""The stage protocol: a stage declares what the pipeline needs to know, registers in one line, and the generic
layer (recipe, preflight, runner, gate, export) handles it without knowing its kind.

A toy stage defined here (int8 weight-only quantization: every Conv/Gemm weight stored as int8 with a
DequantizeLinear, activations float) runs end to end through ``quantize``, ``gate`` and ``export`` with a typed
precision of its own (``w8a32``); the sense checks of issue 23 item 3 are refused before any stage runs.
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
import json
from pathlib import Path
from typing import Literal

import numpy as np
import onnx
import pytest
import torch
import yaml
from onnx import helper, numpy_helper
from typer.testing import CliRunner

from murso_edge.cli.main import app
from murso_edge.export.artifacts import artifact_filename, module_path
from murso_edge.export.onnx_graph import export_onnx, prune_unused, save_onnx_atomic
from murso_edge.pipeline.base import Candidate, StageOutcome, StageSettings
from murso_edge.pipeline.registry import BUILTIN_MODULES, register_stage
from murso_edge.precision import FP32, INT8, INT8_POW2, Precision

runner = CliRunner()
CALLS: list[str] = []  # kinds of the toy stages run, in order (the follower and preflight tests read it)
WEIGHT_ONLY_INT8 = Precision(weights=8, activations=None)


class ToyWeightsInt8(StageSettings):
    """Writes the working model as ONNX with every Conv/Gemm weight stored in int8 (per-tensor, symmetric)."""

    default_candidate = "toy"
    changes_model = False  # an artifact stage: torchrun's followers skip it

    kind: Literal["toy_w8"] = "toy_w8"
    keep_float: list[str] = []

    def layer_patterns(self) -> tuple[str, list[str]]:
        return "keep_float", list(self.keep_float)


class ToyNudge(StageSettings):
    """A transform stage: adds ``delta`` to the position head's bias (the defaults declare a transform stage)."""

    kind: Literal["toy_nudge"] = "toy_nudge"
    delta: float = 0.01


class ToyTrainsToo(ToyWeightsInt8):
    """The toy artifact stage declared as training: followers run it (the declaration, not a kind list, decides)."""

    default_candidate = "toy_trains"
    trains = True

    kind: Literal["toy_w8_trains"] = "toy_w8_trains"


def weights_to_int8(proto: onnx.ModelProto, keep_float: list[str]) -> tuple[onnx.ModelProto, int]:
    """Each Conv/Gemm weight initializer W -> int8 round(W / s) and DequantizeLinear(., s), s = max|W| / 127."""
    g = proto.graph
    inits = {i.name: i for i in g.initializer}
    dq_nodes = []
    for node in g.node:
        if node.op_type not in ("Conv", "Gemm") or node.input[1] not in inits:
            continue
        if any(fnmatch.fnmatchcase(module_path(node), p) for p in keep_float):
            continue
        name = node.input[1]
        w = numpy_helper.to_array(inits[name])
        s = np.float32(np.abs(w).max() / 127)
        q = np.clip(np.round(w / s), -127, 127).astype(np.int8)
        g.initializer.remove(inits[name])
        g.initializer.extend([numpy_helper.from_array(q, f"{name}_q"), numpy_helper.from_array(s, f"{name}_s")])
        dq_nodes.append(helper.make_node("DequantizeLinear", [f"{name}_q", f"{name}_s"], [name], name=f"{name}_dq"))
    nodes = dq_nodes + list(g.node)  # the DequantizeLinear nodes read initializers only: first is topological
    del g.node[:]
    g.node.extend(nodes)
    return proto, len(dq_nodes)


def run_toy(cfg: ToyWeightsInt8, model, ctx) -> StageOutcome:
    CALLS.append(cfg.kind)
    name = ctx.claim_name(cfg.candidate_names()[0])
    meta = dataclasses.replace(ctx.meta, model=model.config)
    proto, n = weights_to_int8(prune_unused(export_onnx(model, meta)), cfg.keep_float)
    path = ctx.stage_dir / artifact_filename(name)
    save_onnx_atomic(proto, path)
    precision = Precision(8, None, layers=tuple((p, None) for p in cfg.keep_float))
    cand = Candidate(name, precision, path, {"engine": "toy: int8 weights, float activations"})
    return StageOutcome(model=model, candidates=[cand], details={"int8_weights": n}, changed=False)


def run_nudge(cfg: ToyNudge, model, ctx) -> StageOutcome:
    CALLS.append(cfg.kind)
    out = copy.deepcopy(model)
    with torch.no_grad():
        out.pos[-1].bias += cfg.delta
    return StageOutcome(model=out, details={"delta": cfg.delta})


register_stage(ToyWeightsInt8, run_toy)
register_stage(ToyNudge, run_nudge)
register_stage(ToyTrainsToo, run_toy)


@pytest.fixture(autouse=True)
def _no_calls():
    CALLS.clear()


def _write(d: Path, name: str, rec: dict) -> Path:
    p = d / f"{name}.yaml"
    p.write_text(yaml.safe_dump(rec))
    return p


def _recipe(d: Path, model: Path, stages: list, **extra) -> Path:
    cal = _write(d, "cal", {"kind": "synthetic", "split": "calib", "n": 8})
    rec = {
        "format_version": 2,
        "model": {"path": str(model)},
        "eval": {"n": 8, "batch_size": 8},
        "calibration": str(cal),
        "stages": stages,
        "latency": {"runs": 30, "warmup": 0},
        "output": str(d / "out"),
        **extra,
    }
    return _write(d, "rec", rec)


def _one_line_refusal(r, recipe: Path, field: str, out: Path) -> str:
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(recipe) in lines[0] and f"field '{field}'" in lines[0], r.output
    assert not out.exists() and not CALLS  # refused before any stage ran, nothing written
    return lines[0]


@pytest.fixture(scope="module")
def regression_checkpoint(tmp_path_factory):
    """An untrained quaternion-regression model (no bins) at 64x40."""
    from murso_edge.model import MobileURSONet
    from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing, save_checkpoint

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("reg") / "reg.pt"
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=64, input_height=40))
    save_checkpoint(MobileURSONet(bins=None, position_encoding="uv_logz").eval(), meta, path)
    return path


@pytest.fixture(scope="module")
def toy_run(tiny_checkpoint, tmp_path_factory):
    d = tmp_path_factory.mktemp("toy")
    rec = _recipe(d, tiny_checkpoint, [{"kind": "toy_nudge"}, {"kind": "toy_w8", "keep_float": ["ori.*"]}],
                  final="toy")  # fmt: skip
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    assert r.exit_code == 0, r.output
    return d / "out", json.loads((d / "out" / "report.json").read_text())


def test_toy_stage_runs_end_to_end_through_quantize(toy_run):
    out, rep = toy_run
    assert rep["final"] == "toy" and set(rep["candidates"]) == {"fp32", "toy"}
    assert [s["kind"] for s in rep["stages"]] == ["toy_nudge", "toy_w8"]
    toy = rep["candidates"]["toy"]
    assert toy["precision"] == "w8a32" and rep["candidates"]["fp32"]["precision"] == "fp32"
    assert Precision.of_candidate(toy) == Precision(8, None, layers=(("ori.*", None),))
    assert rep["esa"] == toy["metrics"]["esa"] and rep["degradation"] == toy["degradation"]
    assert "int8" not in rep  # report v1's int8 section is for integer-compute candidates only
    # the artifact's weights are the fp32 candidate's rounded to int8, independently recomputed here; ori.* float
    fp32 = {i.name: numpy_helper.to_array(i) for i in onnx.load(str(out / "model_fp32.onnx")).graph.initializer}
    g = onnx.load(str(out / toy["file"])).graph
    inits = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    dq = [n for n in g.node if n.op_type == "DequantizeLinear"]
    layers = [n for n in g.node if n.op_type in ("Conv", "Gemm")]
    assert len(dq) == rep["stages"][1]["details"]["int8_weights"] == len(layers) - 1  # all but the ori Gemm
    assert not any(n.op_type == "QuantizeLinear" for n in g.node)
    for n in dq:
        w = fp32[n.output[0]]
        s = np.abs(w).max() / 127
        assert inits[n.input[0]].dtype == np.int8 and inits[n.input[1]] == pytest.approx(s, rel=1e-6)
        np.testing.assert_array_equal(inits[n.input[0]], np.clip(np.round(w / np.float32(s)), -127, 127))
    # the nudge changed the working model the toy exported: the fp32 candidate carries it too
    assert rep["stages"][0]["metrics"]["esa"] != rep["baseline"]["esa"]


def test_toy_candidate_through_gate_reads_its_typed_precision(toy_run, tmp_path):
    out, rep = toy_run
    budget = _write(tmp_path, "loose", {"defaults": {"esa_rel_max": 100.0}})
    res = {}
    for cand in ("toy", "fp32"):
        args = ["gate", "--report", str(out / "report.json"), "--target", "zu3eg", "--budget", str(budget)]
        r = runner.invoke(app, [*args, "--candidate", cand, "--out-dir", str(tmp_path / cand)])
        assert r.exit_code == 0, r.output
        res[cand] = json.loads((tmp_path / cand / "gate.json").read_text())
    g = res["toy"]
    assert g["precision"] == "w8a32" and (g["numerics"]["weights_bits"], g["numerics"]["activations_bits"]) == (8, None)
    # weight-only int8 computes in float: the float MAC rate of the profile, read here from its YAML
    prof = yaml.safe_load(Path("recipes/targets/zu3eg.yaml").read_text())["throughput"]
    lat = {c["id"]: c["value"] for c in g["checks"]}["latency_ms_estimate"]
    assert lat == pytest.approx(g["graph"]["macs"] / (prof["fp32_gmacs"] * 1e9) * 1e3, rel=1e-9)
    assert g["graph"]["macs"] == res["fp32"]["graph"]["macs"]
    # ...and stores 1 byte per weight of the int8 layers: fewer parameter bytes than the float twin
    pb = {k: {c["id"]: c["value"] for c in v["checks"]}["param_bytes"] for k, v in res.items()}
    assert pb["toy"] < pb["fp32"] / 2


def test_toy_candidate_through_export(toy_run, tmp_path):
    out, rep = toy_run
    r = runner.invoke(app, ["export", "--report", str(out / "report.json"), "--out", str(tmp_path / "b")])
    assert r.exit_code == 0, r.output
    man = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert man["model_card"]["candidate"] == "toy"
    assert man["model_card"]["this_bundle"]["esa"] == rep["candidates"]["toy"]["metrics"]["esa"]
    assert (tmp_path / "b" / "model.onnx").is_file()


def test_report_precision_must_agree_with_the_artifact(toy_run, tmp_path):
    """The typed precision picks the latency rate, so gate refuses a report whose precision the artifact denies."""
    out, rep = toy_run
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in rep["files"]:
        (bad / f).write_bytes((out / f).read_bytes())
    edited = json.loads(json.dumps(rep))
    edited["candidates"]["toy"]["precision"] = "int8"
    edited["candidates"]["toy"]["numerics"] = INT8.record()
    (bad / "report.json").write_text(json.dumps(edited))
    r = runner.invoke(app, ["gate", "--report", str(bad / "report.json"), "--target", "zu3eg"])
    assert r.exit_code == 2 and "candidates.toy.precision" in r.output, r.output
    edited["candidates"]["toy"]["numerics"] = {"weights_bits": 99}
    (bad / "report.json").write_text(json.dumps(edited))
    r = runner.invoke(app, ["gate", "--report", str(bad / "report.json"), "--target", "zu3eg"])
    assert r.exit_code == 2 and "candidates.toy.numerics" in r.output, r.output


def test_follower_ranks_run_what_the_declarations_say(tiny_checkpoint, tmp_path):
    """Under torchrun a rank > 0 runs transform and training stages, skips artifact-only ones: by declaration."""
    from murso_edge.model.checkpoint import load_checkpoint
    from murso_edge.pipeline.recipe import load_recipe
    from murso_edge.pipeline.runner import _follow

    stages = [{"kind": "toy_w8"}, {"kind": "toy_nudge"}, {"kind": "toy_w8_trains"}]
    recipe = load_recipe(_recipe(tmp_path, tiny_checkpoint, stages))
    assert [s.runs_on_followers for s in recipe.stages] == [False, True, True]
    model, meta = load_checkpoint(tiny_checkpoint)
    _follow(recipe, model, meta, None, None, rank=1, size=2)
    assert CALLS == ["toy_nudge", "toy_w8_trains"]
    # the built-in stages declare the same way: ptq only writes an artifact, qat trains
    from murso_edge.pipeline.registry import stages as registered

    follows = {k: s.settings.model_construct().runs_on_followers for k, s in registered().items()}
    assert [k for k, v in follows.items() if not v] == ["ptq", "toy_w8"]  # built-ins registered first


def test_declared_layer_patterns_are_checked_at_preflight(tiny_checkpoint, tmp_path):
    """The toy declares ``keep_float`` as a layer-pattern field and gets the preflight check with no other code."""
    rec = _recipe(tmp_path, tiny_checkpoint, [{"kind": "toy_nudge"}, {"kind": "toy_w8", "keep_float": ["head.*"]}])
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    line = _one_line_refusal(r, rec, "stages.1.toy_w8.keep_float", tmp_path / "out")
    assert "'head.*' matches no Conv/Linear layer" in line
    # after a stage that renames layers, patterns are left to the stage (they name the renamed model's layers)
    rec = _recipe(tmp_path, tiny_checkpoint, [{"kind": "low_rank", "rank": 8, "whiten": False},
                                              {"kind": "toy_w8", "keep_float": ["ori.2"]}])  # fmt: skip
    from murso_edge.model.checkpoint import load_checkpoint
    from murso_edge.pipeline.preflight import check_recipe_against
    from murso_edge.pipeline.recipe import load_recipe

    check_recipe_against(load_recipe(rec), load_checkpoint(tiny_checkpoint)[0], rec)  # no error: ori.2 is new


@pytest.mark.parametrize(
    "stages, field, needle",
    [
        # tiny model: F = 1280 head inputs, K = 4^3 = 64 orientation outputs
        ([{"kind": "low_rank", "rank": 5000}], "stages.1.low_rank.rank", "above the min(F, K) = 64"),
        ([{"kind": "low_rank", "rank": 65}], "stages.1.low_rank.rank", "grow the head"),
        # a second low_rank may not grow the head the first one factored (rank 8)
        ([{"kind": "low_rank", "rank": 8}, {"kind": "low_rank", "rank": 16}], "stages.2.low_rank.rank", "rank 8"),
        ([{"kind": "low_rank", "rank": 8}, {"kind": "low_rank", "ratio": 0.5}], "stages.2.low_rank.ratio", "32"),
        # the shape is tracked: after keeping 300 features, F = 300 for the next stage
        ([{"kind": "prune_features", "keep": 300}, {"kind": "prune_features", "keep": 300}],
         "stages.2.prune_features.keep", "1..299"),
        ([{"kind": "prune_features", "keep": 50}, {"kind": "low_rank", "rank": 60}], "stages.2.low_rank.rank",
         "min(F, K) = 50"),
        ([{"kind": "prune_features", "keep": 1280}], "stages.1.prune_features.keep", "1..1279"),
        ([{"kind": "prune_features", "keep": 5000}], "stages.1.prune_features.keep", "1..1279"),
        ([{"kind": "prune_features", "ratio": 1.0}], "stages.1.prune_features.ratio", "keeps 1280 of the 1280"),
    ],
)  # fmt: skip
def test_sense_checks_refused_before_any_stage_runs(tiny_checkpoint, tmp_path, stages, field, needle):
    rec = _recipe(tmp_path, tiny_checkpoint, [{"kind": "toy_nudge"}, *stages])
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    assert needle in _one_line_refusal(r, rec, field, tmp_path / "out")


def test_prune_bins_on_a_regression_model_is_refused(regression_checkpoint, tmp_path):
    rec = _recipe(tmp_path, regression_checkpoint, [{"kind": "toy_nudge"}, {"kind": "prune_bins"}])
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    assert "regression" in _one_line_refusal(r, rec, "stages.1.prune_bins", tmp_path / "out")


@pytest.mark.parametrize(
    "stages, field, needle",
    [
        ([{"kind": "ptq"}, {"kind": "ptq"}], "stages.1.name", "'int8' is already stage 0's"),
        ([{"kind": "ptq", "name": "fp32"}], "stages.0.name", "'fp32' is already the float model's"),
        ([{"kind": "ptq", "name": "toy"}, {"kind": "toy_w8"}], "stages.1.name", "'toy' is already stage 0's"),
        ([{"kind": "toy_w8"}, {"kind": "qat", "name": "toy"}], "stages.1.name", "'toy'"),
        ([{"kind": "toy_w8", "name": "a/b"}], "stages.0.name", "letters, digits"),
    ],
)
def test_duplicate_candidate_names_are_refused_at_load(tmp_path, stages, field, needle):
    """At load: the model file does not even exist, and the refusal is about the names."""
    rec = _recipe(tmp_path, tmp_path / "no-such-model.pt", stages)
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    assert needle in _one_line_refusal(r, rec, field, tmp_path / "out")


def test_final_names_a_declared_candidate(tmp_path):
    rec = _recipe(tmp_path, tmp_path / "no-such-model.pt", [{"kind": "toy_w8"}], final="int8")
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    assert "['fp32', 'toy']" in _one_line_refusal(r, rec, "final", tmp_path / "out")


QUIET = {  # the same stages set not to read calibration images
    "low_rank": {"whiten": False},
    "equalize": {"relu6": "to_relu"},
    "prune_features": {"compensate": "none", "importance": "l2"},
    "prune_bins": {"keep_top": None},
}


@pytest.mark.parametrize(
    "stage",
    [{"kind": "ptq"}, {"kind": "low_rank", "rank": 4}, {"kind": "equalize"}, {"kind": "prune_features", "keep": 10},
     {"kind": "prune_bins", "keep_top": 9}, {"kind": "qat"}],
)  # fmt: skip
def test_a_stage_that_reads_calibration_images_needs_them_at_load(tmp_path, stage):
    rec = _recipe(tmp_path, tmp_path / "no-such-model.pt", [{"kind": "toy_w8"}, stage], calibration=None)
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    line = _one_line_refusal(r, rec, "calibration", rec.parent / "out")
    assert f"stage 1 ({stage['kind']}) reads calibration" in line
    # the declaration follows the settings: set not to read them, the same stage loads without calibration
    from murso_edge.pipeline.recipe import load_recipe

    if stage["kind"] in QUIET:
        load_recipe(_recipe(tmp_path, tmp_path / "m.pt", [{**stage, **QUIET[stage["kind"]]}], calibration=None))


def test_registering_is_one_line_and_kinds_do_not_collide():
    class Impostor(StageSettings):
        kind: Literal["toy_w8"] = "toy_w8"

    assert register_stage(ToyWeightsInt8, run_toy).settings is ToyWeightsInt8  # again: a no-op
    with pytest.raises(ValueError, match="already registered"):
        register_stage(Impostor, run_toy)
    with pytest.raises(TypeError):
        Candidate("x", "int8", Path("x.onnx"))  # free text is what the typed precision replaced


def test_precision_labels_records_and_names():
    assert (FP32.label, INT8.label, INT8_POW2.label, INT8_POW2.name) == ("fp32", "int8", "int8", "int8-pow2")
    assert WEIGHT_ONLY_INT8.label == "w8a32" and not WEIGHT_ONLY_INT8.integer_compute and WEIGHT_ONLY_INT8.quantized
    assert Precision(4, 8).label == "w4a8" and Precision(8, 8, layers=(("ori.*", 4),)).label == "mixed"
    assert Precision(8, 8, layers=(("features.0.0", None),)).label == "int8"  # float layers: still int8
    for p in (FP32, INT8, INT8_POW2, WEIGHT_ONLY_INT8, Precision(4, 8, True, (("b", None), ("a", 4)))):
        assert Precision.from_record(json.loads(json.dumps(p.record()))) == p
        assert Precision.of_candidate({"precision": p.label, "numerics": p.record()}) == p
    assert Precision.parse("int8-pow2") == INT8_POW2 and Precision.parse("w8a32") == WEIGHT_ONLY_INT8
    assert Precision.of_candidate({"precision": "int8"}) == INT8  # report v2 before 'numerics'
    for bad in ({"weights_bits": 1}, {"weights_bits": True}, {"pow2_scales": True}, {"bits": 8},
                {"weights_bits": 8, "activations_bits": 8, "name": "fp32"}, {"layers": {"a": "x"}}, []):  # fmt: skip
        with pytest.raises(ValueError):
            Precision.from_record(bad)
    with pytest.raises(ValueError, match="disagrees"):
        Precision.of_candidate({"precision": "fp32", "numerics": INT8.record()})
    with pytest.raises(ValueError):
        Precision.parse("int8ish")


@pytest.mark.parametrize("module", BUILTIN_MODULES)
def test_each_builtin_stage_module_imports_first(module):
    """A script that imports one stage module before anything else (``from murso_edge.qat.stage import
    QatSettings``) gets it, with every built-in kind registered: a built-in's registration used to load the others,
    and ``mixed.stage`` then imported the half-made ``qat.stage`` (ImportError)."""
    import subprocess
    import sys

    code = f"import {module}; from murso_edge.pipeline.registry import stages; print(sorted(stages()))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-600:]
    assert {"qat", "mixed_precision", "finetune", "ptq"} <= set(eval(out.stdout))  # noqa: S307 - our own print
