"""Values checked for sense, not only type (issue 23, item 3): checkpoint metadata as a schema, budget target names,
one image under two spellings, image bounds read from the header before decoding, ``train --max-images``."""

from __future__ import annotations

import dataclasses
import json
import struct
import typing
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from murso_edge.board import runtime as board
from murso_edge.board.runtime import ImageHeaderError, check_image_size, image_size
from murso_edge.cli.main import app
from murso_edge.data.geometry import Camera
from murso_edge.data.speed import SpeedDataset, write_speed_folder
from murso_edge.data.synthetic import SyntheticDataset
from murso_edge.errors import BadDataError, UserError
from murso_edge.model.checkpoint import (
    RESIZE_METHODS,
    CheckpointMeta,
    ModelSchema,
    Preprocessing,
    PreprocessingSchema,
    load_checkpoint,
)
from murso_edge.model.ursonet import ModelConfig

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _one_line_exit_2(r) -> str:
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1, r.output
    return lines[0]


# ------------------------------------------------------------------------------------------ checkpoint metadata


def _edited(tiny_checkpoint: Path, tmp_path: Path, edit) -> Path:
    ck = torch.load(tiny_checkpoint, weights_only=True)
    ck["meta"] = json.loads(json.dumps(ck["meta"]))
    edit(ck)
    out = tmp_path / "edited.pt"
    torch.save(ck, out)
    return out


def test_misspelt_preprocessing_section_is_refused_not_defaulted(tiny_checkpoint, tmp_path):
    # the campaign's case: 'preprocesing' ran with the default 384x240 input (ESA 0.214 -> 0.570, exit 0)
    bad = _edited(tiny_checkpoint, tmp_path, lambda ck: ck["meta"].update(preprocesing=ck["meta"].pop("preprocessing")))
    with pytest.raises(UserError) as e:
        load_checkpoint(bad)
    msg = str(e.value)
    assert "edited.pt" in msg and "field 'meta.preprocesing': unknown key (did you mean 'preprocessing'?)" in msg
    line = _one_line_exit_2(runner.invoke(app, ["evaluate", "--model", str(bad), "--n", "2"]))
    assert "edited.pt" in line and "meta.preprocesing" in line


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda m: m["preprocessing"].update(input_width="64"), "meta.preprocessing.input_width"),
        (lambda m: m["preprocessing"].update(input_width=64.0), "meta.preprocessing.input_width"),
        (lambda m: m["preprocessing"].update(grayscale_to_rgb=1), "meta.preprocessing.grayscale_to_rgb"),
        (lambda m: m["preprocessing"].update(mean=[0.5, 0.5]), "meta.preprocessing.mean"),
        (lambda m: m["preprocessing"].update(std=[0.2, 0.0, 0.2]), "meta.preprocessing.std.1"),
        (lambda m: m["preprocessing"].update(resize="bicubic"), "meta.preprocessing.resize"),
        (lambda m: m["preprocessing"].pop("input_height"), "meta.preprocessing.input_height"),
        (lambda m: m.pop("preprocessing"), "meta.preprocessing"),
        (lambda m: m["preprocessing"].update(input_widht=64), "meta.preprocessing.input_widht"),
        (lambda m: m["model"].update(bins=True), "meta.model.bins"),
        (lambda m: m["model"].update(bins="eight"), "meta.model.bins"),
        (lambda m: m["model"].update(position_encoding="uvz"), "meta.model.position_encoding"),
        (lambda m: m["model"].update(kept_bins=[0, 1, 99]), "meta.model"),
        (lambda m: m.update(model=[4]), "meta.model"),
        (lambda m: m["training"].update(images_seen="16"), "meta.training.images_seen"),
        (lambda m: m["training"].update(wall_seconds=3.0), "meta.training.wall_seconds"),
        (lambda m: m["training"]["recipe"]["data"]["scene"].update(distance_max="far"), "meta.training"),
        (lambda m: m.update(trainig={}), "meta.trainig"),
    ],
)
def test_wrong_metadata_is_one_line_naming_file_and_field(tiny_checkpoint, tmp_path, edit, field):
    bad = _edited(tiny_checkpoint, tmp_path, lambda ck: edit(ck["meta"]))
    with pytest.raises(UserError) as e:
        load_checkpoint(bad)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{bad}: malformed checkpoint metadata: field '{field}")


def test_unknown_top_level_key_is_refused(tiny_checkpoint, tmp_path):
    bad = _edited(tiny_checkpoint, tmp_path, lambda ck: ck.update(metta=ck["meta"]))
    with pytest.raises(UserError, match=r"field 'metta': unknown key \(did you mean 'meta'\?\)"):
        load_checkpoint(bad)


def test_resumable_training_checkpoint_still_loads(tmp_path):
    from murso_edge.train.loop import train
    from murso_edge.train.recipe import TrainRecipe

    rec = TrainRecipe.model_validate(
        {
            "out_dir": str(tmp_path / "run"),
            "threads": 1,
            "model": {"bins": 4},
            "data": {"input_size": [64, 40], "val_images": 2, "workers": 0},
            "batch_size": 2,
            "total_images": 8,
            "val_every_images": 4,
            "checkpoint_every_images": 4,
        }
    )
    last = train(rec, max_images=4)
    assert "train_state" in torch.load(last, weights_only=True)  # a top-level key besides the four
    _, meta = load_checkpoint(last)
    assert meta.training["images_seen"] == 4 and meta.preprocessing.input_width == 64


@pytest.mark.parametrize("name", ["reference-8bins.pt", "reference-16bins.pt", "reference-16bins-pruned.pt"])
def test_every_shipped_model_loads_with_its_recorded_input(name):
    model, meta = load_checkpoint(REPO / "models" / name)
    # docs/reference-model.md: the reference models run at 192x120 with ImageNet normalisation
    assert (meta.preprocessing.input_width, meta.preprocessing.input_height) == (192, 120)
    assert meta.preprocessing.mean == (0.485, 0.456, 0.406) and meta.model.position_encoding == "uv_logz"
    assert meta.training["images_seen"] > 0
    if name.endswith("pruned.pt"):  # docs/pruning.md: 3,180 kept bins, rank 96
        assert meta.model.ori_rank == 96 and len(meta.model.kept_bins) == 3180


def test_schema_mirrors_the_dataclasses():
    # a field added to ModelConfig / Preprocessing must be added to the schema, or its checkpoints would not load
    assert set(ModelSchema.model_fields) == {f.name for f in dataclasses.fields(ModelConfig)}
    assert set(PreprocessingSchema.model_fields) == {f.name for f in dataclasses.fields(Preprocessing)}
    assert typing.get_args(PreprocessingSchema.model_fields["resize"].annotation) == RESIZE_METHODS
    meta = CheckpointMeta(ModelConfig(bins=8, kept_bins=(0, 3, 9), ori_rank=4), Preprocessing(96, 60))
    assert CheckpointMeta.from_dict(json.loads(json.dumps(meta.to_dict()))) == meta


def test_onnx_metadata_typo_is_refused(tiny_checkpoint):
    from murso_edge.export.onnx_graph import META_KEY, export_onnx, get_meta

    model, meta = load_checkpoint(tiny_checkpoint)
    proto = export_onnx(model, meta)
    d = meta.to_dict()
    d["preprocesing"] = d.pop("preprocessing")
    proto.metadata_props[0].key, proto.metadata_props[0].value = META_KEY, json.dumps(d)
    with pytest.raises(ValueError, match="meta.preprocesing': unknown key"):
        get_meta(proto)


# ------------------------------------------------------------------------------------------------ budget targets


def test_budget_target_typo_is_refused_naming_the_profiles(tmp_path):
    from murso_edge.budget.gate import load_budget

    bad = tmp_path / "b.yaml"
    bad.write_text(yaml.safe_dump({"defaults": {"latency_ms_max": 1000}, "targets": {"zu3egg": {"latency_ms_max": 5}}}))
    with pytest.raises(UserError) as e:
        load_budget(bad, [])
    msg = str(e.value)
    assert msg.startswith(f"{bad}: field 'targets.zu3egg': no target profile of that name (did you mean 'zu3eg'?")
    for name in ("zu3eg", "zu7ev", "zu9eg", "zynq-7020", "zynq-7030"):  # recipes/targets/
        assert name in msg
    assert load_budget(bad, [], also_known=["zu3egg"]).targets["zu3egg"].latency_ms_max == 5


@pytest.mark.parametrize("name", ["default.yaml", "l2-resident.yaml"])
def test_shipped_budgets_load(name):
    from murso_edge.budget.gate import load_budget

    load_budget(REPO / "recipes" / "budgets" / name, [])


def test_gate_exits_2_on_a_budget_target_typo(tmp_path):
    bad = tmp_path / "b.yaml"
    bad.write_text(yaml.safe_dump({"targets": {"zu3egg": {"latency_ms_max": 5}}}))
    rep = tmp_path / "report.json"
    rep.write_text("{}")
    r = runner.invoke(app, ["gate", "--report", str(rep), "--target", "zu3eg", "--budget", str(bad)])
    assert r.exit_code == 2 and "targets.zu3egg" in r.output and "Traceback" not in r.output


# ------------------------------------------------------------------------------------ one image, two spellings


@pytest.fixture()
def speed_root(tmp_path):
    ds = SyntheticDataset(5, 4, Camera.speed().resized(64, 40))
    write_speed_folder(tmp_path / "speed", (ds[i] for i in range(4)), "train", ext="png")
    return tmp_path / "speed"


def _relabel(root: Path, i: int, name: str) -> None:
    labels = json.loads((root / "train.json").read_text())
    labels[i]["filename"] = name
    (root / "train.json").write_text(json.dumps(labels))


def test_same_image_under_a_dot_slash_spelling_is_refused(speed_root):
    first = json.loads((speed_root / "train.json").read_text())[0]["filename"]
    _relabel(speed_root, 2, f"./{first}")
    with pytest.raises(UserError, match=rf"train\.json: entry 2 \(\./{first}\): duplicate of entry 0 \('{first}'\)"):
        SpeedDataset(speed_root, "train")


def test_same_image_through_a_symlink_is_refused(speed_root):
    labels = json.loads((speed_root / "train.json").read_text())
    link = speed_root / "images" / "train" / "alias.png"
    link.symlink_to(speed_root / "images" / "train" / labels[1]["filename"])
    _relabel(speed_root, 3, "alias.png")
    with pytest.raises(UserError, match=r"entry 3 \(alias\.png\): duplicate of entry 1 .*the same image file"):
        SpeedDataset(speed_root, "train")


def test_calibration_list_two_spellings_refused_and_dot_slash_matches(speed_root):
    from murso_edge.compress.calibration import CalibrationSet

    names = [e["filename"] for e in json.loads((speed_root / "train.json").read_text())]
    with pytest.raises(ValueError, match=rf"'files' lists '{names[0]}' twice, as '{names[0]}' and '\./{names[0]}'"):
        CalibrationSet(kind="speed_list", root=str(speed_root), split="train", files=[names[0], f"./{names[0]}"])
    cs = CalibrationSet(kind="speed_list", root=str(speed_root), split="train", files=[f"./{names[2]}", names[1]])
    sub = cs.dataset(CheckpointMeta(preprocessing=Preprocessing(64, 40)))
    assert [sub[i].name for i in range(len(sub))] == [names[2], names[1]]


# -------------------------------------------------------------------------------------- image bounds (headers)


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose IHDR declares width x height, followed by a tiny IDAT and IEND (not decodable as that size)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00")) + chunk(b"IEND", b"")


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp"])
@pytest.mark.parametrize(("w", "h"), [(64, 40), (37, 300), (1920, 1200)])
def test_header_size_matches_what_opencv_decodes(tmp_path, ext, w, h):
    img = np.random.default_rng(0).integers(0, 255, (h, w), dtype=np.uint8)
    path = tmp_path / f"x{ext}"
    path.write_bytes(cv2.imencode(ext, img)[1].tobytes())
    decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image_size(path)[1:] == (decoded.shape[1], decoded.shape[0]) == (w, h)


def test_jpeg_frame_header_found_after_large_metadata_segments(tmp_path):
    jpg = cv2.imencode(".jpg", np.zeros((50, 70), np.uint8))[1].tobytes()
    app1 = b"\xff\xe1" + struct.pack(">H", 65535) + b"\x00" * 65533  # a maximal APP1 (EXIF-sized) segment
    path = tmp_path / "exif.jpg"
    path.write_bytes(jpg[:2] + app1 + app1 + jpg[2:])
    assert cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).shape == (50, 70)
    assert image_size(path) == ("JPEG", 70, 50)


def test_huge_declared_image_refused_before_decoding(speed_root, monkeypatch):
    # the campaign's case: a 389 KB PNG that decodes to 20000 x 20000 took 878 MB and was scored
    name = json.loads((speed_root / "train.json").read_text())[1]["filename"]
    (speed_root / "images" / "train" / name).write_bytes(_png_header_only(20000, 20000))
    ds = SpeedDataset(speed_root, "train")

    def no_decode(*a, **k):
        raise AssertionError("decoded")

    monkeypatch.setattr("murso_edge.data.speed.decode_image", no_decode)
    with pytest.raises(BadDataError, match=r"20000 x 20000 = 400000000 pixels, more than the 16777216"):
        ds[1]


def test_evaluate_on_a_folder_with_a_huge_image_exits_2_in_one_line(speed_root, tiny_checkpoint):
    name = json.loads((speed_root / "train.json").read_text())[3]["filename"]
    (speed_root / "images" / "train" / name).write_bytes(_png_header_only(20000, 20000))
    args = ["evaluate", "--model", str(tiny_checkpoint), "--data", str(speed_root), "--split", "train"]
    line = _one_line_exit_2(runner.invoke(app, args))
    assert name in line and "20000 x 20000" in line


@pytest.mark.parametrize(("w", "h"), [(1, 1), (15, 200), (200, 8)])
def test_images_too_small_to_hold_the_target_are_refused(speed_root, w, h):
    name = json.loads((speed_root / "train.json").read_text())[0]["filename"]
    (speed_root / "images" / "train" / name).write_bytes(cv2.imencode(".png", np.zeros((h, w), np.uint8))[1].tobytes())
    ds = SpeedDataset(speed_root, "train")
    with pytest.raises(BadDataError, match=rf"{w} x {h} pixels, a side below the minimum of 16"):
        ds[0]
    assert ds[1].image.shape == (40, 64)  # the others still read


def test_limits_are_the_documented_ones(tmp_path):
    # docs/data.md: at most 4096 x 4096 pixels, each side at least 16 (the renderer's smallest side)
    assert board.MAX_IMAGE_PIXELS == 4096 * 4096 and board.MIN_IMAGE_SIDE == 16
    p = tmp_path / "edge.png"
    p.write_bytes(_png_header_only(4096, 4096))
    assert check_image_size(p) == (4096, 4096)
    p.write_bytes(_png_header_only(4097, 4096))
    with pytest.raises(ImageHeaderError):
        check_image_size(p)
    p.write_bytes(_png_header_only(16, 16))
    assert check_image_size(p) == (16, 16)
    p.write_bytes(_png_header_only(16, 15))
    with pytest.raises(ImageHeaderError):
        check_image_size(p)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"GIF89a" + b"\x00" * 40, r"not a readable image \(not a JPEG, PNG or BMP file\)"),
        (b"", "empty image file"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\x0dIDAT" + b"\x00" * 12, "no IHDR chunk first"),
        (b"\xff\xd8\xff\xe0\x00\x10JFIF", "truncated JPEG"),
        (b"\xff\xd8\xff\xda\x00\x08" + b"\x00" * 30, "no frame header before the image data"),
    ],
)
def test_malformed_headers_are_refused(tmp_path, data, match):
    p = tmp_path / "bad.img"
    p.write_bytes(data)
    with pytest.raises(ImageHeaderError, match=match):
        image_size(p)


def test_host_and_board_share_one_header_reader():
    # one implementation: the data sets read images through the board runtime's bounds (run.py in every bundle);
    # tests/test_export.py holds that file to numpy / onnxruntime / cv2 and the standard library
    from murso_edge.data import speed

    assert speed.check_image_size is board.check_image_size and speed.decode_image is board.decode_image
    assert not (REPO / "src" / "murso_edge" / "data" / "image_header.py").exists()


# -------------------------------------------------------------------------------------------- train --max-images


@pytest.mark.parametrize(
    ("n", "what"), [("-5", "expected a number of images >= 1"), ("0", ">= 1"), ("3", "less than one batch")]
)
def test_train_max_images_out_of_range_exits_2_without_a_checkpoint(tmp_path, n, what):
    rec = tmp_path / "train.yaml"
    out = tmp_path / "run"
    rec.write_text(
        yaml.safe_dump(
            {
                "out_dir": str(out),
                "model": {"bins": 4},
                "data": {"input_size": [64, 40], "val_images": 2, "workers": 0},
                "batch_size": 4,
                "total_images": 8,
            }
        )
    )
    line = _one_line_exit_2(runner.invoke(app, ["train", "--recipe", str(rec), "--max-images", n]))
    assert f"--max-images {n}" in line and what in line and "checkpoint:" not in line
    assert not (out / "last.pt").exists() and not (out / "model.pt").exists()
