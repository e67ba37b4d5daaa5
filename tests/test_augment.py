"""The pose-consistent in-plane rotation: re-projected keypoints follow the warped image."""

import numpy as np

from murso_edge.data.augment import rotate_in_plane
from murso_edge.data.geometry import TANGO_KEYPOINTS, Camera, project, quat_to_matrix


def test_rotation_label_matches_warp():
    cam = Camera.speed().resized(192, 120)
    q = np.array([0.7, 0.1, -0.5, 0.5])
    q /= np.linalg.norm(q)
    t = np.array([0.4, -0.2, 9.0])
    img = np.zeros((120, 192), np.uint8)
    for angle_deg in (-25.0, 10.0, 20.0):
        a = np.deg2rad(angle_deg)
        _, q2, t2 = rotate_in_plane(img, q, t, cam, a)
        uv_old = project(TANGO_KEYPOINTS, q, t, cam)
        uv_new = project(TANGO_KEYPOINTS, q2, t2, cam)
        # where the homography K Rz K^-1 sends the old keypoints (computed here independently)
        k = cam.matrix
        c, s = np.cos(a), np.sin(a)
        h = k @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.linalg.inv(k)
        p = np.c_[uv_old, np.ones(len(uv_old))] @ h.T
        assert np.allclose(p[:, :2] / p[:, 2:], uv_new, atol=1e-6)
        # the quaternion update is R' = Rz(a) R (Hamilton, scalar-first)
        assert np.allclose(quat_to_matrix(q2), np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ quat_to_matrix(q))


def test_rotation_moves_pixels_with_label():
    cam = Camera.speed().resized(192, 120)
    img = np.zeros((120, 192), np.uint8)
    img[40:44, 130:134] = 255  # a bright square away from the centre
    q, t = np.array([1.0, 0, 0, 0]), np.array([0.0, 0, 10])
    warped, _, _ = rotate_in_plane(img, q, t, cam, np.deg2rad(20))
    v, u = np.argwhere(warped > 100).mean(axis=0)
    k = cam.matrix
    c, s = np.cos(np.deg2rad(20)), np.sin(np.deg2rad(20))
    h = k @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.linalg.inv(k)
    p = h @ np.array([131.5, 41.5, 1.0])
    assert abs(u - p[0] / p[2]) < 1.0 and abs(v - p[1] / p[2]) < 1.0


# --- style randomisation (SPNv2-style): appearance changes, labels and geometry do not


def _scene_image():
    from murso_edge.data.synthetic import render_sample

    img, q, t = render_sample(3, 2, Camera.speed().resized(192, 120))
    return img, q, t


def test_style_augmentation_keeps_labels_and_is_seeded():
    from murso_edge.data.augment import AugmentSpec, augment

    img, q, t = _scene_image()
    cam = Camera.speed().resized(192, 120)
    spec = AugmentSpec(
        rotate_probability=0, blur_probability=0, jitter_probability=0,
        randconv_probability=1, fourier_probability=1, histogram_probability=1,
    )  # fmt: skip
    a, qa, ta = augment(img, q, t, cam, spec, np.random.default_rng(5))
    b, qb, tb = augment(img, q, t, cam, spec, np.random.default_rng(5))
    c, _, _ = augment(img, q, t, cam, spec, np.random.default_rng(6))
    assert np.array_equal(qa, q) and np.array_equal(ta, t) and np.array_equal(a, b)
    assert a.shape == img.shape and a.dtype == np.uint8
    assert not np.array_equal(a, img) and not np.array_equal(a, c)


def test_style_off_by_default_draws_nothing():
    """Old recipes: the default spec leaves the image stream and the generator exactly as before."""
    from murso_edge.data.augment import AugmentSpec, style_randomize

    img, _, _ = _scene_image()
    rng = np.random.default_rng(1)
    before = rng.bit_generator.state
    assert style_randomize(img, AugmentSpec(), rng) is img and rng.bit_generator.state == before


def test_histogram_remap_is_monotonic():
    from murso_edge.data.augment import histogram_remap

    ramp = np.arange(256, dtype=np.uint8).reshape(16, 16)
    for seed in range(10):
        out = histogram_remap(ramp, np.random.default_rng(seed), 4).ravel().astype(int)
        assert (np.diff(out) >= 0).all() and out[0] == 0 and out[-1] == 255


def test_random_convolution_k1_is_the_image_or_its_negative():
    """A 1x1 kernel is a gain: after matching mean and std the result is f or 2 mean - f (clipped)."""
    from murso_edge.data.augment import random_convolution

    img, _, _ = _scene_image()
    f = img.astype(float)
    for seed in range(6):
        out = random_convolution(img, np.random.default_rng(seed), 1, 1.0).astype(float)
        same, neg = np.abs(out - f).max(), np.abs(out - np.clip(2 * f.mean() - f, 0, 255)).max()
        assert min(same, neg) <= 1.0


def test_fourier_mix_keeps_phase_and_high_frequencies():
    from murso_edge.data.augment import fourier_amplitude_mix

    rng = np.random.default_rng(0)
    img = np.clip(rng.normal(120, 30, (120, 192)), 0, 255).astype(np.uint8)  # mid-grey: clipping plays no part
    out = fourier_amplitude_mix(img, np.random.default_rng(3), 0.1, 1.0)
    a, b = np.fft.rfft2(img.astype(float)), np.fft.rfft2(out.astype(float))
    fy = np.abs(np.fft.fftfreq(120))[:, None]
    fx = np.fft.rfftfreq(192)[None, :]
    high = (fy > 0.15) | (fx > 0.15)
    assert np.median(np.abs(np.abs(b[high]) - np.abs(a[high])) / np.abs(a[high])) < 0.05
    low = (fy <= 0.1) & (fx <= 0.1)
    low[0, 0] = False
    assert np.median(np.abs(np.abs(b[low]) - np.abs(a[low])) / np.abs(a[low])) > 0.2  # the style took over
    dphase = np.angle(b[low] * np.conj(a[low]))
    assert np.median(np.abs(dphase)) < 0.1
    assert abs(out.astype(float).mean() - img.mean()) < 1.0  # DC kept


def test_style_fields_are_checked():
    import pytest
    from pydantic import ValidationError

    from murso_edge.data.augment import AugmentSpec

    for bad in ({"randconv_kernels": (2,)}, {"fourier_mix": (0.8, 0.2)}, {"histogram_points": 0}):
        with pytest.raises(ValidationError):
            AugmentSpec(**bad)
