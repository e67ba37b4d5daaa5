"""Deterministic renderer of the Tango spacecraft in SPEED's camera and pose convention.

SPEED itself cannot be downloaded here, so every model in this project is trained and judged on images rendered
by this module. Image ``i`` of seed ``s`` is a pure function of ``(s, i)`` and of the scene settings: any image can
be re-rendered alone, in any process, in any order, which is what makes on-the-fly training resumable and the
validation, calibration and test splits fixed without storing them.

The scene follows docs/reference/tango-geometry.md: a bright foil body box, a dark glossy solar panel with a
cell grid on top, three thin bright antenna rods (which break the symmetry), one directional Sun, little ambient
light, black space or a textured Earth behind, slight blur and sensor noise. Polygons are drawn far-to-near
(painter's algorithm) with back-face culling, supersampled then area-downsampled for anti-aliasing.

That is the ``v1`` look, and what ``SceneSpec()`` still renders bit for bit. The broader appearance fields (all
off by default) add per-face materials and a microfacet model, textured faces (:mod:`~murso_edge.data.surfaces`),
Earth views of two more kinds and stars (:mod:`~murso_edge.data.background`), grazing and back-lit Sun, Sun and
Earth-albedo light intensities, bloom, flare, defocus and motion blur (:mod:`~murso_edge.data.optics`), exposure,
shot and read noise, hot pixels, gamma and JPEG (:mod:`~murso_edge.data.sensor`). Named presets (``v1``,
``broad``, the ``shift-*`` sets) are files under ``data/scenes/`` (:mod:`~murso_edge.data.scenes`).

Compatibility: every v1 random draw is taken from the image's generator in v1's order; each new feature draws
from its own child stream (:func:`_stream`), only when enabled. So a v1 scene renders exactly as before, and
turning one feature on changes that feature and nothing else it need not (paired comparisons in the tests). The
pose is drawn first, so no appearance field can change a label.
"""

from __future__ import annotations

import operator
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, model_validator

from murso_edge.data import background, optics, sensor
from murso_edge.data.geometry import TANGO_KEYPOINTS, Camera, project, quat_to_matrix
from murso_edge.data.surfaces import TEXTURE_VARIANTS, FaceTexture, Material, reflect_one, shade_face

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

    # --- broader appearance (issue 25). Every default reproduces v1; a range [lo, hi] is drawn uniformly (log-
    # uniformly where marked) once per image, or per face where marked; lo == hi draws nothing.
    sun_grazing_probability: float = Field(
        0.0, ge=0, le=1, description="per image: move the Sun to within sun_grazing_deg of edge-on to the view"
    )
    sun_grazing_deg: float = Field(10.0, ge=0, le=90, description="grazing Sun: max elevation from the edge-on plane")
    sun_intensity: tuple[float, float] = Field((1.0, 1.0), description="per image: Sun irradiance factor")
    earth_light: tuple[float, float] = Field(
        (0.0, 0.0), description="per image: Earth-albedo light, fraction of the Sun's, from the Earth's direction"
    )
    body_albedo: tuple[float, float] = Field((0.55, 0.85), description="per image: foil body albedo")
    face_albedo_factor: tuple[float, float] = Field((0.9, 1.1), description="per face: body albedo factor")
    body_specular: tuple[float, float] = Field((0.35, 0.35), description="per image: body specular strength")
    face_specular_factor: tuple[float, float] = Field((1.0, 1.0), description="per face: specular factor")
    body_shininess: tuple[float, float] = Field(
        (12.0, 12.0), description="per image, log-uniform: body Blinn-Phong exponent"
    )
    panel_albedo: tuple[float, float] = Field((0.12, 0.12), description="per image: solar panel top albedo")
    panel_specular: tuple[float, float] = Field((0.5, 0.5), description="per image: solar panel top specular")
    ggx_probability: float = Field(
        0.0, ge=0, le=1, description="per image: shade with GGX (Cook-Torrance microfacet) instead of Blinn-Phong"
    )
    roughness: tuple[float, float] = Field((0.2, 0.6), description="per image: GGX roughness (alpha = r^2)")
    body_textures: dict[Literal["plain", "mli", "panels"], float] = Field(
        {}, description="per face: weights of plain, mli (crinkled foil) and panels (seams, bolts); {} = flat v1"
    )
    texture_scale_m: tuple[float, float] = Field(
        (0.05, 0.2), description="per face, log-uniform: physical size of one texture tile (m)"
    )
    texture_strength: tuple[float, float] = Field((0.5, 1.5), description="per face: bump (normal) strength")
    edge_gain: tuple[float, float] = Field((0.0, 0.0), description="per image: albedo change on the face edges")
    edge_width_m: tuple[float, float] = Field((0.005, 0.02), description="per image: width of the edge band (m)")
    panel_cells_probability: float = Field(
        0.0, ge=0, le=1, description="per image: shade the panel top per pixel with a random solar-cell grid"
    )
    panel_cell_count: tuple[int, int] = Field((4, 12), description="per image and axis: solar cells along the panel")
    earth_generators: dict[Literal["v1", "planet", "surface"], float] = Field(
        {"v1": 1.0}, description="weights of the Earth generators when an Earth is drawn (earth_probability)"
    )
    earth_brightness: tuple[float, float] = Field(
        (1.0, 1.0), description="per image: brightness of the planet and surface Earths"
    )
    stars_probability: float = Field(0.0, ge=0, le=1, description="per image: stars on the sky (else black sky)")
    stars_count: tuple[int, int] = Field((20, 300), description="per image: number of stars in the frame")
    stars_brightness: tuple[float, float] = Field((0.3, 1.0), description="per image: brightest star, full scale")
    bloom_probability: float = Field(0.0, ge=0, le=1, description="per image: glare around bright areas")
    bloom_strength: tuple[float, float] = Field((0.2, 1.0), description="per image: bloom gain")
    bloom_threshold: tuple[float, float] = Field((0.5, 0.8), description="per image: radiance that blooms")
    bloom_sigma: tuple[float, float] = Field((0.01, 0.04), description="per image: bloom spread, image widths")
    flare_probability: float = Field(0.0, ge=0, le=1, description="per image: lens flare (ghosts and a streak)")
    flare_strength: tuple[float, float] = Field((0.1, 0.5), description="per image: flare gain")
    defocus_probability: float = Field(0.0, ge=0, le=1, description="per image: disc (defocus) blur")
    defocus_radius: tuple[float, float] = Field((0.002, 0.012), description="per image: disc radius, image widths")
    motion_blur_probability: float = Field(0.0, ge=0, le=1, description="per image: linear motion blur")
    motion_blur_length: tuple[float, float] = Field((0.005, 0.03), description="per image: length, image widths")
    exposure_ev: tuple[float, float] = Field((0.0, 0.0), description="per image: exposure in stops (2^ev gain)")
    full_well: tuple[float, float] = Field(
        (0.0, 0.0), description="per image, log-uniform: electrons at full scale for shot noise (0 = none)"
    )
    read_noise: tuple[float, float] = Field((0.0, 0.0), description="per image: read-noise std, full scale")
    hot_pixel_fraction: tuple[float, float] = Field((0.0, 0.0), description="per image: stuck-high pixels")
    gamma: tuple[float, float] = Field((1.0, 1.0), description="per image: display gamma (v ** (1/gamma))")
    jpeg_probability: float = Field(0.0, ge=0, le=1, description="per image: JPEG round trip")
    jpeg_quality: tuple[int, int] = Field((50, 95), description="per image: JPEG quality (1-100)")

    @model_validator(mode="before")
    @classmethod
    def _preset(cls, data: Any, info: ValidationInfo) -> Any:
        """A preset name (``scene: broad``) or ``{preset: broad, <overrides>}`` becomes the preset's fields."""
        if isinstance(data, str) or (isinstance(data, dict) and "preset" in data):
            from murso_edge.data.scenes import preset_fields

            base_dir = (info.context or {}).get("base_dir")
            if isinstance(data, str):
                return preset_fields(data, base_dir)
            rest = {k: v for k, v in data.items() if k != "preset"}
            return {**preset_fields(data["preset"], base_dir), **rest}
        return data

    def __hash__(self) -> int:  # frozen and hashable as before, although two fields are mappings
        return hash(self.model_dump_json())

    @model_validator(mode="after")
    def _ranges(self) -> SceneSpec:
        for name, value in self:
            if isinstance(value, tuple):
                lo, hi = value
                if lo > hi:
                    raise ValueError(f"field '{name}': [{lo}, {hi}] has low > high")
                if lo < 0 and name not in ("exposure_ev", "edge_gain"):
                    raise ValueError(f"field '{name}': [{lo}, {hi}] must not be negative")
        for name in ("earth_generators", "body_textures"):
            weights = getattr(self, name)
            if any(v < 0 for v in weights.values()) or (weights and sum(weights.values()) <= 0):
                raise ValueError(f"field '{name}': weights must be >= 0 with a positive sum")
        if not self.earth_generators:
            raise ValueError("field 'earth_generators': needs at least one generator")
        if self.jpeg_quality[0] < 1 or self.jpeg_quality[1] > 100:
            raise ValueError(f"field 'jpeg_quality': {list(self.jpeg_quality)} must lie within 1-100")
        if self.gamma[0] <= 0 or self.sun_intensity[1] > 100 or self.hot_pixel_fraction[1] > 0.1:
            raise ValueError("fields 'gamma' > 0, 'sun_intensity' <= 100 and 'hot_pixel_fraction' <= 0.1")
        if self.panel_cell_count[0] < 1 or self.stars_count[1] > 100_000:
            raise ValueError("fields 'panel_cell_count' >= 1 and 'stars_count' <= 100000")
        return self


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


_STREAMS = {"light": 1, "earth": 2, "material": 3, "texture": 4, "stars": 5, "optics": 6, "sensor": 7}


def _stream(rng: np.random.Generator, name: str) -> np.random.Generator:
    """The child generator of ``rng`` for one feature: fixed per (image, feature), independent of other draws."""
    seq = rng.bit_generator.seed_seq
    key = (*getattr(seq, "spawn_key", ()), 1000 + _STREAMS[name])
    return np.random.default_rng(np.random.SeedSequence(getattr(seq, "entropy", 0), spawn_key=key))


class _Streams:
    """Feature streams of one image, created on first use (most scenes use few)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng, self._made = rng, {}

    def __getitem__(self, name: str) -> np.random.Generator:
        if name not in self._made:
            self._made[name] = _stream(self.rng, name)
        return self._made[name]

    def draw(self, name: str, span: tuple[float, float], log: bool = False) -> float:
        """``_draw`` from stream ``name``, creating the stream only when the range is not a single value."""
        return float(span[0]) if span[0] == span[1] else _draw(self[name], span, log)


def _draw(rng: np.random.Generator, span: tuple[float, float], log: bool = False) -> float:
    """A uniform (or log-uniform) draw from [lo, hi]; lo == hi is returned as is, drawing nothing."""
    lo, hi = span
    if lo == hi:
        return float(lo)
    if log and lo > 0:
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    return float(rng.uniform(lo, hi))


def _choose(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    if len(names) == 1:
        return names[0]
    p = np.array([weights[n] for n in names], float)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _grazing(sun: np.ndarray, view: np.ndarray, rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """The Sun moved to within ``max_deg`` of the plane perpendicular to the line of sight (edge-on light)."""
    perp = sun - (sun @ view) * view
    if np.linalg.norm(perp) < 1e-6:
        perp = np.cross(view, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    e = np.deg2rad(rng.uniform(-max_deg, max_deg))
    return np.cos(e) * perp + np.sin(e) * view


def _face_frame(corners: np.ndarray, normal: np.ndarray, rot: np.ndarray):
    """(normal, u tangent, v tangent) in the camera frame and the (u, v) edge lengths of a box face."""
    eu, ev = corners[1] - corners[0], corners[3] - corners[0]
    lu, lv = float(np.linalg.norm(eu)), float(np.linalg.norm(ev))
    return (rot @ normal, rot @ (eu / lu), rot @ (ev / lv)), (lu, lv)


def render(
    q: np.ndarray, t: np.ndarray, cam: Camera, rng: np.random.Generator, spec: SceneSpec = SceneSpec()
) -> tuple[np.ndarray, np.ndarray]:
    """Render one grayscale uint8 image (H, W) of Tango at pose (q, t), and its object mask (H, W) bool."""
    ss = spec.supersample
    big = cam.resized(cam.width * ss, cam.height * ss)
    h, w = big.height, big.width
    rot = quat_to_matrix(q)
    streams = _Streams(rng)
    sun = rng.normal(size=3)
    sun /= np.linalg.norm(sun)
    view = -t / np.linalg.norm(t)
    if sun @ view < 0 and rng.random() < spec.front_lit_probability:
        sun = sun - 2 * (sun @ view) * view  # mirror to the camera's side: most SPEED images are lit
    ambient = rng.uniform(0.01, spec.ambient_max)
    if spec.sun_grazing_probability > 0 and streams["light"].random() < spec.sun_grazing_probability:
        sun = _grazing(sun, view, streams["light"], spec.sun_grazing_deg)
    sun_i = streams.draw("light", spec.sun_intensity)
    earth_i = streams.draw("light", spec.earth_light)
    earth_dir = None
    cover = None  # Earth coverage of the big frame (for stars), None: no Earth
    if rng.random() < spec.earth_probability:
        kind = _choose(streams["earth"], spec.earth_generators)
        if kind == "v1":
            img = _earth(rng, h, w, sun)
            cover = (img > 0).astype(np.float32)
        else:
            make = background.planet if kind == "planet" else background.surface
            gain = streams.draw("earth", spec.earth_brightness) * sun_i
            low, cover, earth_dir = make(streams["earth"], cam.height, cam.width, sun, gain)
            img = cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
            cover = cv2.resize(cover, (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        img = np.zeros((h, w), np.float32)
    mask = np.zeros((h, w), np.uint8)
    lights = [(sun, sun_i)]
    if earth_i > 0:
        if earth_dir is None:  # the Earth out of the frame: anywhere but inside the field of view (+z within 25 deg)
            while True:
                earth_dir = streams["light"].normal(size=3)
                earth_dir /= np.linalg.norm(earth_dir)
                if earth_dir[2] < np.cos(np.deg2rad(25.0)):
                    break
        lights.append((earth_dir, earth_i * 0.5 * (1.0 - float(sun @ earth_dir))))  # the Earth's lit phase
    simple = sun_i == 1.0 and earth_i == 0.0  # v1's scalar Blinn-Phong applies exactly

    body_spec = streams.draw("material", spec.body_specular)
    body_shin = streams.draw("material", spec.body_shininess, log=True)
    ggx = spec.ggx_probability > 0 and streams["material"].random() < spec.ggx_probability
    roughness = streams.draw("material", spec.roughness) if ggx else 0.5
    panel_f = streams.draw("material", spec.panel_albedo) / 0.12
    panel_sf = streams.draw("material", spec.panel_specular) / 0.5
    tex_rng = streams["texture"] if spec.body_textures or spec.panel_cells_probability > 0 else None
    edge_gain = _draw(tex_rng, spec.edge_gain) if tex_rng else 0.0
    edge_w = _draw(tex_rng, spec.edge_width_m) if tex_rng and edge_gain else 0.01
    cells = None
    if tex_rng is not None and spec.panel_cells_probability > 0 and tex_rng.random() < spec.panel_cells_probability:
        lo, hi = spec.panel_cell_count
        cells = (int(tex_rng.integers(lo, hi + 1)), int(tex_rng.integers(lo, hi + 1)))

    body_albedo = rng.uniform(*spec.body_albedo)
    prims: list[tuple[float, str, np.ndarray, float]] = []  # (depth, kind, points, intensity)
    textured: dict[int, tuple] = {}  # prim index -> (corners, frame, extent, material, texture)
    for faces, kind in ((BODY_FACES, "body"), (PANEL_FACES, "panel")):
        for corners, normal in faces:
            pc = corners @ rot.T + t
            center = pc.mean(axis=0)
            n_cam = rot @ normal
            if n_cam @ center >= 0:  # back face
                continue
            top = normal[2] > 0
            if kind == "body":
                albedo = body_albedo * rng.uniform(*spec.face_albedo_factor)
                fs = streams.draw("material", spec.face_specular_factor)
                mat = Material(albedo, body_spec * fs, body_shin, roughness, "ggx" if ggx else "blinn_phong")
            else:
                mat = Material(
                    (0.12 if top else 0.08) * panel_f,
                    (0.5 if top else 0.1) * panel_sf,
                    40.0,
                    roughness * 0.5,
                    "ggx" if ggx else "blinn_phong",
                )
            if simple and not ggx:
                val = _shade(n_cam, center, sun, mat.albedo, mat.specular, mat.shininess, ambient)
            else:
                v = -center / np.linalg.norm(center)
                val = reflect_one(n_cam, v, lights, mat, ambient)
            kind_tag = "panel_top" if kind == "panel" and normal[2] > 0 else kind
            tex = None
            if kind == "body" and spec.body_textures:
                tex = FaceTexture(
                    _choose(tex_rng, spec.body_textures),
                    int(tex_rng.integers(TEXTURE_VARIANTS)),
                    _draw(tex_rng, spec.texture_scale_m, log=True),
                    float(tex_rng.uniform(0, 2 * np.pi)),
                    (float(tex_rng.random()), float(tex_rng.random())),
                    _draw(tex_rng, spec.texture_strength),
                    edge_gain,
                    edge_w,
                )
            elif kind_tag == "panel_top" and cells is not None:
                tex = FaceTexture("cells", cells=cells, gap=float(tex_rng.uniform(0.04, 0.12)), edge_gain=edge_gain)
            if tex is not None:
                textured[len(prims)] = (corners, *_face_frame(corners, normal, rot), mat, tex, center)
            prims.append((float(np.linalg.norm(center)), kind_tag, corners, val))
    rod_val = 0.9 * (ambient + 0.6 + 0.4 * rng.random())
    if sun_i != 1.0:
        rod_val *= sun_i
    for base, tip in zip(ANTENNA_BASES, ANTENNA_TIPS):
        mid = (base + tip) / 2 @ rot.T + t
        prims.append((float(np.linalg.norm(mid)), "rod", np.stack([base, tip]), rod_val))

    order = sorted(range(len(prims)), key=lambda i: -prims[i][0])
    face_id = np.zeros((h, w), np.uint8) if textured else None
    scale = 16.0  # cv2 sub-pixel shift of 4 bits
    for i in order:
        _, kind, pts, val = prims[i]
        uv = np.round(project(pts, q, t, big) * scale).astype(np.int32)
        if kind == "rod":
            thick = max(1, int(round(ANTENNA_DIAMETER_M * big.fx / float((pts.mean(0) @ rot.T + t)[2]))))
            cv2.line(img, tuple(uv[0]), tuple(uv[1]), float(val), thick, cv2.LINE_8, shift=4)
            cv2.line(mask, tuple(uv[0]), tuple(uv[1]), 1, thick, cv2.LINE_8, shift=4)
            if face_id is not None:
                cv2.line(face_id, tuple(uv[0]), tuple(uv[1]), 0, thick, cv2.LINE_8, shift=4)
            continue
        cv2.fillConvexPoly(img, uv, float(val), cv2.LINE_8, shift=4)
        cv2.fillConvexPoly(mask, uv, 1, cv2.LINE_8, shift=4)
        if face_id is not None:
            cv2.fillConvexPoly(face_id, uv, i + 1 if i in textured else 0, cv2.LINE_8, shift=4)
        if kind == "panel_top" and i not in textured:
            _panel_grid(img, pts, q, t, big, val)
    for i, (corners, frame, extent, mat, tex, center) in textured.items():
        v = -center / np.linalg.norm(center)
        shade_face(img, face_id == i + 1, project(corners, q, t, big), frame, extent, v, lights, mat, ambient, tex)

    img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(mask, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST) > 0
    img = _optics(img, mask, cover, sun, cam, spec, streams)
    sigma = rng.uniform(0.0, spec.blur_sigma_max)
    if sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    s_rng = streams["sensor"] if _sensor_on(spec) else None
    if s_rng is not None:
        img = sensor.expose(img, _draw(s_rng, spec.exposure_ev))
        img = sensor.shot_and_read_noise(
            img, s_rng, _draw(s_rng, spec.full_well, log=True), _draw(s_rng, spec.read_noise)
        )
    img = img + rng.normal(0.0, rng.uniform(0.0, spec.noise_sigma_max), img.shape).astype(np.float32)
    if s_rng is not None:
        img = sensor.hot_pixels(img, s_rng, _draw(s_rng, spec.hot_pixel_fraction))
        img = sensor.encode_gamma(np.clip(img, 0.0, 1.0), _draw(s_rng, spec.gamma))
    out = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if s_rng is not None and spec.jpeg_probability > 0 and s_rng.random() < spec.jpeg_probability:
        lo, hi = spec.jpeg_quality
        out = sensor.jpeg(out, int(s_rng.integers(lo, hi + 1)))
    return out, mask


def _sensor_on(spec: SceneSpec) -> bool:
    return (
        spec.exposure_ev != (0.0, 0.0)
        or spec.full_well[1] > 0
        or spec.read_noise[1] > 0
        or spec.hot_pixel_fraction[1] > 0
        or spec.gamma != (1.0, 1.0)
        or spec.jpeg_probability > 0
    )


def _optics(
    img: np.ndarray, mask: np.ndarray, cover: np.ndarray | None, sun: np.ndarray, cam: Camera, spec: SceneSpec, st
) -> np.ndarray:
    """Stars on the open sky, then bloom, flare, defocus and motion blur (each only if its probability > 0)."""
    if spec.stars_probability > 0 and st["stars"].random() < spec.stars_probability:
        r = st["stars"]
        lo, hi = spec.stars_count
        sky = ~mask if cover is None else (~mask) * (1.0 - cv2.resize(cover, (cam.width, cam.height)))
        points = background.stars(
            r, cam.height, cam.width, int(r.integers(lo, hi + 1)), _draw(r, spec.stars_brightness)
        )
        img = img + points * sky
    if spec.bloom_probability > 0 and st["optics"].random() < spec.bloom_probability:
        r = st["optics"]
        img = optics.bloom(
            img, _draw(r, spec.bloom_strength), _draw(r, spec.bloom_threshold), _draw(r, spec.bloom_sigma)
        )
    if spec.flare_probability > 0 and st["optics"].random() < spec.flare_probability:
        r = st["optics"]
        if sun[2] > 0.05:  # the Sun ahead of the camera: the flare starts at its image, maybe off the frame
            source = (cam.fx * sun[0] / sun[2] + cam.cx, cam.fy * sun[1] / sun[2] + cam.cy)
        else:  # stray light from a source just outside the field of view
            a = r.uniform(0, 2 * np.pi)
            source = (cam.cx + np.cos(a) * 0.6 * cam.width, cam.cy + np.sin(a) * 0.6 * cam.width)
        if abs(source[0] - cam.cx) > 3 * cam.width or abs(source[1] - cam.cy) > 3 * cam.width:
            a = np.arctan2(source[1] - cam.cy, source[0] - cam.cx)
            source = (cam.cx + np.cos(a) * 0.6 * cam.width, cam.cy + np.sin(a) * 0.6 * cam.width)
        img = optics.flare(img, r, source, _draw(r, spec.flare_strength))
    if spec.defocus_probability > 0 and st["optics"].random() < spec.defocus_probability:
        img = optics.defocus(img, _draw(st["optics"], spec.defocus_radius) * cam.width)
    if spec.motion_blur_probability > 0 and st["optics"].random() < spec.motion_blur_probability:
        r = st["optics"]
        img = optics.motion(img, _draw(r, spec.motion_blur_length) * cam.width, float(r.uniform(0, np.pi)))
    return img.astype(np.float32, copy=False)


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
        img, q, t = render_sample(self.seed, i, self.camera, self.spec_at(i))
        return PoseSample(f"syn{self.seed:03d}_{i:07d}.jpg", img, q, t)

    def spec_at(self, i: int) -> SceneSpec:
        """The scene image ``i`` of the split renders (one for the whole split; a mixture overrides it)."""
        return self.spec
