"""`tt view`: a recording of the bus (an MCAP file) as a Rerun recording (.rrd), to look at in a 3-D viewer.

    tt view RECORDING.mcap [--out FILE.rrd] [--rate-hz 100] [--config configs/sim.toml] [--spawn]

A recording holds one MCAP channel per Zenoh key (topic = the key), `message_encoding = "msgpack"`, the
exact bus payloads, `log_time` = wall receive time [ns] and `publish_time` = the message's `stamp_ns`.
The .rrd has one timeline, `sim_time`: the messages' `stamp_ns` (the time of what they describe), so the
ball, the arm and the planner's answers line up however late they arrived. What goes into it:

- the static scene, from the same MJCF that MuJoCo simulates (`sim_bridge.world.load_scene`): every geom
  of the bodies fixed to the world (table, lines, legs, net, posts, launcher, floor) as its primitive;
- the ball's truth (`tt/sim/ball/truth`, while in play) as a point and a trail of the current ball's
  flight, vision's estimate (`tt/vision/ball`, when seen), the planner's virtual hitting point and goal
  bounce point (`tt/planner/status`), its stage changes and the referee's outcomes (`tt/sim/outcome`)
  as text log entries, and each outcome's landing point;
- the arm from `tt/sim/wam/state` (or, without it, the measured q of `tt/wam/state`): the seven joint
  angles as plots (beside the driver's q_desired from `tt/wam/state` when that was recorded), and in 3-D
  its links as their MJCF primitives posed by forward kinematics of the project's Pinocchio model (the
  one the planner and the driver use), the joint origins as a line strip, and the racket's pose (site
  `racket`: origin at the face centre, blue axis = face normal) with a trail.

The arm and ball streams come at 500 Hz; the viewer gets them thinned to `--rate-hz` of sim time
(default 100 Hz: the first message of every 10 ms), which keeps the file small and the viewer fluid and
still shows a 10 m/s ball every 10 cm. The event streams (vision, planner, outcomes) are kept whole.

Why Rerun: it writes the file from Python with 3-D primitives, timelines and plots, and its viewer (native,
or the web viewer bundled in the wheel) opens it offline; Foxglove's viewer is a hosted web app.
"""

from __future__ import annotations

import argparse
import struct
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from interfaces import keys
from interfaces.codec import DecodeError
from interfaces.messages import ArmState, BallObservation, BallTruth, Outcome, PlannerStatus, WamState

if TYPE_CHECKING:
    import mujoco
    import rerun as rr

    from services.arm_model import ArmModel
    from sim_bridge.world import WorldConfig

APP_ID = "tt_stack"
TIMELINE = "sim_time"
DEFAULT_RATE_HZ = 100.0
#: The ball's trail is the current ball's flight, at most this long [s] of sim time.
BALL_TRAIL_S = 3.0
#: The racket's trail: the last this many seconds [s].
RACKET_TRAIL_S = 0.6
#: Keys read from a recording; every other channel is skipped without being decoded.
TOPICS = (keys.SIM_WAM_STATE, keys.WAM_STATE, keys.SIM_BALL_TRUTH, keys.VISION_BALL, keys.PLANNER_STATUS,
          keys.SIM_OUTCOME)
#: Geoms of these MJCF groups and above are not drawn (group 5: the arm's 1 mm fluid-drag proxies).
HIDDEN_GEOM_GROUP = 3
#: The 3-D view's eye [m], W: behind the robot's forehand side, above the table, looking at the robot's half.
EYE_W = (1.8, -4.0, 1.3)
LOOK_AT_W = (0.0, -0.9, 0.0)
#: Progress is printed at most this often [s] of wall time.
PROGRESS_PERIOD_S = 2.0
MISSING = "tt view needs the package {package}: pip install -e '.[viewer]' (or pip install {package})"

# colours, RGBA 0-255
BALL_RGBA = (255, 115, 0, 255)
ESTIMATE_RGBA = (40, 160, 255, 255)
HIT_RGBA = (40, 220, 90, 255)
GOAL_RGBA = (240, 240, 40, 255)
LANDING_RGBA = (230, 40, 200, 255)
SKELETON_RGBA = (255, 210, 60, 255)
RACKET_TRAIL_RGBA = (220, 60, 60, 255)


@dataclass
class Summary:
    """What a conversion read and wrote, for the report line and the tests."""

    messages: int = 0  #: messages read on the keys of TOPICS
    kept: dict[str, int] = field(default_factory=dict)  #: key -> messages that went into the .rrd
    thinned: dict[str, int] = field(default_factory=dict)  #: key -> messages left out by the rate limit
    undecodable: int = 0  #: messages that did not decode (or not msgpack)
    t_first_ns: int | None = None  #: sim time span [ns]
    t_last_ns: int | None = None
    truncated: str = ""  #: why reading stopped early, if it did

    def note(self, key: str, kept: bool) -> None:
        counts = self.kept if kept else self.thinned
        counts[key] = counts.get(key, 0) + 1


class Thinner:
    """Keeps the first message of every period of sim time, so the arm and the ball stay on the same ticks."""

    def __init__(self, rate_hz: float) -> None:
        self.period_ns = round(1e9 / rate_hz) if rate_hz > 0 else 0
        self._bucket: int | None = None

    def keep(self, stamp_ns: int) -> bool:
        if self.period_ns == 0:
            return True
        bucket = stamp_ns // self.period_ns
        if bucket == self._bucket:
            return False
        self._bucket = bucket
        return True


class Trail:
    """The last `span_ns` of positions [m], as a line strip."""

    def __init__(self, span_ns: int) -> None:
        self.span_ns = span_ns
        self._points: deque[tuple[int, np.ndarray]] = deque()

    def add(self, stamp_ns: int, p: np.ndarray) -> np.ndarray:
        self._points.append((stamp_ns, np.asarray(p, dtype=np.float32)))
        while self._points and self._points[0][0] < stamp_ns - self.span_ns:
            self._points.popleft()
        return np.array([p for _, p in self._points])

    def clear(self) -> None:
        self._points.clear()


def _sim_time(rec: rr.RecordingStream, stamp_ns: int) -> None:
    rec.set_time(TIMELINE, duration=np.timedelta64(stamp_ns, "ns"))


# ---- the scene from the MJCF --------------------------------------------------------------------------------


def _geom_rgba(model: mujoco.MjModel, g: int) -> tuple[int, int, int, int]:
    """The colour MuJoCo draws geom `g` with: its material's (a texture's mean colour) unless rgba is set."""
    rgba = np.array(model.geom_rgba[g], dtype=float)
    mat = int(model.geom_matid[g])
    if mat >= 0 and np.allclose(rgba, (0.5, 0.5, 0.5, 1.0)):  # MuJoCo's default rgba: the material decides
        rgba = np.array(model.mat_rgba[mat], dtype=float)
        tex = int(np.max(model.mat_texid[mat]))
        if tex >= 0:  # a textured material (the floor's checker): its mean colour
            adr, n = int(model.tex_adr[tex]), int(model.tex_width[tex] * model.tex_height[tex])
            channels = int(model.tex_nchannel[tex])
            texels = np.asarray(model.tex_data[adr:adr + n * channels], dtype=float).reshape(n, channels)
            rgba[:3] *= texels[:, :3].mean(axis=0) / 255.0
    return tuple(int(round(255 * c)) for c in np.clip(rgba, 0.0, 1.0))  # type: ignore[return-value]


def _log_geom(rec: rr.RecordingStream, model: mujoco.MjModel, g: int, path: str) -> bool:
    """Geom `g` as a static primitive at `path`, placed in its body's frame; False for a kind not drawn."""
    import mujoco
    import rerun as rr

    kind, size, color = int(model.geom_type[g]), model.geom_size[g], _geom_rgba(model, g)
    t = mujoco.mjtGeom
    if kind == t.mjGEOM_BOX:
        shape = rr.Boxes3D(half_sizes=[size], colors=[color], fill_mode="solid")
    elif kind == t.mjGEOM_PLANE:  # size 0 means infinite: draw 6 m
        half = [size[0] or 6.0, size[1] or 6.0, 0.0005]
        shape = rr.Boxes3D(centers=[[0.0, 0.0, -0.0005]], half_sizes=[half], colors=[color], fill_mode="solid")
    elif kind == t.mjGEOM_CYLINDER:  # radius, half length along z
        shape = rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color], fill_mode="solid")
    elif kind == t.mjGEOM_CAPSULE:  # Rerun's capsule starts at its origin and runs along +z
        shape = rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[[0.0, 0.0, -size[1]]],
                              colors=[color], fill_mode="solid")
    elif kind == t.mjGEOM_SPHERE:
        shape = rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[color], fill_mode="solid")
    elif kind == t.mjGEOM_ELLIPSOID:
        shape = rr.Ellipsoids3D(half_sizes=[size], colors=[color], fill_mode="solid")
    else:
        return False
    w, x, y, z = model.geom_quat[g]
    rec.log(path, rr.Transform3D(translation=model.geom_pos[g], quaternion=rr.Quaternion(xyzw=[x, y, z, w])),
            shape, static=True)
    return True


def _geom_name(model: mujoco.MjModel, g: int) -> str:
    return model.geom(g).name or f"geom_{g}"


def _body_geoms(model: mujoco.MjModel, body: int) -> list[int]:
    return [g for g in range(model.ngeom)
            if int(model.geom_bodyid[g]) == body and int(model.geom_group[g]) < HIDDEN_GEOM_GROUP]


def log_scene(rec: rr.RecordingStream, model: mujoco.MjModel, arm_bodies: set[str]) -> None:
    """Every geom of the bodies welded to the world, except the arm's (posed per sample), as static primitives."""
    import mujoco
    import rerun as rr

    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for body in range(model.nbody):
        name = model.body(body).name or "world"
        if int(model.body_weldid[body]) != 0 or name in arm_bodies:
            continue  # moves (the ball) or is the arm
        path = f"world/scene/{name}"
        w, x, y, z = data.xquat[body]
        rec.log(path, rr.Transform3D(translation=data.xpos[body], quaternion=rr.Quaternion(xyzw=[x, y, z, w])),
                static=True)
        for g in _body_geoms(model, body):
            _log_geom(rec, model, g, f"{path}/{_geom_name(model, g)}")


# ---- the arm ------------------------------------------------------------------------------------------------


class ArmDrawer:
    """Poses the arm's links from joint angles with the Pinocchio model, and logs them, the skeleton and the racket."""

    def __init__(self, arm: ArmModel, scene: mujoco.MjModel) -> None:
        import mujoco
        import pinocchio as pin

        self.arm = arm
        self.data = arm.new_data()
        model = arm.model
        #: MJCF bodies of the arm (wam_base ... racket_body) and their Pinocchio frames; body frames = MuJoCo's
        self.bodies = {f.name: i for i, f in enumerate(model.frames) if f.type == pin.FrameType.BODY
                       and mujoco.mj_name2id(scene, mujoco.mjtObj.mjOBJ_BODY, f.name) >= 0}
        base = model.frames[self.bodies["wam_base"]] if "wam_base" in self.bodies else None
        self.p_W_base = np.zeros(3) if base is None else base.placement.translation.copy()
        self.racket_trail = Trail(round(RACKET_TRAIL_S * 1e9))

    def log_links(self, rec: rr.RecordingStream, scene: mujoco.MjModel) -> None:
        """The links' geoms as static primitives under their body's entity, whose pose log() moves."""
        import rerun as rr

        for name in self.bodies:
            body = scene.body(name).id
            for g in _body_geoms(scene, body):
                _log_geom(rec, scene, g, f"world/arm/{name}/{_geom_name(scene, g)}")
        axes = 0.12  # [m]
        rec.log("world/arm/racket/axes", rr.Arrows3D(vectors=[[axes, 0, 0], [0, axes, 0], [0, 0, axes]],
                                                     colors=[(230, 40, 40), (40, 200, 40), (40, 80, 255)],
                                                     radii=0.004), static=True)

    def log(self, rec: rr.RecordingStream, stamp_ns: int, q: np.ndarray) -> None:
        import pinocchio as pin
        import rerun as rr

        model, data = self.arm.model, self.data
        pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
        for name, frame in self.bodies.items():
            X = data.oMf[frame]
            rec.log(f"world/arm/{name}", rr.Transform3D(translation=X.translation, mat3x3=X.rotation))
        X_WR = data.oMf[self.arm.racket_frame]
        p_WR = X_WR.translation
        joints = [data.oMi[j].translation for j in range(1, model.njoints)]
        rec.log("world/arm/skeleton", rr.LineStrips3D([[self.p_W_base, *joints, p_WR]], radii=0.008,
                                                      colors=[SKELETON_RGBA]),
                rr.Points3D([self.p_W_base, *joints], radii=0.018, colors=[SKELETON_RGBA]))
        rec.log("world/arm/racket", rr.Transform3D(translation=p_WR, mat3x3=X_WR.rotation))
        rec.log("world/arm/racket_trail", rr.LineStrips3D([self.racket_trail.add(stamp_ns, p_WR)], radii=0.004,
                                                          colors=[RACKET_TRAIL_RGBA]))


# ---- reading ------------------------------------------------------------------------------------------------


def _messages(path: Path, summary: Summary) -> Iterator[tuple[str, int, bytes, int]]:
    """(topic, publish_time [ns], data, total messages or 0) of the keys in TOPICS, in receive order."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, make_reader

    with path.open("rb") as f:
        reader = make_reader(f)
        try:
            mcap_summary = reader.get_summary()
        except (McapError, ValueError, EOFError):  # no footer: a recorder that did not finish
            mcap_summary = None
        total = 0
        if mcap_summary is not None and mcap_summary.statistics is not None:
            counts = mcap_summary.statistics.channel_message_counts
            total = sum(counts.get(cid, 0) for cid, ch in mcap_summary.channels.items() if ch.topic in TOPICS)
        if mcap_summary is None:
            f.seek(0)
            reader = NonSeekingReader(f)
        try:
            for _, channel, message in reader.iter_messages(topics=list(TOPICS), log_time_order=True):
                if channel.message_encoding != "msgpack":
                    summary.undecodable += 1
                    continue
                yield channel.topic, message.publish_time, message.data, total
        except (McapError, EOFError, struct.error) as e:  # a truncated file: keep what came before
            summary.truncated = f"{type(e).__name__}: {e}"


def _print_progress(done: int, total: int, t_ns: int | None) -> None:
    share = f" ({100 * done / total:.0f} %)" if total else ""
    sim = "" if t_ns is None else f", sim time {t_ns / 1e9:.1f} s"
    print(f"tt view: {done}{f' of {total}' if total else ''} messages{share}{sim}", flush=True)


# ---- the conversion -----------------------------------------------------------------------------------------


def blueprint() -> Any:
    """The 3-D view beside seven joint plots and the event log; the side panels start collapsed."""
    import rerun.blueprint as rrb

    eye = rrb.EyeControls3D(position=EYE_W, look_target=LOOK_AT_W, eye_up=(0.0, 0.0, 1.0))
    plots = [rrb.TimeSeriesView(origin=f"/joints/j{i}", name=f"joint {i} [rad]") for i in range(1, 8)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="world W", eye_controls=eye),
            rrb.Vertical(rrb.Grid(*plots), rrb.TextLogView(origin="/log", name="events"), row_shares=[3, 1]),
            column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE))


def convert(recording: Path, out: Path, *, rate_hz: float = DEFAULT_RATE_HZ, world: WorldConfig | None = None,
            progress: Callable[[int, int, int | None], None] | None = _print_progress) -> Summary:
    """Write the .rrd of `recording` to `out` (see the module docstring for what is in it)."""
    import rerun as rr

    from services.arm_model import load_arm_model
    from sim_bridge.world import WorldConfig, load_scene

    scene = load_scene(world or WorldConfig())
    arm = ArmDrawer(load_arm_model(), scene)
    summary = Summary()
    rec = rr.RecordingStream(APP_ID, recording_id=f"tt-view-{recording.stem}")
    rec.save(out, default_blueprint=blueprint())
    rec.send_recording_name(recording.name)
    log_scene(rec, scene, set(arm.bodies))
    arm.log_links(rec, scene)

    thin_arm, thin_ball, thin_wam = Thinner(rate_hz), Thinner(rate_hz), Thinner(rate_hz)
    ball_trail = Trail(round(BALL_TRAIL_S * 1e9))
    ball_id, ball_shown = None, False
    stage, estimate_shown, hit_shown, goal_shown = None, False, False, False
    # joint plots go in as columns at the end: (stamps [ns], q [rad]) per series
    series: dict[str, tuple[list[int], list[np.ndarray]]] = {"q": ([], []), "q_desired": ([], [])}
    pose_key: str | None = None  # the key whose measured q poses the arm: the first of ArmState, WamState seen
    done, last_print = 0, time.monotonic()

    for topic, _, data, total in _messages(recording, summary):
        summary.messages += 1
        done += 1
        if progress is not None and time.monotonic() - last_print >= PROGRESS_PERIOD_S:
            progress(done, total, summary.t_last_ns)
            last_print = time.monotonic()
        try:
            msg = keys.decode(topic, data)
        except DecodeError:
            summary.undecodable += 1
            continue
        t = msg.stamp_ns
        summary.t_first_ns = t if summary.t_first_ns is None else min(summary.t_first_ns, t)
        summary.t_last_ns = t if summary.t_last_ns is None else max(summary.t_last_ns, t)

        if isinstance(msg, ArmState | WamState):
            if pose_key is None or (pose_key == keys.WAM_STATE and isinstance(msg, ArmState)):
                pose_key = topic  # ArmState wins: the simulated arm's own measurement
            thinner = thin_arm if topic == pose_key else thin_wam
            if not thinner.keep(t):
                summary.note(topic, False)
                continue
            summary.note(topic, True)
            if topic == pose_key:
                series["q"][0].append(t)
                series["q"][1].append(msg.q)
                _sim_time(rec, t)
                arm.log(rec, t, msg.q)
            if isinstance(msg, WamState):
                series["q_desired"][0].append(t)
                series["q_desired"][1].append(msg.q_desired)
        elif isinstance(msg, BallTruth):
            if not thin_ball.keep(t):
                summary.note(topic, False)
                continue
            summary.note(topic, True)
            _sim_time(rec, t)
            if msg.ball_id != ball_id:
                ball_id = msg.ball_id
                ball_trail.clear()
            if msg.in_play:
                rec.log("world/ball/truth", rr.Points3D([msg.p_WB], radii=0.02, colors=[BALL_RGBA],
                                                        labels=[f"ball {msg.ball_id}"], show_labels=False))
                rec.log("world/ball/trail", rr.LineStrips3D([ball_trail.add(t, msg.p_WB)], radii=0.005,
                                                            colors=[BALL_RGBA]))
                ball_shown = True
            elif ball_shown:  # decided: the ball goes, its trail stays until the next serve
                rec.log("world/ball/truth", rr.Clear(recursive=False))
                ball_shown = False
        elif isinstance(msg, BallObservation):
            summary.note(topic, True)
            _sim_time(rec, t)
            if msg.p_WB is not None:
                rec.log("world/ball/estimate", rr.Points3D([msg.p_WB], radii=0.024, colors=[ESTIMATE_RGBA]))
                estimate_shown = True
            elif estimate_shown:
                rec.log("world/ball/estimate", rr.Clear(recursive=False))
                estimate_shown = False
        elif isinstance(msg, PlannerStatus):
            summary.note(topic, True)
            _sim_time(rec, t)
            if msg.p_WH is not None and msg.hit_time_ns is not None:
                label = f"hit at {msg.hit_time_ns / 1e9:.2f} s"  # the stamp's sim time, as the timeline shows it
                rec.log("world/planner/hitting_point", rr.Points3D([msg.p_WH], radii=0.03, colors=[HIT_RGBA],
                                                                   labels=[label]))
                hit_shown = True
            elif hit_shown:
                rec.log("world/planner/hitting_point", rr.Clear(recursive=False))
                hit_shown = False
            if msg.goal_bounce_xy_W is not None:
                p_WG = [msg.goal_bounce_xy_W[0], msg.goal_bounce_xy_W[1], 0.002]
                rec.log("world/planner/goal_bounce", rr.Points3D([p_WG], radii=0.03, colors=[GOAL_RGBA]))
                goal_shown = True
            elif goal_shown:
                rec.log("world/planner/goal_bounce", rr.Clear(recursive=False))
                goal_shown = False
            if msg.stage != stage:
                stage = msg.stage
                rec.log("log/planner", rr.TextLog(f"planner: {msg.stage} ({msg.reason})", level="DEBUG"))
        elif isinstance(msg, Outcome):
            summary.note(topic, True)
            _sim_time(rec, t)
            text = f"ball {msg.ball_id}: {msg.outcome}" + (f" ({msg.detail})" if msg.detail else "")
            rec.log("log/outcome", rr.TextLog(text, level="INFO" if msg.outcome == "returned" else "WARN"))
            if msg.p_WL is not None:
                rec.log("world/outcome/landing", rr.Points3D([msg.p_WL], radii=0.03, colors=[LANDING_RGBA],
                                                             labels=[f"ball {msg.ball_id}: {msg.outcome}"],
                                                             show_labels=False))

    _log_joint_series(rec, series)
    rec.flush()
    rec.disconnect()
    return summary


def _log_joint_series(rec: rr.RecordingStream, series: dict[str, tuple[list[int], list[np.ndarray]]]) -> None:
    """Each joint's q (and q_desired) as a scalar series under joints/j<i>, one column per series."""
    import rerun as rr

    for name, (stamps_ns, qs) in series.items():
        if not stamps_ns:
            continue
        q = np.array(qs)
        times = rr.TimeColumn(TIMELINE, duration=np.array(stamps_ns, dtype="timedelta64[ns]"))
        for i in range(q.shape[1]):
            path = f"joints/j{i + 1}/{name}"
            rec.log(path, rr.SeriesLines(names=name, widths=1.5 if name == "q" else 1.0), static=True)
            rec.send_columns(path, indexes=[times], columns=rr.Scalars.columns(scalars=q[:, i]))


# ---- the command --------------------------------------------------------------------------------------------


def _missing_package() -> str | None:
    """The pip name of the first package tt view needs that is not installed, if any."""
    for module, package in (("rerun", "rerun-sdk"), ("mcap", "mcap")):
        try:
            __import__(module)
        except ImportError:
            return package
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt view", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recording", type=Path, help="an MCAP recording of the bus")
    parser.add_argument("--out", type=Path, help="the .rrd to write (default: the recording's name with .rrd)")
    parser.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ,
                        help="arm and ball samples per second of sim time in the viewer (0: all; default "
                             f"{DEFAULT_RATE_HZ:g})")
    parser.add_argument("--config", type=Path,
                        help="deployment TOML whose sim_bridge table built the recorded world (the "
                             "launcher's place); default: the scene as the MJCF has it")
    parser.add_argument("--spawn", action="store_true", help="open the native Rerun viewer on the result")
    args = parser.parse_args(argv)
    missing = _missing_package()
    if missing is not None:
        print(MISSING.format(package=missing), file=sys.stderr)
        return 2
    if not args.recording.is_file():
        print(f"tt view: no such recording: {args.recording}", file=sys.stderr)
        return 2
    if args.rate_hz < 0:
        parser.error("--rate-hz must be >= 0")
    out = args.out or args.recording.with_suffix(".rrd")
    world = None
    if args.config is not None:
        from runtime.deployment import build, load_deployment
        from sim_bridge.config import SimBridgeConfig

        world = build(load_deployment(args.config), "sim_bridge", SimBridgeConfig.from_toml).world_config()
    from mcap.exceptions import McapError

    started = time.monotonic()
    try:
        summary = convert(args.recording, out, rate_hz=args.rate_hz, world=world)
    except McapError as e:
        print(f"tt view: {args.recording} is not a readable MCAP file: {e}", file=sys.stderr)
        return 2
    span = (0.0 if summary.t_first_ns is None or summary.t_last_ns is None
            else (summary.t_last_ns - summary.t_first_ns) / 1e9)
    kept = ", ".join(f"{k} {n}" for k, n in sorted(summary.kept.items()))
    thinned = sum(summary.thinned.values())
    print(f"tt view: {summary.messages} messages, {span:.1f} s of sim time in {time.monotonic() - started:.1f} s; "
          f"kept {kept or 'nothing'}; {thinned} thinned out (--rate-hz {args.rate_hz:g})"
          + (f"; {summary.undecodable} did not decode" if summary.undecodable else ""))
    if summary.truncated:
        print(f"tt view: the recording ends early ({summary.truncated}); converted what came before it")
    print(f"tt view: wrote {out} ({out.stat().st_size / 1e6:.1f} MB); open it with: rerun {out}")
    if args.spawn:
        subprocess.Popen([sys.executable, "-m", "rerun", str(out)], start_new_session=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
