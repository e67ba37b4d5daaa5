"""Calibration sets: the stratified SPEED list covers the distance range, and lists load back as datasets."""

import json

import numpy as np
from typer.testing import CliRunner

from murso_edge.cli.main import app
from murso_edge.compress.calibration import CalibrationSet
from murso_edge.config import load_config
from murso_edge.data.geometry import Camera
from murso_edge.data.speed import write_speed_folder
from murso_edge.data.synthetic import SyntheticDataset
from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing

runner = CliRunner()


def test_stratified_list_spans_distances(tmp_path):
    ds = SyntheticDataset(8, 20, Camera.speed().resized(96, 60))
    write_speed_folder(tmp_path / "speed", (ds[i] for i in range(20)), "train")
    out = tmp_path / "cal.yaml"
    r = runner.invoke(app, ["calib-list", "--data", str(tmp_path / "speed"), "--n", "4", "--out", str(out)])
    assert r.exit_code == 0, r.output
    cs = load_config(CalibrationSet, out)
    assert cs.kind == "speed_list" and len(cs.files) == 4
    labels = {
        e["filename"]: np.linalg.norm(e["r_Vo2To_vbs_true"])
        for e in json.loads((tmp_path / "speed" / "train.json").read_text())
    }
    dist = sorted(labels.values())
    picked = sorted(labels[f] for f in cs.files)
    # one image from each distance quartile: the nearest pick is in the first 5, the farthest in the last 5
    assert picked[0] <= dist[4] and picked[-1] >= dist[15]
    data = cs.dataset(CheckpointMeta(preprocessing=Preprocessing(96, 60)))
    assert len(data) == 4 and data[0].image.shape == (60, 96)


def test_calib_list_rejects_bad_n(tmp_path):
    ds = SyntheticDataset(8, 3, Camera.speed().resized(96, 60))
    write_speed_folder(tmp_path / "speed", (ds[i] for i in range(3)), "train")
    r = runner.invoke(
        app, ["calib-list", "--data", str(tmp_path / "speed"), "--n", "10", "--out", str(tmp_path / "c.yaml")]
    )
    assert r.exit_code == 2 and "between 1 and 3" in r.output
