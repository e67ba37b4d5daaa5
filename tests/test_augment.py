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
