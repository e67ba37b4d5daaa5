"""``murso-edge``: the command-line entry point. Each stage of the pipeline is one sub-command."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from murso_edge.cli.common import user_errors, write_json_atomic
from murso_edge.errors import UserError

app = typer.Typer(
    help="Compress a trained Mobile-URSONet for Zynq-class onboard computers and prove what it costs in ESA score.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console(width=max(130, shutil.get_terminal_size((130, 24)).columns))


@app.command("model-info")
@user_errors
def model_info(
    bins: list[str] = typer.Option(
        ["regression", "8", "12", "16", "24", "32"],
        "--bins",
        help="Variants to list: 'regression' or a bins-per-dimension number.",
    ),
) -> None:
    """Parameter counts of Mobile-URSONet variants (the paper's table, exact integers)."""
    from murso_edge.model import MobileURSONet, OrientationBins, count_parameters

    table = Table(title="Mobile-URSONet parameters (MobileNet-v2 width 1.0)")
    for col in (
        "variant",
        "orientation outputs",
        "redundant bins",
        "backbone",
        "position head",
        "orientation head",
        "total",
        "total (M)",
    ):
        table.add_column(col, justify="right")
    for b in bins:
        if b == "regression":
            n = None
        else:
            try:
                n = int(b)
            except ValueError:
                raise UserError(f"--bins {b!r}: expected 'regression' or an integer") from None
            if n < 2:
                raise UserError(f"--bins {b}: must be >= 2")
        m = MobileURSONet(bins=n)
        red = "-" if n is None else str(int(OrientationBins(n).redundant.sum()))
        total = count_parameters(m)
        table.add_row(
            b if n is None else f"{n} bins",
            str(m.config.ori_outputs),
            red,
            f"{count_parameters(m.features):,}",
            f"{count_parameters(m.pos):,}",
            f"{count_parameters(m.ori):,}",
            f"{total:,}",
            f"{int(total / 1e5) / 10:.1f}",
        )
    console.print(table)


def _print_eval(res: dict, title: str) -> None:
    t = Table(title=title)
    for col in ("images", "ESA", "e_q (deg)", "e_q median (deg)", "e_t (rel)", "e_t (m)"):
        t.add_column(col, justify="right")
    t.add_row(
        str(res["n_images"]),
        f"{res['esa']:.4f}",
        f"{res['e_q_deg']:.2f}",
        f"{res['e_q_deg_median']:.2f}",
        f"{res['e_t_rel']:.4f}",
        f"{res['e_t_m']:.3f}",
    )
    console.print(t)
    d = Table(title="by distance")
    for col in ("range (m)", "images", "ESA", "e_q (deg)", "e_t (rel)", "e_t (m)"):
        d.add_column(col, justify="right")
    for row in res["by_distance"]:
        lo, hi = row["range_m"]
        d.add_row(
            f"{lo:g}-{hi:g}" if hi is not None else f">{lo:g}",
            str(row["n_images"]),
            f"{row['esa']:.4f}",
            f"{row['e_q_deg']:.2f}",
            f"{row['e_t_rel']:.4f}",
            f"{row['e_t_m']:.3f}",
        )
    console.print(d)


@app.command()
@user_errors
def evaluate(
    model: Path = typer.Option(..., "--model", help="Checkpoint (.pt) or int8/float ONNX model."),
    data: str = typer.Option("synthetic", "--data", help="'synthetic' or a SPEED / SPEED+ root folder."),
    split: str = typer.Option("test", "--split", help="Split name (synthetic: train/val/calib/test)."),
    n: int | None = typer.Option(None, "--n", help="Number of images (synthetic default 500; SPEED: all)."),
    seed: int | None = typer.Option(None, "--seed", help="Synthetic: render this seed instead of the split's own."),
    bins: int | None = typer.Option(None, "--bins", help="Fail unless the model has this many bins."),
    batch_size: int = typer.Option(32, "--batch-size"),
    json_out: Path | None = typer.Option(None, "--json", help="Write the metrics as JSON here."),
    submission: Path | None = typer.Option(None, "--submission", help="Write a Kelvins submission CSV here."),
    speedplus_floors: bool = typer.Option(False, "--speedplus-floors", help="Zero errors below SPEED+ precision."),
) -> None:
    """ESA score of a model on a labelled split: e_t (m, relative), e_q (deg), ESA, by distance."""
    from murso_edge.data.sources import open_dataset
    from murso_edge.data.speed import write_submission
    from murso_edge.evaluate import predict_dataset, score_predictions
    from murso_edge.io import guard_output_file
    from murso_edge.runtime.predictors import open_predictor

    if n is not None and n < 1:
        raise UserError(f"--n {n}: expected a number of images >= 1")
    if batch_size < 1:
        raise UserError(f"--batch-size {batch_size}: expected >= 1")
    if seed is not None and (seed < 0 or data != "synthetic"):
        raise UserError(f"--seed {seed}: expected a non-negative seed, and only with --data synthetic")
    for target in (json_out, submission):  # refuse a bad output path before the evaluation, not after it
        if target is not None:
            guard_output_file(target, [model, data])
    predict, meta = open_predictor(model, expect_bins=bins if bins is not None else "any")
    ds = open_dataset(data, split, meta, n, seed)
    preds = predict_dataset(predict, ds, meta.preprocessing, batch_size, progress="evaluate")
    if submission is not None:
        write_submission(submission, list(preds["names"]), preds["q_pred"], preds["t_pred"])
    if not getattr(ds, "labelled", True):
        console.print(f"{len(ds)} images predicted; split {split!r} has no labels, nothing to score")
        return
    res = score_predictions(preds, speedplus_floors)
    _print_eval(res, f"{model.name} on {data}:{split}")
    if json_out is not None:
        from murso_edge.metrics import summary

        write_json_atomic(json_out, {"model": str(model), "data": data, "split": split, "seed": seed, **summary(res)})


@app.command()
@user_errors
def synth(
    out: Path = typer.Option(..., "--out", help="Folder to write (SPEED layout)."),
    n: int = typer.Option(..., "--n", min=1, help="Number of images."),
    seed: int = typer.Option(0, "--seed"),
    size: str = typer.Option("1920x1200", "--size", help="WxH of the images (intrinsics scaled)."),
    split: str = typer.Option("train", "--split", help="Split name: writes <split>.json and images/<split>/."),
    recipe: Path | None = typer.Option(None, "--scene", help="YAML file of scene fields (distance range, ...)."),
    scene_from: Path | None = typer.Option(None, "--scene-from", help="Use the training scene of this checkpoint."),
    ext: str = typer.Option("jpg", "--ext", help="jpg (as SPEED) or png (lossless)."),
) -> None:
    """Render a synthetic Tango data set in SPEED's format (readable by the SPEED reader)."""
    from tqdm import tqdm

    from murso_edge.config import load_config
    from murso_edge.data.geometry import Camera
    from murso_edge.data.speed import write_speed_folder
    from murso_edge.data.synthetic import SceneSpec, SyntheticDataset

    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise UserError(f"--size {size!r}: expected WIDTHxHEIGHT, e.g. 1920x1200") from None
    if ext not in ("jpg", "png"):
        raise UserError(f"--ext {ext!r}: expected jpg or png")
    if recipe and scene_from:
        raise UserError("give at most one of --scene and --scene-from")
    scene = load_config(SceneSpec, recipe) if recipe else SceneSpec()
    if scene_from:
        from murso_edge.data.sources import scene_of
        from murso_edge.model.checkpoint import load_checkpoint

        scene = scene_of(load_checkpoint(scene_from)[1])
    cam = Camera.speed().resized(w, h)
    ds = SyntheticDataset(seed, n, cam, scene)
    samples = (ds[i] for i in tqdm(range(n), desc="render", unit="img", disable=None))
    write_speed_folder(out, samples, split, ext=ext)
    console.print(f"wrote {n} images and {split}.json to {out}")


@app.command()
@user_errors
def samples(
    out: Path = typer.Option(Path("docs/synthetic-samples.png"), "--out"),
    seed: int = typer.Option(3, "--seed"),
    rows: int = typer.Option(3, "--rows"),
    cols: int = typer.Option(4, "--cols"),
    size: str = typer.Option("480x300", "--size"),
) -> None:
    """A picture grid of synthetic samples with the projected keypoints (for docs/)."""
    from murso_edge.data.preview import sample_grid

    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise UserError(f"--size {size!r}: expected WIDTHxHEIGHT, e.g. 480x300") from None
    from murso_edge.data.synthetic import check_render_size

    check_render_size(w, h)
    sample_grid(out, seed, rows, cols, w, h)
    console.print(f"wrote {out}")


@app.command()
@user_errors
def train(
    recipe: Path = typer.Option(..., "--recipe", help="Training recipe YAML (recipes/train-*.yaml)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from <out_dir>/last.pt."),
    set_: list[str] = typer.Option([], "--set", help="Override one recipe field: a.b=value (repeatable)."),
    max_images: int | None = typer.Option(None, "--max-images", help="Stop (resumably) after this many images."),
    resume_from: Path | None = typer.Option(None, "--resume-from", help="Resume from this checkpoint file."),
) -> None:
    """Float training (resumable, periodic atomic checkpoints, CSV/JSON log of validation ESA)."""
    from murso_edge.config import load_config
    from murso_edge.train.loop import train as run_train
    from murso_edge.train.recipe import TrainRecipe

    if max_images is not None and max_images < 1:  # 0 used to mean "no limit", a negative number "train nothing"
        raise UserError(f"--max-images {max_images}: expected a number of images >= 1")
    cfg = load_config(TrainRecipe, recipe, set_)
    if max_images is not None and max_images < cfg.batch_size:
        raise UserError(
            f"--max-images {max_images}: less than one batch ({cfg.batch_size} images): no step, no checkpoint"
        )
    path = run_train(cfg, resume=resume, max_images=max_images, resume_from=resume_from)
    console.print(f"checkpoint: {path}")


def _print_candidates(r: dict, name: str, output: str) -> None:
    t = Table(title=f"{name}: baseline vs candidates on {r['data']['eval']} ({r['data']['n_images']} images)")
    for col in ("model", "ESA", "vs baseline", "e_q (deg)", "e_t (rel)", "e_t (m)", "param bytes", "latency (ms)"):
        t.add_column(col, justify="right")
    b = r["baseline"]
    t.add_row(
        "baseline (torch)",
        f"{b['esa']:.5f}",
        "",
        f"{b['e_q_deg']:.3f}",
        f"{b['e_t_rel']:.5f}",
        f"{b['e_t_m']:.4f}",
        f"{4 * r['params']['count']:,}",
        "",
    )
    for c in r["candidates"].values():
        m = c["metrics"]
        t.add_row(
            f"{c['name']} ({c['precision']}){' *' if c['name'] == r['final'] else ''}",
            f"{m['esa']:.5f}",
            f"{100 * c['degradation']['esa_rel']:+.3f} %",
            f"{m['e_q_deg']:.3f}",
            f"{m['e_t_rel']:.5f}",
            f"{m['e_t_m']:.4f}",
            f"{c['param_bytes']:,}",
            f"{c['latency_ms']:.2f}",
        )
    console.print(t)
    console.print(
        f"final candidate {r['final']}: ESA degradation {100 * r['degradation']['esa_rel']:+.3f} % relative; "
        f"report: {output}/report.md"
    )


@app.command()
@user_errors
def quantize(
    recipe: Path = typer.Option(..., "--recipe", help="Recipe YAML (recipes/int8.yaml; v2 stage list or v1)."),
    set_: list[str] = typer.Option([], "--set", help="Override one recipe field: a.b=value, stages.N.x=value."),
) -> None:
    """Run a recipe's compression stages (fold_bn, ptq, qat, prune_*, finetune, ...) and measure every artifact."""
    from murso_edge.pipeline.recipe import load_recipe
    from murso_edge.pipeline.runner import run_recipe

    cfg = load_recipe(recipe, set_)
    r = run_recipe(cfg, recipe)
    if r is not None:  # None: a torchrun rank > 0, which trained its shard; rank 0 reports
        _print_candidates(r, cfg.name, cfg.output)


app.command("compress", help="Alias of quantize: run a recipe's stages.")(quantize)


@app.command("calib-list")
@user_errors
def calib_list(
    data: Path = typer.Option(..., "--data", help="SPEED / SPEED+ root folder."),
    split: str = typer.Option("train", "--split"),
    n: int = typer.Option(256, "--n"),
    seed: int = typer.Option(0, "--seed"),
    out: Path = typer.Option(..., "--out", help="Calibration set YAML to write (e.g. calibration/speed-256.yaml)."),
) -> None:
    """Make a calibration set of SPEED images chosen stratified by distance."""
    from murso_edge.compress.calibration import stratified_speed_list, write_calibration_set

    cs = stratified_speed_list(data, split, n, seed)
    write_calibration_set(cs, out)
    console.print(f"wrote {out}: {cs.description}")


@app.command()
@user_errors
def inspect(
    model: Path = typer.Argument(..., help="ONNX model (float or QDQ int8)."),
    json_out: Path | None = typer.Option(None, "--json", help="Write the analysis as JSON here."),
    target: str | None = typer.Option(None, "--target", help="Also print the estimated latency on this target."),
) -> None:
    """Per-layer parameters, bytes at deployed precision, MACs, and peak activation memory of an ONNX model."""
    from murso_edge.budget.graph import analyse
    from murso_edge.budget.targets import load_target

    if not model.is_file():
        raise UserError(f"{model}: model file not found")
    import onnx
    from google.protobuf.message import DecodeError

    try:
        proto = onnx.load(str(model))
    except (DecodeError, ValueError, RuntimeWarning) as exc:
        raise UserError(f"{model}: not a readable ONNX model ({type(exc).__name__})") from None
    if not any(n.domain.startswith("com.microsoft") for n in proto.graph.node):
        try:
            onnx.checker.check_model(proto)
        except onnx.checker.ValidationError as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise UserError(f"{model}: not a valid ONNX model ({first})") from None
    # analyse refuses an onnxruntime-fused graph with a pointer to the QDQ model (UserError); any other failure on
    # a valid model is a bug and keeps its traceback
    rep = analyse(proto)
    t = Table(title=f"{model.name} ({'QDQ int8' if rep.quantized else 'float'}), input {list(rep.input_shape)}")
    for col in ("#", "layer (module)", "op", "precision", "params", "bytes", "MACs", "output"):
        t.add_column(col, justify="right" if col not in ("layer (module)", "op") else "left")
    for i, layer in enumerate(rep.layers):
        t.add_row(
            str(i),
            layer.module,
            layer.op,
            layer.precision,
            f"{layer.params:,}",
            f"{layer.param_bytes:,}",
            f"{layer.macs:,}",
            "x".join(map(str, layer.out_shape)),
        )
    t.add_row("", "TOTAL", "", "", f"{rep.params:,}", f"{rep.param_bytes:,}", f"{rep.macs:,}", "")
    console.print(t)
    console.print(f"peak activation memory: {rep.peak_activation_bytes:,} B (at {rep.peak_at})")
    if target:
        prof = load_target(target)
        ms = prof.estimate_latency_ms(rep.macs, "int8" if rep.quantized else "fp32")
        console.print(f"ESTIMATED latency on {prof.name} ({prof.cpu}, {prof.clock_mhz:g} MHz): {ms:.1f} ms")
    if json_out:
        write_json_atomic(json_out, rep.to_dict())


@app.command()
def gate(
    report: Path = typer.Option(..., "--report", help="report.json written by murso-edge quantize."),
    target: str = typer.Option(..., "--target", help="Target profile name (recipes/targets/) or YAML path."),
    candidate: str | None = typer.Option(None, "--candidate", help="Candidate to gate (default: the report's final)."),
    verify: bool = typer.Option(
        False, "--verify", help="Re-measure the candidate's and the baseline's ESA on the report's data first."
    ),
    budget: Path = typer.Option(Path("recipes/budgets/default.yaml"), "--budget", help="Budget YAML."),
    set_: list[str] = typer.Option([], "--set", help="Override a budget field, e.g. defaults.latency_ms_max=50."),
    out_dir: Path | None = typer.Option(
        None, "--out-dir", help="Where gate.json, gate.md, junit.xml go (default: <report folder>/gate-<target>)."
    ),
) -> None:
    """Check ESA degradation, memory and estimated latency against a budget: exit 0 pass, 1 exceeded, 2 error."""
    from murso_edge.budget.gate import evaluate_gate, gate_markdown, load_budget, write_gate_outputs
    from murso_edge.budget.targets import load_target

    try:
        prof = load_target(target)
        bud = load_budget(budget, set_, also_known=[prof.name])
        g = evaluate_gate(report, prof, bud, candidate, verify)
        default_out = (
            report.parent / f"gate-{prof.name}"
            if candidate is None
            else report.parent / f"gate-{prof.name}-{g['candidate']}"
        )
        paths = write_gate_outputs(g, out_dir or default_out)
    except UserError as exc:
        typer.echo(f"murso-edge: error: gate could not evaluate: {exc}", err=True)
        raise typer.Exit(2) from None
    except Exception as exc:  # noqa: BLE001 - fail closed: never pass because the gate broke
        typer.echo(f"murso-edge: error: gate could not evaluate: {type(exc).__name__}: {exc}", err=True)
        raise typer.Exit(2) from None
    t = Table(
        title=f"gate on {prof.name}, candidate {g['candidate']} ({g['precision']}): "
        f"{'PASSED' if g['passed'] else 'FAILED'}"
    )
    for col in ("check", "status", "measured", "limit", "margin"):
        t.add_column(col, justify="left" if col == "check" else "right")
    from murso_edge.budget.gate import _fmt

    for c in g["checks"]:
        t.add_row(
            c["description"],
            c["status"].upper(),
            _fmt(c["value"], c["unit"]),
            _fmt(c["limit"], c["unit"]),
            _fmt(c["margin"], c["unit"]) if c["margin"] is not None else "-",
        )
    console.print(t)
    console.print(f"{g['note']}; wrote {', '.join(str(p) for p in paths.values())}")
    if os.environ.get("GITHUB_STEP_SUMMARY"):
        with open(os.environ["GITHUB_STEP_SUMMARY"], "a") as f:
            f.write(gate_markdown(g))
    raise typer.Exit(0 if g["passed"] else 1)


@app.command("fit-table")
@user_errors
def fit_table(
    input_size: str = typer.Option("192x120", "--input-size", help="WxH the network runs at."),
    targets: list[str] = typer.Option([], "--target", help="Targets (default: all shipped profiles)."),
    json_out: Path | None = typer.Option(None, "--json"),
) -> None:
    """Which Mobile-URSONet variants fit each target's L2 and OCM at int8 (weights; peak activations shown too)."""
    from murso_edge.budget.fit import variant_fit

    try:
        w, h = (int(v) for v in input_size.lower().split("x"))
    except ValueError:
        raise UserError(f"--input-size {input_size!r}: expected WIDTHxHEIGHT") from None
    rows, profiles = variant_fit(w, h, targets or None)
    t = Table(title=f"int8 fit at {w}x{h} (weights = int8 + int32 bias + QDQ scales; activations 1 B)")
    cols = ("variant", "params", "int8 weights (B)", "ori head (B)", "peak act. (B)", "MACs")
    for col in (*cols, *[p.name for p in profiles]):
        t.add_column(col, justify="right")
    yn = {True: "yes", False: "no"}
    for r in rows:
        cells = [
            f"{yn[f['fits_l2']]}/{yn[f['fits_ocm']]}/{yn[f['fits_model_memory']]} "
            f"(head {yn[f['head_fits_l2']]}/{yn[f['head_fits_ocm']]})"
            for f in r["fit"].values()
        ]
        nums = ("params", "int8_param_bytes", "int8_orientation_head_bytes", "int8_peak_activation_bytes", "macs")
        t.add_row(r["variant"], *(f"{r[k]:,}" for k in nums), *cells)
    console.print(t)
    console.print(
        "cells: whole int8 network fits L2 / OCM / the model's DDR share (weights + peak activations); "
        "(orientation head alone fits L2 / OCM)"
    )
    if json_out:
        write_json_atomic(json_out, rows)


@app.command()
@user_errors
def export(
    recipe: Path | None = typer.Option(None, "--recipe", help="The recipe whose output folder to bundle from."),
    report: Path | None = typer.Option(None, "--report", help="Or: the report.json of a run."),
    candidate: str | None = typer.Option(None, "--candidate", help="Candidate to bundle (default: the final one)."),
    out: Path = typer.Option(Path("bundle"), "--out", help="Bundle folder to write."),
    target: str | None = typer.Option(None, "--target", help="Record this target profile in the manifest."),
    precision: str | None = typer.Option(None, "--precision", help="Deprecated: 'fp32' = --candidate fp32."),
    sign_key: Path | None = typer.Option(
        None, "--sign-key", help="Sign the bundle digest with this key (run.py --new-key KEY makes one)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override one recipe field."),
) -> None:
    """Write the deploy bundle: a candidate with in-graph decoding, pre-processing spec, runtime, manifest."""
    from murso_edge.export.bundle import export_bundle, report_of

    if (recipe is None) == (report is None):
        raise UserError("export: give exactly one of --recipe or --report")
    if precision is not None:
        if precision not in ("int8", "fp32"):
            raise UserError(f"--precision {precision!r}: expected int8 or fp32")
        if candidate is not None:
            raise UserError("export: --precision and --candidate cannot be combined; use --candidate")
        candidate = "fp32" if precision == "fp32" else None
    if recipe is not None:
        from murso_edge.pipeline.recipe import load_recipe

        report = report_of(load_recipe(recipe, set_).output)
    assert report is not None
    man = export_bundle(report, out, target, candidate, sign_key)
    t = Table(title=f"bundle {out} (candidate {man['model_card']['candidate']})")
    t.add_column("file")
    t.add_column("bytes", justify="right")
    t.add_column("sha256")
    for name, f in man["files"].items():
        t.add_row(name, f"{f['bytes']:,}", f["sha256"][:16] + "...")
    console.print(t)


@app.command()
@user_errors
def score(
    submission: Path = typer.Option(..., "--submission", help="Kelvins CSV (filename, qw, qx, qy, qz, x, y, z)."),
    labels: Path | None = typer.Option(None, "--labels", help="SPEED-format label JSON to score against."),
    reference: Path | None = typer.Option(None, "--reference", help="Another submission CSV to compare with."),
    json_out: Path | None = typer.Option(None, "--json"),
) -> None:
    """ESA score of a submission CSV against labels, or pose-by-pose agreement with another submission."""
    from murso_edge.metrics.submission import compare_submissions, score_submission

    if (labels is None) == (reference is None):
        raise UserError("give exactly one of --labels or --reference")
    res = score_submission(submission, labels) if labels else compare_submissions(submission, reference)
    for k, v in res.items():
        if not isinstance(v, (list, dict)):
            console.print(f"{k}: {v}")
    if json_out:
        write_json_atomic(json_out, res)


@app.command()
@user_errors
def release(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Training checkpoint (model.pt or last.pt)."),
    out: Path = typer.Option(..., "--out", help="Model file to write (weights + metadata)."),
    n: int = typer.Option(500, "--n", help="Held-out synthetic test images to measure the card on."),
    curve: Path | None = typer.Option(None, "--curve", help="Write the learning-curve PNG here."),
    card_md: Path | None = typer.Option(None, "--card-md", help="Write the model card as Markdown here."),
) -> None:
    """Ship a trained checkpoint: weights-only model file, a measured model card (<out>.card.json), a curve."""
    from murso_edge.io import atomic_write, check_not_input
    from murso_edge.train.release import release as do_release

    for target in (out, curve, card_md):
        if target is not None:
            check_not_input(target, [checkpoint], folder=False)
    card = do_release(checkpoint, out, n, curve)
    if card_md is not None:
        from murso_edge.train.release import card_markdown

        rel = os.path.relpath(curve, card_md.parent) if curve else None
        with atomic_write(card_md) as f:
            f.write(card_markdown(card, rel))
    _print_eval(card["test"], f"{out.name} on {card['test']['split']}")
    console.print(f"wrote {out} and {out.with_suffix('.card.json')}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
