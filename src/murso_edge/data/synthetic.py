"""Deterministic renderer of the Tango spacecraft in SPEED's camera and pose convention.

SPEED itself cannot be downloaded here, so every model in this project is trained and judged on images rendered
by this module. Image ``i`` of seed ``s`` is a pure function of ``(s, i)`` and of the scene settings: any image can
be re-rendered alone, in any process, in any order, which is what makes on-the-fly training resumable and the
validation, calibration and test splits fixed without storing them.

The scene follows docs/reference/tango-geometry.md: a bright foil body box, a dark glossy solar panel with a
cell grid on top, three thin bright antenna rods (which break the symmetry), one directional Sun, little ambient
light, black space or a textured Earth behind, slight blur and sensor noise. Polygons are drawn far-to-near
(painter's algorithm) with back-face culling, supersampled then area-downsampled for anti-aliasing.
"""

from __future__ import annotations

import operator

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from murso_edge.data.geometry import TANGO_KEYPOINTS, Camera, project, quat_to_matrix

# The body's y extent follows keypoints 5-8 (bottom corners at y = -0.264 and 0.304: 0.568 m wide, offset by
# 2 cm) rather than the rounded +-0.285 of the box description, so that every published keypoint is a corner.
BODY = ((-0.37, 0.37), (-0.264, 0.304), (0.0, 0.295))
PANEL = ((-0.37, 0.37), (-0.385, 0.385), (0.3115, 0.3215))
ANTENNA_TIPS = np.array([[-0.5427, 0.4877, 0.2535], [0.5427, 0.4877, 0.2591], [0.305, -0.579, 0.2515]])
# Rods leave the body's side faces towards their tips; the bases are this project's choice.
ANTENNA_BASES = np.array([[-0.30, 0.304, 0.2535], [0.30, 0.304, 0.2591], [0.305, -0.264, 0.2515]])
ANTENNA_DIAMETER_M = 0.02  # the reference gives 1-2 cm; the upper end keeps rods visible at low resolution
PANEL_CELLS = (6, 8)  # grid lines across x and y of the panel's top face


class SceneSpec(BaseModel):
    """Pose and appearance distribution of a synthetic split (recipes and split definitions set these fields)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    distance_min: float = 3.0
    distance_max: float = 40.0
    distance_median: float = 9.0  # log-normal around this, most images 5-15 m as in SPEED
    distance_log_sigma: float = 0.45
    center_sigma: float = 0.15  # spread of the target's image position, fraction of the image size
    earth_probability: float = 0.5
    front_lit_probability: float = 0.8
    ambient_max: float = 0.08
    blur_sigma_max: float = 0.8  # output pixels
    noise_sigma_max: float = 0.03  # fraction of full scale
    supersample: int = Field(2, ge=1, le=4)


def _box_faces(extent: tuple[tuple[float, float], ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The 6 faces of an axis-aligned box as (corners (4, 3) in order, outward normal (3,))."""
    (x0, x1), (y0, y1), (z0, z1) = extent
    c = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)])
    idx = {  # corner index = 4*ix + 2*iy + iz
        (0, -1): [0, 1, 3, 2],
        (0, 1): [4, 6, 7, 5],
        (1, -1): [0, 4, 5, 1],
        (1, 1): [2, 3, 7, 6],
        (2, -1): [0, 2, 6, 4],
        (2, 1): [1, 5, 7, 3],
    }
    faces = []
    for (axis, sign), ids in idx.items():
        n = np.zeros(3)
        n[axis] = sign
        faces.append((c[ids], n))
    return faces


BODY_FACES = _box_faces(BODY)
PANEL_FACES = _box_faces(PANEL)


def sample_pose(rng: np.random.Generator, spec: SceneSpec, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Orientation uniform on SO(3); distance log-normal within limits; target kept inside the frame."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    while True:
        z = float(np.exp(rng.normal(np.log(spec.distance_median), spec.distance_log_sigma)))
        if spec.distance_min <= z <= spec.distance_max:
            break
    for _ in range(50):
        u = cam.cx + rng.normal() * spec.center_sigma * cam.width
        v = cam.cy + rng.normal() * spec.center_sigma * cam.height
        t = np.array([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z])
        uv = project(TANGO_KEYPOINTS, q, t, cam)
        if np.all((uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)):
            return q, t
    return q, np.array([0.0, 0.0, z])


def _earth(rng: np.random.Generator, h: int, w: int, sun: np.ndarray) -> np.ndarray:
    """A large textured Earth disc entering the frame from a random side (cloud-like two-octave noise)."""
    img = np.zeros((h, w), np.float32)
    radius = rng.uniform(1.0, 3.0) * w
    ang = rng.uniform(0, 2 * np.pi)
    reach = rng.uniform(0.2, 1.0)  # how far into the frame the limb comes
    d = radius + (1.0 - reach) * 0.5 * np.hypot(w, h) - 0.3 * min(w, h)
    cx, cy = w / 2 + np.cos(ang) * d, h / 2 + np.sin(ang) * d
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2) / radius
    inside = r < 1.0
    if not inside.any():
        return img
    coarse = cv2.resize(rng.random((6, 10)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    fine = cv2.resize(rng.random((24, 40)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    texture = np.clip(0.25 + 0.45 * coarse + 0.25 * fine, 0, 1)
    light = rng.uniform(0.3, 0.9) * (0.5 + 0.5 * max(0.0, -float(sun[2])))
    limb = np.sqrt(np.clip(1.0 - r**2, 0, 1))
    img[inside] = (texture * light * (0.35 + 0.65 * limb))[inside]
    return img


def _shade(
    n_cam: np.ndarray, center: np.ndarray, sun: np.ndarray, albedo: float, spec: float, shin: float, ambient: float
) -> float:
    view = -center / np.linalg.norm(center)
    diffuse = max(0.0, float(n_cam @ sun))
    half = sun + view
    half /= np.linalg.norm(half) + 1e-12
    specular = spec * max(0.0, float(n_cam @ half)) ** shin if diffuse > 0 else 0.0
    return albedo * (ambient + diffuse) + specular


def render(
    q: np.ndarray, t: np.ndarray, cam: Camera, rng: np.random.Generator, spec: SceneSpec = SceneSpec()
) -> tuple[np.ndarray, np.ndarray]:
    """Render one grayscale uint8 image (H, W) of Tango at pose (q, t), and its object mask (H, W) bool."""
    ss = spec.supersample
    big = cam.resized(cam.width * ss, cam.height * ss)
    h, w = big.height, big.width
    rot = quat_to_matrix(q)
    sun = rng.normal(size=3)
    sun /= np.linalg.norm(sun)
    view = -t / np.linalg.norm(t)
    if sun @ view < 0 and rng.random() < spec.front_lit_probability:
        sun = sun - 2 * (sun @ view) * view  # mirror to the camera's side: most SPEED images are lit
    ambient = rng.uniform(0.01, spec.ambient_max)
    img = _earth(rng, h, w, sun) if rng.random() < spec.earth_probability else np.zeros((h, w), np.float32)
    mask = np.zeros((h, w), np.uint8)

    body_albedo = rng.uniform(0.55, 0.85)
    prims: list[tuple[float, str, np.ndarray, float]] = []  # (depth, kind, points, intensity)
    for faces, kind in ((BODY_FACES, "body"), (PANEL_FACES, "panel")):
        for corners, normal in faces:
            pc = corners @ rot.T + t
            center = pc.mean(axis=0)
            n_cam = rot @ normal
            if n_cam @ center >= 0:  # back face
                continue
            if kind == "body":
                val = _shade(n_cam, center, sun, body_albedo * rng.uniform(0.9, 1.1), 0.35, 12.0, ambient)
            else:
                top = normal[2] > 0
                val = _shade(n_cam, center, sun, 0.12 if top else 0.08, 0.5 if top else 0.1, 40.0, ambient)
            kind_tag = "panel_top" if kind == "panel" and normal[2] > 0 else kind
            prims.append((float(np.linalg.norm(center)), kind_tag, corners, val))
    rod_val = 0.9 * (ambient + 0.6 + 0.4 * rng.random())
    for base, tip in zip(ANTENNA_BASES, ANTENNA_TIPS):
        mid = (base + tip) / 2 @ rot.T + t
        prims.append((float(np.linalg.norm(mid)), "rod", np.stack([base, tip]), rod_val))

    prims.sort(key=lambda p: -p[0])
    scale = 16.0  # cv2 sub-pixel shift of 4 bits
    for _, kind, pts, val in prims:
        uv = np.round(project(pts, q, t, big) * scale).astype(np.int32)
        if kind == "rod":
            thick = max(1, int(round(ANTENNA_DIAMETER_M * big.fx / float((pts.mean(0) @ rot.T + t)[2]))))
            cv2.line(img, tuple(uv[0]), tuple(uv[1]), float(val), thick, cv2.LINE_8, shift=4)
            cv2.line(mask, tuple(uv[0]), tuple(uv[1]), 1, thick, cv2.LINE_8, shift=4)
            continue
        cv2.fillConvexPoly(img, uv, float(val), cv2.LINE_8, shift=4)
        cv2.fillConvexPoly(mask, uv, 1, cv2.LINE_8, shift=4)
        if kind == "panel_top":
            _panel_grid(img, pts, q, t, big, val)

    img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(mask, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST) > 0
    sigma = rng.uniform(0.0, spec.blur_sigma_max)
    if sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img = img + rng.normal(0.0, rng.uniform(0.0, spec.noise_sigma_max), img.shape).astype(np.float32)
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8), mask


def _panel_grid(img: np.ndarray, corners: np.ndarray, q: np.ndarray, t: np.ndarray, cam: Camera, val: float) -> None:
    """Cell grid on the panel's top face: lighter lines between darker cells."""
    (x0, x1), (y0, y1), (_, z) = PANEL
    lines = [((x, y0, z), (x, y1, z)) for x in np.linspace(x0, x1, PANEL_CELLS[0] + 1)[1:-1]]
    lines += [((x0, y, z), (x1, y, z)) for y in np.linspace(y0, y1, PANEL_CELLS[1] + 1)[1:-1]]
    pts = np.array(lines).reshape(-1, 3)
    uv = np.round(project(pts, q, t, cam) * 16.0).astype(np.int32).reshape(-1, 2, 2)
    line_val = float(min(1.0, val * 1.8 + 0.06))
    for a, b in uv:
        cv2.line(img, tuple(a), tuple(b), line_val, 1, cv2.LINE_8, shift=4)


def render_sample(
    seed: int, index: int, cam: Camera, spec: SceneSpec = SceneSpec()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image ``index`` of split ``seed``: (uint8 image (H, W), q (4,), t (3,)). A pure function of its arguments."""
    rng = np.random.default_rng([int(seed), int(index)])
    q, t = sample_pose(rng, spec, cam)
    img, _ = render(q, t, cam, rng, spec)
    return img, q, t


# Bounds on what may be rendered: below 16 px the target is a few pixels (and 0 divides by zero); above 8192 px a
# side, or 3840x2400 pixels in all (4x SPEED's frame), one supersampled frame would need gigabytes.
MIN_IMAGE_SIDE = 16
MAX_IMAGE_SIDE = 8192
MAX_IMAGE_PIXELS = 3840 * 2400
MAX_IMAGES = 1 << 40


def check_render_size(width: int, height: int) -> None:
    """Refuse an image size the renderer cannot or should not draw (one line, naming the limits)."""
    from murso_edge.errors import UserError

    try:
        width, height = operator.index(width), operator.index(height)
    except TypeError:
        raise UserError(f"image size {width!r}x{height!r}: expected whole numbers of pixels") from None
    if not (MIN_IMAGE_SIDE <= width <= MAX_IMAGE_SIDE and MIN_IMAGE_SIDE <= height <= MAX_IMAGE_SIDE):
        raise UserError(f"image size {width}x{height}: each side must be {MIN_IMAGE_SIDE} to {MAX_IMAGE_SIDE} pixels")
    if width * height > MAX_IMAGE_PIXELS:
        raise UserError(f"image size {width}x{height}: more than {MAX_IMAGE_PIXELS:,} pixels (3840x2400)")


# Fixed seeds of the named synthetic splits. Training draws from an unbounded stream of SPLIT_SEEDS["train"];
# the others are never used for training, so a model is judged on images it cannot have seen.
SPLIT_SEEDS = {"train": 0, "val": 1, "calib": 2, "test": 3}


class SyntheticDataset:
    """``n`` images of a seeded synthetic split, rendered on demand at the given camera (no disk).

    Implements :class:`murso_edge.data.base.PoseDataset`.
    """

    def __init__(self, seed: int, n: int, camera: Camera, spec: SceneSpec | None = None, offset: int = 0) -> None:
        from murso_edge.errors import UserError

        check_render_size(camera.width, camera.height)
        if not 0 <= int(n) <= MAX_IMAGES or int(offset) < 0:
            raise UserError(f"synthetic split: {n} images from index {offset} is out of range (0 to {MAX_IMAGES})")
        self.seed, self.n, self.camera = int(seed), int(n), camera
        self.spec = spec or SceneSpec()
        self.offset = int(offset)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int):  # -> PoseSample
        from murso_edge.data.base import PoseSample

        if not 0 <= index < self.n:
            raise IndexError(index)
        i = self.offset + index
        img, q, t = render_sample(self.seed, i, self.camera, self.spec)
        return PoseSample(f"syn{self.seed:03d}_{i:07d}.jpg", img, q, t)
