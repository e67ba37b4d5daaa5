"""Camera and pose geometry shared by the SPEED readers, the renderer and the augmentations.

Conventions (docs/reference/speed-format.md): scalar-first Hamilton quaternions ``q_vbs2tango``; a body point
``p`` maps to the camera frame as ``R(q) p + r``; pinhole projection ``u = fx x/z + cx``, ``v = fy y/z + cy``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SPEED_WIDTH, SPEED_HEIGHT = 1920, 1200
SPEED_FOCAL_M = 0.0176
SPEED_PIXEL_PITCH_M = 5.86e-6

# The 11 keypoints of the SPEED baselines (tango3Dpoints), body frame, metres.
TANGO_KEYPOINTS = np.array(
    [
        [-0.37, -0.385, 0.3215],
        [-0.37, 0.385, 0.3215],
        [0.37, 0.385, 0.3215],
        [0.37, -0.385, 0.3215],
        [-0.37, -0.264, 0.0],
        [-0.37, 0.304, 0.0],
        [0.37, 0.304, 0.0],
        [0.37, -0.264, 0.0],
        [-0.5427, 0.4877, 0.2535],
        [0.5427, 0.4877, 0.2591],
        [0.305, -0.579, 0.2515],
    ]
)


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels (no distortion unless ``dist`` is set)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()

    @classmethod
    def speed(cls) -> Camera:
        f = SPEED_FOCAL_M / SPEED_PIXEL_PITCH_M
        return cls(SPEED_WIDTH, SPEED_HEIGHT, f, f, SPEED_WIDTH / 2, SPEED_HEIGHT / 2)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def resized(self, width: int, height: int) -> Camera:
        """Intrinsics after resizing the whole image to ``width`` x ``height`` (each axis scaled on its own)."""
        sx, sy = width / self.width, height / self.height
        return Camera(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, self.dist)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of scalar-first Hamilton quaternions (..., 4) (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a (x) b of scalar-first quaternions."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def project(points_body: np.ndarray, q: np.ndarray, t: np.ndarray, cam: Camera) -> np.ndarray:
    """Pixel coordinates (N, 2) of body-frame points under pose (q, t)."""
    p = points_body @ quat_to_matrix(q).T + np.asarray(t)
    return np.stack([cam.fx * p[:, 0] / p[:, 2] + cam.cx, cam.fy * p[:, 1] / p[:, 2] + cam.cy], axis=1)
