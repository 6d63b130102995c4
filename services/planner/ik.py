"""Redundant inverse kinematics for the hitting posture (Muelling & Peters 2009, sections 3.2-3.3).

Task (5-D): the racket centre (origin of site ``racket``) on the hitting point p_e and the racket face
normal (the site's z axis) along the required normal n; the rotation about the normal is free. The two
remaining degrees of freedom of the 7-DoF WAM are resolved as in the paper: among the postures that do
the task, take the one closest to the comfort posture q_c in the weighted joint-space distance
``(q - q_c)^T W (q - q_c)``, within the joint limits shrunk by a margin.

Method: Gauss-Newton on the constrained least-squares problem. Each iteration solves the linearised
problem ``min |q + dq - q_c|_W  s.t.  J_task dq = e_task`` in closed form,
``dq = J# e + (I - J# J) (q_c - q)`` with the W^-1-weighted, damped pseudo-inverse J#, so the task
and the comfort objective are both taken with full steps (the null-space part converges in a few
iterations instead of the hundreds a small-gain gradient would need). Joints that reach a limit are
fixed there for the rest of the iteration (active set). Several seeds (a warm start, the comfort
posture, and the comfort posture pre-rotated about the normal) make it robust; the successful solution
nearest to the comfort posture wins. It is deterministic: fixed seeds, fixed iteration counts.

Frames: everything in the world frame W; Jacobians LOCAL_WORLD_ALIGNED at the racket site (linear rows
are the velocity of the racket centre in W, angular rows the angular velocity in W).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike
from scipy.linalg.lapack import dposv as _dposv

from services.arm_model import ArmModel

__all__ = [
    "HitVelocity",
    "IKConfig",
    "IKResult",
    "IKSolver",
    "hit_joint_velocity",
    "normal_basis",
    "racket_reach",
]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class IKConfig:
    """Settings of the IK; defaults measured on the WAM in benchmarks/planner_ik.py."""

    q_comfort: tuple[float, ...] = (1.0, -0.2, -0.1, 1.8, -1.57, 0.1, 0.3)  # q_c [rad], RL 'RIGHT'
    weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)  # W (diagonal) of the comfort distance
    limit_margin: float = 0.05  # [rad] inside the joint limits (RL's optimiser slack)
    tol_p: float = 5e-4  # [m] accepted racket-centre error
    tol_n: float = 5e-3  # [rad] accepted normal error (0.3 deg)
    damping: float = 1e-3  # lambda of the damped pseudo-inverse [m]
    max_iter: int = 40  # Gauss-Newton iterations per seed
    max_step: float = 0.5  # [rad] largest joint change per iteration (keeps the linearisation honest)
    two_sided: bool = False  # also try the racket's back face (site z = -n); the more comfortable face wins
    tol_step: float = 1e-4  # [rad] stop when the task is met and the comfort step is below this
    roll_seeds: tuple[float, ...] = (-1.2, 1.2)  # [rad] extra seeds: comfort posture rolled about the normal
    exhaustive: bool = False  # try every seed and keep the most comfortable; else stop at the first success

    def __post_init__(self) -> None:
        if len(self.q_comfort) != 7 or len(self.weights) != 7:
            raise ValueError("q_comfort and weights need 7 entries")
        if not all(w > 0 for w in self.weights):
            raise ValueError("weights must be > 0")
        if not (self.tol_p > 0 and self.tol_n > 0 and self.damping >= 0 and self.max_iter > 0):
            raise ValueError("tol_p, tol_n, max_iter must be > 0 and damping >= 0")
        if not self.limit_margin >= 0:
            raise ValueError("limit_margin must be >= 0")


@dataclass(frozen=True)
class IKResult:
    """Outcome of one IK solve. When success is False, reason says why and q is the best attempt."""

    success: bool
    q: np.ndarray  # [rad]
    pos_error: float  # [m] |p_racket(q) - p_e|
    normal_error: float  # [rad] angle between the racket normal at q and the required one
    comfort_distance: float  # sqrt((q - q_c)^T W (q - q_c)) [rad]
    iterations: int  # total over all seeds tried
    seed: str  # which seed gave q
    back_face: bool  # the racket's back face (site z = -n) does the hit
    reason: str | None = None


@dataclass(frozen=True)
class HitVelocity:
    """Joint velocity for the hit: qd [rad/s], the racket-centre velocity it gives, and the check."""

    ok: bool
    qd: np.ndarray  # [rad/s]
    v_W: np.ndarray  # [m/s] J_p qd, the achieved racket-centre velocity in W
    reason: str | None = None


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (np.cross costs 10x more for one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def normal_basis(n_W: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors a, b with (a, b, n) orthonormal: the axes about which the normal can tilt."""
    n = np.asarray(n_W, dtype=float)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = _cross(n, helper)
    a /= math.sqrt(float(a @ a))
    return a, _cross(n, a)


def _rotation_error(n_cur: np.ndarray, n_des: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation vector (axis * angle) that turns n_cur onto n_des, and the angle [rad]."""
    w = _cross(n_cur, n_des)
    s = math.sqrt(float(w @ w))
    c = float(np.dot(n_cur, n_des))
    angle = math.atan2(s, c)
    if s < 1e-12:
        if c > 0:
            return np.zeros(3), 0.0
        a, _ = normal_basis(n_cur)  # anti-parallel: any perpendicular axis
        return a * math.pi, math.pi
    return w * (angle / s), angle


class IKSolver:
    """IK of the racket position and normal with the comfort-posture redundancy resolution."""

    def __init__(self, arm: ArmModel, config: IKConfig | None = None):
        self.arm = arm
        self.config = config or IKConfig()
        c = self.config
        self.q_c = np.asarray(c.q_comfort, dtype=float)
        self.w = np.asarray(c.weights, dtype=float)
        self.w_inv = 1.0 / self.w
        self._unit_weights = bool(np.all(self.w == 1.0))  # then W^-1 J = J: one product less per step
        self._damping_eye = c.damping**2 * np.eye(5)  # the 5-D task's lambda^2 I
        self.lo = arm.q_min + c.limit_margin
        self.hi = arm.q_max - c.limit_margin
        if np.any(self.lo >= self.hi):
            raise ValueError("limit_margin leaves no joint range")
        if np.any(self.q_c < self.lo) or np.any(self.q_c > self.hi):
            raise ValueError("q_comfort is outside the joint limits less the margin")
        self._data = arm.new_data()  # scratch, so that solves allocate little
        # the reach from the shoulder gives a quick, explained out-of-reach answer (racket_reach)
        self.p_shoulder_W, self.max_reach = racket_reach(arm, self.q_c)

    # -- public ----------------------------------------------------------------------------------
    def fk(self, q: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Racket centre p_W [m] and face normal n_W (site z axis) at posture q [rad]."""
        d = self._data
        pin.framesForwardKinematics(self.arm.model, d, np.asarray(q, dtype=float))
        X = d.oMf[self.arm.racket_frame]
        return X.translation.copy(), X.rotation[:, 2].copy()

    def comfort_distance(self, q: ArrayLike) -> float:
        """Weighted joint-space distance sqrt((q - q_c)^T W (q - q_c)) [rad] to the comfort posture."""
        r = np.asarray(q, dtype=float) - self.q_c
        return float(math.sqrt(r @ (self.w * r)))

    def reach_check(self, p_W: ArrayLike) -> str | None:
        """None if the racket centre could reach p_W [m] (distance from the shoulder), else why not."""
        dist = float(np.linalg.norm(np.asarray(p_W, dtype=float) - self.p_shoulder_W))
        if dist > self.max_reach:
            return f"out of reach: {dist:.3f} m from the shoulder, reach {self.max_reach:.3f} m"
        return None

    def solve(self, p_e_W: ArrayLike, n_W: ArrayLike, q_warm: ArrayLike | None = None) -> IKResult:
        """Posture with the racket centre on p_e_W [m] and normal n_W, nearest to the comfort posture.

        q_warm (e.g. the previous plan's hitting posture) is tried first, so re-plans stay close to
        what was planned before. Never raises on unreachable targets: success False and a reason.
        """
        p = np.asarray(p_e_W, dtype=float).reshape(3)
        n = np.asarray(n_W, dtype=float).reshape(3)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(n))) or np.linalg.norm(n) < 1e-9:
            nan = np.full(7, np.nan)
            return IKResult(False, nan, math.inf, math.inf, math.inf, 0, "", False, "target is not finite")
        n = n / np.linalg.norm(n)
        dist = float(np.linalg.norm(p - self.p_shoulder_W))
        out = self.reach_check(p)
        if out is not None:
            return IKResult(False, self.q_c.copy(), dist - self.max_reach, math.nan, 0.0, 0, "", False, out)
        faces = [(n, False), (-n, True)] if self.config.two_sided else [(n, False)]
        best: IKResult | None = None
        worst: IKResult | None = None
        iterations = 0
        for n_face, back in faces:  # with two_sided, both faces and the more comfortable wins
            for name, seed in self._seeds(q_warm):
                q, e_p, e_n, it = self._solve_from(seed, p, n_face)
                iterations += it
                ok = e_p <= self.config.tol_p and e_n <= self.config.tol_n
                res = IKResult(ok, q, e_p, e_n, self.comfort_distance(q), 0, name, back)
                if ok and (best is None or res.comfort_distance < best.comfort_distance):
                    best = res
                if not ok and (worst is None or _task_err(res) < _task_err(worst)):
                    worst = res
                if ok and name == "warm":
                    # a re-plan: the posture that continues the previous one is the one to keep
                    return _with(res, iterations=iterations)
                if ok and not self.config.exhaustive:
                    break  # seeds are in order of preference: the first success is this face's answer
        if best is not None:
            return _with(best, iterations=iterations)
        assert worst is not None
        return _with(worst, iterations=iterations,
                     reason=f"no posture found: best racket error {worst.pos_error * 1e3:.1f} mm, normal error "
                            f"{math.degrees(worst.normal_error):.1f} deg (from seed {worst.seed}); the target "
                            f"is {dist:.3f} m from the shoulder (reach {self.max_reach:.3f} m), or the "
                            f"orientation is not reachable within the joint limits")

    def jacobian(self, q: ArrayLike) -> np.ndarray:
        """6x7 racket-site Jacobian (LOCAL_WORLD_ALIGNED: linear rows = racket-centre velocity in W)."""
        d = self._data
        qq = np.asarray(q, dtype=float)
        pin.computeJointJacobians(self.arm.model, d, qq)
        pin.updateFramePlacements(self.arm.model, d)
        return pin.getFrameJacobian(self.arm.model, d, self.arm.racket_frame, _LWA).copy()

    # -- internals -------------------------------------------------------------------------------
    def _seeds(self, q_warm: ArrayLike | None) -> list[tuple[str, np.ndarray]]:
        seeds: list[tuple[str, np.ndarray]] = []
        if q_warm is not None:
            qw = np.asarray(q_warm, dtype=float)
            if qw.shape == (7,) and np.all(np.isfinite(qw)):
                seeds.append(("warm", np.clip(qw, self.lo, self.hi)))
        seeds.append(("comfort", self.q_c.copy()))
        for psi in self.config.roll_seeds:
            seeds.append((f"roll{psi:+.1f}", self._rolled_seed(psi)))
        return seeds

    def _rolled_seed(self, psi: float) -> np.ndarray:
        """The comfort posture with the racket rolled by psi [rad] about its normal (wrist joints only).

        Rolling the racket about its own normal mostly turns the forearm/wrist: a cheap way to start the
        solver in another branch of the 2-D self-motion manifold.
        """
        q = self.q_c.copy()
        q[4] = q[4] + psi
        q[6] = q[6] - 0.5 * psi
        return np.clip(q, self.lo, self.hi)

    def _solve_from(self, q0: np.ndarray, p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, float, float, int]:
        """Gauss-Newton with comfort-optimal null-space steps and joint-limit active set, from q0."""
        c = self.config
        model, arm = self.arm.model, self.arm
        d = self._data
        q = q0.copy()
        e_p = e_n = math.inf
        it = 0
        history: list[float] = []
        px, py, pz = p.tolist()
        n0, n1, n2 = n.tolist()
        J = np.empty((5, 7))
        for it in range(1, c.max_iter + 1):  # noqa: B007 -- it is the count returned
            pin.computeJointJacobians(model, d, q)
            pin.updateFramePlacements(model, d)
            J6 = pin.getFrameJacobian(model, d, arm.racket_frame, _LWA)
            # the task error and the tilt axes on floats (the numpy forms cost ~1 us per call, 3x3 at a time)
            (_, _, nx, tx), (_, _, ny, ty), (_, _, nz, tz), _ = d.oMf[arm.racket_frame].homogeneous.tolist()
            dpx, dpy, dpz = px - tx, py - ty, pz - tz
            e_p = math.sqrt(dpx * dpx + dpy * dpy + dpz * dpz)
            wx, wy, wz = ny * n2 - nz * n1, nz * n0 - nx * n2, nx * n1 - ny * n0  # n_cur x n
            sw = math.sqrt(wx * wx + wy * wy + wz * wz)
            e_n = math.atan2(sw, nx * n0 + ny * n1 + nz * n2)
            if sw < 1e-12:
                rot = _rotation_error(np.array([nx, ny, nz]), n)[0].tolist()
            else:
                k = e_n / sw
                rot = [wx * k, wy * k, wz * k]
            if abs(nx) < 0.9:  # a = n_cur x e_x, else n_cur x e_y (normal_basis)
                ax, ay, az = 0.0, nz, -ny
            else:
                ax, ay, az = -nz, 0.0, nx
            na = math.sqrt(ax * ax + ay * ay + az * az)
            ax, ay, az = ax / na, ay / na, az / na
            bx, by, bz = ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax
            J[0:3] = J6[0:3]
            J[3:5] = np.array([[ax, ay, az], [bx, by, bz]]) @ J6[3:6]
            e = np.array([dpx, dpy, dpz, ax * rot[0] + ay * rot[1] + az * rot[2],
                          bx * rot[0] + by * rot[1] + bz * rot[2]])
            dq, size = self._step(J, e, q)
            q = np.minimum(np.maximum(q + dq, self.lo), self.hi)  # np.clip's result, at a third of its cost
            if e_p < 0.1 * c.tol_p and e_n < 0.1 * c.tol_n and size < c.tol_step:
                break
            # a seed that stalls far from the task (a limit or an unreachable orientation) is given up
            history.append(e_p + 0.1 * e_n)
            if it >= 12 and history[-1] > 10 * c.tol_p and history[-1] > 0.9 * history[-6]:
                break
        # errors at the returned q
        p_fin, n_fin = self.fk(q)
        e_p = float(np.linalg.norm(p - p_fin))
        e_n = _rotation_error(n_fin, n)[1]
        return q, e_p, e_n, it

    def _step(self, J: np.ndarray, e: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, float]:
        """Step of the linearised problem min |q + dq - q_c|_W s.t. J dq = e, within the limits, and max |dq|.

        Closed form dq = r + W^-1 J^T (J W^-1 J^T + lambda^2 I)^-1 (e - J r), r = q_c - q. A joint that
        the step pushes past a limit is fixed there (its step is what reaches the limit) and the rest
        is solved again (active set, a few rounds).
        """
        lam2 = self.config.damping**2
        r = self.q_c - q
        # round 0, every joint free, without masks (most steps end here or after one more round)
        Jw = J if self._unit_weights else J * self.w_inv
        A = Jw @ J.T
        A += self._damping_eye  # + lambda^2 I
        dq = r + Jw.T @ _spd_solve(A, e - J @ r)
        free = None
        for rnd in range(4):
            q_new = q + dq
            low, high = q_new < self.lo, q_new > self.hi
            if free is None:
                if not (low.any() or high.any()):
                    break
                free = np.ones(7, dtype=bool)
            else:
                low &= free
                high &= free
                if not (low.any() or high.any()):
                    break
            dq[low] = self.lo[low] - q[low]
            dq[high] = self.hi[high] - q[high]
            free &= ~(low | high)
            if not free.any() or rnd == 3:
                break
            Jf = J[:, free]
            wi = self.w_inv[free]
            rf = r[free]
            e_free = e - J[:, ~free] @ dq[~free]
            A = (Jf * wi) @ Jf.T
            A.flat[:: A.shape[0] + 1] += lam2
            dq[free] = rf + wi * (Jf.T @ _spd_solve(A, e_free - Jf @ rf))
        biggest = float(np.abs(dq).max())
        if biggest > self.config.max_step:
            dq *= self.config.max_step / biggest
            biggest = self.config.max_step
        return dq, biggest


def racket_reach(arm: ArmModel, q_ref: ArrayLike | None = None) -> tuple[np.ndarray, float]:
    """The shoulder p_shoulder_W [m] and an upper bound of the racket centre's distance from it [m].

    Shoulder = origin of DH frame 1 (= frame 0: d1 = a1 = 0), where the axes of joints 1 and 2 meet (it
    does not move with q; q_ref is the posture it is read at). The shoulder-to-wrist-centre distance
    depends on the elbow angle q4 only, and the racket centre is a fixed distance from the wrist centre
    (origin of DH frame 5): maximise the first over q4 and add the second.
    """
    model = arm.model
    d = arm.new_data()
    wrist = model.getFrameId("wam_link5", pin.FrameType.BODY)
    pin.framesForwardKinematics(model, d, np.zeros(7) if q_ref is None else np.asarray(q_ref, dtype=float))
    p_shoulder = d.oMf[model.getFrameId("wam_link1", pin.FrameType.BODY)].translation.copy()
    best = 0.0
    for q4 in np.linspace(arm.q_min[3], arm.q_max[3], 401):
        q = np.zeros(7)
        q[3] = q4
        pin.framesForwardKinematics(model, d, q)
        best = max(best, float(np.linalg.norm(d.oMf[wrist].translation - p_shoulder)))
    wrist_to_racket = float(np.linalg.norm(d.oMf[arm.racket_frame].translation - d.oMf[wrist].translation))
    return p_shoulder, best + wrist_to_racket + 1e-3


def _spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b for a symmetric positive definite A (Cholesky by LAPACK: a third of np.linalg.solve's cost)."""
    _, x, info = _dposv(A, b)
    return x if info == 0 else np.linalg.solve(A, b)


def _task_err(r: IKResult) -> float:
    return r.pos_error + 0.1 * r.normal_error  # 0.1 m per rad: a rough exchange rate for ranking failures


def _with(r: IKResult, **kw: object) -> IKResult:
    return replace(r, **kw)


def hit_joint_velocity(
    solver: IKSolver,
    q: ArrayLike,
    v_racket_W: ArrayLike,
    n_W: ArrayLike | None = None,
    qd_max: ArrayLike | None = None,
) -> HitVelocity:
    """Joint velocity at the hit that gives the racket centre the velocity v_racket_W [m/s].

    qd = J+ v with the position rows of the racket Jacobian (LOCAL_WORLD_ALIGNED); with n_W given, two
    more rows ask for zero angular velocity about the axes perpendicular to the normal, so the normal
    does not turn around the hit and a small timing error does not tilt the return. Minimum weighted
    norm (the solver's comfort weights), no null-space term. ok is False if a joint speed exceeds qd_max.
    """
    qq = np.asarray(q, dtype=float)
    v = np.asarray(v_racket_W, dtype=float).reshape(3)
    J6 = solver.jacobian(qq)
    if n_W is not None:
        a, b = normal_basis(np.asarray(n_W, dtype=float) / np.linalg.norm(n_W))
        J = np.vstack([J6[0:3], a @ J6[3:6], b @ J6[3:6]])
        rhs = np.concatenate([v, [0.0, 0.0]])
    else:
        J, rhs = J6[0:3], v
    wi = solver.w_inv
    A = (J * wi) @ J.T + solver.config.damping**2 * 1e-3 * np.eye(J.shape[0])
    qd = wi * (J.T @ np.linalg.solve(A, rhs))
    v_ach = J6[0:3] @ qd
    lim = solver.arm.qd_max if qd_max is None else np.asarray(qd_max, dtype=float)
    over = np.abs(qd) > lim
    if over.any():
        j = int(np.argmax(np.abs(qd) / lim))
        return HitVelocity(False, qd, v_ach, f"hitting velocity needs joint {j + 1} at {qd[j]:+.2f} rad/s "
                                            f"(limit {lim[j]:.2f} rad/s)")
    return HitVelocity(True, qd, v_ach)
