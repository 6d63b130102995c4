"""The ball model's free-flight loops, compiled (numba): the RK4 steps between events, as machine code.

A hit attempt flies a few hundred RK4 steps (the incoming flight to the hitting point, the goal solver's
shots); in Python each step costs 3 us of interpreter work for ~100 floating-point operations. These
loops take the steps that need no decision from ball_model (no table contact possible, no event of
interest in the step) and hand back at the first step that does, which ball_model then takes with its
Python code as before. Each loop does the same operations in the same order as ball_model's
`_Flight._rk4_mag` / `_rk4_drag` and the spin decay, in IEEE double precision without reassociation or
fused multiply-adds (numba's default, no fastmath), so a flight is the same bit for bit
(tests/unit/test_planner_fast_paths.py holds them against the Python forms).

Each loop is compiled for its one signature when this module is imported: once per machine into numba's
cache beside this file (a few seconds), then loaded from it (a tenth of a second), so that no flight at
60 Hz waits for a compiler.
"""

from __future__ import annotations

import math

from numba import njit


def _compiled(signature: str | None = None, **options):
    """numba.njit with numba's on-disk cache, or without it where there is no place to keep one (the source
    and the user's cache folder read-only: compiled afresh in each process, a second or two at import)."""
    args = (signature,) if signature else ()

    def wrap(fn):
        try:
            return njit(*args, cache=True, **options)(fn)
        except RuntimeError:  # numba: "cannot cache function ...: no locator available"
            return njit(*args, **options)(fn)
    return wrap

#: free_steps' stops: the n steps taken; the next step crosses y = stop_y downward (not taken); the last
#: step taken ended below floor_z; the next step may touch the table (not taken: ball_model's step() takes it)
DONE, CROSSING_NEXT, BELOW_FLOOR, CONTACT_NEXT = 0, 1, 2, 3
#: free_to_event's stops: the step from (s) to (s1) holds an event (not taken); the last step taken ended
#: below floor_z; n steps taken
EVENT, FELL, OUT_OF_STEPS = 0, 1, 2


@_compiled(inline="always")
def _acc(vx, vy, vz, kd, g, mag, mx, my, mz):  # noqa: PLR0913 -- the velocity and the law, unpacked
    """The law's acceleration [m/s^2] at velocity v: ball_model's inlined acc(), operation for operation."""
    c = -kd * math.sqrt(vx * vx + vy * vy + vz * vz)
    if mag:
        return c * vx + (my * vz - mz * vy), c * vy + (mz * vx - mx * vz), c * vz - g + (mx * vy - my * vx)
    return c * vx, c * vy, c * vz - g


@_compiled(inline="always")
def _rk4(px, py, pz, vx, vy, vz, h, kd, g, mag, mx, my, mz):  # noqa: PLR0913 -- the state and the law, unpacked
    """One RK4 step: ball_model's _rk4_mag (mag) or _rk4_drag, operation for operation."""
    hh = 0.5 * h
    a1x, a1y, a1z = _acc(vx, vy, vz, kd, g, mag, mx, my, mz)
    v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
    a2x, a2y, a2z = _acc(v2x, v2y, v2z, kd, g, mag, mx, my, mz)
    v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
    a3x, a3y, a3z = _acc(v3x, v3y, v3z, kd, g, mag, mx, my, mz)
    v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
    a4x, a4y, a4z = _acc(v4x, v4y, v4z, kd, g, mag, mx, my, mz)
    h6 = h / 6.0
    return (px + h6 * (vx + 2.0 * (v2x + v3x) + v4x),
            py + h6 * (vy + 2.0 * (v2y + v3y) + v4y),
            pz + h6 * (vz + 2.0 * (v2z + v3z) + v4z),
            vx + h6 * (a1x + 2.0 * (a2x + a3x) + a4x),
            vy + h6 * (a1y + 2.0 * (a2y + a3y) + a4y),
            vz + h6 * (a1z + 2.0 * (a2z + a3z) + a4z))


@_compiled("Tuple((int64, int64, float64))(float64[::1], float64[::1], float64[::1], float64, float64[::1], boolean, "
           "int64, float64, float64, float64[:, ::1], float64[:, ::1])")
def free_steps(s, w, mw, wn, law, table, n, stop_y, floor_z, out_s, out_w):  # noqa: PLR0913
    """Up to n free steps of a spinning ball with its spin decay: _Flight.steps' fast path.

    s (6,): the state [m, m/s]; w, mw (3,): the spin [rad/s] and k_M w, updated in place; wn: |w| as the
    flight carries it (decayed step by step, not recomputed from w); law (7,): h [s],
    kd [1/m], g [m/s^2], the spin decay c, the ball radius r [m], the table's half width and half length
    [m] (hx, hy); table: the table is there. Writes the state and the spin after each step taken to out_s
    (n, 6) and out_w (n, 3). Returns (steps taken, stop, |w| after them) with stop one of DONE,
    CROSSING_NEXT, BELOW_FLOOR, CONTACT_NEXT.
    """
    h, kd, g, cw, r, hx, hy = law[0], law[1], law[2], law[3], law[4], law[5], law[6]
    touch_z = r - 0.01  # ball_model._PENETRATION_TOL
    px, py, pz, vx, vy, vz = s[0], s[1], s[2], s[3], s[4], s[5]
    wx, wy, wz = w[0], w[1], w[2]
    mx, my, mz = mw[0], mw[1], mw[2]
    k = 0
    stop = DONE
    while k < n:
        if table and vz < 0.0 and touch_z < pz < r and abs(px) <= hx and abs(py) <= hy:
            stop = CONTACT_NEXT
            break
        qx, qy, qz, ux, uy, uz = _rk4(px, py, pz, vx, vy, vz, h, kd, g, True, mx, my, mz)
        if table and pz >= r > qz:
            stop = CONTACT_NEXT
            break
        if py > stop_y >= qy:
            stop = CROSSING_NEXT
            break
        if cw != 0.0 and wn != 0.0:  # _Flight.decay(h)
            f = 1.0 / (1.0 + cw * wn * h)
            wn *= f
            wx, wy, wz = f * wx, f * wy, f * wz
            mx, my, mz = f * mx, f * my, f * mz
        out_s[k, 0], out_s[k, 1], out_s[k, 2], out_s[k, 3], out_s[k, 4], out_s[k, 5] = qx, qy, qz, ux, uy, uz
        out_w[k, 0], out_w[k, 1], out_w[k, 2] = wx, wy, wz
        k += 1
        px, py, pz, vx, vy, vz = qx, qy, qz, ux, uy, uz
        if qz < floor_z:
            stop = BELOW_FLOOR
            break
    w[0], w[1], w[2] = wx, wy, wz
    mw[0], mw[1], mw[2] = mx, my, mz
    return k, stop, wn


@_compiled("Tuple((int64, int64, float64))(float64[::1], float64[::1], boolean, float64[::1], int64, float64, boolean, "
           "boolean, float64, float64, float64[::1])")
def free_to_event(s, mw, mag, law, n, elapsed, want_net, want_land, watch_y, floor_z, s1):  # noqa: PLR0913
    """Free steps (no table, constant spin) up to the first step with an event: _outgoing_free's loop.

    s (6,): the state, advanced in place over the steps taken; mw (3,): k_M w; mag: with the Magnus term
    (else the drag-only law, _rk4_drag's operations); law (7,): as free_steps' (h, kd, g and r used);
    elapsed [s]: the flight time at s, summed step by step as _outgoing_free does. An event is the net
    plane y = 0 crossed upward (want_net), the centre's descent through z = r (want_land), or the plane
    y = watch_y crossed upward (-inf: none). Returns (steps taken, stop, elapsed after them) with stop one
    of EVENT (the event step's end state in s1, the step not taken), FELL, OUT_OF_STEPS.
    """
    h, kd, g, r = law[0], law[1], law[2], law[4]
    mx, my, mz = mw[0], mw[1], mw[2]
    px, py, pz, vx, vy, vz = s[0], s[1], s[2], s[3], s[4], s[5]
    k = 0
    stop = OUT_OF_STEPS
    while k < n:
        qx, qy, qz, ux, uy, uz = _rk4(px, py, pz, vx, vy, vz, h, kd, g, mag, mx, my, mz)
        if (want_net and py < 0.0 <= qy) or (want_land and pz >= r > qz) or py < watch_y <= qy:
            s1[0], s1[1], s1[2], s1[3], s1[4], s1[5] = qx, qy, qz, ux, uy, uz
            stop = EVENT
            break
        px, py, pz, vx, vy, vz = qx, qy, qz, ux, uy, uz
        elapsed += h
        k += 1
        if qz < floor_z:
            stop = FELL
            break
    s[0], s[1], s[2], s[3], s[4], s[5] = px, py, pz, vx, vy, vz
    return k, stop, elapsed
