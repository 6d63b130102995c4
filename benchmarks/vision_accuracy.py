"""Vision accuracy benchmark: VisionCore on frames rendered by SimWorld, against ground truth.

Serves balls with the arm holding its posture and runs every rendered frame set through VisionCore, as
the vision node would (tracking windows included). Reports, at the chosen resolution:

- detection rate over the frame sets in which at least two cameras see the ball. "Sees" comes from a
  segmentation render of the same state: the ball geom covers at least 75 % of the pixels its
  unoccluded disc would (pixel centres inside the projected circle), and the whole disc is inside the
  image; partly hidden or cut balls count neither for nor against the rate;
- false detections: a 2-D detection farther than max(3 px, 2 ball radii) from the ball's true pixel or
  in a camera whose image holds no ball pixel, and 3-D observations farther than 5 cm from the truth or
  while no camera shows the ball. Frames without a ball: while it is parked after every serve, and with
  the arm in random postures at the end (racket, handle and arm all over the image);
- 3-D error, median / p95 / max, against the ball as rendered (data.geom_xpos at render time) and
  against ball_truth at the frame's stamp. The two differ by the world's render lag: SimWorld renders
  after mj_step, so the image shows the state one physics step (0.5 ms) before the stamp (geom_xpos is
  computed before the integration). That is the world's error, not vision's; both are reported;
- time per frame set in VisionCore.process (wall and CPU, median and p99) and the CPU share of one core
  at 60 Hz; the world's render time per frame set for comparison.

A PNG (error histogram, error vs distance, time per frame set) goes to --png. Usage:

    MUJOCO_GL=egl python benchmarks/vision_accuracy.py [--balls 50 --width 320 --height 240 --seed 1]
        [--tessellation 16 8] [--plain-floor]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from services.vision.core import BALL_RADIUS_M, VisionConfig, VisionCore, configure_opencv  # noqa: E402
from sim_bridge.world import (  # noqa: E402
    DEFAULT_SCENE,
    P_BALL_PARKED_W,
    CameraConfig,
    CameraRenderer,
    FrameSnapshot,
    SimWorld,
    WorldConfig,
)

VISIBLE_FRACTION = 0.75
FALSE_3D_M = 0.05
PHYSICS_STEP_NS = 500_000


@dataclass
class Stats:
    sets_two_seen: int = 0
    detected_two_seen: int = 0
    sets_total: int = 0
    sets_no_ball: int = 0
    false_2d: int = 0
    false_3d: int = 0
    obs_partial: int = 0  #: observations on sets where fewer than two cameras fully see the ball
    err_render_m: list[float] = field(default_factory=list)
    err_stamp_m: list[float] = field(default_factory=list)
    dist_m: list[float] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)
    render_s: list[float] = field(default_factory=list)


def scene_with_fovy(fovy: float) -> Path:
    """A copy of the scene with the vision cameras' vertical field of view changed (what-if runs)."""
    spec = mujoco.MjSpec.from_file(str(DEFAULT_SCENE))
    for cam in spec.cameras:
        if cam.name.startswith("cam_"):
            cam.fovy = fovy
    path = Path(tempfile.mkdtemp()) / "scene.xml"
    path.write_text(spec.to_xml())
    return path


class Visibility:
    """Which cameras see the ball, from a segmentation render of the current state."""

    def __init__(self, world: SimWorld) -> None:
        cams = world.config.cameras
        self.world = world
        self.renderer = mujoco.Renderer(world.model, cams.height, cams.width)
        self.renderer.enable_segmentation_rendering()
        self.ball = world.model.geom("ball").id
        self.geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: numpy compares enums one by one
        self.cals = {n: world.calibration(n) for n in cams.names}

    def pixels(self, camera: str) -> int:
        self.renderer.update_scene(self.world.data, camera=camera)
        seg = self.renderer.render()
        return int(np.count_nonzero((seg[..., 0] == self.ball) & (seg[..., 1] == self.geom_type)))

    def expected(self, camera: str, p_W: np.ndarray) -> tuple[np.ndarray, float, int, bool]:
        """True pixel, disc radius [px], pixel centres inside the disc, disc fully inside the image."""
        c = self.cals[camera]
        x = c.R_CW @ p_W + c.t_CW
        d = float(np.linalg.norm(x))
        if x[2] <= BALL_RADIUS_M:
            return np.full(2, np.nan), 0.0, 0, False
        uv = (c.K @ x)[:2] / x[2]
        r = float(c.K[0, 0] * BALL_RADIUS_M / np.sqrt(d * d - BALL_RADIUS_M ** 2))
        u = np.arange(int(np.floor(uv[0] - r)), int(np.ceil(uv[0] + r)) + 1)
        v = np.arange(int(np.floor(uv[1] - r)), int(np.ceil(uv[1] + r)) + 1)
        n = int(np.count_nonzero((u[None, :] - uv[0]) ** 2 + (v[:, None] - uv[1]) ** 2 <= r * r))
        inside = r <= uv[0] <= c.width - 1 - r and r <= uv[1] <= c.height - 1 - r
        return uv, r, n, inside


def evaluate(core: VisionCore, vis: Visibility, frames, p_render: np.ndarray, p_stamp: np.ndarray | None,
             st: Stats) -> None:
    """One frame set: run the core, score it against the truth."""
    frame_set = {f.camera: (f.stamp_ns, f.image()) for f in frames}
    t0, c0 = time.perf_counter(), time.process_time()
    obs = core.process(frame_set)
    st.wall_s.append(time.perf_counter() - t0)
    st.cpu_s.append(time.process_time() - c0)
    st.sets_total += 1
    seeing, any_pixels = 0, False
    for f in frames:
        n_vis = vis.pixels(f.camera)
        uv, r, n_exp, inside = vis.expected(f.camera, p_render)
        any_pixels |= n_vis > 0
        sees = inside and n_exp > 0 and n_vis >= VISIBLE_FRACTION * n_exp
        seeing += sees
        det = obs.views[f.camera].detection
        found = det is not None and obs.views[f.camera].reason == ""
        if found and (n_vis == 0 or not np.hypot(*(det.uv_px - uv)) <= max(3.0, 2.0 * r)):
            st.false_2d += 1
    if not any_pixels:
        st.sets_no_ball += 1
    if obs.seen and (not any_pixels or np.linalg.norm(obs.p_WB - p_render) > FALSE_3D_M):
        st.false_3d += 1
        return
    if seeing >= 2:
        st.sets_two_seen += 1
        if obs.seen:
            st.detected_two_seen += 1
            st.err_render_m.append(float(np.linalg.norm(obs.p_WB - p_render)))
            if p_stamp is not None:
                st.err_stamp_m.append(float(np.linalg.norm(obs.p_WB - p_stamp)))
            st.dist_m.append(min(float(np.linalg.norm(core.cameras[n].p_WC - p_render)) for n in frame_set))
    elif obs.seen:
        st.obs_partial += 1


def hold(world: SimWorld, q: np.ndarray) -> np.ndarray:
    s = world.arm_state()
    kp, kd = np.array([200, 300, 100, 50, 10, 10, 2.5]), np.array([7, 15, 5, 2.5, 0.3, 0.3, 0.075])
    return world.data.qfrc_bias[:7] + kp * (q - s.q) - kd * s.qd


def run(args: argparse.Namespace) -> Stats:
    scene = scene_with_fovy(args.fovy) if args.fovy else DEFAULT_SCENE
    cams = CameraConfig(width=args.width, height=args.height,
                        tessellation=tuple(args.tessellation) if args.tessellation else None,
                        plain_floor=args.plain_floor)
    world = SimWorld(WorldConfig(scene_path=scene, control_period_ns=PHYSICS_STEP_NS, cameras=cams), args.seed)
    core = VisionCore({n: world.calibration(n) for n in cams.names}, VisionConfig(track=not args.no_track))
    vis = Visibility(world)
    ball = world.model.geom("ball").id
    q_hold = np.array(world.config.q_initial)
    parked = np.array(P_BALL_PARKED_W)
    st = Stats()
    for _ in range(args.balls):
        world.serve()
        end_ns = world.time_ns + 3_000_000_000
        after_park = 0
        while world.time_ns < end_ns and after_park < args.parked_sets:
            t0 = time.perf_counter()
            res = world.step(hold(world, q_hold))
            if not res.frames:
                continue
            st.render_s.append(time.perf_counter() - t0)
            truth = world.ball_truth()
            assert res.frames[0].stamp_ns == truth.stamp_ns
            p_render = world.data.geom_xpos[ball].copy()  # the state the images show
            evaluate(core, vis, res.frames, p_render, truth.p_WB, st)
            if np.allclose(truth.p_WB, parked):
                after_park += 1
    # Frames without a ball: the arm in random postures within its joint ranges, ball parked.
    rng = np.random.default_rng(args.seed)
    lo, hi = world.model.jnt_range[:7, 0], world.model.jnt_range[:7, 1]
    d = world.data
    cameras = CameraRenderer(world.model, cams)  # the frames as the world renders them (its tessellation)
    for k in range(args.posture_sets):
        d.qpos[:7] = rng.uniform(lo, hi)
        mujoco.mj_forward(world.model, d)
        stamp = world.time_ns + (k + 1) * 16_666_667  # a new capture time for every set
        frames = cameras.render(FrameSnapshot(k, stamp, d.qpos.copy(), d.geom_xpos[ball].copy()))
        evaluate(core, vis, frames, d.geom_xpos[ball].copy(), None, st)
    cameras.close()
    world.close()
    st.counters = core.counters  # type: ignore[attr-defined]
    return st


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def report(args: argparse.Namespace, st: Stats) -> None:
    rate = st.detected_two_seen / max(st.sets_two_seen, 1)
    e_r, e_s = np.array(st.err_render_m) * 1e3, np.array(st.err_stamp_m) * 1e3
    wall, cpu = np.array(st.wall_s) * 1e3, np.array(st.cpu_s) * 1e3
    fovy = f", cameras' fovy {args.fovy} deg" if args.fovy else ""
    rows = [
        ("resolution", f"{args.width}x{args.height}{fovy}", ""),
        ("tessellation (slices, stacks)", str(tuple(args.tessellation)) if args.tessellation else "the scene's", ""),
        ("floor", "plain (untextured)" if args.plain_floor else "the scene's checker", ""),
        ("balls served / frame sets", f"{args.balls} / {st.sets_total}", ""),
        ("sets with >= 2 cameras seeing the ball", f"{st.sets_two_seen}", ""),
        ("detection rate on those", f"{100 * rate:.2f} %", ">= 99 %"),
        ("sets without any ball pixel", f"{st.sets_no_ball}", ""),
        ("false 2-D detections (all sets)", f"{st.false_2d}", "0"),
        ("false 3-D observations (all sets)", f"{st.false_3d}", "0"),
        ("observations with < 2 full views", f"{st.obs_partial}", "(partly hidden balls)"),
        ("3-D error vs rendered ball: median", f"{np.median(e_r):.2f} mm", "<= 5 mm"),
        ("                            p95", f"{pct(e_r, 95):.2f} mm", "<= 15 mm"),
        ("                            max", f"{e_r.max():.2f} mm", ""),
        ("3-D error vs truth at stamp: median", f"{np.median(e_s):.2f} mm", "(includes the world's"),
        ("                             p95", f"{pct(e_s, 95):.2f} mm", " 0.5 ms render lag)"),
        ("VisionCore.process wall: median / p99", f"{np.median(wall):.3f} / {pct(wall, 99):.3f} ms", ""),
        ("VisionCore.process CPU:  median / p99", f"{np.median(cpu):.3f} / {pct(cpu, 99):.3f} ms", ""),
        ("CPU share of one core at 60 Hz", f"{100 * cpu.mean() * 60 / 1e3:.1f} %", ""),
        ("world step + render per frame set", f"{1e3 * statistics.median(st.render_s):.2f} ms", "(the world's)"),
    ]
    print(f"\nvision accuracy, seed {args.seed}, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    for name, value, target in rows:
        print(f"  {name:40s} {value:>26s}  {target}")
    c = st.counters  # type: ignore[attr-defined]
    print(f"  counters: seen {c.seen}, not seen {c.not_seen}, window searches {c.window_searches} "
          f"(fell back to the whole image {c.window_fallbacks}), whole-image searches {c.full_searches}, "
          f"single view {c.single_view}, gate rejections {c.gate_rejections}, outliers dropped "
          f"{dict(c.outliers_dropped)}")
    if args.png and str(args.png):
        plot(args, st, e_r, e_s, wall)


def plot(args: argparse.Namespace, st: Stats, e_r: np.ndarray, e_s: np.ndarray, wall: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    bins = np.linspace(0, max(15.0, pct(list(e_s), 99.5)), 60)
    ax[0].hist(e_r, bins, alpha=0.7, label="vs rendered ball")
    ax[0].hist(e_s, bins, alpha=0.5, label="vs truth at stamp")
    ax[0].axvline(np.median(e_r), color="C0", ls="--")
    ax[0].set(xlabel="3-D error [mm]", ylabel="frame sets", title=f"error, {args.width}x{args.height}")
    ax[0].legend()
    ax[1].scatter(st.dist_m, e_r, s=3, alpha=0.4)
    ax[1].set(xlabel="distance to the nearer camera [m]", ylabel="3-D error vs rendered [mm]",
              title="error vs distance")
    ax[2].hist(wall, 60)
    ax[2].set(xlabel="VisionCore.process [ms]", ylabel="frame sets", title="time per frame set")
    fig.tight_layout()
    args.png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.png, dpi=110)
    print(f"  plot: {args.png}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = CameraConfig()
    p.add_argument("--balls", type=int, default=50)
    p.add_argument("--width", type=int, default=defaults.width)
    p.add_argument("--height", type=int, default=defaults.height)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--parked-sets", type=int, default=6, help="frame sets with the ball parked after each serve")
    p.add_argument("--posture-sets", type=int, default=200, help="frame sets of random arm postures, no ball")
    p.add_argument("--fovy", type=float, default=None, help="what-if: override the vision cameras' fovy [deg]")
    p.add_argument("--no-track", action="store_true", help="search the whole image in every frame")
    p.add_argument("--tessellation", type=int, nargs=2, metavar=("SLICES", "STACKS"),
                   help="the cameras' tessellation of curved geoms (sim_bridge.camera_tessellation; default: "
                        "the scene's)")
    p.add_argument("--plain-floor", action="store_true",
                   help="the floor untextured in the cameras' pictures (sim_bridge.camera_plain_floor)")
    p.add_argument("--png", default="out/vision_accuracy.png", help="plot file; '' for none")
    args = p.parse_args(argv)
    args.png = Path(args.png) if args.png else None
    configure_opencv(1)  # as the vision node does
    report(args, run(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
