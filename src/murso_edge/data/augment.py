"""Training augmentations that keep image and label consistent.

The in-plane rotation is the one from orientation-encoding.md: rotating the camera about its optical axis by ``a``
warps the image by ``K Rz(a) K^-1`` and changes the label to ``t' = Rz(a) t``, ``q' = [cos a/2, 0, 0, sin a/2] (x) q``
(the original Mobile-URSONet code composes this the wrong way round; tests re-project keypoints to check ours).
"""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from murso_edge.data.geometry import Camera, quat_multiply


class AugmentSpec(BaseModel):
    """Probabilities and ranges of the training augmentations (the paper's values by default)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    rotate_probability: float = Field(0.5, ge=0, le=1)
    rotate_max_deg: float = Field(25.0, ge=0, le=180)
    blur_probability: float = Field(0.5, ge=0, le=1)
    blur_sigma: tuple[float, float] = (0.1, 2.0)
    jitter_probability: float = Field(0.5, ge=0, le=1)
    brightness: float = Field(0.2, ge=0, le=1)
    contrast: float = Field(0.2, ge=0, le=1)


def rotz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_in_plane(
    image: np.ndarray, q: np.ndarray, t: np.ndarray, cam: Camera, angle: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotate the camera by ``angle`` (radians) about its optical axis: warped image and the new (q, t)."""
    r = rotz(angle)
    k = cam.matrix
    h = k @ r @ np.linalg.inv(k)
    warped = cv2.warpPerspective(
        image,
        h,
        (image.shape[1], image.shape[0]),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    dq = np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])
    q_new = quat_multiply(dq, q)
    if q_new[0] < 0:
        q_new = -q_new
    return warped, q_new, r @ t


def augment(
    image: np.ndarray, q: np.ndarray, t: np.ndarray, cam: Camera, spec: AugmentSpec, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply rotation, blur and brightness/contrast jitter, each with its probability."""
    if spec.rotate_probability > 0 and rng.random() < spec.rotate_probability:
        angle = np.deg2rad(rng.uniform(-spec.rotate_max_deg, spec.rotate_max_deg))
        image, q, t = rotate_in_plane(image, q, t, cam, angle)
    if spec.blur_probability > 0 and rng.random() < spec.blur_probability:
        image = cv2.GaussianBlur(image, (5, 5), rng.uniform(*spec.blur_sigma))
    if spec.jitter_probability > 0 and rng.random() < spec.jitter_probability:
        b = 1.0 + rng.uniform(-spec.brightness, spec.brightness)
        c = 1.0 + rng.uniform(-spec.contrast, spec.contrast)
        f = image.astype(np.float32)
        f = (f - f.mean()) * c + f.mean()
        image = np.clip(f * b, 0, 255).astype(np.uint8)
    return image, q, t
