"""Picture grid of synthetic samples, with the 11 Tango keypoints projected from the label (a visual label check)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from murso_edge.data.geometry import TANGO_KEYPOINTS, Camera, project
from murso_edge.data.synthetic import SceneSpec, SyntheticDataset
from murso_edge.io import atomic_write


def sample_grid(
    out: Path,
    seed: int,
    rows: int,
    cols: int,
    width: int,
    height: int,
    scene: SceneSpec | None = None,
    colors: int | None = None,
) -> Path:
    """Write the grid to ``out``; ``colors``: a palette PNG of that many colours (docs/ pictures stay small)."""
    cam = Camera.speed().resized(width, height)
    ds = SyntheticDataset(seed, rows * cols, cam, scene)
    tiles = []
    for i in range(rows * cols):
        s = ds[i]
        tile = cv2.cvtColor(s.image, cv2.COLOR_GRAY2BGR)
        for u, v in project(TANGO_KEYPOINTS, s.q, s.t, cam):
            cv2.circle(tile, (int(round(u)), int(round(v))), max(1, width // 200), KEYPOINT_BGR, -1, cv2.LINE_AA)
        label = f"z={s.t[2]:.1f} m"
        cv2.putText(tile, label, (6, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    grid = np.vstack([np.hstack(tiles[r * cols : (r + 1) * cols]) for r in range(rows)])
    out.parent.mkdir(parents=True, exist_ok=True)
    if colors:
        _save_palette(out, grid, colors)
        return out
    ok, buf = cv2.imencode(Path(out).suffix or ".png", grid)
    if not ok:
        raise RuntimeError(f"could not encode {out}")
    with atomic_write(out, "wb") as f:  # never half a picture, never over an input (murso_edge.io)
        f.write(buf.tobytes())
    return out


KEYPOINT_BGR = (0, 200, 255)


def _save_palette(out: Path, grid: np.ndarray, colors: int) -> None:
    """A palette PNG: ``colors - 1`` evenly spaced grey levels for the images, one colour for the keypoints."""
    from PIL import Image  # matplotlib's dependency

    levels = colors - 1
    b, g, r = (grid[..., i].astype(np.int32) for i in range(3))
    grey = (g * (levels - 1) + 127) // 255
    coloured = np.maximum(np.maximum(b, g), r) - np.minimum(np.minimum(b, g), r) > 100  # the dots, not their rims
    index = np.where(coloured, levels, grey).astype(np.uint8)
    ramp = np.linspace(0, 255, levels).round().astype(np.uint8)
    palette = np.concatenate([np.repeat(ramp[:, None], 3, axis=1).ravel(), np.array(KEYPOINT_BGR[::-1], np.uint8)])
    img = Image.fromarray(index, mode="P")
    img.putpalette(palette.tolist())
    with atomic_write(out, "wb") as f:  # never half a picture, never over an input (murso_edge.io)
        img.save(f, format="PNG", optimize=True)
