"""Shifted evaluation sets (``eval.shift``): the report's shift figures against hand-computed values, the gate's shift
budgets, report v2 still gated and exported, and every bad input refused with one line before any work."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from murso_edge.cli.main import app
from murso_edge.errors import UserError
from murso_edge.pipeline.recipe import load_recipe
from murso_edge.pipeline.report_shift import shift_section
from murso_edge.pipeline.shift import ShiftSet, resolve_shift_sets

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def _recipe(d: Path, shift, name: str = "r", **extra) -> Path:
    rec = {"format_version": 2, "stages": [{"kind": "fold_bn"}], "eval": {"n": 8, "shift": shift}, **extra}
    p = d / f"{name}.yaml"
    p.write_text(yaml.safe_dump(rec))
    return p


def _res(scores: list[float]) -> dict:
    """A scoring result (the keys ``score_predictions`` gives) whose per-image scores are ``scores``."""
    s = np.asarray(scores, np.float64)
    return {
        "esa": float(s.mean()),
        "e_q_deg": 1.0,
        "e_q_deg_median": 1.0,
        "e_t_rel": 0.01,
        "e_t_m": 0.1,
        "n_images": len(s),
        "by_distance": [],
        "per_image": {"score": s},
    }


# ------------------------------------------------------------------------------------------------ figures


def test_g_factor_and_esa_rel_by_hand():
    """Two sets, two images each. In-domain: baseline ESA 0.3, candidate 0.3 (scores 0.2, 0.4 and 0.3, 0.3).
    Set A: baseline 1.0, 2.0 (1.5), candidate 1.5, 2.1 (1.8): esa_rel 0.3 / 1.5 = 0.2, G 1.8 / 0.3 = 6 and
    1.5 / 0.3 = 5; paired differences 0.5, 0.1: std sqrt(0.08), over sqrt(2), over 1.5 = 0.13333.
    Set B: baseline 0.6, 0.6, candidate 0.6, 0.9 (0.75): esa_rel 0.25, G 2.5 and 2.
    Worst set B; mean G 4.25 (candidate), 3.5 (baseline); mean shifted ESA 1.275."""
    a = ShiftSet("a", "scene", "x: field 'eval.shift.0'", 2, "set a", scene_name="shift-dark", seed=101)
    b = ShiftSet("b", "scene", "x: field 'eval.shift.1'", 2, "set b", scene_name="shift-glare", seed=102)
    results = [
        (a, _res([1.0, 2.0]), {"int8": _res([1.5, 2.1])}),
        (b, _res([0.6, 0.6]), {"int8": _res([0.6, 0.9])}),
    ]
    shift, summ = shift_section(results, {"int8": (0.3, np.array([0.3, 0.3]))}, (0.3, np.array([0.2, 0.4])))
    ca = shift["a"]["candidates"]["int8"]
    assert ca["degradation"]["esa_rel"] == pytest.approx(0.2)
    assert ca["degradation"]["esa_rel_se"] == pytest.approx(math.sqrt(0.08) / math.sqrt(2) / 1.5)
    assert shift["a"]["g_factor"] == {"baseline": pytest.approx(5.0), "candidates": {"int8": pytest.approx(6.0)}}
    assert shift["b"]["candidates"]["int8"]["degradation"]["esa_rel"] == pytest.approx(0.25)
    assert shift["b"]["g_factor"]["candidates"]["int8"] == pytest.approx(2.5)
    # ESA SE of set A's baseline: std(1, 2) = sqrt(0.5), over sqrt(2) = 0.5
    assert shift["a"]["baseline"]["esa_se"] == pytest.approx(0.5)
    # G's SE, independent sets: 5 * hypot(0.5 / 1.5, 0.1 / 0.3) (in-domain SE: std(0.2, 0.4) / sqrt 2 = 0.1)
    assert shift["a"]["g_factor_se"]["baseline"] == pytest.approx(5 * math.hypot(0.5 / 1.5, 0.1 / 0.3))
    assert summ["candidates"]["int8"] == {
        "worst_set": "b",
        "worst_esa_rel": pytest.approx(0.25),
        "worst_esa_rel_se": pytest.approx(math.sqrt(0.045) / math.sqrt(2) / 0.6),
        "mean_esa": pytest.approx(1.275),
        "mean_g": pytest.approx(4.25),
    }
    assert summ["baseline"] == {"mean_esa": pytest.approx(1.05), "mean_g": pytest.approx(3.5)}
    assert shift["a"]["source"] == {"kind": "scene", "scene": "shift-dark", "seed": 101, "n": 2}
    for key in ("esa", "e_q_deg", "e_t_rel", "e_t_m", "n_images"):  # the keys users' scripts read
        assert key in ca and key in shift["a"]["baseline"]


def test_one_pass_scores_equal_each_model_scored_alone():
    """Scoring several models in one pass over the images gives what ``evaluate_predictor`` gives each alone."""
    from murso_edge.data.geometry import Camera
    from murso_edge.data.scenes import load_scene
    from murso_edge.evaluate import evaluate_predictor
    from murso_edge.model.checkpoint import Preprocessing
    from murso_edge.pipeline.shift_eval import score_many

    pre = Preprocessing(input_width=64, input_height=40)
    data = __import__("murso_edge.data.synthetic", fromlist=["x"]).SyntheticDataset(
        101, 7, Camera.speed().resized(64, 40), load_scene("shift-dark").scene
    )

    def from_pixels(scale):  # image-dependent predictions, so a mixed-up image order would show
        def predict(x):
            m = x.mean(axis=(1, 2, 3))
            q = np.stack([np.cos(scale * m), np.sin(scale * m), 0 * m, 0 * m], 1)
            return q, np.stack([0 * m, 0 * m, 5 + scale * m], 1)

        return predict

    many = score_many({"a": from_pixels(1.0), "b": from_pixels(3.0)}, data, pre, batch_size=3)
    for name, scale in (("a", 1.0), ("b", 3.0)):
        alone, _ = evaluate_predictor(from_pixels(scale), data, pre, 3)
        assert many[name]["esa"] == alone["esa"] and many[name]["n_images"] == 7
        assert np.array_equal(many[name]["per_image"]["score"], alone["per_image"]["score"])
    assert many["a"]["esa"] != many["b"]["esa"]


# ------------------------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "shift, field, words",
    [
        ([{"name": "a b", "scene": "shift-dark"}], "eval.shift.0.name", "letters, digits"),
        ([{"name": "a.b", "scene": "shift-dark"}], "eval.shift.0.name", "letters, digits"),
        ([{"name": "x", "scene": "shift-dark", "n": 0}], "eval.shift.0.n", "0 images"),
        ([{"name": "x", "scene": "shift-dark", "speed": "/d"}], "eval.shift.0", "exactly one of"),
        ([{"name": "x", "speed_plus": "/d"}], "eval.shift.0", "needs a 'split'"),
        ([{"name": "x", "speed_plus": "/d", "split": "test"}], "eval.shift.0", "not a speed_plus split"),
        ([{"name": "x", "speed": "/d", "split": "train", "seed": 5}], "eval.shift.0", "'seed' is for scene"),
        ([{"scene": "shift-dark"}], "eval.shift.0", "needs a 'name'"),
        ([{"include": "f.yaml", "name": "x"}], "eval.shift.0", "an include takes only"),
    ],
)
def test_malformed_entries_refused_when_the_recipe_loads(tmp_path, shift, field, words):
    p = _recipe(tmp_path, shift)
    with pytest.raises(UserError, match=rf"r.yaml: field '{field}'.*{words}"):
        load_recipe(p)


def test_resolve_refuses_unknown_preset_duplicates_and_training_seeds(tmp_path):
    def resolve(shift):
        p = _recipe(tmp_path, shift)
        return resolve_shift_sets(load_recipe(p), p)

    with pytest.raises(UserError, match=r"r.yaml: field 'eval.shift.1.scene': 'shift-drak': unknown scene preset"):
        resolve([{"name": "a", "scene": "shift-dark"}, {"name": "b", "scene": "shift-drak"}])
    with pytest.raises(UserError, match=r"r.yaml: field 'eval.shift.1.name': 'a' already names the set of .*r.yaml"):
        resolve([{"name": "a", "scene": "shift-dark"}, {"name": "a", "scene": "shift-glare"}])
    with pytest.raises(UserError, match=r"field 'eval.shift.0.seed': seed 0 renders the poses of the reference"):
        resolve([{"name": "a", "scene": "shift-dark", "seed": 0}])
    with pytest.raises(UserError, match=r"field 'eval.shift.0.include': .*nope.yaml: eval-set file not found"):
        resolve([{"include": str(tmp_path / "nope.yaml")}])
    # a name in an included file that repeats one of the recipe's
    inc = tmp_path / "sets.yaml"
    inc.write_text(yaml.safe_dump({"sets": [{"name": "a", "scene": "shift-glare"}]}))
    with pytest.raises(UserError, match=r"sets.yaml: field 'sets.0.name': 'a' already names the set of .*eval.shift.0"):
        resolve([{"name": "a", "scene": "shift-dark"}, {"include": str(inc)}])
    # an eval-set file's own bad field is named in that file
    inc.write_text(yaml.safe_dump({"sets": [{"name": "a", "scene": "shift-glare", "n": 0}]}))
    with pytest.raises(UserError, match=r"sets.yaml: field 'sets.0.n': a shift set of 0 images"):
        resolve([{"include": str(inc)}])
    # the shorthand and the include's n
    inc.write_text(yaml.safe_dump({"sets": [{"name": "a", "scene": "shift-glare", "n": 40}]}))
    assert [(s.name, s.n, s.seed) for s in resolve(str(inc))] == [("a", 40, 102)]
    assert [(s.name, s.n) for s in resolve([{"include": str(inc), "n": 3}])] == [("a", 3)]


def _speed_folder(d: Path, split: str = "train", n: int = 3) -> Path:
    from murso_edge.data.geometry import Camera
    from murso_edge.data.speed import write_speed_folder
    from murso_edge.data.synthetic import SyntheticDataset

    ds = SyntheticDataset(7, n, Camera.speed().resized(64, 40))
    return write_speed_folder(d, (ds[i] for i in range(n)), split, ext="png")


def _speedplus_folder(d: Path, n: int = 3) -> Path:
    """A SPEED+ layout (camera.json, lightbox/test.json, lightbox/images/) holding a few rendered images."""
    src = _speed_folder(d.parent / f"{d.name}-src", "train", n)
    (d / "lightbox" / "images").mkdir(parents=True)
    labels = json.loads((src / "train.json").read_text())
    for e in labels:
        shutil.copy(src / "images" / "train" / e["filename"], d / "lightbox" / "images" / e["filename"])
        e["q_vbs2tango_true"] = e.pop("q_vbs2tango")
    (d / "lightbox" / "test.json").write_text(json.dumps(labels))
    cam = {"Nu": 64, "Nv": 40, "fx": 100.1, "fy": 100.1, "ppx": 32, "ppy": 20, "distCoeffs": [0, 0, 0, 0, 0]}
    (d / "camera.json").write_text(json.dumps(cam))
    return d


def test_speed_sets_refused_without_labels_split_or_images(tmp_path, tiny_checkpoint):
    from murso_edge.model.checkpoint import load_checkpoint
    from murso_edge.pipeline.shift import open_shift_sets

    _, meta = load_checkpoint(tiny_checkpoint)
    speed = _speed_folder(tmp_path / "speed")
    plus = _speedplus_folder(tmp_path / "plus")

    def open_(entry):
        p = _recipe(tmp_path, [entry])
        return open_shift_sets(resolve_shift_sets(load_recipe(p), p), meta)

    assert len(open_({"name": "s", "speed": str(speed), "split": "train"})[0][1]) == 3
    assert len(open_({"name": "s", "speed": str(speed), "split": "train", "n": 2})[0][1]) == 2
    assert len(open_({"name": "l", "speed_plus": str(plus), "split": "lightbox/test"})[0][1]) == 3
    # a SPEED folder without the split's labels JSON
    with pytest.raises(UserError, match=r"field 'eval.shift.0.split': .*test.json: label file of split 'test'"):
        open_({"name": "s", "speed": str(speed), "split": "test"})
    # a SPEED+ folder without the split
    with pytest.raises(UserError, match=r"field 'eval.shift.0.split': .*sunlamp/test.json: label file of split"):
        open_({"name": "l", "speed_plus": str(plus), "split": "sunlamp/test"})
    # labels without poses (SPEED's test.json lists file names only)
    names = [{"filename": e["filename"]} for e in json.loads((speed / "train.json").read_text())]
    (speed / "images" / "test").mkdir()
    for e in names:
        shutil.copy(speed / "images" / "train" / e["filename"], speed / "images" / "test" / e["filename"])
    (speed / "test.json").write_text(json.dumps(names))
    with pytest.raises(UserError, match=r"field 'eval.shift.0.split': .*test.json has no pose labels"):
        open_({"name": "s", "speed": str(speed), "split": "test"})
    # 0 images: an empty label list
    (speed / "test.json").write_text("[]")
    with pytest.raises(UserError, match=r"field 'eval.shift.0.split': .*test.json: expected a non-empty list"):
        open_({"name": "s", "speed": str(speed), "split": "test"})
    # the other layout's key, a missing folder
    with pytest.raises(UserError, match=r"field 'eval.shift.0.speed': .* is a SPEED\+ folder .*'speed_plus:'"):
        open_({"name": "s", "speed": str(plus), "split": "train"})
    with pytest.raises(UserError, match=r"field 'eval.shift.0.speed_plus': .*nowhere: dataset folder not found"):
        open_({"name": "l", "speed_plus": str(tmp_path / "nowhere"), "split": "lightbox/test"})


@pytest.mark.parametrize(
    "shift, words",
    [
        ([{"name": "x", "scene": "no-such-preset"}], "field 'eval.shift.0.scene': 'no-such-preset': unknown scene"),
        ([{"name": "x", "scene": "shift-dark"}, {"name": "x", "scene": "shift-glare"}], "'x' already names"),
        ([{"name": "x|y", "scene": "shift-dark"}], "field 'eval.shift.0.name'"),
        ([{"name": "x", "scene": "shift-dark", "n": 0}], "a shift set of 0 images"),
        ("SPEED_NO_LABELS", "label file of split 'test'"),
    ],
)
def test_quantize_refuses_bad_shift_sets_before_any_work(tmp_path, tiny_checkpoint, shift, words):
    """Exit 2, one line naming the file and the field, and nothing written."""
    if shift == "SPEED_NO_LABELS":
        shift = [{"name": "s", "speed": str(_speed_folder(tmp_path / "speed")), "split": "test"}]
    out = tmp_path / "out"
    p = _recipe(tmp_path, shift, model={"path": str(tiny_checkpoint)}, calibration=None, output=str(out))
    r = runner.invoke(app, ["quantize", "--recipe", str(p)])
    assert r.exit_code == 2, r.output
    assert "r.yaml: field 'eval.shift." in r.output and words in r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    assert not out.exists() and sorted(x.name for x in tmp_path.iterdir() if "speed" not in x.name) == ["r.yaml"]


# ------------------------------------------------------------------------------------------------ end to end


@pytest.mark.slow  # quantize end to end, and six evaluations to check it against
def test_quantize_scores_every_model_on_every_shift_set(tmp_path, tiny_checkpoint):
    """A scene set and a SPEED folder set: report v3's keys; the figures are what ``murso-edge evaluate`` gives each
    artifact and the float model on those images; the degradation and G follow from them; report.md shows them."""
    speed = _speed_folder(tmp_path / "speed", n=4)
    cal = tmp_path / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 4}))
    shift = [{"name": "dark", "scene": "shift-dark", "n": 5}, {"name": "folder", "speed": str(speed), "split": "train"}]
    stages = [{"kind": "fold_bn"}, {"kind": "ptq", "name": "int8"}]
    p = _recipe(tmp_path, shift, model={"path": str(tiny_checkpoint)}, calibration=str(cal), output=str(tmp_path / "o"),
                latency={"runs": 30, "warmup": 0}, stages=stages)  # fmt: skip
    r = runner.invoke(app, ["quantize", "--recipe", str(p)])
    assert r.exit_code == 0, r.output
    assert "shifted sets (dark, folder)" in r.output
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["format_version"] == 3 and list(rep["shift"]) == ["dark", "folder"]

    def evaluate(model, *args):
        j = tmp_path / f"e{len(list(tmp_path.glob('e*.json')))}.json"
        res = runner.invoke(app, ["evaluate", "--model", str(model), "--json", str(j), *args])
        assert res.exit_code == 0, res.output
        return json.loads(j.read_text())

    sets = {"dark": ["--scene", "shift-dark", "--n", "5"], "folder": ["--data", str(speed), "--split", "train"]}
    for name, args in sets.items():
        s = rep["shift"][name]
        base = evaluate(tiny_checkpoint, *args)
        assert s["baseline"]["esa"] == pytest.approx(base["esa"], rel=1e-12)
        assert s["baseline"]["n_images"] == base["n_images"] == (5 if name == "dark" else 4)
        for c in ("fp32", "int8"):
            got = evaluate(tmp_path / "o" / f"model_{c}.onnx", *args)
            sc = s["candidates"][c]
            assert sc["esa"] == pytest.approx(got["esa"], rel=1e-12)
            assert sc["e_q_deg"] == pytest.approx(got["e_q_deg"], rel=1e-12)
            assert sc["degradation"]["esa_rel"] == pytest.approx((got["esa"] - base["esa"]) / base["esa"])
            assert s["g_factor"]["candidates"][c] == pytest.approx(got["esa"] / rep["candidates"][c]["metrics"]["esa"])
        assert s["g_factor"]["baseline"] == pytest.approx(base["esa"] / rep["baseline"]["esa"])
    assert rep["shift"]["folder"]["source"] == {"kind": "speed", "root": str(speed), "split": "train", "n": None}
    md = (tmp_path / "o" / "report.md").read_text()
    assert "## Shifted sets" in md and "| `dark` | scene `shift-dark`, seed 101 | 5 |" in md
    int8 = rep["shift"]["dark"]["candidates"]["int8"]
    assert f"{int8['esa']:.4f} +/- {int8['esa_se']:.4f}" in md


# ------------------------------------------------------------------------------------------------ gate


def _gate(report, *extra):
    return runner.invoke(app, ["gate", "--report", str(report), "--target", "zu3eg", *extra])


ROOM = ("--set", "defaults.esa_rel_max=100", "--set", "defaults.esa_abs_max=100")


@pytest.fixture
def shifted_report(tiny_int8, tmp_path):
    """The tiny int8 run's folder, its report given two shift sets by hand: ``dark`` (baseline 0.6, int8 0.63:
    +5 %) and ``glare`` (1.5 and 1.8: +20 %), G of int8 = its shifted ESA over its in-domain ESA."""
    d = tmp_path / "run"
    shutil.copytree(tiny_int8["out"], d)
    rep = json.loads((d / "report.json").read_text())
    c_in = rep["candidates"]["int8"]["metrics"]["esa"]
    shift = {}
    for name, b, c in (("dark", 0.6, 0.63), ("glare", 1.5, 1.8)):
        shift[name] = {
            "baseline": {"esa": b, "n_images": 10},
            "candidates": {"int8": {"esa": c, "n_images": 10, "degradation": {"esa_rel": (c - b) / b}}},
            "g_factor": {"baseline": b / rep["baseline"]["esa"], "candidates": {"int8": c / c_in}},
        }
    g = (0.63 / c_in + 1.8 / c_in) / 2
    rep["shift"] = shift
    rep["shift_summary"] = {"candidates": {"int8": {"worst_set": "glare", "worst_esa_rel": 0.2, "mean_g": g}}}
    (d / "report.json").write_text(json.dumps(rep))
    return d / "report.json", g


def test_gate_refuses_a_candidate_over_the_shift_budget(shifted_report, tmp_path):
    report, g = shifted_report
    r = _gate(report, *ROOM, "--set", "defaults.max_esa_rel_shift=0.1", "--out-dir", str(tmp_path / "g1"))
    assert r.exit_code == 1, r.output
    gj = json.loads((tmp_path / "g1" / "gate.json").read_text())
    row = next(c for c in gj["checks"] if c["id"] == "esa_degradation_rel_shift")
    assert row["status"] == "fail" and row["value"] == pytest.approx(0.2) and row["set"] == "glare"
    assert "glare" in r.output and "FAIL" in r.output
    md = (tmp_path / "g1" / "gate.md").read_text()
    assert "| worst shifted set's relative ESA degradation (glare, of 2 sets) | FAIL | +20.000 % | +10.000 % |" in md
    assert (
        '<testcase classname="murso_edge.gate.zu3eg" name="esa_degradation_rel_shift">'
        in (tmp_path / "g1" / "junit.xml").read_text()
    )
    # within both budgets: passes; G over its budget: fails on that row alone
    r = _gate(report, *ROOM, "--set", "defaults.max_esa_rel_shift=0.25", "--set", f"defaults.max_g_factor={g + 0.01}",
              "--out-dir", str(tmp_path / "g2"))  # fmt: skip
    assert r.exit_code == 0, r.output
    r = _gate(report, *ROOM, "--set", f"defaults.max_g_factor={g - 0.01}", "--out-dir", str(tmp_path / "g3"))
    assert r.exit_code == 1, r.output
    gj = json.loads((tmp_path / "g3" / "gate.json").read_text())
    assert [c["id"] for c in gj["checks"] if c["status"] == "fail"] == ["g_factor"]
    assert next(c for c in gj["checks"] if c["id"] == "g_factor")["value"] == pytest.approx(g)


def test_gate_refuses_an_edited_shift_figure(shifted_report, tmp_path):
    report, _ = shifted_report
    rep = json.loads(report.read_text())
    rep["shift"]["glare"]["candidates"]["int8"]["degradation"]["esa_rel"] = 0.01  # the ESA figures say 0.2
    report.write_text(json.dumps(rep))
    r = _gate(report, *ROOM, "--set", "defaults.max_esa_rel_shift=0.1", "--out-dir", str(tmp_path / "g"))
    assert r.exit_code == 2 and "shift.glare.candidates.int8.degradation.esa_rel" in r.output


def test_report_without_shift_sets_and_a_shift_budget_is_not_a_pass(tiny_int8, tmp_path):
    report = tiny_int8["out"] / "report.json"
    assert json.loads(report.read_text())["shift"] == {}
    for limit in ("max_esa_rel_shift=0.1", "max_g_factor=2"):
        r = _gate(report, *ROOM, "--set", f"defaults.{limit}", "--out-dir", str(tmp_path / "g"))
        assert r.exit_code == 2, r.output
        assert "the report has no shift sets" in r.output and len(r.output.strip().splitlines()) == 1
    # without a shift budget the gate has no shift rows to show
    r = _gate(report, *ROOM, "--out-dir", str(tmp_path / "g"))
    assert r.exit_code == 0 and "shift" not in (tmp_path / "g" / "gate.md").read_text()


def test_report_v2_still_gated_and_exported(tiny_int8, tmp_path):
    """A report written before v3 (format_version 2, no shift keys) is gated and exported as before; a shift
    budget on it is refused (it has no shift sets)."""
    d = tmp_path / "v2"
    shutil.copytree(tiny_int8["out"], d)
    rep = json.loads((d / "report.json").read_text())
    rep["format_version"] = 2
    del rep["shift"], rep["shift_summary"]
    (d / "report.json").write_text(json.dumps(rep))
    r = _gate(d / "report.json", *ROOM, "--out-dir", str(tmp_path / "g"))
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "g" / "gate.json").read_text())["checks"][0]["value"] == rep["degradation"]["esa_rel"]
    r = _gate(d / "report.json", *ROOM, "--set", "defaults.max_g_factor=3", "--out-dir", str(tmp_path / "g"))
    assert r.exit_code == 2 and "no shift sets" in r.output
    r = runner.invoke(app, ["export", "--report", str(d / "report.json"), "--out", str(tmp_path / "bundle")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "bundle" / "manifest.json").is_file()


# ------------------------------------------------------------------------------------------------ shipped files


SHIPPED = ["int8.yaml", "qat-int8.yaml", "qat-int8-per-tensor.yaml", "qat-int8-pow2.yaml", "prune-16bins.yaml",
           "prune-16bins-16x.yaml", "int8-16bins-pruned.yaml"]  # fmt: skip


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_recipes_name_the_four_shift_sets(name, monkeypatch):
    monkeypatch.chdir(ROOT)
    p = ROOT / "recipes" / name
    sets = resolve_shift_sets(load_recipe(p), p)
    assert [s.name for s in sets] == ["shift-dark", "shift-glare", "shift-earth", "shift-textures"]
    assert [s.seed for s in sets] == [101, 102, 103, 104] and all(s.n >= 100 for s in sets)
