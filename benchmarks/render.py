"""Render benchmark: milliseconds per frame set of the vision cameras as sim_bridge renders them (its
CameraRenderer: the cameras' own model copy, offscreen buffer of the camera size), in the real scene with a
ball in flight. Reports medians of wall time and of the rendering thread's CPU time (shared machines are
noisy; CPU time leaves out Mesa's helper threads, whose CPU the process pays as well). Usage:

    python benchmarks/render.py [--width 320 --height 240 --frames 120 --tessellation 16 8 --plain-floor
        --render-threads 0 --processes 1 2]

`--render-threads` is Mesa llvmpipe's LP_NUM_THREADS (sim_bridge.render_threads; 0: the calling thread
rasterises). `--tessellation` is sim_bridge.camera_tessellation (default: the scene's), `--plain-floor`
sim_bridge.camera_plain_floor. `--processes 1 2` times the frame sets rendered in this process, then with
each camera rendered in a process of its own at the same time (one process's GL contexts do not render in
parallel): from handing the snapshot out over a pipe to the last frame back, with a pause of
`--pause-ms` between sets as in the stack, where a set comes every 16.7 ms.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import sys
import time
from typing import Any


def _camera_config(args: argparse.Namespace, names: tuple[str, ...] | None = None) -> Any:
    from sim_bridge.world import CameraConfig

    extra = {} if names is None else {"names": names}
    return CameraConfig(width=args.width, height=args.height,
                        tessellation=tuple(args.tessellation) if args.tessellation else None,
                        plain_floor=args.plain_floor, **extra)


def _render_worker(conn: Any, args: argparse.Namespace, names: tuple[str, ...]) -> None:
    """A process that renders `names` for each (stamp_ns, qpos) it is sent, and answers with the frame count."""
    from sim_bridge.world import CameraRenderer, FrameSnapshot, SimWorld, WorldConfig

    cams = _camera_config(args, names)
    world = SimWorld(WorldConfig(cameras=cams, render=False), seed=0)
    renderer = CameraRenderer(world.model, cams)
    conn.send("ready")
    while (job := conn.recv()) is not None:
        stamp_ns, qpos = job
        conn.send(len(renderer.render(FrameSnapshot(0, stamp_ns, qpos, qpos[:3]))))
    renderer.close()
    world.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--frames", type=int, default=120, help="frame sets to time")
    parser.add_argument("--tessellation", type=int, nargs=2, metavar=("SLICES", "STACKS"))
    parser.add_argument("--plain-floor", action="store_true", help="sim_bridge.camera_plain_floor")
    parser.add_argument("--render-threads", type=int, default=0, help="Mesa's LP_NUM_THREADS")
    parser.add_argument("--processes", type=int, nargs="+", choices=[1, 2], default=[1],
                        help="1: this process renders every camera; 2: one process per camera, at once")
    parser.add_argument("--pause-ms", type=float, default=None,
                        help="[ms] wall time between frame sets (default: none with --processes 1 alone, "
                             "else 12, about what a 60 Hz set leaves between renders)")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")  # before the first GL context, as sim_bridge's entry point does
    os.environ["LP_NUM_THREADS"] = str(args.render_threads)
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from sim_bridge.world import CameraRenderer, FrameSnapshot, SimWorld, WorldConfig

    pause_s = (0.0 if args.processes == [1] else 0.012) if args.pause_ms is None else args.pause_ms / 1e3
    cams = _camera_config(args)
    world = SimWorld(WorldConfig(cameras=cams, render=False), seed=0)
    world.serve()
    tess = f"{args.tessellation[0]} x {args.tessellation[1]}" if args.tessellation else "the scene's"
    floor = "plain" if args.plain_floor else "checker"
    print(f"{len(cams.names)} cameras at {args.width}x{args.height}, tessellation {tess}, {floor} floor, "
          f"LP_NUM_THREADS={args.render_threads}, MUJOCO_GL={os.environ['MUJOCO_GL']}, {args.frames} frame sets, "
          f"{1e3 * pause_s:.0f} ms between them")

    def next_snapshot() -> FrameSnapshot:
        for _ in range(8):  # 16 ms of simulated time between frame sets
            world.step(world.data.qfrc_bias[:7].copy())
        qpos = world.data.qpos.copy()
        return FrameSnapshot(0, world.time_ns, qpos, qpos[:3])

    for processes in args.processes:
        wall, cpu = [], []
        if processes == 1:
            renderer = CameraRenderer(world.model, cams)
            for _ in range(10):  # warm up the GL context
                renderer.render(next_snapshot())
            for _ in range(args.frames):
                snapshot = next_snapshot()
                t0, c0 = time.perf_counter(), time.thread_time()
                renderer.render(snapshot)
                wall.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
                time.sleep(pause_s)
            renderer.close()
        else:
            spawn = multiprocessing.get_context("spawn")
            pipes, workers = [], []
            for name in cams.names:
                ours, theirs = spawn.Pipe()
                worker = spawn.Process(target=_render_worker, args=(theirs, args, (name,)), daemon=True)
                worker.start()
                pipes.append(ours)
                workers.append(worker)
            for pipe in pipes:
                pipe.recv()  # "ready": its GL context is made
            for k in range(10 + args.frames):  # the first 10 warm the contexts up
                snapshot = next_snapshot()
                t0 = time.perf_counter()
                for pipe in pipes:
                    pipe.send((snapshot.stamp_ns, snapshot.qpos))
                for pipe in pipes:
                    pipe.recv()
                if k >= 10:
                    wall.append(time.perf_counter() - t0)
                time.sleep(pause_s)
            for pipe in pipes:
                pipe.send(None)
            for worker in workers:
                worker.join(10)
        median_wall = statistics.median(wall)
        how = "in this process" if processes == 1 else "one process per camera, handed over by pipes"
        cpu_part = f", {1e3 * statistics.median(cpu):.2f} ms CPU of the rendering thread" if cpu else ""
        print(f"  {how}: per frame set median {1e3 * median_wall:.2f} ms wall{cpu_part}, p90 "
              f"{1e3 * sorted(wall)[int(0.9 * (len(wall) - 1))]:.2f} ms; 60 Hz needs {1e3 * median_wall * 60:.0f} ms "
              "of every second")
    world.close()


if __name__ == "__main__":
    main()
