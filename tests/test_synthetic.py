"""The renderer: deterministic per (seed, index), labels consistent with the pixels."""

import numpy as np
import pytest

from murso_edge.data.geometry import TANGO_KEYPOINTS, Camera, project
from murso_edge.data.synthetic import SceneSpec, SyntheticDataset, render, render_sample, sample_pose


def test_image_is_pure_function_of_seed_and_index():
    cam = Camera.speed().resized(96, 60)
    a = render_sample(3, 17, cam)
    render_sample(3, 5, cam)  # other renders in between change nothing
    b = render_sample(3, 17, cam)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    c = render_sample(4, 17, cam)
    assert not np.array_equal(a[0], c[0])


def test_keypoints_land_on_rendered_object():
    """The 11 Tango keypoints projected with the label fall on the object's silhouette, not on background."""
    cam = Camera.speed().resized(480, 300)
    spec = SceneSpec(distance_max=12.0, earth_probability=0.0)
    for i in range(6):
        rng = np.random.default_rng([11, i])
        q, t = sample_pose(rng, spec, cam)
        img, mask = render(q, t, cam, rng, spec)
        uv = project(TANGO_KEYPOINTS, q, t, cam)
        # a keypoint sits on a corner or a rod tip: allow one pixel of rasterisation
        import cv2

        near = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        for u, v in uv:
            assert near[int(np.floor(v)), int(np.floor(u))], (i, u, v)
        # the object is visible in the pixels: brighter than black space on average somewhere
        assert img[mask].max() > img[~mask].mean() + 10


def test_pose_distribution_respects_scene():
    cam = Camera.speed().resized(192, 120)
    spec = SceneSpec(distance_min=4.0, distance_max=10.0)
    ds = SyntheticDataset(9, 40, cam, spec)
    z = np.array([ds[i].t[2] for i in range(40)])
    assert z.min() >= 4.0 and z.max() <= 10.0
    q = np.array([ds[i].q for i in range(40)])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    for i in range(40):  # whole target inside the frame
        uv = project(TANGO_KEYPOINTS, ds[i].q, ds[i].t, cam)
        assert (uv[:, 0] >= 0).all() and (uv[:, 0] < 192).all()


def test_render_size_and_type():
    s = SyntheticDataset(0, 1, Camera.speed().resized(160, 100))[0]
    assert s.image.shape == (100, 160) and s.image.dtype == np.uint8
    with pytest.raises(IndexError):
        SyntheticDataset(0, 1, Camera.speed())[1]
