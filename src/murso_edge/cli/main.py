"""``murso-edge``: the command-line entry point. Each stage of the pipeline is one sub-command."""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from murso_edge.cli.common import parse_wxh, user_errors, write_json_atomic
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
    scene: str | None = typer.Option(
        None, "--scene", help="Synthetic: render this scene preset or YAML file (and its seed) instead of the model's."
    ),
) -> None:
    """ESA score of a model on a labelled split: e_t (m, relative), e_q (deg), ESA, by distance."""
    from murso_edge.data.sources import open_dataset
    from murso_edge.data.speed import write_submission
    from murso_edge.evaluate import predict_dataset, score_predictions
    from murso_edge.runtime.predictors import open_predictor

    if n is not None and n < 1:
        raise UserError(f"--n {n}: expected a number of images >= 1")
    if batch_size < 1:
        raise UserError(f"--batch-size {batch_size}: expected >= 1")
    if seed is not None and (seed < 0 or data != "synthetic"):
        raise UserError(f"--seed {seed}: expected a non-negative seed, and only with --data synthetic")
    # --json and --submission were claimed before this ran (cli.common): a path that names an input or the other
    # output is refused before the evaluation, not after it
    preset = _eval_scene(scene, data)
    predict, meta = open_predictor(model, expect_bins=bins if bins is not None else "any")
    if preset is not None:  # the preset's own seed (a shift set) unless --seed; else the split's
        seed = seed if seed is not None else preset.seed
    ds = open_dataset(data, split, meta, n, seed) if preset is None else _scene_dataset(preset, split, meta, n, seed)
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

        extra = {"scene": preset.name} if preset is not None else {}
        doc = {"model": str(model), "data": data, "split": split, "seed": seed, **extra, **summary(res)}
        write_json_atomic(json_out, doc)


def _eval_scene(scene: str | None, data: str):
    """``evaluate --scene``: the resolved preset (checked before the model is loaded), or None."""
    if scene is None:
        return None
    if data != "synthetic":
        raise UserError(f"--scene {scene!r}: only with --data synthetic")
    from murso_edge.data.scenes import load_scene

    return load_scene(scene)


def _scene_dataset(preset, split: str, meta, n: int | None, seed: int | None):
    """A synthetic split rendered with ``preset``'s scene at the model's input size."""
    from murso_edge.data.geometry import Camera
    from murso_edge.data.sources import DEFAULT_SYNTHETIC_IMAGES
    from murso_edge.data.synthetic import SPLIT_SEEDS, SyntheticDataset

    if seed is None and split not in SPLIT_SEEDS:
        raise UserError(f"--split {split!r}: unknown synthetic split (expected one of {', '.join(SPLIT_SEEDS)})")
    cam = Camera.speed().resized(meta.preprocessing.input_width, meta.preprocessing.input_height)
    images = n or DEFAULT_SYNTHETIC_IMAGES
    return SyntheticDataset(SPLIT_SEEDS[split] if seed is None else seed, images, cam, preset.scene)


@app.command()
@user_errors
def synth(
    out: Path = typer.Option(..., "--out", help="Folder to write (SPEED layout)."),
    n: int = typer.Option(..., "--n", min=1, help="Number of images."),
    seed: int = typer.Option(0, "--seed"),
    size: str = typer.Option("1920x1200", "--size", help="WxH of the images (intrinsics scaled)."),
    split: str = typer.Option("train", "--split", help="Split name: writes <split>.json and images/<split>/."),
    scene_file: Path | None = typer.Option(None, "--scene", help="Scene preset name (v1, broad, ...) or YAML file."),
    scene_from: Path | None = typer.Option(None, "--scene-from", help="Use the training scene of this checkpoint."),
    ext: str = typer.Option("jpg", "--ext", help="jpg (as SPEED) or png (lossless)."),
) -> None:
    """Render a synthetic Tango data set in SPEED's format (readable by the SPEED reader)."""
    from murso_edge.data.geometry import Camera
    from murso_edge.data.scenes import load_scene
    from murso_edge.data.speed import write_speed_folder
    from murso_edge.data.synthetic import SceneSpec, SyntheticDataset
    from murso_edge.progress import track

    w, h = parse_wxh(size, "--size")
    if ext not in ("jpg", "png"):
        raise UserError(f"--ext {ext!r}: expected jpg or png")
    if scene_file and scene_from:
        raise UserError("give at most one of --scene and --scene-from")
    scene = load_scene(scene_file).scene if scene_file else SceneSpec()
    if scene_from:
        from murso_edge.data.sources import scene_of
        from murso_edge.model.checkpoint import load_checkpoint

        scene = scene_of(load_checkpoint(scene_from)[1])
    cam = Camera.speed().resized(w, h)
    ds = SyntheticDataset(seed, n, cam, scene)
    samples = (ds[i] for i in track(range(n), "render", n, count=lambda _: 1))
    write_speed_folder(out, samples, split, ext=ext)
    console.print(f"wrote {n} images and {split}.json to {out}")


@app.command()
@user_errors
def samples(
    out: Path = typer.Option(Path("docs/synthetic-samples.png"), "--out"),
    seed: int | None = typer.Option(None, "--seed", help="Split seed (default: the preset's own, else 3)."),
    rows: int = typer.Option(3, "--rows"),
    cols: int = typer.Option(4, "--cols"),
    size: str = typer.Option("480x300", "--size"),
    scene: str | None = typer.Option(None, "--scene", help="Scene preset name (v1, broad, shift-*) or YAML file."),
    colors: int | None = typer.Option(None, "--colors", min=2, max=256, help="Palette PNG of this many colours."),
) -> None:
    """A picture grid of synthetic samples with the projected keypoints (for docs/)."""
    from murso_edge.data.preview import sample_grid

    w, h = parse_wxh(size, "--size", "480x300")
    from murso_edge.data.synthetic import check_render_size

    check_render_size(w, h)
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise UserError(f"--out {out}: expected a .png or .jpg file name")
    preset = None
    if scene is not None:
        from murso_edge.data.scenes import load_scene

        preset = load_scene(scene)
    if seed is None:
        seed = preset.seed if preset is not None and preset.seed is not None else 3
    sample_grid(out, seed, rows, cols, w, h, preset.scene if preset is not None else None, colors)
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
    from murso_edge.io import claim_output, note_input, updates_in_place

    note_input(cfg.init.from_model if cfg.init else None, cfg.data.root)
    run_dir = Path(cfg.out_dir)
    updates_in_place(run_dir / "last.pt")  # the resumable state is read and replaced by design
    for name in ("model.pt", "last.pt", "log.csv", "log.json"):  # refused before training, not after it
        claim_output(run_dir / name, f"out_dir's {name}")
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
    from murso_edge.pipeline.report_shift import shift_lines

    for line in shift_lines(r):
        console.print(line)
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


@app.command()
@user_errors
def sensitivity(
    recipe: Path = typer.Option(..., "--recipe", help="Recipe YAML: its model; its mixed_precision stage's settings."),
    out: Path | None = typer.Option(None, "--out", help="Folder for sensitivity.json/.md (default <output>/)."),
    plot: Path | None = typer.Option(None, "--plot", help="Also draw the table (docs/sensitivity.png)."),
    n: int | None = typer.Option(None, "--n", min=8, help="Validation images (default: the stage's, 256)."),
) -> None:
    """One layer at a time below 8 bits (weights 4/3/2, input activation 4), the ESA change on validation images."""
    from murso_edge.mixed.run import sensitivity_of_recipe

    for path in sensitivity_of_recipe(recipe, out, plot, n):
        console.print(f"wrote {path}")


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
@user_errors
def gate(
    report: Path = typer.Option(..., "--report", help="report.json written by murso-edge quantize."),
    target: str = typer.Option(..., "--target", help="Target profile name (recipes/targets/) or YAML path."),
    candidate: str | None = typer.Option(None, "--candidate", help="Candidate to gate (default: the report's final)."),
    verify: bool = typer.Option(
        False, "--verify", help="Re-measure the candidate's and the baseline's ESA on the report's data first."
    ),
    budget: Path | None = typer.Option(
        None, "--budget", help="Budget YAML (default: recipes/budgets/default.yaml here, else the shipped one)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a budget field, e.g. defaults.latency_ms_max=50."),
    out_dir: Path | None = typer.Option(
        None, "--out-dir", help="Where gate.json, gate.md, junit.xml go (default: <report folder>/gate-<target>)."
    ),
) -> None:
    """Check ESA degradation, memory and estimated latency against a budget: exit 0 pass, 1 exceeded, 2 error."""
    from murso_edge.budget.gate import (
        default_budget_path,
        evaluate_gate,
        gate_markdown,
        load_budget,
        write_gate_outputs,
    )
    from murso_edge.budget.targets import load_target
    from murso_edge.io import claim_output, staged_dir

    summary_file = os.environ.get("GITHUB_STEP_SUMMARY")
    if summary_file:  # appended to, not replaced; still never one of the gate's inputs or outputs
        claim_output(summary_file, "GITHUB_STEP_SUMMARY", append=True)
    with _fail_closed("gate could not evaluate: ", prefix_user_errors=True):
        prof = load_target(target)
        bud = load_budget(budget or default_budget_path(), set_, also_known=[prof.name])
        g = evaluate_gate(report, prof, bud, candidate, verify)
    out = out_dir or report.parent / (
        f"gate-{prof.name}" if candidate is None else f"gate-{prof.name}-{g['candidate']}"
    )
    # a folder of its own, published like every output folder: never over a folder of other files (docs/), never
    # into another output (a quantize output's own files), never half written
    with _fail_closed("gate could not write its outputs: "), staged_dir(out, inputs=[report], kind="gate") as stage:
        written = write_gate_outputs(g, stage)
    paths = {name: out / name for name in written}
    from murso_edge.budget.gate import ROW_HEADER, deploy_line, gate_rows, gate_title

    t = Table(title=gate_title(g))
    for col in ROW_HEADER:
        t.add_column(col, justify="left" if col == "check" else "right")
    for row in gate_rows(g):
        t.add_row(*row)
    console.print(t)
    console.print(deploy_line(g), soft_wrap=True, markup=False, highlight=False)
    console.print(f"{g['note']}; wrote {', '.join(str(p) for p in paths.values())}")
    if summary_file:
        _append_summary(summary_file, gate_markdown(g))
    raise typer.Exit(0 if g["passed"] else 1)


@contextlib.contextmanager
def _fail_closed(prefix: str, prefix_user_errors: bool = False) -> Iterator[None]:
    """The gate fails closed: any failure is one line and exit 2 (never 1, "exceeded", and never a pass).

    User errors and OS errors on user paths go to ``user_errors`` as for every command; anything else (a bug in an
    analysis, an OS error of another kind) becomes a ``UserError`` too, where other commands keep the traceback.
    Interrupts pass through (130 / 143).
    """
    from murso_edge.cli.common import is_user_os_error, os_error_message

    try:
        yield
    except UserError as exc:
        if prefix_user_errors:
            raise UserError(f"{prefix}{exc}") from None
        raise
    except OSError as exc:
        if is_user_os_error(exc):
            raise
        raise UserError(f"{prefix}{os_error_message(exc)}") from None
    except Exception as exc:  # noqa: BLE001 - fail closed
        raise UserError(f"{prefix}{type(exc).__name__}: {exc}") from None


def _append_summary(path: str, text: str) -> None:
    """Append the gate table to the CI job summary; a summary that cannot be written is a warning, not a verdict.

    The verdict is the exit code and gate.json/junit.xml, already written: turning a pass into an error (or a
    failure into "could not evaluate") because a cosmetic summary could not be appended would misreport the gate.
    """
    from murso_edge.cli.common import os_error_message

    try:
        with open(path, "a") as f:
            f.write(text)
    except OSError as exc:
        if exc.filename is None:
            exc.filename = path
        typer.echo(
            f"murso-edge: warning: GITHUB_STEP_SUMMARY: could not append the gate table ({os_error_message(exc)}); "
            "the gate's result stands",
            err=True,
        )


@app.command("fit-table")
@user_errors
def fit_table(
    input_size: str = typer.Option("192x120", "--input-size", help="WxH the network runs at."),
    targets: list[str] = typer.Option([], "--target", help="Targets (default: all shipped profiles)."),
    json_out: Path | None = typer.Option(None, "--json"),
) -> None:
    """Which Mobile-URSONet variants fit each target's L2 and OCM at int8 (weights; peak activations shown too)."""
    from murso_edge.budget.fit import variant_fit

    w, h = parse_wxh(input_size, "--input-size", "192x120")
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
    target: str | None = typer.Option(
        None, "--target", help="Record this target profile in the manifest (its deploy backend/arch are the defaults)."
    ),
    backend: str | None = typer.Option(
        None, "--backend", help="onnxruntime, ncnn or qonnx (default: the target profile's, else onnxruntime)."
    ),
    arch: str | None = typer.Option(None, "--arch", help="armv7, aarch64 or x86_64: the board the bundle is for."),
    precision: str | None = typer.Option(None, "--precision", help="Deprecated: 'fp32' = --candidate fp32."),
    sign_key: Path | None = typer.Option(
        None, "--sign-key", help="Sign the bundle digest with this Ed25519 private key (murso-edge keygen makes one)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override one recipe field."),
) -> None:
    """Write the deploy bundle for one backend: the candidate's model files, pre-processing and decoding specs,
    manifest (onnxruntime: in-graph decoding and run.py; ncnn: param/bin for murso-run)."""
    from murso_edge.export.backends import check_backend_arch
    from murso_edge.export.bundle import export_bundle, report_of

    if backend is not None:
        check_backend_arch(backend, arch)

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
    man = export_bundle(report, out, target, candidate, sign_key, backend, arch)
    where = f"{man['backend']}" + (f"/{man['arch']}" if man.get("arch") else "")
    t = Table(title=f"bundle {out} (candidate {man['model_card']['candidate']}, {where})")
    t.add_column("file")
    t.add_column("bytes", justify="right")
    t.add_column("sha256")
    for name, f in man["files"].items():
        t.add_row(name, f"{f['bytes']:,}", f["sha256"][:16] + "...")
    console.print(t)
    if man.get("runtime") == "murso-run" and not man.get("runtime_file"):
        console.print(
            f"no murso-run built for {man.get('arch') or 'an arch'} yet, so the bundle holds none: "
            f"`murso-edge build-runner --arch {man.get('arch') or 'armv7'}`, then export again",
            soft_wrap=True,
        )
    if "signature" in man:
        console.print(_signed_line(man["signature"]["public_key_sha256"], man["bundle_digest"]), soft_wrap=True)


def _signed_line(fingerprint: str, digest: str) -> str:
    """What export and sign say of a signed bundle: the signer's public-key name and the digest it signed."""
    return f"signed (ed25519, public key sha256 {fingerprint[:16]}...), bundle digest {digest}"


@app.command()
@user_errors
def keygen(
    out: Path = typer.Option(..., "--out", help="Private key file to write (its public key goes to OUT.pub)."),
) -> None:
    """Make an Ed25519 signing key pair: OUT (private, mode 0600, stays on the signing host) and OUT.pub (boards)."""
    from murso_edge.export.signing import keygen as make_keys

    key, pub, fingerprint = make_keys(out)
    console.print(
        f"{key}: Ed25519 private key (mode 0600; keep it on the signing host); {pub}: public key sha256 "
        f"{fingerprint[:16]}... (give it to the boards: run.py --trust {pub.name})",
        soft_wrap=True,
    )


@app.command()
@user_errors
def sign(
    bundle: Path = typer.Option(..., "--bundle", help="Bundle folder to sign (or re-sign) in place."),
    key: Path = typer.Option(..., "--key", help="Ed25519 private key (murso-edge keygen --out KEY)."),
) -> None:
    """Sign an existing bundle, e.g. one signed with the retired HMAC scheme, after checking every file."""
    from murso_edge.export.signing import sign_bundle

    digest, fingerprint = sign_bundle(bundle, key)
    console.print(f"{bundle}: {_signed_line(fingerprint, digest)}", soft_wrap=True)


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
    scenes: str | None = typer.Option(
        None, "--scenes", help="Comma-separated scene presets to measure on the card too (e.g. v1,broad,shift-dark)."
    ),
    n_scene: int = typer.Option(500, "--n-scene", help="Images per scene preset."),
) -> None:
    """Ship a trained checkpoint: weights-only model file, a measured model card (<out>.card.json), a curve."""
    from murso_edge.io import atomic_write, claim_output
    from murso_edge.train.release import release as do_release

    # --out, --curve and --card-md were claimed by cli.common; the card beside the model is an output too
    claim_output(out.with_suffix(".card.json"), f"--out's model card ({out.with_suffix('.card.json').name})")
    names = [x.strip() for x in scenes.split(",") if x.strip()] if scenes else None
    if names:
        from murso_edge.data.scenes import load_scene

        for name in names:  # an unknown preset is one line before anything is written
            load_scene(name, "--scenes")
    card = do_release(checkpoint, out, n, curve, names, n_scene)
    if card_md is not None:
        from murso_edge.train.release import card_markdown

        rel = os.path.relpath(curve, card_md.parent) if curve and curve.is_file() else None
        with atomic_write(card_md) as f:
            f.write(card_markdown(card, rel))
    _print_eval(card["test"], f"{out.name} on {card['test']['split']}")
    console.print(f"wrote {out} and {out.with_suffix('.card.json')}")


@app.command("build-runner")
@user_errors
def build_runner(
    arch: str = typer.Option(..., "--arch", help="armv7 (Zynq-7000 Cortex-A9), aarch64 (Cortex-A53) or x86_64."),
    jobs: int | None = typer.Option(None, "--jobs", min=1, help="Parallel compile jobs (default: all cores)."),
) -> None:
    """Build murso-run, the static board program for ncnn bundles (fetches ncnn's pinned source into build/)."""
    from murso_edge.runner_build import build_runner as build

    binary, seconds = build(arch, jobs)
    console.print(f"built {binary} ({binary.stat().st_size} bytes, static) in {seconds:.0f} s", soft_wrap=True)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
