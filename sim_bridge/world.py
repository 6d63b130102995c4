"""SimWorld: the simulated table tennis world as a pure core (no Zenoh, no threads, no wall clock).

It owns simulation time. Each `step(tau)` advances one control period (2 ms by default, several 0.5 ms
physics steps), applies the joint torques (clamped to the actuators' limits), feeds the referee with the
ball's contacts after every physics step, and renders every camera whenever a 1/60 s frame time falls in
the period. Everything it reports carries the simulation time in integer nanoseconds.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import mujoco
import numpy as np

from interfaces.messages import CONTROL_PERIOD_NS, ArmState, BallTruth, CameraCalibration, CameraFrame, Outcome
from sim_bridge.launcher import DEFAULT_SCENE, Aim, BallState, Launcher, LauncherConfig, set_ball_aerodynamics
from sim_bridge.referee import Referee

ARM_JOINTS = tuple(f"wam_j{i}" for i in range(1, 8))
ARM_COLLISION_GEOMS = frozenset({"wam_upper_arm", "wam_forearm", "wam_wrist"})
#: The RL group's default rest posture "RIGHT" (docs/reference.md 1.6): racket on the forehand side, at
#: table height behind the robot's end line.
Q_COMFORT = (1.0, -0.2, -0.1, 1.8, -1.57, 0.1, 0.3)
#: Where the ball waits between serves: on the floor far behind the launcher, outside every camera view.
P_BALL_PARKED_W = (0.0, 5.5, -0.74)
#: The floor's colour without its texture (CameraConfig.plain_floor): rendered, as bright as the checker's mean.
PLAIN_FLOOR_RGB = (0.302, 0.302, 0.323)
#: How long the ball stays in flight after the referee's decision before it is collected [ns].
COLLECT_AFTER_NS = 300_000_000


@dataclass(frozen=True)
class CameraConfig:
    """The vision cameras rendered offscreen."""

    names: tuple[str, ...] = ("cam_left", "cam_right")
    width: int = 640  #: [px]
    height: int = 480  #: [px]
    fps: int = 60  #: frames per second of simulated time
    #: (slices, stacks) of the curved geoms (ball, capsules, cylinders) in the cameras' own model copy
    #: (MuJoCo's vis.quality.numslices / numstacks); None: the scene's (MuJoCo's 28 / 16). Fewer triangles
    #: make a frame set cheaper to rasterise; benchmarks/vision_accuracy.py checks what vision loses.
    tessellation: tuple[int, int] | None = None
    #: The floor in one flat shade (PLAIN_FLOOR_RGB, the checker's rendered mean) instead of its checker
    #: texture, in the cameras' copy only: the software rasteriser's texture sampling was about a quarter of a
    #: frame set's CPU; benchmarks/vision_accuracy.py checks what vision loses.
    plain_floor: bool = False


@dataclass(frozen=True)
class WorldConfig:
    scene_path: Path = DEFAULT_SCENE
    control_period_ns: int = CONTROL_PERIOD_NS  #: one `step` [ns]; a whole number of physics steps
    magnus: bool = True  #: Magnus lift from spin on the ball (model README step 15)
    render: bool = True  #: render the vision cameras at `cameras.fps`
    #: Return a FrameSnapshot per frame set instead of rendering inside `step`, for a caller that renders
    #: in another thread (MuJoCo releases the GIL while it renders) so the control loop never stalls.
    defer_rendering: bool = False
    cameras: CameraConfig = field(default_factory=CameraConfig)
    launcher: LauncherConfig = field(default_factory=LauncherConfig)
    q_initial: tuple[float, ...] = Q_COMFORT  #: arm posture at reset [rad]
    referee_timeout_ns: int = 4_000_000_000  #: a ball still undecided after this is judged [ns]


@dataclass(frozen=True)
class FrameSnapshot:
    """What a frame set shows: the generalised positions at its capture time, to render later."""

    seq: int  #: frame number, the same for all cameras of one frame set
    stamp_ns: int  #: capture time
    qpos: np.ndarray
    p_WB: np.ndarray  #: the ball's centre at the capture time [m], W (ground truth)


@dataclass(frozen=True)
class StepResult:
    outcomes: list[Outcome]
    frames: list[CameraFrame]  #: rendered frame sets (WorldConfig.render without defer_rendering)
    snapshots: list[FrameSnapshot] = field(default_factory=list)  #: frame sets to render (defer_rendering)


def camera_model(model: mujoco.MjModel, cameras: CameraConfig) -> mujoco.MjModel:
    """A copy of `model` for rendering `cameras` only: its offscreen buffer is the cameras' size (the scene's
    1280x720 is for videos, and the software rasteriser clears the whole buffer for every image: same
    pixels, less work), its curved geoms have `cameras.tessellation` and, with `cameras.plain_floor`, the
    floor is untextured. `model` itself stays as it is. (Before the GL context: MuJoCo takes the materials'
    textures in when the context is made.)"""
    own = copy.copy(model)  # a deep copy (mj_copyModel): the world's model is never touched
    own.vis.global_.offwidth, own.vis.global_.offheight = cameras.width, cameras.height
    if cameras.tessellation is not None:
        own.vis.quality.numslices, own.vis.quality.numstacks = cameras.tessellation
    if cameras.plain_floor:
        floor_mat = own.geom_matid[own.geom("floor").id]
        if floor_mat >= 0:
            own.mat_texid[floor_mat] = -1
            own.mat_rgba[floor_mat, :3] = PLAIN_FLOOR_RGB
    return own


class CameraRenderer:
    """Renders the vision cameras of a snapshot with its own model copy (`camera_model`), MjData and GL
    context, so it can run in its own thread.

    MuJoCo's GL calls as mujoco.Renderer makes them (the same pixels), without its per-image extras: the
    pixels are read into one buffer kept for every image and flipped (GL's rows run bottom-up) in the
    copy that makes the frame's bytes, not in a copy of their own; the cameras are looked up once."""

    def __init__(self, model: mujoco.MjModel, cameras: CameraConfig) -> None:
        from mujoco import gl_context

        self.model = camera_model(model, cameras)
        self.cameras = cameras
        self.data = mujoco.MjData(self.model)
        self._gl: Any = gl_context.GLContext(cameras.width, cameras.height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._scene = mujoco.MjvScene(self.model, maxgeom=10000)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, cameras.width, cameras.height)
        self._pixels = np.empty((cameras.height, cameras.width, 3), dtype=np.uint8)
        self._cameras: list[tuple[str, mujoco.MjvCamera]] = []
        for name in cameras.names:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = self.model.camera(name).id
            self._cameras.append((name, cam))

    def render(self, snapshot: FrameSnapshot) -> list[CameraFrame]:
        """One rgb8 CameraFrame per camera, as the bus carries it (`frame.image()` is a view of its pixels)."""
        return list(self.render_each(snapshot))

    def render_each(self, snapshot: FrameSnapshot) -> Iterator[CameraFrame]:
        """render(), each frame handed out as soon as it is rendered: sim_bridge publishes a camera's frame
        while the next camera renders, so that vision detects in it meanwhile."""
        m, d = self.model, self.data
        d.qpos[:] = snapshot.qpos
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        height, width = self._pixels.shape[:2]
        for name, cam in self._cameras:
            self._gl.make_current()  # again after each hand-out: the caller may have used another context
            mujoco.mjv_updateScene(m, d, self._option, None, cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
            mujoco.mjr_render(self._rect, self._scene, self._context)
            mujoco.mjr_readPixels(self._pixels, None, self._rect, self._context)
            yield CameraFrame(stamp_ns=snapshot.stamp_ns, camera=name, seq=snapshot.seq, width=width,
                              height=height, encoding="rgb8", data=self._pixels[::-1].tobytes())

    def close(self) -> None:
        if self._gl is not None:
            with self._gl.as_current():
                self._context.free()
            self._gl.free()
            self._gl = None


class SceneFileError(ValueError):
    """A scene file (scene.xml, or the wam7.xml it includes) that is missing or not the world; names the file."""


def _index(addresses) -> slice | np.ndarray:
    """Addresses into qpos or qvel as a slice when they are consecutive (a slice is several times cheaper to
    read and write at 500 Hz than fancy indexing), else as an index array."""
    a = np.array(list(addresses))
    return slice(int(a[0]), int(a[-1]) + 1) if np.array_equal(a, np.arange(a[0], a[0] + a.size)) else a


def _compile_scene(path: Path) -> mujoco.MjModel:
    """The scene's MuJoCo model, or SceneFileError naming the file."""
    if not path.is_file():
        raise SceneFileError(f"scene file not found: {path}")
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
        for name in ("launcher", "ball", "table"):  # what the world and the launcher look up by name
            model.body(name)
        model.joint("ball_free")
        for joint in ARM_JOINTS:
            model.joint(joint)
    except (ValueError, KeyError) as exc:  # MuJoCo's parse and compile errors, and missing names
        message = " ".join(str(exc).split())  # one line
        if "Include error" in message:  # name the included file, which MuJoCo does not
            included = [path.parent / str(e.get("file")) for e in ElementTree.parse(path).iter("include")]
            message = f"in the file it includes ({', '.join(map(str, included))}): {message}"
        raise SceneFileError(f"{path}: not a usable scene (MJCF): {message}") from exc
    return model


@functools.lru_cache(maxsize=8)
def _checked_scene(path: str, _mtime_ns: int, _size: int) -> None:
    _compile_scene(Path(path))


def check_scene_file(path: str | Path) -> None:
    """Compile the scene once per file version, for a config's validation: SceneFileError naming the file.
    (An edited wam7.xml that the scene includes is seen through the scene's error.)"""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        raise SceneFileError(f"scene file not found: {path}") from None
    _checked_scene(str(path), st.st_mtime_ns, st.st_size)


def load_scene(config: WorldConfig) -> mujoco.MjModel:
    """The scene as the world shows it (the launcher where the config puts it), also for replaying a
    recording into pictures that match what the simulation saw."""
    model = _compile_scene(Path(config.scene_path))
    model.body("launcher").pos[:] = config.launcher.p_mouth_W
    return model


def make_launcher(config: WorldConfig, seed: int) -> Launcher:
    """The launcher of a world built from `config` and `seed`: the one SimWorld draws from, and the one
    sim_bridge's draw process builds for itself, so that both draw the same serves."""
    return Launcher(config.scene_path, config.launcher, np.random.default_rng(seed), config.magnus)


class SimWorld:
    """The MuJoCo world with arm, ball, launcher, referee and cameras."""

    def __init__(self, config: WorldConfig, seed: int) -> None:
        self.config = config
        self.model = load_scene(config)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._physics_step_ns = round(m.opt.timestep * 1e9)
        if config.control_period_ns % self._physics_step_ns:
            raise ValueError(f"control period {config.control_period_ns} ns is not a multiple of the physics "
                             f"step {self._physics_step_ns} ns")
        self._substeps = config.control_period_ns // self._physics_step_ns
        set_ball_aerodynamics(m, config.magnus)
        self._arm_qpos = _index(m.joint(j).qposadr[0] for j in ARM_JOINTS)
        self._arm_dof = _index(m.joint(j).dofadr[0] for j in ARM_JOINTS)
        ball = m.joint("ball_free")
        self._ball_qpos, self._ball_dof = int(ball.qposadr[0]), int(ball.dofadr[0])
        self._ball_geom = m.geom("ball").id
        self.tau_max = m.actuator_ctrlrange[:, 1].copy()
        self._geom_names = [m.geom(i).name for i in range(m.ngeom)]
        self._seed = seed
        self.referee = Referee(config.referee_timeout_ns, ARM_COLLISION_GEOMS)
        for name in config.cameras.names:
            if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name) < 0:
                raise ValueError(f"scene has no camera named {name!r}")
        self._renderer: mujoco.Renderer | None = None  # on-demand views of the current state
        self._cameras: CameraRenderer | None = None  # the vision cameras' frame sets
        self.reset()

    # ---- state ---------------------------------------------------------------------------------------
    @property
    def time_ns(self) -> int:
        return self._steps * self._physics_step_ns

    def reset(self, q: np.ndarray | None = None) -> None:
        """Time back to zero, arm at `q` (default: the configured posture) at rest, ball parked."""
        mujoco.mj_resetData(self.model, self.data)
        self._steps = 0
        self._ball_id = 0
        self._in_play = False
        self._collect_at_ns: int | None = None
        self._tau_applied = np.zeros(7)
        self._pending_outcomes: list[Outcome] = []  # decided outside a step (a serve ended the last ball)
        self._next_frame = 0
        self.data.qpos[self._arm_qpos] = self.config.q_initial if q is None else q
        self._park_ball()
        mujoco.mj_forward(self.model, self.data)

    @property
    def ticks(self) -> int:
        """Control periods stepped since the reset: the seq of the next ArmState."""
        return self._steps // self._substeps

    @functools.cached_property
    def launcher(self) -> Launcher:
        """The world's launcher (make_launcher), built when first used: sim_bridge draws in a process of its own
        (the same launcher, built there), so its world never needs one."""
        return make_launcher(self.config, self._seed)

    def arm_state(self, epoch: int = 0) -> ArmState:
        """The arm's state now, as sim_bridge publishes it for control tick `ticks`; `epoch`: ArmState.epoch,
        the id of this run of the world (its node picks it at start)."""
        return ArmState(*self.arm_state_values(epoch))

    def arm_state_values(self, epoch: int = 0) -> tuple[int, int, np.ndarray, np.ndarray, np.ndarray, int]:
        """`arm_state`'s field values in field order (stamp_ns, seq, q [rad], qd [rad/s], tau_applied [N m],
        epoch): what sim_bridge packs for the bus every tick without building the message (FlatCodec)."""
        d = self.data
        return (self.time_ns, self.ticks, d.qpos[self._arm_qpos].copy(), d.qvel[self._arm_dof].copy(),
                self._tau_applied.copy(), epoch)

    def ball_truth(self) -> BallTruth:
        return BallTruth(*self.ball_truth_values())

    def ball_truth_values(self) -> tuple[int, int, np.ndarray, np.ndarray, np.ndarray, bool]:
        """`ball_truth`'s field values in field order (stamp_ns, ball_id, p_WB [m], v_WB [m/s], w_WB [rad/s],
        in_play), packed for the bus every tick like `arm_state_values`."""
        d = self.data
        p = d.qpos[self._ball_qpos:self._ball_qpos + 3].copy()
        v = d.qvel[self._ball_dof:self._ball_dof + 3].copy()
        # a free joint's angular velocity is in the ball's own frame: turned into W by the ball's orientation
        # (the frames part once a bounce has tilted the spin axis, e.g. a ball served with sidespin)
        w = np.zeros(3)
        mujoco.mju_rotVecQuat(w, d.qvel[self._ball_dof + 3:self._ball_dof + 6],
                              d.qpos[self._ball_qpos + 3:self._ball_qpos + 7])
        return self.time_ns, self._ball_id, p, v, w, self._in_play

    # ---- serving -------------------------------------------------------------------------------------
    def serve(self, state: BallState | None = None, ball_id: int | None = None,
              aim: Aim | None = None) -> tuple[int, Aim | None]:
        """Put a new ball in play: `state`, or a draw of the launcher protocol. Returns its id and aim.

        `ball_id` defaults to one more than the last ball's (a ServeCommand names its own). `aim`: what
        `state` was drawn for, when the caller drew it from `self.launcher` itself (ahead of time)."""
        if state is None:
            state, aim = self.launcher.draw()
        self._ball_id = self._ball_id + 1 if ball_id is None else ball_id
        self._set_ball(state.p_WB, state.v_WB, state.w_WB)
        self._in_play = True
        self._collect_at_ns = None
        ended = self.referee.start(self._ball_id, self.time_ns)
        if ended is not None:
            self._pending_outcomes.append(ended)
        mujoco.mj_forward(self.model, self.data)
        return self._ball_id, aim

    def _set_ball(self, p, v, w) -> None:
        d = self.data
        d.qpos[self._ball_qpos:self._ball_qpos + 3] = p
        d.qpos[self._ball_qpos + 3:self._ball_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
        d.qvel[self._ball_dof:self._ball_dof + 3] = v
        d.qvel[self._ball_dof + 3:self._ball_dof + 6] = w

    def _park_ball(self) -> None:
        self._set_ball(P_BALL_PARKED_W, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    # ---- stepping ------------------------------------------------------------------------------------
    def step(self, tau: np.ndarray | None) -> StepResult:
        """Apply joint torques `tau` [N m] (clamped to the actuator limits) for one control period.

        `tau = None` engages the arm's brakes instead: the joints stay where they are, as a real WAM's do
        while its safety module idles it (nothing is commanding it).
        """
        braked = tau is None
        if braked:
            self._tau_applied = np.zeros(7)
            q_braked = self.data.qpos[self._arm_qpos].copy()
        else:
            tau = np.asarray(tau, dtype=float)
            if tau.shape != (7,) or not np.isfinite(tau).all():
                raise ValueError(f"tau must be 7 finite torques [N m] or None (brakes), got {tau!r}")
            # np.clip's values at a few times the cost (500 Hz: its wrappers were a tenth of a step's time)
            self._tau_applied = np.minimum(np.maximum(tau, -self.tau_max), self.tau_max)
        self.data.ctrl[:] = self._tau_applied
        outcomes, self._pending_outcomes = self._pending_outcomes, []
        frames: list[CameraFrame] = []
        snapshots: list[FrameSnapshot] = []
        for _ in range(self._substeps):
            if braked:
                self.data.qpos[self._arm_qpos] = q_braked
                self.data.qvel[self._arm_dof] = 0.0
            mujoco.mj_step(self.model, self.data)
            self._steps += 1
            if self._in_play or self.referee.active:
                outcome = self.referee.update(self.time_ns, *self._ball_pv(), self.ball_contacts())
                if outcome is not None:
                    outcomes.append(outcome)
                    self._in_play = False
                    self._collect_at_ns = self.time_ns + COLLECT_AFTER_NS
            if self._collect_at_ns is not None and self.time_ns >= self._collect_at_ns:
                self._collect_at_ns = None
                self._park_ball()
            if self.config.render and self.time_ns >= self._frame_time_ns(self._next_frame):
                qpos = self.data.qpos.copy()
                snapshot = FrameSnapshot(self._next_frame, self.time_ns, qpos,
                                         qpos[self._ball_qpos:self._ball_qpos + 3].copy())
                self._next_frame += 1
                if self.config.defer_rendering:
                    snapshots.append(snapshot)
                else:
                    frames.extend(self._camera_renderer().render(snapshot))
        if braked:  # held through the whole period: no sag from the last substep's gravity, no velocity
            self.data.qpos[self._arm_qpos] = q_braked
            self.data.qvel[self._arm_dof] = 0.0
        return StepResult(outcomes, frames, snapshots)

    def _ball_pv(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        return d.qpos[self._ball_qpos:self._ball_qpos + 3], d.qvel[self._ball_dof:self._ball_dof + 3]

    def ball_contacts(self) -> frozenset[str]:
        """Names of the geoms the ball touches now."""
        d = self.data
        names = set()
        for i in range(d.ncon):
            c = d.contact[i]
            if c.geom1 == self._ball_geom:
                names.add(self._geom_names[c.geom2])
            elif c.geom2 == self._ball_geom:
                names.add(self._geom_names[c.geom1])
        return frozenset(names)

    # ---- cameras -------------------------------------------------------------------------------------
    def _frame_time_ns(self, k: int) -> int:
        """Nominal capture time of frame k: k / fps seconds, rounded up to whole nanoseconds."""
        return -(-k * 1_000_000_000 // self.config.cameras.fps)

    def _camera_renderer(self) -> CameraRenderer:
        if self._cameras is None:
            self._cameras = CameraRenderer(self.model, self.config.cameras)
        return self._cameras

    def render(self, camera: str, width: int | None = None, height: int | None = None) -> np.ndarray:
        """RGB image (height, width, 3) of the current state seen by `camera`."""
        cams = self.config.cameras
        width, height = width or cams.width, height or cams.height
        r = self._renderer
        if r is None or (r.width, r.height) != (width, height):
            if r is not None:
                r.close()
            r = self._renderer = mujoco.Renderer(self.model, height, width)
        # the poses in data are those before the last integration step: bring them to the present state
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        r.update_scene(self.data, camera=camera)
        return r.render()

    def calibration(self, camera: str) -> CameraCalibration:
        """Intrinsics and extrinsics of `camera` at the configured resolution, OpenCV conventions, zero
        distortion; stamped with the current sim time."""
        m, d = self.model, self.data
        cam = m.camera(camera)
        w, h = self.config.cameras.width, self.config.cameras.height
        f = 0.5 * h / np.tan(0.5 * np.deg2rad(cam.fovy[0]))
        # MuJoCo's image plane spans [0, w] x [0, h]; OpenCV puts pixel centres on integers.
        K = np.array([[f, 0.0, 0.5 * w - 0.5], [0.0, f, 0.5 * h - 0.5], [0.0, 0.0, 1.0]])
        R_WC = d.cam_xmat[cam.id].reshape(3, 3)  # MuJoCo camera axes: x right, y up, z backward
        R_CW = np.diag([1.0, -1.0, -1.0]) @ R_WC.T
        t_CW = -R_CW @ d.cam_xpos[cam.id]
        return CameraCalibration(stamp_ns=self.time_ns, camera=camera, width=w, height=h, K=K, dist=np.zeros(5),
                                 R_CW=R_CW, t_CW=t_CW)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._cameras is not None:
            self._cameras.close()
            self._cameras = None
