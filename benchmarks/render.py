"""Render benchmark: milliseconds per frame set of the vision cameras as sim_bridge renders them (its
CameraRenderer: the cameras' own model copy, offscreen buffer of the camera size), in the real scene with a
ball in flight. Reports medians of wall time and of the rendering thread's CPU time (shared machines are
noisy; CPU time leaves out Mesa's helper threads, whose CPU the process pays as well). Usage:

    python benchmarks/render.py [--width 320 --height 240 --frames 120 --tessellation 16 8 --plain-floor
        --render-threads 0]

`--render-threads` is Mesa llvmpipe's LP_NUM_THREADS (sim_bridge.render_threads; 0: the calling thread
rasterises). `--tessellation` is sim_bridge.camera_tessellation (default: the scene's), `--plain-floor`
sim_bridge.camera_plain_floor.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--frames", type=int, default=120, help="frame sets to time")
    parser.add_argument("--tessellation", type=int, nargs=2, metavar=("SLICES", "STACKS"))
    parser.add_argument("--plain-floor", action="store_true", help="sim_bridge.camera_plain_floor")
    parser.add_argument("--render-threads", type=int, default=0, help="Mesa's LP_NUM_THREADS")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")  # before the first GL context, as sim_bridge's entry point does
    os.environ["LP_NUM_THREADS"] = str(args.render_threads)
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from sim_bridge.world import CameraConfig, CameraRenderer, FrameSnapshot, SimWorld, WorldConfig

    cams = CameraConfig(width=args.width, height=args.height,
                        tessellation=tuple(args.tessellation) if args.tessellation else None,
                        plain_floor=args.plain_floor)
    world = SimWorld(WorldConfig(cameras=cams, render=False), seed=0)
    world.serve()
    renderer = CameraRenderer(world.model, cams)

    def snapshot() -> FrameSnapshot:
        qpos = world.data.qpos.copy()
        return FrameSnapshot(0, world.time_ns, qpos, qpos[:3])

    for _ in range(10):  # warm up the GL context
        renderer.render(snapshot())
    wall, cpu = [], []
    for _ in range(args.frames):
        for _ in range(8):  # 16 ms of simulated time between frame sets
            world.step(world.data.qfrc_bias[:7].copy())
        t0, c0 = time.perf_counter(), time.thread_time()
        renderer.render(snapshot())
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    renderer.close()
    world.close()
    tess = f"{args.tessellation[0]} x {args.tessellation[1]}" if args.tessellation else "the scene's"
    floor = "plain" if args.plain_floor else "checker"
    print(f"{len(cams.names)} cameras at {args.width}x{args.height}, tessellation {tess}, {floor} floor, "
          f"LP_NUM_THREADS={args.render_threads}, MUJOCO_GL={os.environ['MUJOCO_GL']}, {args.frames} frame sets")
    median_wall, median_cpu = statistics.median(wall), statistics.median(cpu)
    print(f"  per frame set: median {1e3 * median_wall:.2f} ms wall, {1e3 * median_cpu:.2f} ms CPU of the "
          f"rendering thread; 60 Hz needs {1e3 * median_wall * 60:.0f} ms of every second")


if __name__ == "__main__":
    main()
