# ruff: noqa: N815  -- monogram field names (p_WB, v_WB, O_W) are the project style (docs/architecture.md)
"""Ball flight and table-bounce model in the world frame W: the one model the planner uses.

Both the estimator (process model and its Jacobian) and the goal solver (shooting) fly the ball through
this module, so that what the planner predicts and what it aims for agree by construction.

Frame W (docs/architecture.md, "Frames and conventions"): origin at the centre of the playing surface,
z = 0 on the surface, z up, y from the robot's end (y < 0) to the opponent's end (y > 0), x to the
robot's right. All positions are of the ball centre, in metres; velocities in m/s; times in seconds.

Model:

- flight: ``a = -g e_z - k_D |v| v + k_M (w x v)`` with ``k_D = rho C_D A / (2 m)`` [1/m] and an
  optional lumped Magnus term (``k_M`` [-], spin ``w`` [rad/s]); the spin decays in the air,
  ``dw/dt = -c |w| w`` (``spin_decay``, applied between the RK4 steps), and changes at a bounce;
- table: when the centre reaches ``z = r`` over the table with ``v_z < 0``, a velocity reset at the
  contact instant, found inside the integration step by Newton on the sub-step length (to ~1e-12 m).
  Two laws (docs/reference.md 2.2):

  - fixed multipliers, the RL "no-spin" contact (``table_friction = 0``, the default):
    ``v_x <- c_x v_x, v_y <- c_y v_y, v_z <- -e_n v_z``;
  - Coulomb friction for a ball without spin (``table_friction = mu > 0``, the RL "spin mode" with
    w = 0): ``v_T <- k v_T, v_z <- -e_n v_z`` with ``k = max(1 - mu (1 + e_n) |v_z| / |v_T|, k_roll)``:
    the ball slides for the whole contact (shallow balls), or stops sliding and rolls (steep ones). For
    a thin shell the rolling limit is 0.6; ``k_roll = table_rolling_ratio - table_rolling_slope |v_z|``
    lets a fit follow a soft contact's compression (benchmarks/planner_bounce_fit.py). With spin the law
    works on the contact point's slip, and the friction impulse leaves the ball spinning
    (_Flight.bounce_spin; services/planner/README.md, "Spin"). The spin is a parameter of the flight, not
    a state: the flight after a contact is another _Flight with the spin the contact left;
- the net and the floor are not obstacles in the flight: the net is reported (crossing height), the
  floor only ends predictions.

Integration is classical RK4 with a fixed step (``params.dt``, 2 ms). The single-ball integrator works
on Python floats, not numpy: for one ball it measured about 13x faster (2 us against 26 us per step);
without the Magnus term the step is inlined (the same operations, half the calls). The runs of steps that
need no decision (no table contact possible, no event) are compiled loops (``flight_kernels``: the same
operations in the same order, bit for bit): a 1 s prediction of a spinning ball with its bounce took
1.1 ms before them and 0.2-0.3 ms with them, most of that now the states handed back as tuples.
``propagate_with_jacobian`` steps the state on floats and evaluates the RK4 variational equations of all
its steps in one batch of numpy operations (the same numbers as the per-step form, a quarter of the
time). ``acceleration`` is the vectorised numpy form of the law for callers with many velocities at once.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from services.planner import flight_kernels as fk

__all__ = [
    "BallModelParams",
    "Bounce",
    "NetCrossing",
    "PlaneCrossing",
    "Trajectory",
    "acceleration",
    "acceleration_jacobian",
    "bounce_velocity",
    "find_bounce",
    "find_net_crossing",
    "fly_outgoing",
    "predict_plane_crossing",
    "predict_trajectory",
    "propagate",
    "propagate_spin",
    "propagate_spin_with_jacobian",
    "propagate_with_jacobian",
]

_State = tuple[float, float, float, float, float, float]  # (p_WB [m], v_WB [m/s]) as floats

# A ball whose centre is at most this far below z = r over the table while moving down is treated as
# touching it now (bounced at once). Estimates carry mm of noise; without this a noisy state just below
# the surface would fall through the table.
_PENETRATION_TOL = 0.01  # [m]
_EVENT_TOL = 1e-12  # [m] accuracy of contact and plane-crossing instants, as position error
_NEWTON_ITERS = 8


@dataclass(frozen=True)
class BallModelParams:
    """Physical constants of ball, air and table, and the integration step.

    Defaults: ITTF ball and table, C_D 0.5 at rho 1.2 (k_D = 0.1396 1/m, RL's 0.1414), RL's table
    restitution 0.88 and tangential multipliers rounded to 0.7 (docs/reference.md 2.2, 3.2).
    """

    g: float = 9.81  # gravity [m/s^2], along -z_W
    ball_radius: float = 0.02  # [m]
    ball_mass: float = 0.0027  # [kg]
    air_density: float = 1.2  # rho [kg/m^3]
    drag_coeff: float = 0.5  # C_D [-]
    magnus_coeff: float = 0.0  # k_M [-]: a_M = k_M (w x v), w [rad/s]; RL's Clift is 0.001
    table_restitution: float = 0.88  # e_n [-]: v_z <- -e_n v_z at a table contact
    table_tangential_x: float = 0.7  # [-]: v_x <- c_x v_x at a table contact
    table_tangential_y: float = 0.7  # [-]: v_y <- c_y v_y at a table contact
    # Friction bounce, used instead of the two multipliers above when table_friction > 0:
    table_friction: float = 0.0  # mu [-]: v_T <- max(1 - mu (1 + e_n) |v_z| / |v_T|, k_roll) v_T
    table_rolling_ratio: float = 0.6  # k_roll at |v_z| = 0 [-]; 0.6 = rolling limit of a thin shell
    table_rolling_slope: float = 0.0  # [s/m]: k_roll = table_rolling_ratio - table_rolling_slope |v_z|
    # Spin through the friction bounce (table_friction > 0): the friction impulse J_T at the contact point
    # changes the spin by (3 lambda / (2 r)) e_z x J_T / m (a thin shell, I = 2/3 m r^2), with the lever
    # lambda = spin_lever - spin_lever_slope |v_z| (< 1 for a soft contact: the ball sinks in, the contact
    # point is above the shell's bottom)
    spin_lever: float = 1.0  # lambda at |v_z| = 0 [-]; 1 = a rigid contact at the shell's bottom
    spin_lever_slope: float = 0.0  # [s/m]
    spin_decay: float = 0.0  # c [1/rad]: the spin's air drag dw/dt = -c |w| w (MuJoCo's angular drag)
    table_length: float = 2.74  # along y_W [m]
    table_width: float = 1.525  # along x_W [m]
    net_height: float = 0.1525  # net top above the playing surface [m]
    net_overhang: float = 0.1525  # post outside limit beyond each side line [m]
    floor_z: float = -0.76  # floor height in W [m]; ends predictions
    dt: float = 0.002  # fixed RK4 step [s]

    def __post_init__(self) -> None:
        positive = ("g", "ball_radius", "ball_mass", "air_density", "table_length", "table_width", "dt")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"BallModelParams.{name} must be > 0, got {getattr(self, name)}")
        if self.drag_coeff < 0.0:
            raise ValueError("BallModelParams.drag_coeff must be >= 0")
        for name in ("table_friction", "table_rolling_slope", "spin_lever_slope", "spin_decay"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"BallModelParams.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.spin_lever <= 1.5:
            raise ValueError(f"BallModelParams.spin_lever must be in [0, 1.5], got {self.spin_lever}")
        for name in ("table_restitution", "table_tangential_x", "table_tangential_y", "table_rolling_ratio"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"BallModelParams.{name} must be in [0, 1]")

    @property
    def drag_k(self) -> float:
        """Lumped drag k_D = rho C_D A / (2 m) [1/m]; the drag acceleration is -k_D |v| v."""
        area = math.pi * self.ball_radius**2
        return self.air_density * self.drag_coeff * area / (2.0 * self.ball_mass)

    @property
    def terminal_speed(self) -> float:
        """Speed [m/s] at which drag balances gravity, sqrt(2 m g / (rho C_D A)); inf without drag."""
        k = self.drag_k
        return math.inf if k == 0.0 else math.sqrt(self.g / k)

    @property
    def half_length(self) -> float:
        """Half the table length [m]: the table spans |y_W| <= half_length."""
        return 0.5 * self.table_length

    @property
    def half_width(self) -> float:
        """Half the table width [m]: the table spans |x_W| <= half_width."""
        return 0.5 * self.table_width


@dataclass(frozen=True)
class PlaneCrossing:
    """Ball centre crossing a plane y_W = const: time t [s], position p_WB [m], velocity v_WB [m/s]."""

    t: float
    p_WB: np.ndarray
    v_WB: np.ndarray
    n_bounces: int  # table contacts between the start state and the crossing
    w_WB: np.ndarray | None = None  # the ball's spin there [rad/s] (through the bounce and its decay)


@dataclass(frozen=True)
class NetCrossing:
    """Outgoing ball at the net plane y_W = 0 (moving toward +y)."""

    t: float  # [s]
    p_WB: np.ndarray  # ball centre [m]; p_WB[2] is the net-crossing height of the centre
    v_WB: np.ndarray  # [m/s]
    clearance: float  # ball bottom above the net top [m]; > 0 means it passes over the net height
    within_net_span: bool  # |x| within the net including the post overhang
    n_bounces: int  # table contacts before the crossing (a good return has 0)

    @property
    def clears_net(self) -> bool:
        """True if the ball passes over the net (not through it, not around the posts)."""
        return self.within_net_span and self.clearance > 0.0


@dataclass(frozen=True)
class Bounce:
    """A table contact: centre position at contact p_WB [m] (z = r), velocities before/after [m/s]."""

    t: float  # [s]
    p_WB: np.ndarray
    v_in_WB: np.ndarray
    v_out_WB: np.ndarray

    @property
    def on_opponent_court(self) -> bool:
        """True if the contact is on the opponent's half (y_W > 0)."""
        return bool(self.p_WB[1] > 0.0)


@dataclass(frozen=True)
class Trajectory:
    """Sampled flight: times t [s] (N,), ball centre p_WB [m] (N, 3), velocity v_WB [m/s] (N, 3)."""

    t: np.ndarray
    p_WB: np.ndarray
    v_WB: np.ndarray
    w_WB: np.ndarray | None = None  # the spin [rad/s] (N, 3): through the bounces, decaying (predict_trajectory)


@dataclass(frozen=True)
class _Contact:
    tau: float  # contact instant inside the step [s]
    s_in: _State  # state at contact, before the velocity reset
    s_out: _State  # state at contact, after the velocity reset
    #: the flight after the contact: this one, or one with the spin the contact left
    after: _Flight = field(repr=False, compare=False)


class _Flight:
    """RK4 on floats for one ball with the table contact; built once per call from params and spin."""

    def __init__(self, params: BallModelParams, spin_W: ArrayLike | None, table: bool = True):
        self.params = params
        self.g = params.g
        self.kd = params.drag_k
        self.r = params.ball_radius
        self.h = params.dt
        self.table = table
        self.hx = params.half_width
        self.hy = params.half_length
        self.cx = params.table_tangential_x
        self.cy = params.table_tangential_y
        self.en = params.table_restitution
        self.mu1e = params.table_friction * (1.0 + params.table_restitution)  # mu (1 + e_n)
        self.kr0 = params.table_rolling_ratio
        self.kr1 = params.table_rolling_slope
        self.km = params.magnus_coeff
        self.cw = params.spin_decay
        self.lev0, self.lev1 = params.spin_lever, params.spin_lever_slope
        #: the law as the compiled loops take it (flight_kernels): h, kd, g, c, r, hx, hy
        self.law = np.array([self.h, self.kd, self.g, self.cw, self.r, self.hx, self.hy])
        if spin_W is None:
            w = (0.0, 0.0, 0.0)
        else:
            a = np.asarray(spin_W, dtype=float).reshape(3)
            w = (float(a[0]), float(a[1]), float(a[2]))
        self._set_spin(w)

    # -- the spin: a parameter of the flight, changed by a contact and by its decay ---------------
    def _set_spin(self, w: tuple[float, float, float]) -> None:
        self.w = w
        self.wn = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])  # |w| [rad/s]
        km = self.km
        self.mag = km != 0.0 and (w[0] != 0.0 or w[1] != 0.0 or w[2] != 0.0)
        self.mw = (km * w[0], km * w[1], km * w[2]) if self.mag else (0.0, 0.0, 0.0)
        # without Magnus: the same arithmetic with acc() inlined, 2x faster, bit for bit
        self.rk4 = self._rk4_mag if self.mag else self._rk4_drag

    def with_spin(self, w: tuple[float, float, float]) -> _Flight:
        """This flight with spin w [rad/s] (the flight after a contact that changed the spin)."""
        if w == self.w:
            return self
        other = copy.copy(self)
        other._set_spin(w)
        return other

    def decay(self, h: float) -> None:
        """The spin's air drag over a step of h [s] (exact for dw/dt = -c |w| w), between steps."""
        if self.cw == 0.0 or self.wn == 0.0:
            return
        f = 1.0 / (1.0 + self.cw * self.wn * h)  # the direction stays; |w| -> |w| / (1 + c |w| h)
        self.wn *= f
        wx, wy, wz = self.w
        self.w = (f * wx, f * wy, f * wz)
        if self.mag:
            mx, my, mz = self.mw
            self.mw = (f * mx, f * my, f * mz)

    def advance(self, c: _Contact | None, h: float) -> _Flight:
        """The flight for the next step after a step of h [s] with contact c: the contact's, decayed."""
        fl = self if c is None else c.after
        if fl.cw != 0.0 and fl.wn != 0.0:
            fl.decay(h)
        return fl

    # -- the law ---------------------------------------------------------------------------------
    def acc(self, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
        c = -self.kd * math.sqrt(vx * vx + vy * vy + vz * vz)
        ax, ay, az = c * vx, c * vy, c * vz - self.g
        if self.mag:
            wx, wy, wz = self.mw
            ax += wy * vz - wz * vy
            ay += wz * vx - wx * vz
            az += wx * vy - wy * vx
        return ax, ay, az

    def rk4(self, s: _State, h: float) -> _State:
        """One RK4 step of length h [s] of free flight (no contact); the instance binds a fast form."""
        return self.rk4_stages(s, h)[0]

    def _rk4_mag(self, s: _State, h: float) -> _State:
        """rk4() with the Magnus term, acc() inlined (the same operations in the same order)."""
        px, py, pz, vx, vy, vz = s
        kd, g = self.kd, self.g
        wx, wy, wz = self.mw
        c = -kd * math.sqrt(vx * vx + vy * vy + vz * vz)
        a1x, a1y, a1z = c * vx + (wy * vz - wz * vy), c * vy + (wz * vx - wx * vz), c * vz - g + (wx * vy - wy * vx)
        hh = 0.5 * h
        v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
        c = -kd * math.sqrt(v2x * v2x + v2y * v2y + v2z * v2z)
        a2x = c * v2x + (wy * v2z - wz * v2y)
        a2y = c * v2y + (wz * v2x - wx * v2z)
        a2z = c * v2z - g + (wx * v2y - wy * v2x)
        v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
        c = -kd * math.sqrt(v3x * v3x + v3y * v3y + v3z * v3z)
        a3x = c * v3x + (wy * v3z - wz * v3y)
        a3y = c * v3y + (wz * v3x - wx * v3z)
        a3z = c * v3z - g + (wx * v3y - wy * v3x)
        v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
        c = -kd * math.sqrt(v4x * v4x + v4y * v4y + v4z * v4z)
        a4x = c * v4x + (wy * v4z - wz * v4y)
        a4y = c * v4y + (wz * v4x - wx * v4z)
        a4z = c * v4z - g + (wx * v4y - wy * v4x)
        h6 = h / 6.0
        return (
            px + h6 * (vx + 2.0 * (v2x + v3x) + v4x),
            py + h6 * (vy + 2.0 * (v2y + v3y) + v4y),
            pz + h6 * (vz + 2.0 * (v2z + v3z) + v4z),
            vx + h6 * (a1x + 2.0 * (a2x + a3x) + a4x),
            vy + h6 * (a1y + 2.0 * (a2y + a3y) + a4y),
            vz + h6 * (a1z + 2.0 * (a2z + a3z) + a4z),
        )

    def _rk4_drag(self, s: _State, h: float) -> _State:
        """rk4() without the Magnus term, acc() inlined (the same operations in the same order)."""
        px, py, pz, vx, vy, vz = s
        kd, g = self.kd, self.g
        c = -kd * math.sqrt(vx * vx + vy * vy + vz * vz)
        a1x, a1y, a1z = c * vx, c * vy, c * vz - g
        hh = 0.5 * h
        v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
        c = -kd * math.sqrt(v2x * v2x + v2y * v2y + v2z * v2z)
        a2x, a2y, a2z = c * v2x, c * v2y, c * v2z - g
        v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
        c = -kd * math.sqrt(v3x * v3x + v3y * v3y + v3z * v3z)
        a3x, a3y, a3z = c * v3x, c * v3y, c * v3z - g
        v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
        c = -kd * math.sqrt(v4x * v4x + v4y * v4y + v4z * v4z)
        a4x, a4y, a4z = c * v4x, c * v4y, c * v4z - g
        h6 = h / 6.0
        return (
            px + h6 * (vx + 2.0 * (v2x + v3x) + v4x),
            py + h6 * (vy + 2.0 * (v2y + v3y) + v4y),
            pz + h6 * (vz + 2.0 * (v2z + v3z) + v4z),
            vx + h6 * (a1x + 2.0 * (a2x + a3x) + a4x),
            vy + h6 * (a1y + 2.0 * (a2y + a3y) + a4y),
            vz + h6 * (a1z + 2.0 * (a2z + a3z) + a4z),
        )

    def rk4_stages(self, s: _State, h: float) -> tuple[_State, tuple[float, ...]]:
        """rk4(s, h) and its four stage velocities (v, v2, v3, v4) flat, for the Jacobian (rk4_jac's).

        acc() inlined (the same operations in the same order: bit for bit, tests/unit/test_planner_fast_paths.py):
        the estimator's 2 ms steps call it for every step of every interval.
        """
        px, py, pz, vx, vy, vz = s
        kd, g = self.kd, self.g
        wx, wy, wz = self.mw  # (0, 0, 0) without Magnus: not added then, as in acc()
        mag = self.mag
        hh = 0.5 * h
        c = -kd * math.sqrt(vx * vx + vy * vy + vz * vz)
        a1x, a1y, a1z = c * vx, c * vy, c * vz - g
        if mag:
            a1x, a1y, a1z = a1x + (wy * vz - wz * vy), a1y + (wz * vx - wx * vz), a1z + (wx * vy - wy * vx)
        v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
        c = -kd * math.sqrt(v2x * v2x + v2y * v2y + v2z * v2z)
        a2x, a2y, a2z = c * v2x, c * v2y, c * v2z - g
        if mag:
            a2x, a2y, a2z = a2x + (wy * v2z - wz * v2y), a2y + (wz * v2x - wx * v2z), a2z + (wx * v2y - wy * v2x)
        v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
        c = -kd * math.sqrt(v3x * v3x + v3y * v3y + v3z * v3z)
        a3x, a3y, a3z = c * v3x, c * v3y, c * v3z - g
        if mag:
            a3x, a3y, a3z = a3x + (wy * v3z - wz * v3y), a3y + (wz * v3x - wx * v3z), a3z + (wx * v3y - wy * v3x)
        v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
        c = -kd * math.sqrt(v4x * v4x + v4y * v4y + v4z * v4z)
        a4x, a4y, a4z = c * v4x, c * v4y, c * v4z - g
        if mag:
            a4x, a4y, a4z = a4x + (wy * v4z - wz * v4y), a4y + (wz * v4x - wx * v4z), a4z + (wx * v4y - wy * v4x)
        h6 = h / 6.0
        s1 = (
            px + h6 * (vx + 2.0 * (v2x + v3x) + v4x),
            py + h6 * (vy + 2.0 * (v2y + v3y) + v4y),
            pz + h6 * (vz + 2.0 * (v2z + v3z) + v4z),
            vx + h6 * (a1x + 2.0 * (a2x + a3x) + a4x),
            vy + h6 * (a1y + 2.0 * (a2y + a3y) + a4y),
            vz + h6 * (a1z + 2.0 * (a2z + a3z) + a4z),
        )
        return s1, (vx, vy, vz, v2x, v2y, v2z, v3x, v3y, v3z, v4x, v4y, v4z)

    def over_table(self, s: _State) -> bool:
        return abs(s[0]) <= self.hx and abs(s[1]) <= self.hy

    def bounce(self, s: _State) -> _State:
        return self.bounce_spin(s)[0]

    def spin_free_contact(self) -> bool:
        """Whether the contact's slip is the centre's tangential velocity (no spin about x or y)."""
        return self.w[0] == 0.0 and self.w[1] == 0.0

    def bounce_spin(self, s: _State) -> tuple[_State, tuple[float, float, float]]:
        """The velocity reset at a contact and the spin it leaves [rad/s].

        Friction law (table_friction > 0) on the contact point's slip u = v_T + r w x (-e_z), i.e.
        (v_x - r w_y, v_y + r w_x): the ball slides for the whole contact, v_T -= mu (1 + e_n) |v_z| u/|u|,
        or reaches the rolling limit, v_T -= (1 - k_roll) u. Without spin about x and y, u = v_T: the
        law of tangential_ratio. The impulse also spins the ball: w_x += g dv_y, w_y -= g dv_x with
        g = 3 lambda / (2 r) (thin shell); w_z stays (no torsional friction, as MuJoCo's condim 3).
        """
        w = self.w
        if self.mu1e == 0.0:
            return (s[0], s[1], s[2], self.cx * s[3], self.cy * s[4], -self.en * s[5]), w
        vx, vy, vz = s[3], s[4], s[5]
        if self.spin_free_contact():
            k = self.tangential_ratio(vx, vy, vz)[0]
            ox, oy = k * vx, k * vy
        else:
            dx, dy = self.slip_impulse(vx, vy, vz)[0:2]
            ox, oy = vx + dx, vy + dy
        g = 1.5 * max(self.lev0 - self.lev1 * abs(vz), 0.0) / self.r
        w_out = (w[0] + g * (oy - vy), w[1] - g * (ox - vx), w[2])
        return (s[0], s[1], s[2], ox, oy, -self.en * vz), w_out

    def slip_impulse(self, vx: float, vy: float, vz: float) -> tuple[float, float, np.ndarray]:
        """Friction law with spin: the change (dv_x, dv_y) [m/s] and its derivative d(dv_x, dv_y)/d(v) (2x3)."""
        r = self.r
        ux, uy = vx - r * self.w[1], vy + r * self.w[0]
        un = math.sqrt(ux * ux + uy * uy)
        az = abs(vz)
        sz = -1.0 if vz < 0.0 else 1.0  # d|v_z|/dv_z
        k_roll = max(self.kr0 - self.kr1 * az, 0.0)
        D = np.zeros((2, 3))
        if un <= 1e-9:
            return 0.0, 0.0, D
        slide = self.mu1e * az
        if slide < (1.0 - k_roll) * un:  # slides for the whole contact
            ex, ey = ux / un, uy / un
            c = slide / un
            D[0, 0:2] = (-c * (1.0 - ex * ex), c * ex * ey)
            D[1, 0:2] = (c * ex * ey, -c * (1.0 - ey * ey))
            D[:, 2] = (-self.mu1e * sz * ex, -self.mu1e * sz * ey)
            return -slide * ex, -slide * ey, D
        f = 1.0 - k_roll
        D[0, 0] = D[1, 1] = -f
        if self.kr0 - self.kr1 * az > 0.0:
            D[:, 2] = (-self.kr1 * sz * ux, -self.kr1 * sz * uy)
        return -f * ux, -f * uy, D

    def tangential_ratio(self, vx: float, vy: float, vz: float) -> tuple[float, float, float, float]:
        """Friction law: the ratio k and its derivatives dk/dv_x, dk/dv_y, dk/dv_z (v_z < 0 at contact)."""
        vt = math.sqrt(vx * vx + vy * vy)
        az = abs(vz)
        k_roll = self.kr0 - self.kr1 * az
        if vt > 1e-9:
            k_slide = 1.0 - self.mu1e * az / vt
            if k_slide >= k_roll:
                c = self.mu1e * az / (vt * vt * vt)
                return k_slide, c * vx, c * vy, self.mu1e / vt * (1.0 if vz < 0.0 else -1.0)
        return max(k_roll, 0.0), 0.0, 0.0, (self.kr1 if vz < 0.0 else -self.kr1) if k_roll > 0.0 else 0.0

    def reset_jac(self, s_in: _State) -> np.ndarray:
        """d s_out / d s_in (6x6) of the contact's velocity reset at a fixed contact state (and spin)."""
        if self.mu1e == 0.0:
            return np.diag([1.0, 1.0, 1.0, self.cx, self.cy, -self.en])
        vx, vy, vz = s_in[3], s_in[4], s_in[5]
        if not self.spin_free_contact():
            D = self.slip_impulse(vx, vy, vz)[2]
            DR = np.eye(6)
            DR[3:5, 3:6] += D
            DR[5, 5] = -self.en
            return DR
        k, kx, ky, kz = self.tangential_ratio(vx, vy, vz)
        DR = np.eye(6)
        DR[3, 3:6] = (k + vx * kx, vx * ky, vx * kz)
        DR[4, 3:6] = (vy * kx, k + vy * ky, vy * kz)
        DR[5, 5] = -self.en
        return DR

    # -- stepping with the contact ---------------------------------------------------------------
    def plane_time(self, s: _State, s1: _State, h: float, idx: int, level: float, with_contact: bool) -> float:
        """Instant tau in [0, h] at which coordinate idx (0..2) of the flight from s equals level.

        Newton on the sub-step length, each iterate re-integrated from s with the same RK4, so the
        returned instant is consistent with the integrator (position error ~1e-12 m) and smooth in s.
        """
        g0, g1 = s[idx] - level, s1[idx] - level
        tau = h * g0 / (g0 - g1) if g0 != g1 else 0.5 * h
        for _ in range(_NEWTON_ITERS):
            st = self.step(s, tau)[0] if with_contact else self.rk4(s, tau)
            gt = st[idx] - level
            if abs(gt) < _EVENT_TOL:
                break
            rate = st[3 + idx]
            if rate == 0.0:
                break
            tau = min(max(tau - gt / rate, 0.0), h)
        return tau

    def step(self, s: _State, h: float) -> tuple[_State, _Contact | None]:
        """Advance by h [s] with at most one table contact (a 2 ms step cannot hold two)."""
        if not self.table or h <= 0.0:
            return (self.rk4(s, h) if h > 0.0 else s), None
        r = self.r
        if s[5] < 0.0 and r - _PENETRATION_TOL < s[2] < r and self.over_table(s):
            sb, wb = self.bounce_spin(s)
            after = self.with_spin(wb)
            return after.rk4(sb, h), _Contact(0.0, s, sb, after)
        s1 = self.rk4(s, h)
        if s[2] >= r > s1[2]:
            tau = self.plane_time(s, s1, h, 2, r, with_contact=False)
            sc = self.rk4(s, tau)
            if self.over_table(sc):
                sb, wb = self.bounce_spin(sc)
                after = self.with_spin(wb)
                return after.rk4(sb, h - tau), _Contact(tau, sc, sb, after)
        return s1, None

    def steps(self, s: _State, n: int, stop_y: float = -math.inf, floor_z: float = -math.inf
              ) -> tuple[list[_State], list[tuple[float, float, float]], list[_Contact], _Flight, bool]:
        """Up to n steps of h from s: `s, c = fl.step(s, h); fl = fl.advance(c, h)` n times, bit for bit.

        A spinning ball's free steps (no contact possible in them) are taken by the compiled loop
        flight_kernels.free_steps, _rk4_mag's and decay()'s operations in the same order (bit for bit:
        tests/unit/test_planner_fast_paths.py); other steps go through step() and advance(). The planner's
        candidate flight and plane crossings are ~100 such steps.
        Returns (the state after each step, the spin [rad/s] after each step, the contacts on the way, the flight
        for the next step, crossing_next). Stops early before a step that crosses y = stop_y downward
        (s[1] > stop_y >= s1[1]: crossing_next, the step not taken), or after a step that ends below floor_z [m].
        """
        fl = self
        h = fl.h
        states: list[_State] = []
        spins: list[tuple[float, float, float]] = []
        contacts: list[_Contact] = []
        while len(states) < n:
            if fl.mag:  # the free steps up to the next one that may touch the table, compiled
                s, stop = fl._free_steps(s, n - len(states), stop_y, floor_z, states, spins)
                if stop == fk.CROSSING_NEXT:
                    return states, spins, contacts, fl, True
                if stop != fk.CONTACT_NEXT:  # n steps taken, or below the floor
                    break
            py = s[1]
            s1, contact = fl.step(s, h)
            if py > stop_y >= s1[1]:
                return states, spins, contacts, fl, True
            if contact is not None:
                contacts.append(contact)
            fl = fl.advance(contact, h)
            states.append(s1)
            spins.append(fl.w)
            s = s1
            if s1[2] < floor_z:
                break
        return states, spins, contacts, fl, False

    def _free_steps(self, s: _State, n: int, stop_y: float, floor_z: float, states: list[_State],
                    spins: list[tuple[float, float, float]]) -> tuple[_State, int]:
        """steps()' free steps of this spinning flight, compiled: appends them (their states and spins),
        decays the spin in place, and returns (the state after them, flight_kernels' stop)."""
        out_s, out_w = np.empty((n, 6)), np.empty((n, 3))
        w, mw = np.array(self.w), np.array(self.mw)
        k, stop, self.wn = fk.free_steps(np.array(s), w, mw, self.wn, self.law, self.table, n, stop_y, floor_z,
                                         out_s, out_w)
        if k:
            states.extend(map(tuple, out_s[:k].tolist()))
            spins.extend(map(tuple, out_w[:k].tolist()))
            self.w, self.mw = tuple(w.tolist()), tuple(mw.tolist())
            s = states[-1]
        return s, stop

    # -- Jacobians -------------------------------------------------------------------------------
    def acc_jac(self, vx: float, vy: float, vz: float) -> np.ndarray:
        v = np.array([vx, vy, vz])
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        J = np.zeros((3, 3))
        if speed > 1e-12 and self.kd != 0.0:
            J -= self.kd * (speed * np.eye(3) + np.outer(v, v) / speed)
        if self.mag:
            wx, wy, wz = self.mw
            J += np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
        return J

    def rk4_jac(self, s: _State, h: float) -> tuple[_State, np.ndarray]:
        """RK4 step and its exact derivative d s1 / d s (6x6), from the same stage velocities."""
        s1 = self.rk4(s, h)
        vx, vy, vz = s[3], s[4], s[5]
        hh = 0.5 * h
        a1 = self.acc(vx, vy, vz)
        v2 = (vx + hh * a1[0], vy + hh * a1[1], vz + hh * a1[2])
        a2 = self.acc(*v2)
        v3 = (vx + hh * a2[0], vy + hh * a2[1], vz + hh * a2[2])
        a3 = self.acc(*v3)
        v4 = (vx + h * a3[0], vy + h * a3[1], vz + h * a3[2])
        J1, J2, J3, J4 = self.acc_jac(vx, vy, vz), self.acc_jac(*v2), self.acc_jac(*v3), self.acc_jac(*v4)
        eye = np.eye(3)
        d2 = eye + hh * J1
        d3 = eye + hh * (J2 @ d2)
        d4 = eye + h * (J3 @ d3)
        M = np.eye(6)
        M[0:3, 3:6] = (h / 6.0) * (eye + 2.0 * (d2 + d3) + d4)
        M[3:6, 3:6] = eye + (h / 6.0) * (J1 + 2.0 * (J2 @ d2 + J3 @ d3) + J4 @ d4)
        return s1, M

    def saltation(self, s_in: _State, s_out: _State, after: _Flight | None = None) -> np.ndarray:
        """Jacobian of the contact map including the dependence of the contact instant on the state.

        Xi = DR + (f+ - DR f-) grad(g)^T / (grad(g)^T f-) with guard g = z - r, reset Jacobian
        DR = d s_out / d s_in (diag(1, 1, 1, c_x, c_y, -e_n) for the fixed multipliers), f = (v, a(v))
        before (-) and after (+) the contact.
        """
        DR = self.reset_jac(s_in)
        f_minus = np.array([*s_in[3:6], *self.acc(*s_in[3:6])])
        f_plus = np.array([*s_out[3:6], *(after or self).acc(*s_out[3:6])])
        Xi = DR.copy()
        Xi[:, 2] += (f_plus - DR @ f_minus) / s_in[5]
        return Xi

    def step_jac(self, s: _State, h: float) -> tuple[_State, np.ndarray, _Contact | None]:
        """step() with the 6x6 derivative of the step map, through a contact by the saltation matrix."""
        s1, c = self.step(s, h)
        if c is None:
            return s1, self.rk4_jac(s, h)[1], None
        if c.tau == 0.0:  # already touching: the reset is applied at once, no timing sensitivity
            DR = self.reset_jac(c.s_in)
            s1, M2 = c.after.rk4_jac(c.s_out, h)
            return s1, M2 @ DR, c
        _, M1 = self.rk4_jac(s, c.tau)
        s1, M2 = c.after.rk4_jac(c.s_out, h - c.tau)
        return s1, M2 @ self.saltation(c.s_in, c.s_out, c.after) @ M1, c


def _state(p_WB: ArrayLike, v_WB: ArrayLike) -> _State:
    p = np.asarray(p_WB, dtype=float).reshape(3)
    v = np.asarray(v_WB, dtype=float).reshape(3)
    s = (float(p[0]), float(p[1]), float(p[2]), float(v[0]), float(v[1]), float(v[2]))
    if not all(map(math.isfinite, s)):  # (on the floats: numpy's checks cost more than a flight step)
        raise ValueError("ball state must be finite")
    return s


def _pv(s: _State) -> tuple[np.ndarray, np.ndarray]:
    return np.array(s[0:3]), np.array(s[3:6])


def _n_steps(duration: float, h: float) -> tuple[int, float]:
    """Full steps and remainder [s] for a duration, robust to duration being a float multiple of h."""
    n = math.floor(duration / h + 1e-9)
    rem = duration - n * h
    return n, (rem if rem > 1e-12 else 0.0)


_DEFAULT = BallModelParams()


def acceleration(v_WB: ArrayLike, params: BallModelParams = _DEFAULT, spin_W: ArrayLike | None = None) -> np.ndarray:
    """Ball acceleration [m/s^2] in W for velocities v_WB [m/s] of shape (..., 3) (vectorised).

    a = -g e_z - k_D |v| v + k_M (w x v): gravity, quadratic drag, optional lumped Magnus with spin
    spin_W [rad/s] in W.
    """
    v = np.asarray(v_WB, dtype=float)
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    a = -params.drag_k * speed * v
    a[..., 2] -= params.g
    if spin_W is not None and params.magnus_coeff != 0.0:
        a = a + params.magnus_coeff * np.cross(np.asarray(spin_W, dtype=float), v)
    return a


def acceleration_jacobian(
    v_WB: ArrayLike, params: BallModelParams = _DEFAULT, spin_W: ArrayLike | None = None
) -> np.ndarray:
    """d a / d v (3x3) [1/s] at one velocity v_WB [m/s]: drag -k_D (|v| I + v v^T / |v|) + Magnus."""
    v = np.asarray(v_WB, dtype=float).reshape(3)
    return _Flight(params, spin_W).acc_jac(float(v[0]), float(v[1]), float(v[2]))


def bounce_velocity(v_WB: ArrayLike, params: BallModelParams = _DEFAULT) -> np.ndarray:
    """Velocity [m/s] just after a table contact, given the one just before, shape (..., 3).

    The fixed multipliers (RL no-spin model), or the friction law when params.table_friction > 0.
    """
    v = np.asarray(v_WB, dtype=float)
    if params.table_friction == 0.0:
        return v * np.array([params.table_tangential_x, params.table_tangential_y, -params.table_restitution])
    fl = _Flight(params, None)
    flat = v.reshape(-1, 3)
    out = np.empty_like(flat)
    for i, (vx, vy, vz) in enumerate(flat):
        k = fl.tangential_ratio(float(vx), float(vy), float(vz))[0]
        out[i] = (k * vx, k * vy, -fl.en * vz)
    return out.reshape(v.shape)


def propagate(
    p_WB: ArrayLike,
    v_WB: ArrayLike,
    duration: float,
    params: BallModelParams = _DEFAULT,
    spin_W: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Fly the ball for duration [s] >= 0 with table contacts.

    Returns (p_WB [m], v_WB [m/s], bounces): the end state and the ball-centre positions [m] of the
    table contacts on the way, in order. Fixed steps of params.dt, then one shorter step for the
    remainder, so the result does not depend on how a caller splits the time (up to rounding).
    """
    p, v, _, bounces = propagate_spin(p_WB, v_WB, duration, params, spin_W)
    return p, v, bounces


def propagate_spin(
    p_WB: ArrayLike,
    v_WB: ArrayLike,
    duration: float,
    params: BallModelParams = _DEFAULT,
    spin_W: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """propagate() that also returns the spin at the end [rad/s]: (p_WB, v_WB, w_WB, bounces).

    The spin changes at a friction bounce (Fl.bounce_spin) and decays in the air (params.spin_decay).
    """
    if duration < 0.0:
        raise ValueError("duration must be >= 0")
    fl = _Flight(params, spin_W)
    s = _state(p_WB, v_WB)
    n, rem = _n_steps(duration, fl.h)
    states, _, contacts, fl, _ = fl.steps(s, n)
    if states:
        s = states[-1]
    bounces = [np.array(c.s_in[0:3]) for c in contacts]
    if rem:
        s, c = fl.step(s, rem)
        if c is not None:
            bounces.append(np.array(c.s_in[0:3]))
        fl = fl.advance(c, rem)
    p, v = _pv(s)
    return p, v, np.array(fl.w), bounces


def propagate_with_jacobian(
    p_WB: ArrayLike,
    v_WB: ArrayLike,
    duration: float,
    params: BallModelParams = _DEFAULT,
    spin_W: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """propagate() plus the state-transition Jacobian Phi = d(p, v)_end / d(p, v)_start (6x6).

    Returns (p_WB [m], v_WB [m/s], Phi, bounces). Phi is the exact derivative of the discrete RK4 map
    (variational equations on the RK4 stages), carried through a table contact by the saltation
    matrix, so an EKF can map its covariance across a bounce. The spin is a parameter of the flight,
    not a state: Phi holds it fixed (the spin a bounce leaves depends on the state; Phi leaves that out).
    """
    p, v, _, Phi, bounces = propagate_spin_with_jacobian(p_WB, v_WB, duration, params, spin_W)
    return p, v, Phi, bounces


def propagate_spin_with_jacobian(
    p_WB: ArrayLike,
    v_WB: ArrayLike,
    duration: float,
    params: BallModelParams = _DEFAULT,
    spin_W: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """propagate_with_jacobian() that also returns the spin at the end: (p_WB, v_WB, w_WB, Phi, bounces)."""
    if duration < 0.0:
        raise ValueError("duration must be >= 0")
    fl = _Flight(params, spin_W)
    s = _state(p_WB, v_WB)
    n, rem = _n_steps(duration, fl.h)
    steps = [fl.h] * n + ([rem] if rem else [])
    stages: list[float] = []  # the RK4 stage velocities of every step, flat (4 x 3 per step)
    mws: list[tuple[float, float, float]] = []  # k_M w of every step (the spin changes at a bounce, decays)
    through_contact: dict[int, np.ndarray] = {}  # step index -> its Jacobian, where a contact may happen
    bounces: list[np.ndarray] = []
    r = fl.r
    hx, hy = fl.hx + 0.05, fl.hy + 0.05  # a step moves the ball < 5 cm: beyond that, no contact this step
    for k, h in enumerate(steps):
        s1, v = fl.rk4_stages(s, h)  # = step(s, h) unless the centre is at or goes below z = r over the table
        c = None
        if fl.table and (s[2] < r or s1[2] < r) and abs(s[0]) <= hx and abs(s[1]) <= hy:
            # a contact may happen: step_jac decides (numpy, rare)
            s1, through_contact[k], c = fl.step_jac(s, h)
            if c is not None:
                bounces.append(np.array(c.s_in[0:3]))
        stages.extend(v)
        mws.append(fl.mw)
        s = s1
        fl = fl.advance(c, h)
    Phi = np.eye(6)
    if steps:
        M = _rk4_jacobians(fl, np.array(stages).reshape(len(steps), 4, 3), steps, np.array(mws))
        for k in range(len(steps)):
            Phi = through_contact.get(k, M[k]) @ Phi
    p, v = _pv(s)
    return p, v, np.array(fl.w), Phi, bounces


def _rk4_jacobians(fl: _Flight, V: np.ndarray, steps: list[float], MW: np.ndarray | None = None) -> np.ndarray:
    """rk4_jac's derivative d s1 / d s (m, 6, 6) of m free-flight steps from their stage velocities V (m, 4, 3).

    The same variational RK4 as _Flight.rk4_jac (exact derivative of the discrete map), evaluated for
    all steps in a handful of batched operations instead of ~30 small numpy calls per step. MW (m, 3): the
    Magnus k_M w of each step (default: fl's for all).
    """
    h = np.array(steps)[:, None]
    speed = np.sqrt(np.sum(V * V, axis=-1))[..., None, None]
    eye = np.eye(3)
    moving = speed > 1e-12
    J = -fl.kd * (speed * eye + V[..., :, None] * V[..., None, :] / np.where(moving, speed, 1.0))
    J = np.where(moving, J, 0.0)
    if MW is None:
        MW = np.tile(np.array(fl.mw), (len(steps), 1))
    if np.any(MW != 0.0):
        wx, wy, wz = MW[:, 0], MW[:, 1], MW[:, 2]
        skew = np.zeros((len(steps), 1, 3, 3))  # [k_M w]x of each step, the same for its four stages
        skew[:, 0, 0, 1], skew[:, 0, 0, 2] = -wz, wy
        skew[:, 0, 1, 0], skew[:, 0, 1, 2] = wz, -wx
        skew[:, 0, 2, 0], skew[:, 0, 2, 1] = -wy, wx
        J = J + skew
    J1, J2, J3, J4 = J[:, 0], J[:, 1], J[:, 2], J[:, 3]
    hb = h[:, :, None]
    d2 = eye + 0.5 * hb * J1
    J2d2 = J2 @ d2
    d3 = eye + 0.5 * hb * J2d2
    J3d3 = J3 @ d3
    d4 = eye + hb * J3d3
    M = np.zeros((len(steps), 6, 6))
    M[:, 0:3, 0:3] = eye
    M[:, 0:3, 3:6] = (hb / 6.0) * (eye + 2.0 * (d2 + d3) + d4)
    M[:, 3:6, 3:6] = eye + (hb / 6.0) * (J1 + 2.0 * (J2d2 + J3d3) + J4 @ d4)
    return M


def predict_trajectory(
    p_WB: ArrayLike,
    v_WB: ArrayLike,
    t0: float,
    t_end: float,
    dt: float,
    params: BallModelParams = _DEFAULT,
    spin_W: ArrayLike | None = None,
    until_fallen: bool = False,
) -> Trajectory:
    """Samples of the flight at t0, t0 + dt, ... <= t_end [s], from the state (p_WB, v_WB) at t0.

    The integration grid is params.dt from t0 whatever the sampling dt; a sample between grid points
    is a partial step from the grid point before it, so samples equal propagate() to the same time.
    until_fallen (with dt = params.dt and t0 = 0: the samples are the grid): the samples end with the first
    one below the floor (params.floor_z + r) from which the ball cannot rise back before t_end (falling, and
    the Magnus lift below g up to t_end: k_M |w| (|v| + g T) < g, since without a contact |w| only decays and
    |v| grows by at most g T); the samples after it would all be below that one, falling, with no contact.
    """
    if dt <= 0.0 or t_end < t0:
        raise ValueError("need dt > 0 and t_end >= t0")
    fl = _Flight(params, spin_W)
    s = _state(p_WB, v_WB)
    n_samples = math.floor((t_end - t0) / dt + 1e-9) + 1
    ts = t0 + dt * np.arange(n_samples)
    if dt == fl.h and t0 == 0.0:  # every sample is a grid point (the loop below takes no partial step then)
        w0 = fl.w  # (steps() decays fl in place)
        n = n_samples - 1
        floor_z = params.floor_z + params.ball_radius if until_fallen else -math.inf
        states, spins, _, fl, _ = fl.steps(s, n, floor_z=floor_z)
        if len(states) < n:  # stopped below the floor: the end, unless the ball could still rise back
            vx, vy, vz = states[-1][3:6]
            speed = math.sqrt(vx * vx + vy * vy + vz * vz)
            if not (vz < 0.0 and fl.km * fl.wn * (speed + fl.g * (n - len(states)) * fl.h) < fl.g):
                more, more_spins, _, _, _ = fl.steps(states[-1], n - len(states))
                states, spins = states + more, spins + more_spins
        out = np.array([s, *states])
        spin = np.array([w0, *spins])
        return Trajectory(t=ts[: len(out)], p_WB=out[:, 0:3].copy(), v_WB=out[:, 3:6].copy(), w_WB=spin)
    out = np.empty((n_samples, 6))
    spin = np.empty((n_samples, 3))
    grid_k = 0  # s is the state at t0 + grid_k * h
    for i, t in enumerate(ts):
        elapsed = t - t0
        n, rem = _n_steps(elapsed, fl.h)
        while grid_k < n:
            s, c = fl.step(s, fl.h)
            fl = fl.advance(c, fl.h)
            grid_k += 1
        if rem:
            out[i], c = fl.step(s, rem)
            spin[i] = (fl if c is None else c.after).w  # (the decay over the partial step left out)
        else:
            out[i], spin[i] = s, fl.w
    return Trajectory(t=ts, p_WB=out[:, 0:3].copy(), v_WB=out[:, 3:6].copy(), w_WB=spin)


def predict_plane_crossing(
    p_WB: ArrayLike,
    v_WB: ArrayLike,
    t: float,
    y_plane: float,
    after_bounce: bool = True,
    params: BallModelParams = _DEFAULT,
    t_max: float = 2.0,
    spin_W: ArrayLike | None = None,
) -> PlaneCrossing | None:
    """When and where the incoming ball's centre crosses y_W = y_plane [m] moving toward the robot.

    The state (p_WB [m], v_WB [m/s]) is at time t [s]. With after_bounce, only a crossing after a table
    contact on the robot's court (y_W < 0) counts: that is the ball the robot should hit. Returns None
    if no such crossing happens within t_max [s] or before the ball falls to the floor.
    """
    fl = _Flight(params, spin_W)
    s = _state(p_WB, v_WB)
    floor = params.floor_z + params.ball_radius
    need_bounce = after_bounce
    bounces = 0
    elapsed = 0.0
    h = fl.h
    n_steps = math.ceil(t_max / h)
    k = 0
    while k < n_steps:
        if fl.mag:  # a spinning ball: the steps up to the plane in one call (_Flight.steps, inlined), then this one
            states, _, contacts, fl, crossing_next = fl.steps(s, n_steps - k, y_plane, floor)
            for c in contacts:
                bounces += 1
                if c.s_in[1] < 0.0:
                    need_bounce = False
            for _ in states:
                elapsed += h
            k += len(states)
            if states:
                s = states[-1]
                if s[2] < floor:
                    return None
            if not crossing_next:
                continue
        k += 1
        s1, c = fl.step(s, h)
        crossing = s[1] > y_plane >= s1[1]
        if crossing:
            tau = fl.plane_time(s, s1, h, 1, y_plane, with_contact=True)
            sc, c_before = fl.step(s, tau)
            n_before = bounces + (c_before is not None)
            robot_bounce = c_before is not None and c_before.s_in[1] < 0.0
            if sc[4] < 0.0 and (not need_bounce or robot_bounce):
                p, v = _pv(sc)
                w = (c_before.after if c_before is not None else fl).w
                return PlaneCrossing(t=t + elapsed + tau, p_WB=p, v_WB=v, n_bounces=n_before, w_WB=np.array(w))
        if c is not None:
            bounces += 1
            if c.s_in[1] < 0.0:
                need_bounce = False
        s = s1
        fl = fl.advance(c, h)
        elapsed += h
        if s[2] < floor:
            return None
        if not fl.mag and s[1] < y_plane and s[4] <= 0.0 and not need_bounce:
            return None  # past the plane and still receding from it: without spin v_y cannot turn
    return None


def _outgoing(
    fl: _Flight, s: _State, t_max: float, want_net: bool = True
) -> tuple[tuple[float, _State, int] | None, tuple[float, _Contact] | None]:
    """Fly an outgoing ball: (net crossing (t, state, bounces before), first descent to z = r).

    With fl.table the second item is the first table contact; without it, the first descending
    crossing of the plane z = r anywhere (a smooth function of the start state, for shooting).
    Stops when both are found (or only the second, without want_net), at the floor, or at t_max [s].
    """
    h = fl.h
    r = fl.r
    floor = fl.params.floor_z + r
    if not fl.table:
        return _outgoing_free(fl, s, t_max, want_net)[:2]
    net = None
    land = None
    bounces = 0
    elapsed = 0.0
    for _ in range(math.ceil(t_max / h)):
        s1, c = fl.step(s, h)
        if net is None and s[1] < 0.0 <= s1[1]:
            tau = fl.plane_time(s, s1, h, 1, 0.0, with_contact=True)
            sc, cb = fl.step(s, tau)
            net = (elapsed + tau, sc, bounces + (cb is not None))
        if land is None:
            if c is not None:
                land = (elapsed + c.tau, c)
            elif not fl.table and s[2] >= r > s1[2]:
                tau = fl.plane_time(s, s1, h, 2, r, with_contact=False)
                sc = fl.rk4(s, tau)
                land = (elapsed + tau, _Contact(tau, sc, fl.bounce(sc), fl))
        bounces += c is not None
        s = s1
        elapsed += h
        if land is not None and (net is not None or not want_net):
            break
        if s1[2] < floor:
            break
    return net, land


_Mark = tuple[int, _State, _State]
"""(step index k, state at the step's start, state at its end) of a flight"""


def _outgoing_free(
    fl: _Flight, s: _State, t_max: float, want_net: bool, watch_y: float = -math.inf
) -> tuple[tuple[float, _State, int] | None, tuple[float, _Contact] | None, _Mark | None]:
    """_outgoing without the table (shooting's flights): the same steps and events, no step() per step.

    The steps between events are flown by the compiled loop flight_kernels.free_to_event (fl.rk4's
    operations in the same order, bit for bit: tests/unit/test_planner_fast_paths.py), the events (the net
    plane, the descent to z = r) here. Third item: the first step that crosses the plane y = watch_y upward
    (goal_solver's table-end check reads it instead of flying the same steps again), or None.
    """
    h = fl.h
    r = fl.r
    floor = fl.params.floor_z + r
    rk4 = fl.rk4
    net = None
    land = None
    mark = None
    elapsed = 0.0
    n = math.ceil(t_max / h)
    k = 0
    at, after, mw = np.array(s), np.empty(6), np.array(fl.mw)
    while k < n:
        taken, stop, elapsed = fk.free_to_event(at, mw, fl.mag, fl.law, n - k, elapsed, net is None, land is None,
                                                watch_y if mark is None else -math.inf, floor, after)
        k += taken
        if stop != fk.EVENT:
            break
        s, s1 = tuple(at.tolist()), tuple(after.tolist())
        if net is None and s[1] < 0.0 <= s1[1]:
            tau = fl.plane_time(s, s1, h, 1, 0.0, with_contact=False)
            net = (elapsed + tau, rk4(s, tau) if tau > 0.0 else s, 0)
        if land is None and s[2] >= r > s1[2]:
            tau = fl.plane_time(s, s1, h, 2, r, with_contact=False)
            sc = rk4(s, tau)
            land = (elapsed + tau, _Contact(tau, sc, fl.bounce(sc), fl))
        if mark is None and s[1] < watch_y <= s1[1]:
            mark = (k, s, s1)
        at[:] = after
        elapsed += h
        k += 1
        if land is not None and (net is not None or not want_net):
            break
        if s1[2] < floor:
            break
    return net, land, mark


def _net_crossing(net: tuple[float, _State, int], t: float, params: BallModelParams) -> NetCrossing:
    tn, sc, nb = net
    p, v = _pv(sc)
    return NetCrossing(
        t=t + tn,
        p_WB=p,
        v_WB=v,
        clearance=float(p[2] - params.ball_radius - params.net_height),
        within_net_span=bool(abs(p[0]) <= params.half_width + params.net_overhang),
        n_bounces=nb,
    )


def _bounce(land: tuple[float, _Contact], t: float) -> Bounce:
    tl, c = land
    return Bounce(t=t + tl, p_WB=np.array(c.s_in[0:3]), v_in_WB=np.array(c.s_in[3:6]), v_out_WB=np.array(c.s_out[3:6]))


def fly_outgoing(
    p_WB: ArrayLike,
    v_WB: ArrayLike,
    t: float = 0.0,
    params: BallModelParams = _DEFAULT,
    t_max: float = 2.0,
    spin_W: ArrayLike | None = None,
    table: bool = True,
) -> tuple[NetCrossing | None, Bounce | None]:
    """Net crossing and first bounce of an outgoing ball in one flight, from a state at time t [s].

    With table=False the ball flies through the table and the "bounce" is the first descent of its
    centre to z = r anywhere (reported with the reflected velocity): a smooth function of the start
    state, which is what shooting needs. With table=True it is the first table contact.
    """
    net, land = _outgoing(_Flight(params, spin_W, table=table), _state(p_WB, v_WB), t_max)
    return (
        None if net is None else _net_crossing(net, t, params),
        None if land is None else _bounce(land, t),
    )


def find_net_crossing(
    p_WB: ArrayLike,
    v_WB: ArrayLike,
    t: float = 0.0,
    params: BallModelParams = _DEFAULT,
    t_max: float = 2.0,
    spin_W: ArrayLike | None = None,
) -> NetCrossing | None:
    """Where an outgoing ball (moving toward +y) crosses the net plane y_W = 0, or None.

    The state is at time t [s]; the crossing height is that of the ball centre above the surface.
    """
    net, _ = _outgoing(_Flight(params, spin_W), _state(p_WB, v_WB), t_max)
    return None if net is None else _net_crossing(net, t, params)


def find_bounce(
    p_WB: ArrayLike,
    v_WB: ArrayLike,
    t: float = 0.0,
    params: BallModelParams = _DEFAULT,
    t_max: float = 2.0,
    spin_W: ArrayLike | None = None,
) -> Bounce | None:
    """The first table contact of a ball whose state (p_WB [m], v_WB [m/s]) is at time t [s], or None.

    None if the ball misses the table and falls to the floor, or nothing happens within t_max [s].
    """
    _, land = _outgoing(_Flight(params, spin_W), _state(p_WB, v_WB), t_max, want_net=False)
    return None if land is None else _bounce(land, t)
