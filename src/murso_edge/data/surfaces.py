"""Per-pixel shading of the spacecraft's faces: materials, body textures and two reflectance models.

Tango's body is wrapped in crinkled multi-layer insulation (MLI) whose creases scatter the Sun into a pattern of
highlights, parts of it are flat panels with seams and bolts, and its edges carry tape or bevels; a flat-shaded
box (the ``v1`` look) has none of that, and a network trained on it learns shortcuts (a face is one grey level).
This module shades a face pixel by pixel inside its bounding box: texture coordinates come from the face's
homography, the texture perturbs the albedo and the normal (bump mapping), and the light is Blinn-Phong or a
GGX / Cook-Torrance microfacet model. Textures are pooled periodic noise (:mod:`murso_edge.data.noise`), sampled at
a random offset, rotation and physical scale per face, so no two images share the same pattern placement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from murso_edge.data.noise import pooled_noise

TEXTURE_SIZE = 128  # texels of one periodic tile
TEXTURE_VARIANTS = 4
BODY_TEXTURES = ("plain", "mli", "panels")


MIP_LEVELS = 6  # 128 down to 4 texels


@lru_cache(maxsize=64)
def texture_tile(kind: str, variant: int, level: int = 0) -> np.ndarray:
    """A periodic tile (T, T, 3) float32: albedo factor and the height gradient (d/du, d/dv, per tile width).

    ``level`` k is the tile area-averaged to T / 2^k texels (a mip level): sampling a tile finer than the pixels
    would alias its relief into speckle noise that no camera shows.
    """
    if level > 0:
        base = texture_tile(kind, variant, 0)
        size = TEXTURE_SIZE >> level
        tile = cv2.resize(base, (size, size), interpolation=cv2.INTER_AREA)
        tile.setflags(write=False)
        return tile
    n = TEXTURE_SIZE
    if kind == "mli":
        # creases: a ridged field (1 - |noise|) has sharp folds where the noise crosses zero
        a = pooled_noise("mli-a", variant, n, n, 3.0)
        b = pooled_noise("mli-b", variant, n, n, 2.2)
        height = (1.0 - np.abs(a)) * 0.7 + 0.3 * (1.0 - np.abs(b))
        albedo = 1.0 + 0.08 * b
        height = height * 0.02  # metres of relief per tile of 1 (scaled by texture_strength)
    elif kind == "panels":
        # 2 x 2 panels per tile: dark seams, slightly different panels, a bolt near every panel corner
        v = np.arange(n, dtype=np.float32) / n
        cu, cv = np.meshgrid(v * 2 % 1.0, v * 2 % 1.0)
        rng = np.random.default_rng([7, variant])
        panel = rng.uniform(0.85, 1.1, size=(2, 2)).astype(np.float32)
        iu, iv = np.meshgrid((v * 2).astype(int), (v * 2).astype(int))
        albedo = panel[iv, iu]
        seam = (np.minimum(cu, 1 - cu) < 0.025) | (np.minimum(cv, 1 - cv) < 0.025)
        albedo = np.where(seam, 0.45, albedo)
        du, dv = np.minimum(cu, 1 - cu) - 0.08, np.minimum(cv, 1 - cv) - 0.08
        bolt = np.sqrt(du**2 + dv**2) < 0.03
        albedo = np.where(bolt, 1.5, albedo)
        height = np.where(bolt, 0.004 * np.sqrt(np.clip(1 - (du**2 + dv**2) / 0.03**2, 0, 1)), 0.0)
        height = height - np.where(seam, 0.002, 0.0)
    else:
        raise ValueError(f"unknown body texture {kind!r}")
    gu = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) * (n / 2.0)
    gv = (np.roll(height, -1, axis=0) - np.roll(height, 1, axis=0)) * (n / 2.0)
    tile = np.stack([albedo, gu, gv], axis=-1).astype(np.float32)
    tile.setflags(write=False)
    return tile


@dataclass
class Material:
    """One face's reflectance: albedo, specular strength, Blinn-Phong exponent or GGX roughness."""

    albedo: float
    specular: float
    shininess: float
    roughness: float
    model: str  # "blinn_phong" or "ggx"


@dataclass
class FaceTexture:
    """How a face is textured in this image (kind, tile variant, placement, strengths)."""

    kind: str  # plain, mli, panels, cells (solar cells: analytic grid)
    variant: int = 0
    scale_m: float = 0.1  # physical size of one tile
    angle: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    strength: float = 1.0  # bump strength multiplier
    edge_gain: float = 0.0  # albedo change in the band along the face's border
    edge_width_m: float = 0.01
    cells: tuple[int, int] = (6, 8)
    gap: float = 0.05
    gap_gain: float = 1.8


def ggx_distribution(nh: np.ndarray | float, roughness: float) -> np.ndarray | float:
    """GGX / Trowbridge-Reitz normal distribution D(n.h) with alpha = roughness^2 (Disney / UE4 convention)."""
    a2 = roughness**4
    return a2 / (np.pi * (nh * nh * (a2 - 1.0) + 1.0) ** 2)


def reflect(
    n: np.ndarray,
    view: np.ndarray,
    lights: list[tuple[np.ndarray, float]],
    mat: Material,
    albedo: np.ndarray | float,
    ambient: float,
) -> np.ndarray:
    """Radiance of surface points with normals ``n`` (N, 3) seen from ``view`` (3,) under directional lights."""
    out = np.asarray(albedo, np.float32) * ambient
    out = np.broadcast_to(out, n.shape[:1]).astype(np.float32)
    view = view.astype(np.float32)
    nv = np.clip(n @ view, 1e-4, None)
    for direction, intensity in lights:
        if intensity <= 0:
            continue
        direction = direction.astype(np.float32)
        nl = n @ direction
        lit = nl > 0
        nl = np.clip(nl, 0.0, None)
        half = direction + view
        half = half / (np.linalg.norm(half) + 1e-12)
        nh = np.clip(n @ half, 0.0, 1.0)
        if mat.model == "ggx":
            d = ggx_distribution(nh, mat.roughness)
            k = (mat.roughness + 1.0) ** 2 / 8.0
            g = (nl / (nl * (1 - k) + k)) * (nv / (nv * (1 - k) + k))
            vh = float(np.clip(view @ half, 0.0, 1.0))
            fresnel = 0.04 + 0.96 * (1.0 - vh) ** 5
            spec = mat.specular * 4.0 * d * g * fresnel / (4.0 * nv + 1e-4)  # times nl / nl
        else:
            spec = mat.specular * nh**mat.shininess
        out = out + np.float32(intensity) * (albedo * nl + np.where(lit, spec, np.float32(0.0)))
    return out.astype(np.float32)


def reflect_one(
    n: np.ndarray, view: np.ndarray, lights: list[tuple[np.ndarray, float]], mat: Material, ambient: float
) -> float:
    """:func:`reflect` for one flat face (scalar maths: numpy's per-call cost dominates at N = 1)."""
    nx, ny, nz = (float(v) for v in n)
    vx, vy, vz = (float(v) for v in view)
    out = mat.albedo * ambient
    nv = max(nx * vx + ny * vy + nz * vz, 1e-4)
    for direction, intensity in lights:
        if intensity <= 0:
            continue
        lx, ly, lz = (float(v) for v in direction)
        nl = nx * lx + ny * ly + nz * lz
        if nl <= 0:
            continue
        hx, hy, hz = lx + vx, ly + vy, lz + vz
        norm = math.sqrt(hx * hx + hy * hy + hz * hz) + 1e-12
        hx, hy, hz = hx / norm, hy / norm, hz / norm
        nh = min(max(nx * hx + ny * hy + nz * hz, 0.0), 1.0)
        if mat.model == "ggx":
            a2 = mat.roughness**4
            d = a2 / (math.pi * (nh * nh * (a2 - 1.0) + 1.0) ** 2)
            k = (mat.roughness + 1.0) ** 2 / 8.0
            g = (nl / (nl * (1 - k) + k)) * (nv / (nv * (1 - k) + k))
            vh = min(max(vx * hx + vy * hy + vz * hz, 0.0), 1.0)
            fresnel = 0.04 + 0.96 * (1.0 - vh) ** 5
            spec = mat.specular * 4.0 * d * g * fresnel / (4.0 * nv + 1e-4)
        else:
            spec = mat.specular * nh**mat.shininess
        out += intensity * (mat.albedo * nl + spec)
    return out


def shade_face(
    img: np.ndarray,
    visible: np.ndarray,
    corners_uv: np.ndarray,
    frame: tuple[np.ndarray, np.ndarray, np.ndarray],
    extent_m: tuple[float, float],
    view: np.ndarray,
    lights: list[tuple[np.ndarray, float]],
    mat: Material,
    ambient: float,
    tex: FaceTexture,
) -> None:
    """Overwrite the pixels of ``img`` where ``visible`` with the face's per-pixel shading (in place).

    ``corners_uv`` (4, 2) are the face corners in pixels, in cyclic order from the corner at texture (0, 0);
    ``frame`` is (normal, u tangent, v tangent) in the camera frame; ``extent_m`` the lengths of the u and v edges.
    """
    h, w = img.shape
    x0, y0 = np.floor(corners_uv.min(axis=0)).astype(int)
    x1, y1 = np.ceil(corners_uv.max(axis=0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 <= x0 or y1 <= y0:
        return
    sel = visible[y0:y1, x0:x1]
    if not sel.any():
        return
    unit = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    hom = cv2.getPerspectiveTransform(corners_uv.astype(np.float32), unit).astype(np.float32)
    ys, xs = np.nonzero(sel)
    xs = xs.astype(np.float32) + np.float32(x0)
    ys = ys.astype(np.float32) + np.float32(y0)
    den = hom[2, 0] * xs + hom[2, 1] * ys + hom[2, 2]
    s = np.clip((hom[0, 0] * xs + hom[0, 1] * ys + hom[0, 2]) / den, 0.0, 1.0)
    t = np.clip((hom[1, 0] * xs + hom[1, 1] * ys + hom[1, 2]) / den, 0.0, 1.0)
    lu, lv = extent_m
    a, b = s * np.float32(lu), t * np.float32(lv)  # metres on the face
    normal, tu, tv = (v.astype(np.float32) for v in frame)
    albedo = np.full(s.shape, mat.albedo, np.float32)
    n = None
    if tex.kind in ("mli", "panels"):
        # mip level from the face's mean footprint: metres per pixel vs metres per texel
        area_px = max(1.0, abs(float(cv2.contourArea(corners_uv.astype(np.float32)))))
        texels_per_px = TEXTURE_SIZE * np.sqrt(lu * lv / area_px) / tex.scale_m
        # one level coarser than the footprint: relief finer than about two pixels would read as sensor noise
        level = int(np.clip(np.floor(np.log2(max(texels_per_px, 1.0))) + 1, 0, MIP_LEVELS - 1))
        tile = texture_tile(tex.kind, tex.variant, level)
        size = np.float32(tile.shape[0])
        c, si = np.float32(np.cos(tex.angle)), np.float32(np.sin(tex.angle))
        ut = (c * a - si * b) / np.float32(tex.scale_m) + np.float32(tex.offset[0])
        vt = (si * a + c * b) / np.float32(tex.scale_m) + np.float32(tex.offset[1])
        sample = _sample(tile, np.mod(ut, 1.0) * size, np.mod(vt, 1.0) * size)
        albedo = albedo * sample[:, 0]
        # height gradient per tile -> per metre, rotated back into the face's (u, v) axes
        k = np.float32(tex.strength / tex.scale_m)
        gu, gv = sample[:, 1] * k, sample[:, 2] * k
        du, dv = c * gu + si * gv, -si * gu + c * gv
        n = normal[None, :] - du[:, None] * tu[None, :] - dv[:, None] * tv[None, :]
        n /= np.sqrt((n * n).sum(axis=1, keepdims=True))
    elif tex.kind == "cells":
        fu, fv = np.mod(s * tex.cells[0], 1.0), np.mod(t * tex.cells[1], 1.0)
        gap = (np.minimum(fu, 1 - fu) < tex.gap / 2) | (np.minimum(fv, 1 - fv) < tex.gap / 2)
        albedo = np.where(gap, albedo * np.float32(tex.gap_gain), albedo)
    if tex.edge_gain != 0.0:
        edge = np.minimum(np.minimum(a, lu - a), np.minimum(b, lv - b)) < tex.edge_width_m
        albedo = np.where(edge, albedo * np.float32(1.0 + tex.edge_gain), albedo)
    if n is None:
        n = np.broadcast_to(normal, (s.size, 3))
    region = img[y0:y1, x0:x1]
    region[sel] = reflect(n, view.astype(np.float32), lights, mat, albedo, ambient)


def _sample(tile: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of ``tile`` at N points (cv2.remap on rows of 1024: its maps are < 32767 wide)."""
    n = x.size
    rows = -(-n // 1024)
    pad = rows * 1024 - n
    mx = np.pad(x, (0, pad)).reshape(rows, 1024).astype(np.float32)
    my = np.pad(y, (0, pad)).reshape(rows, 1024).astype(np.float32)
    out = cv2.remap(tile, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(rows * 1024, -1)[:n]
