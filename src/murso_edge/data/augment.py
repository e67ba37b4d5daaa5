"""Training augmentations that keep image and label consistent.

The in-plane rotation is the one from orientation-encoding.md: rotating the camera about its optical axis by ``a``
warps the image by ``K Rz(a) K^-1`` and changes the label to ``t' = Rz(a) t``, ``q' = [cos a/2, 0, 0, sin a/2] (x) q``
(the original Mobile-URSONet code composes this the wrong way round; tests re-project keypoints to check ours).

Style randomisation (off by default; SPNv2-style, for training that must survive another renderer or a real
camera) changes how the image looks and never where anything is, so the label is kept as is:

- random convolution (RandConv, Xu et al. 2021): a random k x k kernel re-textures every edge and surface, blended
  with the original;
- Fourier amplitude mixing (FDA / AmpMix, Yang & Soatto 2020): the low-frequency amplitude spectrum is mixed with
  that of a random 1/f "style" image while the phase (which holds the geometry) is kept;
- random histogram remapping: a random monotonic tone curve (brightness order is kept, contrast is not).
"""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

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
    # style randomisation (module docstring); every probability 0 = off, drawing nothing (old recipes unchanged)
    randconv_probability: float = Field(0.0, ge=0, le=1)
    randconv_kernels: tuple[int, ...] = (1, 3, 5, 7)  # kernel sizes drawn uniformly
    randconv_mix: tuple[float, float] = (0.3, 1.0)  # weight of the convolved image in the blend
    fourier_probability: float = Field(0.0, ge=0, le=1)
    fourier_window: float = Field(0.1, gt=0, le=0.5)  # half-size of the mixed low-frequency window, fraction of side
    fourier_mix: tuple[float, float] = (0.2, 1.0)  # weight of the style amplitude
    histogram_probability: float = Field(0.0, ge=0, le=1)
    histogram_points: int = Field(4, ge=1, le=32)  # interior control points of the random tone curve

    @model_validator(mode="after")
    def _style_ranges(self) -> AugmentSpec:
        for name in ("randconv_mix", "fourier_mix"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi <= 1:
                raise ValueError(f"field '{name}': [{lo}, {hi}] must be ordered and within [0, 1]")
        if not self.randconv_kernels or any(k < 1 or k % 2 == 0 or k > 31 for k in self.randconv_kernels):
            raise ValueError("field 'randconv_kernels': odd kernel sizes from 1 to 31")
        return self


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
    image = style_randomize(image, spec, rng)
    return image, q, t


def style_randomize(image: np.ndarray, spec: AugmentSpec, rng: np.random.Generator) -> np.ndarray:
    """Random convolution, Fourier amplitude mixing and histogram remapping, each with its probability."""
    if spec.randconv_probability > 0 and rng.random() < spec.randconv_probability:
        image = random_convolution(image, rng, int(rng.choice(spec.randconv_kernels)), rng.uniform(*spec.randconv_mix))
    if spec.fourier_probability > 0 and rng.random() < spec.fourier_probability:
        image = fourier_amplitude_mix(image, rng, spec.fourier_window, rng.uniform(*spec.fourier_mix))
    if spec.histogram_probability > 0 and rng.random() < spec.histogram_probability:
        image = histogram_remap(image, rng, spec.histogram_points)
    return image


def _per_channel(image: np.ndarray, fn) -> np.ndarray:
    if image.ndim == 3:
        return np.stack([fn(image[..., c]) for c in range(image.shape[2])], axis=-1)
    return fn(image)


def random_convolution(image: np.ndarray, rng: np.random.Generator, k: int, mix: float) -> np.ndarray:
    """Convolve with a random k x k kernel (He-normal weights), rescale to the input's mean/std, blend by ``mix``."""
    kernel = rng.normal(0.0, 1.0 / k, size=(k, k)).astype(np.float32)

    def one(ch: np.ndarray) -> np.ndarray:
        f = ch.astype(np.float32)
        out = cv2.filter2D(f, -1, kernel, borderType=cv2.BORDER_REFLECT)
        out = (out - out.mean()) / (out.std() + 1e-6) * f.std() + f.mean()
        return np.clip((1 - mix) * f + mix * out, 0, 255).astype(np.uint8)

    return _per_channel(image, one)


def fourier_amplitude_mix(image: np.ndarray, rng: np.random.Generator, window: float, mix: float) -> np.ndarray:
    """Mix the low-frequency amplitude spectrum with a random 1/f image's (phase kept: geometry unchanged)."""
    h, w = image.shape[:2]
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    style_amp = np.abs(np.fft.rfft2(rng.normal(size=(h, w))) / f ** rng.uniform(0.8, 1.6))
    low = (np.abs(fy) <= window) & (fx <= window)
    low[0, 0] = False  # the mean (DC) stays: brightness is the jitter's job

    def one(ch: np.ndarray) -> np.ndarray:
        spec = np.fft.rfft2(ch.astype(np.float64))
        amp, phase = np.abs(spec), np.angle(spec)
        scale = amp[low].mean() / (style_amp[low].mean() + 1e-12)  # the style's shape at the image's energy
        amp = np.where(low, (1 - mix) * amp + mix * style_amp * scale, amp)
        out = np.fft.irfft2(amp * np.exp(1j * phase), s=(h, w))
        return np.clip(out, 0, 255).astype(np.uint8)

    return _per_channel(image, one)


def histogram_remap(image: np.ndarray, rng: np.random.Generator, points: int) -> np.ndarray:
    """Apply a random monotonic tone curve through (0, 0), ``points`` random interior points and (255, 255)."""
    xs = np.concatenate([[0.0], np.sort(rng.uniform(0, 255, points)), [255.0]])
    ys = np.concatenate([[0.0], np.sort(rng.uniform(0, 255, points)), [255.0]])
    lut = np.clip(np.interp(np.arange(256), xs, ys) + 0.5, 0, 255).astype(np.uint8)
    return cv2.LUT(image, lut)
