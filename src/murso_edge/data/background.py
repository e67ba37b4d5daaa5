"""What is behind the target: procedural Earth views of two kinds, and stars on black sky.

``planet`` is the Earth as a sphere seen from orbit: ocean, land and clouds from pooled fractal fields wrapped on
the sphere at a random rotation, lit by the same Sun as the target (so the terminator is where the target's
lighting says it must be), darkened towards the limb, with a thin bright atmosphere at the lit limb. Its radius,
position and texture rotation are random, so it can fill the frame, cross it as a limb or show as a sliver behind
the target. ``surface`` is the Earth seen close and obliquely: a textured plane in perspective filling the frame,
sometimes up to a horizon with black space above. (The ``v1`` cloud-noise disc stays in ``synthetic``.)

Each returns the background radiance (H, W) float32, its coverage (H, W) float32 in [0, 1] (1 = Earth) and the
direction from the target towards the Earth's centre in the camera frame (for Earth-albedo light).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from murso_edge.data.noise import pooled_noise

EARTH_GENERATORS = ("v1", "planet", "surface")
_MAP_H, _MAP_W = 256, 512  # equirectangular texture of the planet
_VARIANTS = 4


def _earth_albedo(variant: int, cloud_cover: float, sea_level: float) -> np.ndarray:
    """Albedo map (MAP_H, MAP_W) of ocean, land and clouds (cloud cover and sea level in steps of 0.05, cached)."""
    return _earth_albedo_cached(variant, round(cloud_cover * 20), round(sea_level * 20))


@lru_cache(maxsize=128)
def _earth_albedo_cached(variant: int, cloud_step: int, sea_step: int) -> np.ndarray:
    cloud_cover, sea_level = cloud_step / 20.0, sea_step / 20.0
    land_f = pooled_noise("land", variant, _MAP_H, _MAP_W, 3.2)
    rough = pooled_noise("land-detail", variant, _MAP_H, _MAP_W, 2.0)
    cloud_f = pooled_noise("cloud", variant, _MAP_H, _MAP_W, 2.8)
    land = land_f > sea_level
    albedo = np.where(land, 0.18 + 0.06 * rough, 0.06 + 0.01 * rough)
    cloud = np.clip((cloud_f - (1.0 - 2.0 * cloud_cover)) * 0.8, 0.0, 1.0)
    out = (albedo * (1 - cloud) + 0.8 * cloud).astype(np.float32)
    out.setflags(write=False)
    return out


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def planet(
    rng: np.random.Generator, h: int, w: int, sun: np.ndarray, gain: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A spherical Earth (see the module docstring), ``gain`` scaling its brightness."""
    radius = float(np.exp(rng.uniform(np.log(0.6), np.log(6.0)))) * w
    ang = rng.uniform(0, 2 * np.pi)
    # the frame's edge along that direction; the limb lands from well inside the Earth to near that edge, so the
    # planet fills the frame, crosses it as a limb or shows as a sliver behind the target, and never misses it
    edge = min(w / 2 / max(abs(np.cos(ang)), 1e-6), h / 2 / max(abs(np.sin(ang)), 1e-6))
    limb = rng.uniform(-1.5, 0.85) * edge  # signed distance of the limb from the frame centre (< 0: centre on Earth)
    d = radius + limb
    cx, cy = w / 2 + np.cos(ang) * d, h / 2 + np.sin(ang) * d
    xs = (np.arange(w, dtype=np.float32) - cx) / radius
    ys = (np.arange(h, dtype=np.float32) - cy) / radius
    dx, dy = np.meshgrid(xs, ys)
    r2 = dx * dx + dy * dy
    inside = r2 < 1.0
    img = np.zeros((h, w), np.float32)
    cover = inside.astype(np.float32)
    earth_dir = np.array([np.cos(ang) * 0.3, np.sin(ang) * 0.3, 1.0])
    earth_dir /= np.linalg.norm(earth_dir)
    if not inside.any():
        return img, cover, earth_dir
    nz = -np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    normals = np.stack([dx, dy, nz], axis=-1)
    p = normals @ _random_rotation(rng).T.astype(np.float32)
    lon = np.arctan2(p[..., 1], p[..., 0])
    lat = np.arcsin(np.clip(p[..., 2], -1.0, 1.0))
    map_x = ((lon / (2 * np.pi) + 0.5) * _MAP_W).astype(np.float32)
    map_y = ((0.5 - lat / np.pi) * (_MAP_H - 1)).astype(np.float32)
    albedo = _earth_albedo(int(rng.integers(_VARIANTS)), rng.uniform(0.2, 0.7), rng.uniform(-0.3, 0.6))
    alb = cv2.remap(albedo, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    mu = normals @ sun.astype(np.float32)
    terminator = np.clip(mu * 4.0 + 0.15, 0.0, 1.0) * np.clip(mu, 0.0, 1.0) ** 0.5  # soft, slightly scattered
    view_cos = -nz
    haze = 0.25 * np.exp(-view_cos / 0.12) * np.clip(mu + 0.3, 0.0, 1.0)  # thin bright atmosphere at the limb
    img = np.where(inside, gain * (alb * terminator * (0.6 + 0.4 * view_cos) + haze), 0.0).astype(np.float32)
    # a soft edge (one pixel) so the limb is anti-aliased like the rest of the frame
    cover = np.clip((1.0 - np.sqrt(r2)) * radius + 0.5, 0.0, 1.0).astype(np.float32)
    return img * cover, cover, earth_dir


def surface(
    rng: np.random.Generator, h: int, w: int, sun: np.ndarray, gain: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Earth seen close and obliquely: a textured plane filling the frame, sometimes up to a horizon."""
    albedo = _earth_albedo(int(rng.integers(_VARIANTS)), rng.uniform(0.1, 0.8), rng.uniform(-0.5, 0.5))
    sx = rng.uniform(0.3, 2.0) * _MAP_W / w
    rot = rng.uniform(0, 2 * np.pi)
    tilt = rng.uniform(0.0, 1.5) / max(w, h)  # perspective foreshortening along one image direction
    c, s = np.cos(rot), np.sin(rot)
    m = np.array(
        [[sx * c, -sx * s, rng.uniform(0, _MAP_W)], [sx * s, sx * c, rng.uniform(0, _MAP_H)], [tilt * c, tilt * s, 1.0]]
    )
    img = cv2.warpPerspective(
        albedo, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP
    )
    normal = np.array([rng.normal() * 0.4, rng.normal() * 0.4, -1.0])
    normal /= np.linalg.norm(normal)
    light = max(0.02, float(normal @ sun))
    cover = np.ones((h, w), np.float32)
    if rng.random() < 0.5:  # a horizon crosses the frame: black space beyond it
        ang = rng.uniform(0, 2 * np.pi)
        off = rng.uniform(-0.4, 0.4) * min(w, h)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        dist = (xx - w / 2) * np.cos(ang) + (yy - h / 2) * np.sin(ang) - off
        cover = np.clip(dist + 0.5, 0.0, 1.0).astype(np.float32)
        glow = 0.3 * np.exp(-np.abs(dist) / (0.01 * w)) * (light > 0.05)
        img = img * cover * light * gain + glow.astype(np.float32) * gain
    else:
        img = img * light * gain
    earth_dir = -normal  # the surface lies behind the target, facing it
    return img.astype(np.float32), cover, earth_dir


def stars(rng: np.random.Generator, h: int, w: int, count: int, brightness: float) -> np.ndarray:
    """Point stars (H, W): ``count`` points at random sub-pixel positions, log-uniform brightness, bilinear splat."""
    out = np.zeros((h + 1, w + 1), np.float32)
    if count <= 0:
        return out[:h, :w]
    x = rng.uniform(0, w - 1, count)
    y = rng.uniform(0, h - 1, count)
    b = (brightness * np.exp(rng.uniform(np.log(0.15), 0.0, count))).astype(np.float32)
    x0, y0 = x.astype(int), y.astype(int)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    np.add.at(out, (y0, x0), b * (1 - fx) * (1 - fy))
    np.add.at(out, (y0, x0 + 1), b * fx * (1 - fy))
    np.add.at(out, (y0 + 1, x0), b * (1 - fx) * fy)
    np.add.at(out, (y0 + 1, x0 + 1), b * fx * fy)
    return out[:h, :w]
