"""The WAM as Pinocchio sees it, built from the same MJCF file that MuJoCo simulates.

The planner (IK, torque checks) and the driver (inverse dynamics) both need the arm model, also in the
lab where sim_bridge does not run, so they load `wam7.xml` by path through this module instead of
importing sim_bridge. `pin.buildModelFromMJCF` reads the kinematic tree, inertias, armature, damping and
joint ranges, but (Pinocchio 4.1) it ignores the placement of the root body (`wam_base`) in the world,
places sites relative to the joint instead of their body (wrong where a joint has a `pos`), and does not
read the actuators' torque limits. All three are taken here from the same file, so nothing is written
down twice; tests/unit/test_wam_model.py checks the result against MuJoCo.

Beside the model, what its users check a quintic with: `feedforward_torque` and
`quintic_feedforward_torque` (the torque the driver will feed forward, which the planner's and the
driver's torque checks both bound), and `FramePositions` (a frame's position for many postures at
once, for the planner's racket-table check).
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from interfaces.trajectory import eval_quintic

#: Default location of the arm description inside this repository.
DEFAULT_WAM_MJCF = Path(__file__).resolve().parent.parent / "sim_bridge" / "models" / "barrett_wam" / "wam7.xml"

ARM_JOINTS = tuple(f"wam_j{i}" for i in range(1, 8))

#: Joint speed limit [rad/s]. Barrett publishes none; 10 rad/s is what the RL group's optimisers use
#: (docs/reference.md 1.3).
QD_MAX = np.full(7, 10.0)


@dataclass(frozen=True)
class ArmModel:
    """Pinocchio model of the 7-DoF WAM with racket, in the world frame W, plus its limits."""

    model: pin.Model
    q_min: np.ndarray  #: joint position lower limits [rad]
    q_max: np.ndarray  #: joint position upper limits [rad]
    qd_max: np.ndarray  #: joint speed limits [rad/s]
    tau_max: np.ndarray  #: joint torque limits [N m] (the actuators' ctrlrange)
    racket_frame: int  #: frame id of site `racket` (centre of the face, z along the face normal)
    flange_frame: int  #: frame id of site `flange` (DH frame 7)

    def new_data(self) -> pin.Data:
        return self.model.createData()

    def new_pool(self) -> pin.ModelPool:
        """Model copy and scratch for batched algorithms (`feedforward_torque`); build it after any model edit."""
        return pin.ModelPool(self.model, 1)


def _root_placement(root: ET.Element) -> pin.SE3:
    """Pose of body `wam_base` in W, from its MJCF `pos` and `quat` (w, x, y, z)."""
    base = root.find(".//body[@name='wam_base']")
    if base is None:
        raise ValueError("arm MJCF has no body named 'wam_base'")
    return _local_pose(base)


def _local_pose(element: ET.Element) -> pin.SE3:
    """`pos` and `quat` (w, x, y, z) of an MJCF element in its parent body."""
    pos = np.array([float(v) for v in element.get("pos", "0 0 0").split()])
    w, x, y, z = (float(v) for v in element.get("quat", "1 0 0 0").split())
    return pin.SE3(pin.Quaternion(w, x, y, z).normalized().matrix(), pos)


def _fix_site_frames(model: pin.Model, root: ET.Element) -> None:
    """Place every site frame relative to its parent body's frame, as MJCF means it."""
    for body in root.iter("body"):
        for site in body.findall("site"):
            if not model.existFrame(site.get("name"), pin.FrameType.OP_FRAME):
                continue
            body_frame = model.frames[model.getFrameId(body.get("name"), pin.FrameType.BODY)]
            site_frame = model.frames[model.getFrameId(site.get("name"), pin.FrameType.OP_FRAME)]
            site_frame.placement = body_frame.placement * _local_pose(site)


def _torque_limits(root: ET.Element) -> np.ndarray:
    """Torque limit per arm joint [N m] from the `motor` actuators' symmetric ctrlrange."""
    tau_max = np.full(7, np.nan)
    for motor in root.iter("motor"):
        joint = motor.get("joint")
        if joint in ARM_JOINTS:
            lo, hi = (float(v) for v in motor.get("ctrlrange", "").split())
            if lo != -hi:
                raise ValueError(f"actuator {motor.get('name')}: ctrlrange must be symmetric, got {lo} {hi}")
            tau_max[ARM_JOINTS.index(joint)] = hi
    if np.isnan(tau_max).any():
        missing = [j for j, t in zip(ARM_JOINTS, tau_max, strict=True) if np.isnan(t)]
        raise ValueError(f"arm MJCF has no motor with a ctrlrange for {missing}")
    return tau_max


class ModelFileError(ValueError):
    """An arm model file that is missing or cannot be read as the arm; the message names the file."""


def load_arm_model(path: str | Path = DEFAULT_WAM_MJCF) -> ArmModel:
    """Build the arm model from `wam7.xml` (or another MJCF with the same names). Errors name the file:
    FileNotFoundError when it is missing, ModelFileError when it is unreadable or not the arm."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"arm model file not found: {path}")
    try:
        return _load_arm_model(path)
    except ModelFileError:
        raise
    except (OSError, ET.ParseError, ValueError, RuntimeError, IndexError, KeyError) as exc:
        raise ModelFileError(f"{path}: not a usable arm model (MJCF): {str(exc).strip() or type(exc).__name__}") \
            from exc


@functools.lru_cache(maxsize=8)
def _checked(path: str, _mtime_ns: int, _size: int) -> None:
    load_arm_model(path)


def check_arm_model_file(path: str | Path) -> None:
    """Load the arm model once per file version, for a config's validation: ValueError naming the file."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        raise ModelFileError(f"arm model file not found: {path}") from None
    if not path.is_file():
        raise ModelFileError(f"arm model file not found: {path} (not a file)")
    _checked(str(path), st.st_mtime_ns, st.st_size)


def _load_arm_model(path: Path) -> ArmModel:
    root = ET.parse(path).getroot()
    model = pin.buildModelFromMJCF(str(path))
    names = tuple(model.names[1:])
    if names != ARM_JOINTS:
        raise ValueError(f"{path}: expected joints {ARM_JOINTS}, found {names}")
    # buildModelFromMJCF puts the root body at the origin: move everything to where wam_base is.
    X_W_base = _root_placement(root)
    model.jointPlacements[1] = X_W_base * model.jointPlacements[1]
    for frame in model.frames:
        if frame.parentJoint == 0 and frame.name != "universe":
            frame.placement = X_W_base * frame.placement
    _fix_site_frames(model, root)
    tau_max = _torque_limits(root)
    model.effortLimit = tau_max.copy()
    model.velocityLimit = QD_MAX.copy()
    return ArmModel(
        model=model,
        q_min=model.lowerPositionLimit.copy(),
        q_max=model.upperPositionLimit.copy(),
        qd_max=QD_MAX.copy(),
        tau_max=tau_max,
        racket_frame=model.getFrameId("racket", pin.FrameType.OP_FRAME),
        flange_frame=model.getFrameId("flange", pin.FrameType.OP_FRAME),
    )


def feedforward_torque(arm: ArmModel, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                       pool: pin.ModelPool | None = None) -> np.ndarray:
    """Joint torques [N m] (m, 7) for the joint states in the rows of q [rad], qd [rad/s], qdd [rad/s^2] (m, 7).

    RNEA of the rigid bodies with the rotors' armature plus the joints' viscous damping, model.damping * qd,
    which RNEA leaves out: the feed-forward the driver sends, so the planner's and the driver's torque
    checks bound the same number. All rows in one call (pin.rneaInParallel on one thread: the same numbers
    as pin.rnea row by row, without a Python loop, and no threads taken from the other processes).
    pool: from arm.new_pool(), kept by the caller (building one costs more than a short check).
    """
    pool = arm.new_pool() if pool is None else pool
    q, qd, qdd = (np.asarray(x, dtype=np.float64) for x in (q, qd, qdd))
    tau = np.empty((q.shape[0], arm.model.nv))
    if q.shape[0] == 1:  # the driver's tick: plain RNEA, the same numbers without the batch's OpenMP region
        tau[0] = pin.rnea(arm.model, pool.getData(0), q[0], qd[0], qdd[0])
    elif q.shape[0]:
        pin.rneaInParallel(1, pool, q.T, qd.T, qdd.T, tau.T)  # column-major views: no copies
    tau += arm.model.damping * qd
    return tau


def quintic_feedforward_torque(arm: ArmModel, coeffs: np.ndarray, t_s: np.ndarray,
                               pool: pin.ModelPool | None = None) -> np.ndarray:
    """Feed-forward torques [N m] (m, 7) of the quintic coeffs (6, 7) at its local times t_s (m,) [s].

    `feedforward_torque` of the quintic's (q, qd, qdd) at those times: what the driver will send.
    """
    q, qd, qdd = eval_quintic(coeffs, np.asarray(t_s, dtype=np.float64)[:, None])
    return feedforward_torque(arm, q, qd, qdd, pool)


class FramePositions:
    """Position in W [m] of one frame's origin for many postures at once (forward kinematics, vectorised).

    Pinocchio's forwardKinematics takes one posture per call; for a check grid of hundreds of postures
    the calls dominate the planner's check, so the chain from the frame to the root is evaluated here
    for all postures together, from the model's own joint placements and axes (revolute joints only).
    tests/unit/test_trajectory_limits_shared.py checks it against Pinocchio.
    """

    def __init__(self, model: pin.Model, frame: int) -> None:
        f = model.frames[frame]
        self.point = np.array(f.placement.translation)  #: the frame's origin in its parent joint's frame [m]
        # per joint, tip first: (q index, placement rotation transposed, placement translation, axis, cross)
        chain: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        joint = f.parentJoint
        while joint > 0:
            jm = model.joints[joint]
            jd = jm.createData()
            jm.calc(jd, pin.neutral(model))
            S = np.asarray(jd.S).ravel()  # motion subspace (linear, angular)
            if jm.nq != 1 or jm.nv != 1 or np.any(S[:3] != 0.0) or not np.isclose(np.linalg.norm(S[3:]), 1.0):
                raise ValueError(f"joint {model.names[joint]}: only revolute joints supported, got {jm.shortname()}")
            placement = model.jointPlacements[joint]
            a = S[3:].copy()  # unit axis
            cross_t = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]).T  # p @ cross_t = a x p
            chain.append((jm.idx_q, np.array(placement.rotation).T, np.array(placement.translation), a, cross_t))
            joint = model.parents[joint]
        self._chain = chain

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """Positions (m, 3) [m] in W for joint positions q (m, nq) [rad]."""
        q = np.asarray(q, dtype=np.float64)
        cos, sin = np.cos(q)[:, :, None], np.sin(q)[:, :, None]
        p = np.broadcast_to(self.point, (q.shape[0], 3))
        for i, R_t, t, a, cross_t in self._chain:  # from the tip down: p <- placement * rotation(a, q_i) * p
            c = cos[:, i]
            rotated = p * c + (p @ cross_t) * sin[:, i] + (p @ a)[:, None] * (1.0 - c) * a  # Rodrigues
            p = rotated @ R_t + t
        return p
