"""``murso_edge.data.pil_resize`` against Pillow itself, the independent reference: exact uint8 equality.

Exactness is expected, not approximate agreement: the module reproduces Pillow's fixed-point arithmetic (22-bit
integer weights, int32 sums, a uint8 image between the two passes), so any difference is a bug. The pass order is the
one thing that depends on Pillow's version (13.0 may resample vertically first, earlier releases never do); the tests
pick the order the installed Pillow uses, so they hold for either.

Pillow is not a dependency of murso-edge (matplotlib brings it into the venv); without it the module is untested here.
"""

from __future__ import annotations

import numpy as np
import pytest

from murso_edge.data.pil_resize import bilinear_coeffs, pil_resize, pil_resize_float, pillow_horizontal_first

Image = pytest.importorskip("PIL.Image")
PIL = pytest.importorskip("PIL")

# the order the installed Pillow uses: the 13.0 rule (None) or always horizontal first (<= 12.x)
ORDER = None if int(PIL.__version__.split(".")[0]) >= 13 else True


def pillow(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The reference: what torchvision's Resize does to a PIL image, ``Image.resize(size, BILINEAR)``."""
    return np.asarray(Image.fromarray(img).resize(size, Image.BILINEAR))


def structured(h: int, w: int, rgb: bool, seed: int = 0) -> np.ndarray:
    """Gradients, a checkerboard, hard 0/255 edges and noise: saturation (clip) and antialiasing both matter."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    img = (xx * 255 // max(w - 1, 1) + ((yy // 3 + xx // 5) % 2) * 90 + rng.integers(-20, 21, (h, w))).clip(0, 255)
    img[: h // 4, : w // 3] = 255
    img[h // 2 :, w // 2 : w // 2 + max(w // 8, 1)] = 0
    img = img.astype(np.uint8)
    if rgb:
        img = np.stack([img, img[::-1], 255 - img], axis=-1)
    return np.ascontiguousarray(img)


# (in_w, in_h) -> (out_w, out_h): shrink, enlarge, mixed, odd, non-integer ratios, one-pixel edges, one-axis-only
SIZES = [
    ((1920, 1200), (240, 384)),  # the authors' Resize((384, 240)) of a SPEED frame
    ((64, 40), (17, 11)),
    ((17, 11), (64, 40)),
    ((31, 29), (7, 53)),
    ((100, 3), (33, 1)),
    ((1, 1), (5, 3)),
    ((9, 1), (1, 1)),
    ((50, 40), (50, 13)),
    ((50, 40), (77, 40)),
    ((203, 97), (200, 95)),
    ((120, 200), (250, 20)),  # height shrinks most: vertical first under Pillow 13
]


@pytest.mark.parametrize("rgb", [False, True], ids=["L", "RGB"])
@pytest.mark.parametrize(("src", "dst"), SIZES, ids=[f"{a[0]}x{a[1]}-{b[0]}x{b[1]}" for a, b in SIZES])
def test_matches_pillow_exactly(src, dst, rgb):
    (w, h) = src
    rng = np.random.default_rng(w * 1000 + h)
    for img in (structured(h, w, rgb), rng.integers(0, 256, (h, w, 3) if rgb else (h, w), dtype=np.uint8)):
        ref = pillow(img, dst)
        out = pil_resize(img, dst, horizontal_first=ORDER)
        assert out.dtype == np.uint8 and out.shape == ref.shape
        assert np.array_equal(out, ref), f"max |diff| {np.abs(out.astype(int) - ref).max()}"


def test_random_sizes_both_pass_orders():
    """A seeded sweep of size pairs; both of Pillow 13's pass orders must occur in it (and match)."""
    rng = np.random.default_rng(1)
    orders = set()
    for trial in range(60):
        h, w = (int(v) for v in rng.integers(1, 120, 2))
        oh, ow = (int(v) for v in rng.integers(1, 160, 2))
        img = rng.integers(0, 256, (h, w, 3) if trial % 2 else (h, w), dtype=np.uint8)
        orders.add(pillow_horizontal_first((w, h), (ow, oh)))
        assert np.array_equal(pil_resize(img, (ow, oh), horizontal_first=ORDER), pillow(img, (ow, oh))), (h, w, oh, ow)
    assert orders == {True, False}


def test_grey_to_rgb_commutes_with_resize():
    """The authors convert the grey frame to RGB before resizing; resizing grey then copying is the same tensor."""
    grey = structured(1200, 1920, rgb=False, seed=3)
    ref = np.asarray(Image.fromarray(grey).convert("RGB").resize((240, 384), Image.BILINEAR))
    small = pil_resize(grey, (240, 384))
    assert ref.shape == (384, 240, 3)
    assert np.array_equal(np.repeat(small[..., None], 3, axis=-1), ref)


def test_non_contiguous_input_and_identity():
    img = structured(80, 60, rgb=True)
    view = img[::2, 1::2]  # a strided view
    assert np.array_equal(pil_resize(view, (13, 17)), pillow(np.ascontiguousarray(view), (13, 17)))
    same = pil_resize(img, (60, 80))
    assert np.array_equal(same, img) and same is not img


@pytest.mark.parametrize(("src", "dst"), SIZES[1:], ids=[f"{a[0]}x{a[1]}-{b[0]}x{b[1]}" for a, b in SIZES[1:]])
def test_float_variant_matches_pillow_mode_f(src, dst):
    (w, h) = src
    img = np.random.default_rng(7).standard_normal((h, w)).astype(np.float32) * 100
    ref = np.asarray(Image.fromarray(img, "F").resize(dst, Image.BILINEAR))
    out = pil_resize_float(img, dst, horizontal_first=ORDER)
    assert out.dtype == np.float32
    assert np.array_equal(out, ref), f"max |diff| {np.abs(out - ref).max()}"


def test_coefficients_are_a_normalised_triangle():
    idx, w = bilinear_coeffs(1920, 240)
    assert idx.shape == w.shape == (240, 17)  # support 8 px each side: 2 * 8 + 1 taps
    assert np.allclose(w.sum(axis=1), 1.0) and (w >= 0).all()
    assert idx.min() == 0 and idx.max() == 1919
    _, w_up = bilinear_coeffs(10, 40)
    assert w_up.shape[1] == 3  # no widening when enlarging


def test_rejects_what_pillow_would_not_do_the_same_way():
    with pytest.raises(TypeError):
        pil_resize(np.zeros((4, 4), np.float32), (2, 2))
    with pytest.raises(ValueError):
        pil_resize(np.zeros((4,), np.uint8), (2, 2))
    with pytest.raises(ValueError):
        pil_resize(np.zeros((4, 4), np.uint8), (0, 2))


def test_to_tensor_scaling_is_a_division_by_255():
    """torchvision's ToTensor is ``x.float().div(255)``; numpy reproduces it with ``/ np.float32(255)``, bit for bit,
    while ``* (1 / 255)`` differs by one ulp on about half of the 256 values (recorded here for the board runtime)."""
    torch = pytest.importorskip("torch")
    v = np.arange(256, dtype=np.uint8)
    ref = torch.from_numpy(v).to(torch.float32).div(255).numpy()
    assert np.array_equal(v.astype(np.float32) / np.float32(255), ref)
    assert not np.array_equal(v.astype(np.float32) * np.float32(1.0 / 255.0), ref)


def test_cv2_decodes_grey_jpeg_as_pillow_does(tmp_path):
    """The board runtime decodes with cv2, the authors with Pillow: for a grey JPEG the pixels (and so the resized
    input) are the same with the installed libraries."""
    cv2 = pytest.importorskip("cv2")
    grey = structured(120, 192, rgb=False, seed=5)
    path = tmp_path / "frame.jpg"
    Image.fromarray(grey).save(path, quality=90)
    authors = np.asarray(Image.open(path).convert("RGB"))
    board = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert np.array_equal(np.repeat(board[..., None], 3, axis=-1), authors)
    assert np.array_equal(pil_resize(board, (24, 38)), pillow(authors, (24, 38))[..., 0])
