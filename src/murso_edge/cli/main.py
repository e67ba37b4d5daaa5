"""``murso-edge``: the command-line entry point. Each stage of the pipeline is one sub-command."""

from __future__ import annotations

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
    from murso_edge.runtime.predictors import open_predictor

    predict, meta = open_predictor(model, expect_bins=bins if bins is not None else "any")
    ds = open_dataset(data, split, meta, n)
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

        write_json_atomic(json_out, {"model": str(model), "data": data, "split": split, **summary(res)})


@app.command()
@user_errors
def synth(
    out: Path = typer.Option(..., "--out", help="Folder to write (SPEED layout)."),
    n: int = typer.Option(..., "--n", min=1, help="Number of images."),
    seed: int = typer.Option(0, "--seed"),
    size: str = typer.Option("1920x1200", "--size", help="WxH of the images (intrinsics scaled)."),
    split: str = typer.Option("train", "--split", help="Split name: writes <split>.json and images/<split>/."),
    recipe: Path | None = typer.Option(None, "--scene", help="YAML file of scene fields (distance range, ...)."),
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
    scene = load_config(SceneSpec, recipe) if recipe else SceneSpec()
    cam = Camera.speed().resized(w, h)
    ds = SyntheticDataset(seed, n, cam, scene)
    samples = (ds[i] for i in tqdm(range(n), desc="render", unit="img"))
    write_speed_folder(out, samples, split)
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

    w, h = (int(v) for v in size.split("x"))
    sample_grid(out, seed, rows, cols, w, h)
    console.print(f"wrote {out}")


@app.command()
@user_errors
def train(
    recipe: Path = typer.Option(..., "--recipe", help="Training recipe YAML (recipes/train-*.yaml)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from <out_dir>/last.pt."),
    set_: list[str] = typer.Option([], "--set", help="Override one recipe field: a.b=value (repeatable)."),
    max_images: int | None = typer.Option(None, "--max-images", help="Stop (resumably) after this many images."),
) -> None:
    """Float training (resumable, periodic atomic checkpoints, CSV/JSON log of validation ESA)."""
    from murso_edge.config import load_config
    from murso_edge.train.loop import train as run_train
    from murso_edge.train.recipe import TrainRecipe

    cfg = load_config(TrainRecipe, recipe, set_)
    path = run_train(cfg, resume=resume, max_images=max_images)
    console.print(f"checkpoint: {path}")


@app.command()
@user_errors
def quantize(
    recipe: Path = typer.Option(..., "--recipe", help="Quantization recipe YAML (recipes/int8.yaml)."),
    set_: list[str] = typer.Option([], "--set", help="Override one recipe field: a.b=value (repeatable)."),
) -> None:
    """int8 post-training quantization to an ONNX QDQ artifact, with float vs int8 ESA measured on the same images."""
    from murso_edge.compress.pipeline import run_quantize
    from murso_edge.compress.recipe import QuantizeRecipe
    from murso_edge.config import load_config

    cfg = load_config(QuantizeRecipe, recipe, set_)
    r = run_quantize(cfg, str(recipe))
    t = Table(title=f"{cfg.name}: float vs int8 on {r['data']['eval']} ({r['data']['n_images']} images)")
    for col in ("model", "ESA", "e_q (deg)", "e_t (rel)", "e_t (m)", "size (B)", "latency (ms)"):
        t.add_column(col, justify="right")
    fp, i8 = r["files"]["model_fp32.onnx"], r["files"]["model_int8.onnx"]
    t.add_row(
        "float",
        f"{r['float']['esa']:.5f}",
        f"{r['float']['e_q_deg']:.3f}",
        f"{r['float']['e_t_rel']:.5f}",
        f"{r['float']['e_t_m']:.4f}",
        f"{fp['bytes']:,}",
        f"{r['latency_ms']['fp32_ort']:.2f}",
    )
    t.add_row(
        "int8",
        f"{r['int8']['esa']:.5f}",
        f"{r['int8']['e_q_deg']:.3f}",
        f"{r['int8']['e_t_rel']:.5f}",
        f"{r['int8']['e_t_m']:.4f}",
        f"{i8['bytes']:,}",
        f"{r['latency_ms']['int8_ort']:.2f}",
    )
    console.print(t)
    console.print(
        f"ESA degradation {100 * r['degradation']['esa_rel']:+.3f} % relative; "
        f"int8 file {i8['bytes'] / fp['bytes']:.1%} of fp32; report: {cfg.output}/report.md"
    )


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


def main() -> None:
    app()


if __name__ == "__main__":
    main()
