"""SPEED / SPEED+ readers, validation messages and the submission writer."""

import csv
import json

import numpy as np
import pytest

from murso_edge.data.geometry import Camera
from murso_edge.data.speed import SpeedDataset, split_train_val, write_speed_folder, write_submission
from murso_edge.data.synthetic import SyntheticDataset
from murso_edge.errors import UserError


@pytest.fixture()
def speed_root(tmp_path):
    ds = SyntheticDataset(5, 6, Camera.speed().resized(192, 120))
    write_speed_folder(tmp_path / "speed", (ds[i] for i in range(6)), "train")
    return tmp_path / "speed"


def test_reads_back_what_synth_wrote(speed_root):
    ds = SpeedDataset(speed_root, "train")
    ref = SyntheticDataset(5, 6, Camera.speed().resized(192, 120))
    assert len(ds) == 6 and ds.labelled
    s = ds[2]
    assert np.allclose(s.q, ref[2].q) and np.allclose(s.t, ref[2].t)
    assert s.image.shape == (120, 192)
    assert ds.camera.fx == pytest.approx(0.0176 / 5.86e-6)


def _edit(root, fn):
    labels = json.loads((root / "train.json").read_text())
    fn(labels)
    (root / "train.json").write_text(json.dumps(labels))


def test_missing_key_names_file_and_entry(speed_root):
    _edit(speed_root, lambda lab: lab[3].pop("r_Vo2To_vbs_true"))
    with pytest.raises(UserError, match=r"train\.json: entry 3 \(.*\): missing key 'r_Vo2To_vbs_true'"):
        SpeedDataset(speed_root, "train")


def test_non_unit_quaternion_rejected(speed_root):
    _edit(speed_root, lambda lab: lab[1].update(q_vbs2tango=[1.0, 0.5, 0, 0]))
    with pytest.raises(UserError, match=r"entry 1 .*not a unit quaternion"):
        SpeedDataset(speed_root, "train")


def test_missing_image_rejected(speed_root):
    name = json.loads((speed_root / "train.json").read_text())[4]["filename"]
    (speed_root / "images" / "train" / name).unlink()
    with pytest.raises(UserError, match=rf"entry 4 \({name}\): image file not found"):
        SpeedDataset(speed_root, "train")


def test_unknown_split(speed_root):
    with pytest.raises(UserError, match="unknown SPEED split"):
        SpeedDataset(speed_root, "validation")


def test_unlabelled_test_split(speed_root, tmp_path):
    names = [e["filename"] for e in json.loads((speed_root / "train.json").read_text())]
    (speed_root / "test.json").write_text(json.dumps([{"filename": n} for n in names]))
    (speed_root / "images" / "test").symlink_to(speed_root / "images" / "train")
    ds = SpeedDataset(speed_root, "test")
    assert not ds.labelled and ds[0].q is None


def test_speedplus_layout(tmp_path):
    root = tmp_path / "speedplus"
    ds = SyntheticDataset(6, 3, Camera.speed().resized(96, 60))
    write_speed_folder(root / "synthetic", (ds[i] for i in range(3)), "validation")
    # SPEED+ keeps images in <domain>/images/ and names the quaternion q_vbs2tango_true
    (root / "synthetic" / "images" / "validation").rename(root / "synthetic" / "img_tmp")
    (root / "synthetic" / "images").rmdir()
    (root / "synthetic" / "img_tmp").rename(root / "synthetic" / "images")
    labels = json.loads((root / "synthetic" / "validation.json").read_text())
    for e in labels:
        e["q_vbs2tango_true"] = e.pop("q_vbs2tango")
    (root / "synthetic" / "validation.json").write_text(json.dumps(labels))
    (root / "camera.json").write_text(
        json.dumps(
            {
                "Nu": 1920,
                "Nv": 1200,
                "ppx": 960,
                "ppy": 600,
                "fx": 2988.5795,
                "fy": 2988.3401,
                "cameraMatrix": [[2988.5795, 0, 960], [0, 2988.3401, 600], [0, 0, 1]],
                "distCoeffs": [-0.22383, 0.51410, -0.000665, -0.000214, -0.13124],
            }
        )
    )
    sp = SpeedDataset(root, "synthetic/validation")
    assert len(sp) == 3 and sp.camera.fy == pytest.approx(2988.3401) and len(sp.camera.dist) == 5
    assert np.allclose(sp[0].q, ds[0].q)


def test_train_val_split_sizes():
    class Fake:
        camera = None

        def __len__(self):
            return 12000

    tr, va = split_train_val(Fake(), seed=0)
    assert (len(tr), len(va)) == (10200, 1800)
    assert not set(tr.indices) & set(va.indices)


def test_submission_csv(tmp_path):
    write_submission(tmp_path / "sub.csv", ["a.jpg"], np.array([[1.0, 0, 0, 0]]), np.array([[0.1, 0.2, 9.0]]))
    rows = list(csv.reader((tmp_path / "sub.csv").open()))
    assert rows[0][0] == "a.jpg" and len(rows[0]) == 8 and float(rows[0][7]) == 9.0


def test_open_dataset_offset_skips_images_of_a_speed_folder(speed_root):
    """``open_dataset(..., offset=k)`` on a SPEED folder starts at its k-th image, as on a synthetic split (the
    mixed_precision check skips the images its plan was chosen on); past the end it is empty, not an error."""
    from murso_edge.data.sources import open_dataset
    from murso_edge.model.checkpoint import CheckpointMeta

    ref = SyntheticDataset(5, 6, Camera.speed().resized(192, 120))
    meta = CheckpointMeta()
    part = open_dataset(str(speed_root), "train", meta, 3, offset=2)
    assert len(part) == 3
    for k in range(3):
        assert np.allclose(part[k].q, ref[2 + k].q) and np.allclose(part[k].t, ref[2 + k].t)
    assert len(open_dataset(str(speed_root), "train", meta, 4, offset=4)) == 2
    assert len(open_dataset(str(speed_root), "train", meta, 3, offset=9)) == 0
