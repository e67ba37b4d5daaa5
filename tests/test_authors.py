"""The authors' checkpoints, fed as the authors feed them (possoj/Mobile-URSONet), built from their conventions as
written in their code, not from murso-edge's own output:

    transforms.Resize((384, 240))   # (height, width): a portrait 240-wide, 384-high tensor squashed from 1920x1200
    transforms.ToTensor()           # values in [0, 1]; Normalize(...) is commented out in their code
    Image.open(p).convert("RGB")    # grey copied to 3 channels; PIL's default resize filter is antialiased BILINEAR
"""

import numpy as np
import pytest
import torch
from PIL import Image

from murso_edge.data.preprocess import to_input
from murso_edge.model import MobileURSONet
from murso_edge.model.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def authors_file(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("authors") / "model.pth"
    torch.save(MobileURSONet(bins=8).state_dict(), path)  # torch.save(model.state_dict()), as their train.py does
    return path


def test_plain_state_dict_gets_the_authors_preprocessing(authors_file):
    model, meta = load_checkpoint(authors_file)
    pre = meta.preprocessing
    assert (pre.input_height, pre.input_width) == (384, 240)
    assert pre.mean == (0.0, 0.0, 0.0) and pre.std == (1.0, 1.0, 1.0) and pre.resize == "pil_bilinear"
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (1200, 1920), dtype=np.uint8)  # a SPEED frame: 1920 wide, 1200 high, grey
    x = to_input(frame, pre)
    assert x.shape == (3, 384, 240) and x.dtype == np.float32
    assert x.min() >= 0.0 and x.max() <= 1.0
    # the independent reference: what their pipeline computes with Pillow itself
    ref = np.asarray(Image.fromarray(frame).convert("RGB").resize((240, 384), Image.BILINEAR), np.float32) / 255
    np.testing.assert_array_equal(x, ref.transpose(2, 0, 1))
    pos, ori = model(torch.from_numpy(x)[None])
    assert pos.shape == (1, 3) and ori.shape == (1, 512)
