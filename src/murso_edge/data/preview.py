"""Picture grid of synthetic samples, with the 11 Tango keypoints projected from the label (a visual label check)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from murso_edge.data.geometry import TANGO_KEYPOINTS, Camera, project
from murso_edge.data.synthetic import SceneSpec, SyntheticDataset
from murso_edge.io import atomic_write


def sample_grid(
    out: Path, seed: int, rows: int, cols: int, width: int, height: int, scene: SceneSpec | None = None
) -> Path:
    cam = Camera.speed().resized(width, height)
    ds = SyntheticDataset(seed, rows * cols, cam, scene)
    tiles = []
    for i in range(rows * cols):
        s = ds[i]
        tile = cv2.cvtColor(s.image, cv2.COLOR_GRAY2BGR)
        for u, v in project(TANGO_KEYPOINTS, s.q, s.t, cam):
            cv2.circle(tile, (int(round(u)), int(round(v))), 2, (0, 200, 255), -1, cv2.LINE_AA)
        label = f"z={s.t[2]:.1f} m"
        cv2.putText(tile, label, (6, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    grid = np.vstack([np.hstack(tiles[r * cols : (r + 1) * cols]) for r in range(rows)])
    out.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(Path(out).suffix or ".png", grid)
    if not ok:
        raise RuntimeError(f"could not encode {out}")
    with atomic_write(out, "wb") as f:  # never half a picture, never over an input (murso_edge.io)
        f.write(buf.tobytes())
    return out
