# ruff: noqa: N815  -- monogram field names (p_WB, v_WB, O_W) are the project style (docs/architecture.md)
"""Goal parameters of the hitting movement (Muelling & Peters 2009, section 3.2; docs/reference.md 4.2).

From the virtual hitting point p_e, the incoming ball velocity I and a chosen return (bounce point
(x_b, y_b) on the opponent's court, net-crossing height z_n), compute

1. the desired outgoing ball velocity O: the drag-free closed form (the paper's eq. (1), corrected),
   then shooting through ball_model with drag, the same flight model the estimator uses (iterations on
   a 20 ms step, the answer flown and accepted on the model's own step; warm-started from the caller's
   last shot when it passes a ShootingMemory);
2. the racket normal n = (O - I)/|O - I| (eq. (2)) and the racket speed along n from eq. (3),
   v = (O.n + eps_R I.n) / (1 + eps_R).

With the ball's incoming spin (solve_goal's w_in_W) the contact also has its tangential friction and
the return flies with the spin the racket leaves (racket_contact: measured in the world, see there):
n is then along O - I - dv_T, and the shooting flies O with that spin (Magnus, its decay as a mean).

All vectors in the world frame W [m], [m/s]; times [s]. Heights are of the ball centre in W (z = 0 on
the playing surface), so the centre is at z_t = ball radius when it touches the table.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike

from services.planner import ball_model
from services.planner.ball_model import BallModelParams

__all__ = [
    "Goal",
    "GoalDistribution",
    "GoalSolverConfig",
    "GoalTarget",
    "Infeasible",
    "InfeasibleGoalError",
    "ShootingMemory",
    "ShootingResult",
    "dragfree_outgoing_velocity",
    "mirror_law",
    "racket_contact",
    "racket_contact_inverse",
    "racket_normal",
    "racket_speed",
    "shoot_outgoing_velocity",
    "solve_goal",
]


class Infeasible(StrEnum):
    """Why a goal cannot be reached; the value is the human-readable reason."""

    NOT_BEHIND_NET = "hitting point is not on the robot's side of the net plane (need y_e < y_n)"
    TARGET_NOT_BEYOND_NET = "bounce target is not beyond the net plane (need y_b > y_n)"
    NET_TOO_LOW = (
        "net-crossing height is not above the line from the hitting point to the bounce point "
        "(square-root argument of eq. (1) <= 0)"
    )
    NOT_FINITE = "input is not finite"
    NO_CONVERGENCE = "drag-corrected shooting did not converge"
    DEGENERATE_NORMAL = "outgoing and incoming velocity coincide: racket normal undefined"


class InfeasibleGoalError(ValueError):
    """Raised by the closed forms when a goal has no solution; .reason says which condition failed."""

    def __init__(self, reason: Infeasible, detail: str = ""):
        super().__init__(f"{reason.value}{': ' + detail if detail else ''}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class GoalTarget:
    """Where the return should go: bounce point (x_b, y_b) in W [m], net-crossing height z_n [m].

    z_n is the ball centre height above the playing surface in the net plane y_W = 0.
    """

    x_b: float
    y_b: float
    z_n: float


@dataclass(frozen=True)
class GoalDistribution:
    """Distribution of plausible returns (the paper draws them; choosing them is higher-level play).

    Independent uniforms on the given closed ranges; draws need an explicit numpy Generator so that
    runs are reproducible from a seed.
    """

    x_b_range: tuple[float, float] = (-0.45, 0.45)  # [m] across the table
    y_b_range: tuple[float, float] = (0.55, 1.0)  # [m] on the opponent's court (y > 0)
    z_n_range: tuple[float, float] = (0.25, 0.40)  # [m] ball centre height over the net plane

    def __post_init__(self) -> None:
        for name in ("x_b_range", "y_b_range", "z_n_range"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"GoalDistribution.{name} must be a finite (lo, hi) with lo <= hi")
        if self.y_b_range[0] <= 0.0:
            raise ValueError("bounce targets must be on the opponent's court (y_b > 0)")

    def sample(self, rng: np.random.Generator) -> GoalTarget:
        """One target drawn with rng (never global randomness)."""
        u = rng.uniform(size=3)
        lo = np.array([self.x_b_range[0], self.y_b_range[0], self.z_n_range[0]])
        hi = np.array([self.x_b_range[1], self.y_b_range[1], self.z_n_range[1]])
        x_b, y_b, z_n = lo + u * (hi - lo)
        return GoalTarget(x_b=float(x_b), y_b=float(y_b), z_n=float(z_n))


@dataclass(frozen=True)
class GoalSolverConfig:
    """Racket restitution and the shooting solver's settings."""

    #: eps_R [-], the racket's normal coefficient of restitution: the world's, measured with the arm free over
    #: the 3 ms contact as a torque-driven arm is (0.754 at 3-12 m/s; 0.78 with the arm locked; model README step 17)
    racket_restitution: float = 0.75
    #: alpha [-]: the contact's tangential friction, dv_T = -alpha u with u the contact point's slip against the
    #: racket (racket_contact; the world's soft friction over its 3 ms contact: 0.056, fitted on 400 contacts)
    racket_friction: float = 0.056
    #: lambda [-]: lever of that friction impulse on the spin, dw = (3 lambda / (2 r)) dv_T x n (thin shell; < 1:
    #: the ball sinks into the soft contact; the world: 0.90-0.93)
    racket_spin_lever: float = 0.92
    #: fly the return with the mean of its decaying spin (ball_model's outgoing flights hold the spin constant;
    #: False when they decay it themselves): w_eff = F(c |w| T) w, see _decay_mean
    spin_decay_mean: bool = True
    spin_tol: float = 0.5  # [rad/s] shoot again when the outgoing spin of the answer moved more than this
    max_spin_iter: int = 3  # shots at most for the outgoing spin's fixed point (each warm-started)
    drag_correction: bool = True  # False: return the drag-free closed form only
    tol: float = 1e-6  # [m] stop when net-height and bounce-point residuals are all below this
    max_iter: int = 12
    t_max: float = 3.0  # [s] flight time budget for one shot
    # [s] RK4 step of the shooting's iterations (0: the answer's step throughout). The iterations only aim;
    # the answer is flown with answer_dt and must meet tol there. At 20 ms the flight differs from the
    # 0.5 ms one by < 2e-7 m, so the one answer flight almost always confirms (10x fewer steps).
    coarse_dt: float = 0.02
    # [s] RK4 step of the answer's flight, which the net, bounce and table-end checks read (0: the ball
    # model's dt). A return's net height and bounce point at 10 ms differ from the 0.5 ms flight by < 1e-8 m
    # (benchmarks/goal_step_error.py), far below tol; the ball model's 2 ms step is for the incoming
    # flight's prediction, and it made the answer flight half of a hit attempt's time.
    answer_dt: float = 0.01

    def __post_init__(self) -> None:
        if not (self.tol > 0 and self.max_iter > 0 and self.t_max > 0 and self.coarse_dt >= 0
                and self.answer_dt >= 0):
            raise ValueError("GoalSolverConfig: tol, max_iter, t_max must be > 0 and coarse_dt, answer_dt >= 0")
        if not (0.0 <= self.racket_friction <= 0.4 and 0.0 <= self.racket_spin_lever <= 1.5):
            raise ValueError("GoalSolverConfig: racket_friction must be in [0, 0.4] (0.4: rolling at once, thin "
                             "shell) and racket_spin_lever in [0, 1.5]")
        if not (self.spin_tol > 0 and self.max_spin_iter >= 1):
            raise ValueError("GoalSolverConfig: spin_tol must be > 0 and max_spin_iter >= 1")


_DEFAULT_PARAMS = BallModelParams()
_DEFAULT_CONFIG = GoalSolverConfig()


@functools.lru_cache(maxsize=16)
def _answer_model(params: BallModelParams, answer_dt: float) -> BallModelParams:
    """The ball model the goal solver flies its answers with: params with the RK4 step answer_dt (0: as is)."""
    return params if answer_dt <= 0.0 or answer_dt == params.dt else replace(params, dt=answer_dt)


def dragfree_outgoing_velocity(
    p_e: ArrayLike,
    x_b: float,
    y_b: float,
    z_n: float,
    *,
    g: float = 9.81,
    z_t: float = 0.02,
    y_n: float = 0.0,
) -> tuple[np.ndarray, float]:
    """Outgoing velocity O_W [m/s] and time to bounce t_b [s] in the drag-free model (corrected eq. (1)).

    With alpha = (y_n - y_e)/(y_b - y_e) the ball reaches the net plane at alpha t_b; requiring the
    centre to be at z_n there and at z_t (ball radius) at the bounce gives
    t_b = sqrt(2 (z_n - alpha z_t - (1 - alpha) z_e) / (g alpha (1 - alpha))) and
    O = ((x_b - x_e)/t_b, (y_b - y_e)/t_b, (z_t - z_e + g t_b^2 / 2)/t_b). Raises InfeasibleGoalError.
    """
    p = np.asarray(p_e, dtype=float).reshape(3)
    if not (np.all(np.isfinite(p)) and all(math.isfinite(q) for q in (x_b, y_b, z_n, g, z_t, y_n))):
        raise InfeasibleGoalError(Infeasible.NOT_FINITE)
    x_e, y_e, z_e = (float(c) for c in p)
    if not y_e < y_n:
        raise InfeasibleGoalError(Infeasible.NOT_BEHIND_NET, f"y_e = {y_e:.3f} m, y_n = {y_n:.3f} m")
    if not y_b > y_n:
        raise InfeasibleGoalError(Infeasible.TARGET_NOT_BEYOND_NET, f"y_b = {y_b:.3f} m, y_n = {y_n:.3f} m")
    alpha = (y_n - y_e) / (y_b - y_e)
    arg = z_n - alpha * z_t - (1.0 - alpha) * z_e
    if not arg > 0.0:
        raise InfeasibleGoalError(Infeasible.NET_TOO_LOW, f"z_n - alpha z_t - (1 - alpha) z_e = {arg:.4f} m")
    t_b = math.sqrt(2.0 * arg / (g * alpha * (1.0 - alpha)))
    O_W = np.array([(x_b - x_e) / t_b, (y_b - y_e) / t_b, (z_t - z_e + 0.5 * g * t_b * t_b) / t_b])
    return O_W, t_b


@dataclass(frozen=True)
class ShootingResult:
    """Outcome of drag-corrected shooting. residual = (z_net - z_n, x_bounce - x_b, y_bounce - y_b) [m]."""

    O_W: np.ndarray  # [m/s]
    residual: np.ndarray  # [m]
    iterations: int
    converged: bool
    t_net: float  # [s] from the hit to the net plane
    t_bounce: float  # [s] from the hit to the ball centre reaching z = r


@dataclass
class ShootingMemory:
    """The last converged shot's aim-off u - target and secant matrix J: where the next shot starts.

    Successive shots of one planner (the next goal target, the hitting point moved by one observation)
    need almost the same aim-off and Jacobian, so starting there saves most of Broyden's iterations.
    Held by the caller (PlannerCore) and updated by solve_goal: deterministic for a given call sequence.
    """

    offset: np.ndarray | None = None  # u - (z_n, x_b, y_b) [m]
    J: np.ndarray | None = None  # d miss / d u (3x3) [-]


_Flown = tuple[np.ndarray, np.ndarray, float, float, tuple | None, tuple | None, tuple | None]
"""(O_W [m/s], miss (z_net - z_n, x - x_b, y - y_b) [m], t_net [s], t_land [s], raw net, raw land,
the step that crosses the robot's table end y = -half_length (ball_model._outgoing_free) or None)"""


def _broyden(fly, u: np.ndarray, J: np.ndarray, first: _Flown, tol: float, max_iter: int):
    """Broyden's secant method on the virtual target u from (u, J) and its flight; see shoot_outgoing_velocity.

    Returns (u, J, the last accepted flight, iterations).
    """
    res = first[1]
    best = first
    it = 0
    eye = np.eye(3)
    while it < max_iter and np.max(np.abs(res)) > tol:
        it += 1
        try:
            du = -np.linalg.solve(J, res)
        except np.linalg.LinAlgError:
            J, du = eye.copy(), -res
        lam, trial = 1.0, None
        norm_res = np.linalg.norm(res)
        for _ in range(6):
            trial = fly(u + lam * du)
            if trial is not None and np.linalg.norm(trial[1]) < norm_res:
                break
            trial = None
            lam *= 0.5
        if trial is None:
            if np.array_equal(J, eye):
                break
            J = eye.copy()  # the secant model went bad: restart from "aim off by the miss"
            continue
        step = lam * du
        res_new = trial[1]
        J = J + np.outer(res_new - res - J @ step, step) / float(step @ step)  # Broyden's good update
        u, res, best = u + step, res_new, trial
    return u, J, best, it


def _shoot(
    p_e: ArrayLike,
    target: GoalTarget,
    params: BallModelParams,
    config: GoalSolverConfig,
    spin_W: ArrayLike | None,
    memory: ShootingMemory | None = None,
) -> tuple[ShootingResult, tuple | None, tuple | None, tuple | None]:
    """shoot_outgoing_velocity, plus the raw table-free flight (net, land) of the answer at the answer's step
    and that flight's step across the robot's table end (or None).

    With memory, the iterations start from its aim-off and secant matrix (else from u = target, J = I,
    which is also the fallback when that start does not converge), and a converged shot is stored there.
    """
    p = np.asarray(p_e, dtype=float).reshape(3)
    goal = np.array([target.z_n, target.x_b, target.y_b])
    s0 = (float(p[0]), float(p[1]), float(p[2]))

    def flyer(model: BallModelParams):
        fl = ball_model._Flight(model, spin_W, table=False)

        def fly(u: np.ndarray) -> _Flown | None:
            try:
                O_W, _ = dragfree_outgoing_velocity(p, u[1], u[2], u[0], g=params.g, z_t=params.ball_radius)
            except InfeasibleGoalError:
                return None
            s = (*s0, float(O_W[0]), float(O_W[1]), float(O_W[2]))
            # the flight also watches the table end, for _clears_table_end
            net, land, end = ball_model._outgoing_free(fl, s, config.t_max, True, -params.half_length)
            if net is None or land is None:
                return None
            z_net = net[1][2]
            c = land[1].s_in
            res = np.array([z_net - target.z_n, c[0] - target.x_b, c[1] - target.y_b])
            return O_W, res, net[0], land[0], net, land, end
        return fly

    fly = flyer(params)
    nan = np.full(3, np.nan)
    failed = ShootingResult(nan, nan, 0, False, math.nan, math.nan), None, None, None
    u, J, it = goal.copy(), np.eye(3), 0
    starts = [(goal.copy(), np.eye(3))]
    if memory is not None and memory.offset is not None and memory.J is not None:
        starts.insert(0, (goal + memory.offset, memory.J.copy()))
    if config.coarse_dt > params.dt:
        coarse = flyer(replace(params, dt=config.coarse_dt))
        for u0, J0 in starts:
            first = coarse(u0)
            if first is None:
                continue
            u_c, J_c, last, it_c = _broyden(coarse, u0, J0, first, 0.5 * config.tol, config.max_iter)
            it += it_c
            if np.max(np.abs(last[1])) <= 0.5 * config.tol:
                u, J = u_c, J_c
                break
    elif len(starts) > 1:
        u, J = starts[0]
    first = fly(u)
    if first is None and not np.array_equal(u, goal):  # that start does not fly at the answer's step: cold
        u, J = goal.copy(), np.eye(3)
        first = fly(u)
    if first is None:
        return failed
    u, J, last, it_x = _broyden(fly, u, J, first, config.tol, config.max_iter)
    O_W, res, t_net, t_land, net, land, end = last
    converged = bool(np.max(np.abs(res)) <= config.tol)
    if converged and memory is not None:
        memory.offset, memory.J = u - goal, J
    return ShootingResult(O_W, res, it + it_x, converged, t_net, t_land), net, land, end


def shoot_outgoing_velocity(
    p_e: ArrayLike,
    target: GoalTarget,
    params: BallModelParams = _DEFAULT_PARAMS,
    config: GoalSolverConfig = _DEFAULT_CONFIG,
    spin_W: ArrayLike | None = None,
) -> ShootingResult:
    """Correct the drag-free O for drag (and spin) by shooting through ball_model.

    Shooting on O directly is ill-conditioned: net height and bounce depth respond almost alike to
    O_y and O_z, so Newton steps run along a near-null direction where the map is strongly nonlinear.
    Instead the unknown is a virtual target u = (z_n', x_b', y_b'): O(u) is the drag-free closed form
    aimed at u, and we solve flown(O(u)) = target for u. That map is close to a translation, so
    Broyden's secant method from J = I (whose first step is "aim off by the miss") converges in 6-9
    flights (measured over 3000 random and 64 corner goals of the default distribution, to 1 um).
    Steps are halved until the miss decreases. The flight ignores the table so the miss is smooth
    (bounce = first descent of the centre to z = r); solve_goal checks the result with the table.

    The iterations fly with config.coarse_dt (to tol / 2); the answer is then flown with config.answer_dt
    (0: the model's step), and Broyden goes on from there (with the coarse secant matrix) until that flight
    meets tol.
    """
    return _shoot(p_e, target, _answer_model(params, config.answer_dt), config, spin_W)[0]


def _table_flight(p: np.ndarray, net: tuple | None, land: tuple | None, params: BallModelParams,
                  spin: bool) -> tuple[tuple | None, tuple | None] | None:
    """The flight with the table (net, first contact) from the table-free one, when the two are the same.

    They are step for step until the centre first descends to z = r: if the ball crosses the net plane
    in an earlier step (above z = r) and that descent is over the table, it is the first table contact
    and the flight with the table has the same net crossing and contact. None otherwise (then the caller
    flies with the table).

    This holds also for a start below z = r (hitting points below the table's height, behind its end):
    a table contact other than that descent needs a step that starts just below z = r moving down over
    the table (ball_model's penetration case), and a ball below z = r with v_z < 0 keeps v_z < 0 (drag
    cannot turn it), so it would never rise to z = r and there would be no descent (land None) at all.
    With spin (Magnus lift can turn v_z) a start below z = r is not taken.
    """
    r = params.ball_radius
    if net is None or land is None or (spin and not p[2] >= r):
        return None
    t_net, s_net, _ = net
    t_land, c = land
    # the net crossing a step or more before the descent (times are k h + tau, tau in [0, h]), and 5 cm
    # above z = r there, so no sub-step of the crossing's Newton search can touch the table either
    if not (s_net[2] >= r + 0.05 and t_net + 1.5 * params.dt < t_land):
        return None
    sc = c.s_in
    if not (abs(sc[0]) <= params.half_width and abs(sc[1]) <= params.half_length):
        return None
    return net, land


def racket_normal(O_W: ArrayLike, I_W: ArrayLike) -> np.ndarray:
    """Racket normal n = (O - I)/|O - I| (eq. (2)): the contact changes the ball velocity only along n."""
    d = np.asarray(O_W, dtype=float) - np.asarray(I_W, dtype=float)
    norm = float(np.linalg.norm(d))
    if not norm > 1e-9:
        raise InfeasibleGoalError(Infeasible.DEGENERATE_NORMAL, f"|O - I| = {norm:.3g} m/s")
    return d / norm


def racket_speed(O_W: ArrayLike, I_W: ArrayLike, n_W: ArrayLike, eps_R: float = 0.78) -> float:
    """Racket speed along n [m/s] from eq. (3): O.n = -eps_R I.n + (1 + eps_R) v, solved for v."""
    n = np.asarray(n_W, dtype=float)
    return float((np.dot(O_W, n) + eps_R * np.dot(I_W, n)) / (1.0 + eps_R))


def mirror_law(I_W: ArrayLike, n_W: ArrayLike, v_racket_W: ArrayLike, eps_R: float = 0.78) -> np.ndarray:
    """Outgoing ball velocity [m/s] of the racket contact model (RL "mirror law").

    O = I + (1 + eps_R) ((v_racket - I).n) n: the normal relative velocity is reversed and scaled by
    eps_R, the tangential ball velocity is unchanged. The inverse of racket_normal/racket_speed.
    """
    I = np.asarray(I_W, dtype=float)  # noqa: E741 -- the paper's name
    n = np.asarray(n_W, dtype=float)
    return I + (1.0 + eps_R) * float(np.dot(np.asarray(v_racket_W, dtype=float) - I, n)) * n


def racket_contact(
    I_W: ArrayLike,
    w_in_W: ArrayLike,
    n_W: ArrayLike,
    v_racket_W: ArrayLike,
    eps_R: float = 0.75,
    friction: float = 0.056,
    lever: float = 0.92,
    radius: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Ball velocity O_W [m/s] and spin w_out_W [rad/s] after the racket contact: the mirror law plus friction.

    The world's ball-racket pair (friction 0.3, condim 3: sliding friction, none about n; solreffriction
    "-1 -50": a soft friction that damps the slip at about 50 1/s) keeps the ball's spin nearly and adds a
    small tangential part. The contact point of the ball (at -r n from its centre) slips against the racket at
    u = (I - V)_T - r w_in x n (the tangential part, V the racket's velocity there). The friction impulse J
    (tangential) changes v by J/m and, on a thin shell (I = 2/3 m r^2) at the lever lambda r, the spin by
    dw = (3 lambda / (2 r)) (J/m) x n; the slip by (1 + 3 lambda / 2) J/m, so a contact that reached rolling
    would have J/m = -u / (1 + 3 lambda / 2) (~ -0.4 u). The world's soft friction damps the slip only over
    its ~3 ms contact, 1 - exp(-50 * 0.003) = 0.14 of the way: dv_T = -alpha u with alpha ~ 0.14 * 0.4, and

        O = I + (1 + eps_R) ((V - I).n) n + dv_T,    w_out = w_in + (3 lambda / (2 r)) dv_T x n,

    the spin about n unchanged. Fitted on 400 ball-only contacts with the scene (arm free, racket at rest and
    moving, |v_n| 2-8 m/s, |v_T| <= 2.8 m/s, |w| <= 170 rad/s): alpha = 0.056 (0.052-0.059 over |v_n|; the
    rest of dv_T 0.02-0.03 m/s rms of 0.13-0.15), lambda = 0.90-0.93; spin error 2.4-3.0 rad/s rms of a
    9.5-10 rad/s change (tests/unit/test_goal_solver_spin.py measures it again).
    """
    I = np.asarray(I_W, dtype=float)  # noqa: E741 -- the paper's name
    w = np.asarray(w_in_W, dtype=float)
    n = np.asarray(n_W, dtype=float)
    V = np.asarray(v_racket_W, dtype=float)
    rel = I - V
    u = rel - float(rel @ n) * n - radius * np.cross(w, n)
    dv_T = -friction * u
    O_W = I + (1.0 + eps_R) * float((V - I) @ n) * n + dv_T
    return O_W, w + (1.5 * lever / radius) * np.cross(dv_T, n)


def racket_contact_inverse(
    O_W: ArrayLike,
    I_W: ArrayLike,
    w_in_W: ArrayLike,
    eps_R: float = 0.75,
    friction: float = 0.056,
    lever: float = 0.92,
    radius: float = 0.02,
    iterations: int = 4,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Racket normal n, speed v along n [m/s] and the spin w_out [rad/s] that racket_contact turns into O_W.

    The racket moves along n (V = v n: the hitting joint velocity asks zero tilt rate), so the slip is
    u = I_T - r w_in x n and the normal change O - I - dv_T(n) is along n: the fixed point n = (O - I - dv_T(n))
    / |...|, from eq. (2)'s n. It contracts by about alpha |I| / |O - I| (< 0.05 here): four iterations leave
    ~1e-6 of n. v from eq. (3) (dv_T is perpendicular to n). Raises InfeasibleGoalError (DEGENERATE_NORMAL).
    """
    Ix, Iy, Iz = (float(c) for c in np.asarray(I_W, dtype=float).reshape(3))
    Ox, Oy, Oz = (float(c) for c in np.asarray(O_W, dtype=float).reshape(3))
    wx, wy, wz = (float(c) for c in np.asarray(w_in_W, dtype=float).reshape(3))
    # on floats (a hit attempt calls this a few times; numpy's cross on 3-vectors costs 10x the arithmetic)
    dx, dy, dz = Ox - Ix, Oy - Iy, Oz - Iz
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    if not norm > 1e-9:
        raise InfeasibleGoalError(Infeasible.DEGENERATE_NORMAL, f"|O - I| = {norm:.3g} m/s")
    nx, ny, nz = dx / norm, dy / norm, dz / norm
    for k in range(iterations + 1):
        i_n = Ix * nx + Iy * ny + Iz * nz
        # u = I - (I.n) n - r w x n;  dv_T = -alpha u
        tx = -friction * (Ix - i_n * nx - radius * (wy * nz - wz * ny))
        ty = -friction * (Iy - i_n * ny - radius * (wz * nx - wx * nz))
        tz = -friction * (Iz - i_n * nz - radius * (wx * ny - wy * nx))
        if k == iterations:
            break
        dx, dy, dz = Ox - tx - Ix, Oy - ty - Iy, Oz - tz - Iz
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not norm > 1e-9:
            raise InfeasibleGoalError(Infeasible.DEGENERATE_NORMAL, f"|O - dv_T - I| = {norm:.3g} m/s")
        nx, ny, nz = dx / norm, dy / norm, dz / norm
    g = 1.5 * lever / radius  # w_out = w + g dv_T x n
    w_out = np.array([wx + g * (ty * nz - tz * ny), wy + g * (tz * nx - tx * nz), wz + g * (tx * ny - ty * nx)])
    v = (Ox * nx + Oy * ny + Oz * nz + eps_R * (Ix * nx + Iy * ny + Iz * nz)) / (1.0 + eps_R)  # eq. (3)
    return np.array([nx, ny, nz]), v, w_out


def _decay_mean(w_W: np.ndarray, c: float, T: float) -> np.ndarray:
    """The constant spin [rad/s] whose Magnus lift moves the bounce like the decaying spin w_W does over T [s].

    The world's angular drag dw/dt = -c |w| w gives w(t) = w / (1 + b t), b = c |w|. A constant acceleration
    direction moves the ball by int_0^T (T - t) a(t) dt at T: with a ~ w(t) that is F w T^2 / 2 with
    F = 2 ((1 + x) ln(1 + x) - x) / x^2, x = b T (F ~ 1 - x/3; 0.87 for 50 rad/s over 0.7 s). The net crossing
    (earlier) sees a little more spin than this: a 6 % error on its ~4 cm of lift there.
    """
    x = c * float(np.linalg.norm(w_W)) * T
    if not x > 1e-9:
        return w_W
    return (2.0 * ((1.0 + x) * math.log1p(x) - x) / (x * x)) * w_W


@dataclass(frozen=True)
class Goal:
    """Goal of the hitting movement at the virtual hitting point p_e_W; vectors in W.

    If not feasible, reason says why and the vectors are NaN.
    """

    feasible: bool
    infeasible: Infeasible | None  # which condition failed, machine-readable
    reason: str | None  # the same, human-readable, with numbers
    p_e_W: np.ndarray  # hitting point [m]
    I_W: np.ndarray  # incoming ball velocity at p_e [m/s]
    target: GoalTarget
    O_W: np.ndarray  # desired outgoing ball velocity [m/s]
    O_dragfree_W: np.ndarray  # drag-free closed form, the shooting's first guess [m/s]
    n_W: np.ndarray  # racket normal (unit)
    racket_speed: float  # speed along n [m/s]
    v_racket_W: np.ndarray  # racket velocity racket_speed * n [m/s]
    t_b: float  # drag-free time from hit to bounce (eq. (1)) [s]
    t_net: float  # flown time from hit to the net plane [s]
    t_bounce: float  # flown time from hit to the bounce [s]
    residual: np.ndarray  # flown (z_net - z_n, x_bounce - x_b, y_bounce - y_b) [m], with the table
    iterations: int  # shooting iterations
    converged: bool  # shooting met config.tol (True for the drag-free closed form)
    clears_net: bool  # flown ball passes over the net top
    lands_on_table: bool  # flown ball's first bounce is on the opponent's court
    clears_table_end: bool  # flown ball is above the table surface where it passes the robot's end
    #: the spin the racket leaves [rad/s] (racket_contact_inverse; None: solved without the incoming spin)
    w_out_W: np.ndarray | None = None
    #: the constant spin the return was flown with [rad/s] (w_out_W's mean over its decay; None: none)
    w_flown_W: np.ndarray | None = None


def _infeasible(
    p: np.ndarray,
    I_W: np.ndarray,
    target: GoalTarget,
    why: Infeasible,
    detail: str = "",
    O_df: np.ndarray | None = None,
    t_b: float = math.nan,
) -> Goal:
    nan3 = np.full(3, np.nan)
    return Goal(
        feasible=False,
        infeasible=why,
        reason=f"{why.value}{': ' + detail if detail else ''}",
        p_e_W=p,
        I_W=I_W,
        target=target,
        O_W=nan3,
        O_dragfree_W=nan3 if O_df is None else O_df,
        n_W=nan3,
        racket_speed=math.nan,
        v_racket_W=nan3,
        t_b=t_b,
        t_net=math.nan,
        t_bounce=math.nan,
        residual=nan3,
        iterations=0,
        converged=False,
        clears_net=False,
        lands_on_table=False,
        clears_table_end=False,
    )


def _clears_table_end(p: np.ndarray, O_W: np.ndarray, params: BallModelParams, spin_W: ArrayLike | None,
                      mark: tuple | None = None) -> bool:
    """Whether the outgoing ball is above the surface (z > r) where it crosses the robot's table end.

    mark: the step (k, s, s1) of the same flight (O_W from p, table-free, the answer's step) that crosses the
    end, if the shooting's last flight saw it: then that step is not flown again (the same numbers).
    """
    y_end = -params.half_length
    if p[1] >= y_end:
        return True
    fl = ball_model._Flight(params, spin_W, table=False)
    h = fl.h
    if mark is not None:
        k, s, s1 = mark
        if k >= math.ceil(2.0 / h):
            return False
        tau = fl.plane_time(s, s1, h, 1, y_end, with_contact=False)
        return fl.rk4(s, tau)[2] > params.ball_radius
    s = (float(p[0]), float(p[1]), float(p[2]), float(O_W[0]), float(O_W[1]), float(O_W[2]))
    for _ in range(math.ceil(2.0 / h)):
        s1 = fl.rk4(s, h)
        if s[1] < y_end <= s1[1]:
            tau = fl.plane_time(s, s1, h, 1, y_end, with_contact=False)
            return fl.rk4(s, tau)[2] > params.ball_radius
        s = s1
    return False


def solve_goal(
    p_e: ArrayLike,
    I_W: ArrayLike,
    target: GoalTarget,
    params: BallModelParams = _DEFAULT_PARAMS,
    config: GoalSolverConfig = _DEFAULT_CONFIG,
    spin_W: ArrayLike | None = None,
    memory: ShootingMemory | None = None,
    *,
    w_in_W: ArrayLike | None = None,
) -> Goal:
    """Goal parameters (O, racket normal and velocity, times, checks) for one hit; never raises.

    The net and bounce checks fly O with the table once; when the shooting's last flight (without the
    table) is provably the same flight up to the first bounce, it is reused (_table_flight).

    p_e: virtual hitting point in W [m]; I_W: incoming ball velocity there [m/s]; target: where the return
    should go. The residual and the flags are from flying O through the full model (with the table).
    memory: the caller's ShootingMemory (warm start of the shooting, updated here), or None.
    spin_W: a spin [rad/s] to fly the return with as it is (no racket model; ignored with w_in_W).
    w_in_W: the ball's spin at the hitting point before the contact [rad/s], W; None: no spin (the old
    goal, bit for bit). With it the racket is racket_contact's (mirror law plus friction): the return is
    flown with the spin the racket leaves (its decay as _decay_mean), n and v from racket_contact_inverse of
    the shot's O, and since that spin depends on n, the shot is repeated (warm) until the spin it was flown
    with moves by less than config.spin_tol (one or two shots: the spin's change is ~12 % of the spin).
    """
    p = np.asarray(p_e, dtype=float).reshape(3)
    Iv = np.asarray(I_W, dtype=float).reshape(3)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(Iv))):
        return _infeasible(p, Iv, target, Infeasible.NOT_FINITE)
    params = _answer_model(params, config.answer_dt)  # every flight below, and the checks, on the answer's step
    try:
        O_df, t_b = dragfree_outgoing_velocity(
            p, target.x_b, target.y_b, target.z_n, g=params.g, z_t=params.ball_radius
        )
    except InfeasibleGoalError as e:
        return _infeasible(p, Iv, target, e.reason, e.detail)
    w_in = w_out = None
    if w_in_W is not None:
        w_in = np.asarray(w_in_W, dtype=float).reshape(3)
        if not np.all(np.isfinite(w_in)):
            return _infeasible(p, Iv, target, Infeasible.NOT_FINITE, "incoming spin", O_df, t_b)
        try:  # the first guess of the spin the racket leaves: the racket of the drag-free O
            w_out = _contact_inverse(O_df, Iv, w_in, params, config)[2]
        except InfeasibleGoalError as e:
            return _infeasible(p, Iv, target, e.reason, e.detail, O_df, t_b)
        spin_W = _flown_spin(w_out, t_b, params, config)
    raw = end = None
    if config.drag_correction:
        iterations = 0
        for k in range(config.max_spin_iter):
            shot, net_free, land_free, end = _shoot(p, target, params, config, spin_W, memory)
            iterations += shot.iterations
            if w_in is None or not shot.converged:
                break
            try:
                w_out = _contact_inverse(shot.O_W, Iv, w_in, params, config)[2]
            except InfeasibleGoalError:
                break  # the same error again below, with its message
            flown = _flown_spin(w_out, shot.t_bounce, params, config)
            if float(np.max(np.abs(flown - spin_W))) <= config.spin_tol or k + 1 == config.max_spin_iter:
                break  # (the last shot stands with the spin it was flown with: w_flown_W)
            spin_W = flown
        raw = _table_flight(p, net_free, land_free, params, ball_model._Flight(params, spin_W).mag)
        if not shot.converged:
            detail = f"residual {shot.residual} m after {iterations} iterations"
            return _infeasible(p, Iv, target, Infeasible.NO_CONVERGENCE, detail, O_df, t_b)
        O_W = shot.O_W
    else:
        O_W, iterations = O_df, 0
    try:
        if w_in is None:
            n = racket_normal(O_W, Iv)
            v = racket_speed(O_W, Iv, n, config.racket_restitution)
        else:
            n, v, w_out = _contact_inverse(O_W, Iv, w_in, params, config)
    except InfeasibleGoalError as e:
        return _infeasible(p, Iv, target, e.reason, e.detail, O_df, t_b)
    if raw is None:  # one flight with the table for both (find_net_crossing and find_bounce fly the same)
        raw = ball_model._outgoing(ball_model._Flight(params, spin_W), ball_model._state(p, O_W), config.t_max)
    net = None if raw[0] is None else ball_model._net_crossing(raw[0], 0.0, params)
    bounce = None if raw[1] is None else ball_model._bounce(raw[1], 0.0)
    residual = np.full(3, np.nan)
    if net is not None and bounce is not None:
        residual = np.array([net.p_WB[2] - target.z_n, bounce.p_WB[0] - target.x_b, bounce.p_WB[1] - target.y_b])
    return Goal(
        feasible=True,
        infeasible=None,
        reason=None,
        p_e_W=p,
        I_W=Iv,
        target=target,
        O_W=O_W,
        O_dragfree_W=O_df,
        n_W=n,
        racket_speed=v,
        v_racket_W=v * n,
        t_b=t_b,
        t_net=math.nan if net is None else net.t,
        t_bounce=math.nan if bounce is None else bounce.t,
        residual=residual,
        iterations=iterations,
        converged=True,
        clears_net=bool(net is not None and net.clears_net and net.n_bounces == 0),
        lands_on_table=bool(bounce is not None and bounce.on_opponent_court),
        clears_table_end=_clears_table_end(p, O_W, params, spin_W, end),
        w_out_W=w_out,
        w_flown_W=None if w_in is None else np.asarray(spin_W, dtype=float),
    )


def _contact_inverse(O_W: np.ndarray, I_W: np.ndarray, w_in: np.ndarray, params: BallModelParams,
                     config: GoalSolverConfig) -> tuple[np.ndarray, float, np.ndarray]:
    """racket_contact_inverse with the config's racket and the model's ball radius."""
    return racket_contact_inverse(O_W, I_W, w_in, config.racket_restitution, config.racket_friction,
                                  config.racket_spin_lever, params.ball_radius)


def _flown_spin(w_out: np.ndarray, T: float, params: BallModelParams, config: GoalSolverConfig) -> np.ndarray:
    """The constant spin [rad/s] to fly the return with: w_out, or its mean over its decay to the bounce at T [s]."""
    if not config.spin_decay_mean or not math.isfinite(T):
        return w_out
    return _decay_mean(w_out, params.spin_decay, T)
