"""Render benchmark: milliseconds per frame for every vision camera at a resolution, in the real scene
with a ball in flight. Reports medians (shared machines are noisy). Usage:

    MUJOCO_GL=egl python benchmarks/render.py [--width 640 --height 480 --frames 120]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from sim_bridge.world import CameraConfig, SimWorld, WorldConfig  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--frames", type=int, default=120, help="frame sets to time")
    args = parser.parse_args()
    world = SimWorld(WorldConfig(cameras=CameraConfig(width=args.width, height=args.height)), seed=0)
    world.serve()
    names = world.config.cameras.names
    per_camera = {n: [] for n in names}
    per_set = []
    for _ in range(10):  # warm up the GL context
        world.render(names[0])
    for _ in range(args.frames):
        for _ in range(8):  # 16 ms of simulated time between frame sets
            world.step(world.data.qfrc_bias[:7].copy())
        t_set = time.perf_counter()
        for name in names:
            t0 = time.perf_counter()
            world.render(name)
            per_camera[name].append(time.perf_counter() - t0)
        per_set.append(time.perf_counter() - t_set)
    world.close()
    print(f"resolution {args.width}x{args.height}, {args.frames} frame sets, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    for name in names:
        print(f"  {name:10s} median {1e3 * statistics.median(per_camera[name]):6.2f} ms per frame")
    median_set = statistics.median(per_set)
    print(f"  all {len(names)} cameras: median {1e3 * median_set:.2f} ms per frame set; "
          f"60 Hz needs {1e3 * median_set * 60:.0f} ms of every second")


if __name__ == "__main__":
    main()
