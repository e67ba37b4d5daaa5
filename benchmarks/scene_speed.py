"""Rendering speed of scene presets: images/s on one process, best of several interleaved rounds.

The CPUs this project runs on are shared, so the best round (the least disturbed) is the figure, and the presets
are interleaved so that a busy minute slows all of them alike.

    python benchmarks/scene_speed.py 192x120 100 7 v1 broad
    python benchmarks/scene_speed.py 1920x1200 4 3 v1 broad
"""

from __future__ import annotations

import sys
import time

from murso_edge.data.geometry import Camera
from murso_edge.data.scenes import load_scene
from murso_edge.data.synthetic import render_sample


def main() -> None:
    w, h = (int(v) for v in sys.argv[1].split("x"))
    n, rounds = int(sys.argv[2]), int(sys.argv[3])
    names = sys.argv[4:] or ["v1", "broad"]
    cam = Camera.speed().resized(w, h)
    scenes = {k: load_scene(k).scene for k in names}
    best = dict.fromkeys(names, 0.0)
    for k in names:  # warm-up: texture pools are built once per process
        render_sample(0, 0, cam, scenes[k])
    for r in range(rounds):
        for k in names:
            t0 = time.perf_counter()
            for i in range(n):
                render_sample(0, r * n + i, cam, scenes[k])
            best[k] = max(best[k], n / (time.perf_counter() - t0))
    figures = ", ".join(f"{k} {v:.1f} img/s" for k, v in best.items())
    print(f"{w}x{h}, {n} images x {rounds} rounds, best round: {figures}")
    if "v1" in best and "broad" in best:
        print(f"broad / v1 cost per image: {best['v1'] / best['broad']:.2f}")


if __name__ == "__main__":
    main()
