"""Mobile-URSONet shapes, parameter counts (the paper's table) and torchvision/authors' key compatibility."""

import numpy as np
import pytest
import torch

from murso_edge.model import VARIANTS, MobileURSONet, count_parameters

# Hand count: MobileNet-v2 backbone 2,223,872 (torchvision, to features.18); position 1280*3+3 = 3,843;
# orientation 1281*K. Regression: 2,223,872 + 3,843 + 1281*4 = 2,232,839.
# 8 bins: K = 512 -> 2,223,872 + 3,843 + 655,872 = 2,883,587.
HAND_COUNTS = {"regression": 2_232_839, "bins8": 2_883_587}
PAPER_TABLE_M = {"regression": 2.2, "bins8": 2.8, "bins12": 4.4, "bins16": 7.4, "bins24": 19.9, "bins32": 44.2}


@pytest.mark.parametrize("name", sorted(HAND_COUNTS))
def test_parameter_count_matches_hand_count(name):
    assert count_parameters(MobileURSONet.from_config(VARIANTS[name])) == HAND_COUNTS[name]


@pytest.mark.parametrize("name", sorted(PAPER_TABLE_M))
def test_parameter_count_matches_paper_table(name):
    total = count_parameters(MobileURSONet.from_config(VARIANTS[name]))
    assert int(total / 1e5) / 10 == PAPER_TABLE_M[name]  # the paper truncates to one decimal


def test_backbone_parameter_count():
    assert count_parameters(MobileURSONet(bins=8).features) == 2_223_872


def _authors_state_dict(k_ori: int) -> dict[str, torch.Tensor]:
    """Keys and shapes of torchvision's mobilenet_v2 features + the authors' heads, listed from the MobileNet-v2
    paper's table, without using murso_edge's model code."""
    sd: dict[str, torch.Tensor] = {}

    def bn(prefix, c):
        sd[f"{prefix}.weight"] = torch.ones(c)
        sd[f"{prefix}.bias"] = torch.zeros(c)
        sd[f"{prefix}.running_mean"] = torch.zeros(c)
        sd[f"{prefix}.running_var"] = torch.ones(c)
        sd[f"{prefix}.num_batches_tracked"] = torch.tensor(0)

    sd["features.0.0.weight"] = torch.randn(32, 3, 3, 3)
    bn("features.0.1", 32)
    cin, idx = 32, 1
    for t, c, n, _s in [
        (1, 16, 1, 1),
        (6, 24, 2, 2),
        (6, 32, 3, 2),
        (6, 64, 4, 2),
        (6, 96, 3, 1),
        (6, 160, 3, 2),
        (6, 320, 1, 1),
    ]:
        for _ in range(n):
            hid = cin * t
            p = f"features.{idx}.conv"
            j = 0
            if t != 1:
                sd[f"{p}.0.0.weight"] = torch.randn(hid, cin, 1, 1)
                bn(f"{p}.0.1", hid)
                j = 1
            sd[f"{p}.{j}.0.weight"] = torch.randn(hid, 1, 3, 3)
            bn(f"{p}.{j}.1", hid)
            sd[f"{p}.{j + 1}.weight"] = torch.randn(c, hid, 1, 1)
            bn(f"{p}.{j + 2}", c)
            cin, idx = c, idx + 1
    sd["features.18.0.weight"] = torch.randn(1280, 320, 1, 1)
    bn("features.18.1", 1280)
    sd["pos.0.weight"], sd["pos.0.bias"] = torch.randn(3, 1280), torch.randn(3)
    sd["ori.1.weight"], sd["ori.1.bias"] = torch.randn(k_ori, 1280), torch.randn(k_ori)
    return sd


def test_authors_state_dict_loads_strict(tmp_path):
    sd = _authors_state_dict(512)
    assert "features.18.1.running_var" in sd
    m = MobileURSONet(bins=8)
    m.load_state_dict(sd, strict=True)
    assert torch.equal(m.state_dict()["ori.1.weight"], sd["ori.1.weight"])
    # ... and as a plain torch.save(state_dict) file, through the checkpoint loader (variant inferred).
    from murso_edge.model.checkpoint import load_checkpoint

    torch.save(sd, tmp_path / "authors.pth")
    loaded, meta = load_checkpoint(tmp_path / "authors.pth")
    assert meta.model.bins == 8 and meta.model.position_encoding == "xyz"


def test_forward_shapes_and_features():
    m = MobileURSONet(bins=None).eval()
    x = torch.zeros(2, 3, 120, 192)
    assert m.forward_features(x).shape == (2, 1280)
    pos, ori = m(x)
    assert pos.shape == (2, 3) and ori.shape == (2, 4)
    q, t = m.predict(x)
    assert torch.allclose(q.norm(dim=1), torch.ones(2), atol=1e-5)


def test_uv_logz_position_roundtrip():
    from murso_edge.model.ursonet import decode_position, encode_position

    t = torch.tensor([[0.5, -0.3, 8.0], [-1.0, 2.0, 15.0]])
    assert torch.allclose(decode_position(encode_position(t, "uv_logz"), "uv_logz"), t, atol=1e-5)


def test_public_api():
    import murso_edge
    from murso_edge.metrics import esa_score

    m = murso_edge.MobileURSONet(bins=None)
    assert m.config.ori_outputs == 4 and sum(p.numel() for p in m.parameters()) == 2_232_839
    # the documented entry points do what the README says: a perfect prediction scores 0
    q = np.array([[1.0, 0.0, 0.0, 0.0]])
    t = np.array([[0.0, 0.0, 8.0]])
    s = esa_score(q, t, q, t)
    assert s["esa"] == 0.0 and s["n_images"] == 1 and murso_edge.__version__
