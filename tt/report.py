"""Results of a benchmark run: results.json, report.md and the plots, from per-ball records.

Shared by `tt bench` (multi-process) and in-process runs, so both report the same way.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from interfaces.messages import OUTCOMES

TABLE_HALF_X, TABLE_HALF_Y = 0.7625, 1.37  # [m]
#: Time-before-hit bins [s] of the prediction-error table.
PREDICTION_BINS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 1.0)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def plane_crossing(rec: Any, y_plane: float) -> tuple[int, np.ndarray] | None:
    """When and where the ball's centre really crossed y = y_plane moving toward the robot (ground truth,
    linear between 2 ms samples), if it did before it was hit."""
    if len(rec.truth) < 2:
        return None
    t = np.array([s for s, _ in rec.truth], dtype=np.int64)
    p = np.array([q for _, q in rec.truth])
    if rec.racket_contact_ns is not None:
        keep = t <= rec.racket_contact_ns
        t, p = t[keep], p[keep]
    past = np.nonzero((p[1:, 1] <= y_plane) & (p[:-1, 1] > y_plane))[0]
    if past.size == 0:
        return None
    i = int(past[0])
    s = (p[i, 1] - y_plane) / (p[i, 1] - p[i + 1, 1])
    return int(t[i] + s * (t[i + 1] - t[i])), p[i] + s * (p[i + 1] - p[i])


def prediction_errors(records: list[Any]) -> list[tuple[float, float, float]]:
    """(time before the crossing [s], hitting-point position error [m], hit-time error [s]) per
    prediction: the predicted virtual hitting point p_WH and its time against the ball's real crossing of
    the same plane y = p_WH.y (balls hit before the plane are left out: there is no crossing to compare)."""
    rows = []
    for rec in records:
        for t_obs, p_WH, t_pred in rec.predictions:
            crossing = plane_crossing(rec, p_WH[1])
            if crossing is None or t_obs >= crossing[0]:
                continue
            t_cross, p_cross = crossing
            rows.append(((t_cross - t_obs) / 1e9, float(np.linalg.norm(np.asarray(p_WH) - p_cross)),
                         (t_pred - t_cross) / 1e9))
    return rows


def vision_errors(records: list[Any]) -> list[tuple[float, float]]:
    """(ball y_W [m], 3-D error [m]) of every observation of a ball in play against the ground truth at
    its capture time (linear between the 2 ms truth samples)."""
    rows = []
    for rec in records:
        seen = [(t, p) for t, p in rec.observations if p is not None]
        if len(rec.truth) < 2 or not seen:
            continue
        t = np.array([s for s, _ in rec.truth], dtype=float)
        p = np.array([q for _, q in rec.truth])
        for t_f, p_obs in seen:
            if t[0] <= t_f <= t[-1]:
                p_true = np.array([np.interp(t_f, t, p[:, k]) for k in range(3)])
                rows.append((float(p_true[1]), float(np.linalg.norm(np.asarray(p_obs) - p_true))))
    return rows


#: Why a ball was lost (or that it was not), in report order: `tt bench`'s classes from ground truth and the
#: planner's log (`miss_class`). The hit-but-failed ones are the referee's classes of a ball the racket touched.
MISS_CLASSES = ("returned", "unreachable", "no_plan", "racket_missed", "net", "out", "own_side", "double_hit",
                "volley")
MISS_CLASS_MEANINGS = {
    "returned": "returned (referee)",
    "unreachable": "never within the arm's reach after its bounce (tt/reach.py, ground truth)",
    "no_plan": "reachable, but the planner had no feasible hit plan in time (its last reason)",
    "racket_missed": "a hit was planned, but the racket did not touch the ball (missed), or the arm did (hit_arm)",
    "net": "hit, into the net", "out": "hit, over the net but off the table", "own_side": "hit, onto its own court",
    "double_hit": "touched twice", "volley": "hit before its bounce",
}
#: The referee's outcomes of a ball the racket never touched.
UNTOUCHED = ("missed", "hit_arm")
#: Planner reasons that come after the one that says why (the ball given up, or between balls).
_AFTERMATH = ("ball already played", "ball not coming", "ball moving toward the opponent", "no ball",
              "stroke finished")
#: Planner reasons that give a ball up: a "ball lost" after one of them is its aftermath too.
_GIVE_UP = ("too late", "ball passed the hitting planes")
#: (text in a planner reason, its kind), for counting the no_plan balls' reasons; the earliest in a reason wins.
REASON_KINDS = (("too late", "too late"), ("passed the hitting planes", "passed the hitting planes"),
                ("IK:", "IK"), ("goal:", "goal"), ("hit velocity:", "hit velocity"), ("trajectory:", "trajectory"),
                ("out of reach", "out of reach"), ("does not cross", "no plane crossing"),
                ("no hitting point predicted", "no hitting point predicted"), ("ball lost", "ball lost"),
                ("no ball", "never seen"))
_DIGITS = re.compile(r"[-+]?\d+(\.\d+)?")


def _aftermath(reason: str) -> bool:
    """Whether a planner reason is one of _AFTERMATH (alone, or followed by ":" or ";" and what was done)."""
    return any(reason == a or reason.startswith((a + ":", a + ";")) for a in _AFTERMATH)


def planner_reason(rec: Any) -> str:
    """The planner's last reason that says why it did not hit, from BallRecord.planner_log (awaiting and
    preparation): not the statuses after it gave the ball up, or "ball lost" after it gave up; "" if it
    said nothing while the ball was in play."""
    log = [r for _, stage, r in getattr(rec, "planner_log", ()) if stage in ("awaiting", "preparation")]
    kept = [r for r in log if not _aftermath(r)]
    if not kept:
        return log[-1] if log else ""
    if kept[-1].startswith("ball lost"):
        gave_up = [r for r in kept if r.startswith(_GIVE_UP)]
        if gave_up:
            return gave_up[-1]
    return kept[-1]


def reason_kind(reason: str) -> str:
    """A planner reason's kind (REASON_KINDS), else its text with the numbers as #."""
    found = [(reason.find(text), kind) for text, kind in REASON_KINDS if text in reason]
    if found:
        return min(found)[1]
    return _DIGITS.sub("#", reason)[:60] or "no status"


def miss_class(rec: Any) -> tuple[str, str]:
    """(class, detail) of one decided ball (MISS_CLASSES; "bad_serve" for the launcher's faults, "unclassified"
    for an untouched ball without reach levels).

    The racket touched it: the referee's class (returned, net, out, own_side, double_hit, volley). Untouched
    (missed, hit_arm): racket_missed if the planner was in the hitting stage for it (a hit was planned: its
    own checks found one feasible, whatever the ground truth's middle-target test says), else unreachable if
    tt/reach.py says so from ground truth, else no_plan with the planner's last reason."""
    if rec.outcome == "bad_serve" or rec.outcome not in UNTOUCHED:
        landing = getattr(rec, "landing_W", None)
        where = f"first bounce at ({landing[0]:+.2f}, {landing[1]:+.2f}) m" if landing else ""
        return rec.outcome, "; ".join(x for x in (rec.detail, where) if x)
    reach = getattr(rec, "reach", None)
    planned_ns = getattr(rec, "hit_planned_ns", None)
    if planned_ns is not None:
        note = "" if reach is None or reach["ik"] else " (classed unreachable from ground truth)"
        after = [(stage, r) for t, stage, r in rec.planner_log if t > planned_ns]
        stroke = after[:next((i for i, (stage, _) in enumerate(after) if stage == "finishing"), len(after))]
        # the plan dropped before its hit time, e.g. "ball lost while hitting (...): aborting"
        aborted = [r for stage, r in stroke if stage in ("awaiting", "preparation") and not _aftermath(r)]
        return "racket_missed", (rec.outcome + (f": {rec.detail}" if rec.detail else "") + note
                                 + (f"; the planner then: {aborted[0]}" if aborted else ""))
    if reach is None:
        return "unclassified", "no reach levels"
    if not reach["ik"]:
        if not reach["bounced"]:
            return "unreachable", "no bounce on the robot's court"
        if reach["reach"]:
            return "unreachable", (f"within the links' reach, but no hit for the middle target (goal, IK or joint "
                                   f"speeds); flight ends: {reach['end']}")
        return "unreachable", (f"out of reach: the ball {reach['closest_m']:.2f} m from the shoulder at the closest; "
                               f"flight ends: {reach['end']}")
    return "no_plan", planner_reason(rec) or "no planner status while in play"


def spin_kind(v_W: Any, w_W: Any, min_spin: float = 5.0) -> str:
    """The dominant spin of a ball moving with v_W [m/s] and spin w_W [rad/s], relative to its flight:
    topspin / backspin (about the horizontal axis across the flight; topspin's Magnus force points down),
    sidespin (about the vertical), gyro (about the flight direction), or none below `min_spin` [rad/s]."""
    v, w = np.asarray(v_W, dtype=float), np.asarray(w_W, dtype=float)
    if float(np.linalg.norm(w)) < min_spin:
        return "none"
    e = np.array([v[0], v[1], 0.0])
    if float(np.linalg.norm(e)) < 1e-9:
        return "sidespin" if abs(w[2]) >= math.hypot(w[0], w[1]) else "topspin/backspin"
    e /= np.linalg.norm(e)
    across = np.cross([0.0, 0.0, 1.0], e)  # spin along this: the ball's top moves forward (topspin)
    top, side, gyro = float(w @ across), float(w[2]), float(w @ e)
    k = int(np.argmax(np.abs([top, side, gyro])))
    return ("topspin" if top > 0 else "backspin") if k == 0 else ("sidespin" if k == 1 else "gyro")


def ball_row(rec: Any) -> dict[str, Any]:
    """The per-ball figures of the report: serve speed |v| [m/s] and spin |w| [rad/s] and kind, the class."""
    serve = rec.serve_W or {}
    v, w = serve.get("v_WB"), serve.get("w_WB")
    cls, detail = miss_class(rec)
    reach = getattr(rec, "reach", None)
    return {"ball_id": rec.ball_id, "outcome": rec.outcome, "miss_class": cls, "miss_detail": detail,
            "speed_mps": None if v is None else float(np.linalg.norm(v)),
            "spin_radps": None if w is None else float(np.linalg.norm(w)),
            "spin_kind": None if v is None or w is None else spin_kind(v, w),
            "reach": None if reach is None else reach["reach"], "reachable": None if reach is None else reach["ik"],
            "hit_planned": getattr(rec, "hit_planned_ns", None) is not None}


def miss_summary(records: list[Any], reach_meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """Counts per class, the reach ceiling (reachable / all), the return rate among the reachable balls, and
    the no_plan balls' reasons by kind, over the balls that count (no bad serves)."""
    rows = [ball_row(r) for r in records if r.outcome != "bad_serve"]
    classes = Counter(r["miss_class"] for r in rows)
    known = [r for r in rows if r["reachable"] is not None]
    reachable = [r for r in known if r["reachable"]]
    returned = sum(r["outcome"] == "returned" for r in reachable)
    lo, hi = wilson_interval(returned, len(reachable))
    no_plan = [r for r in rows if r["miss_class"] == "no_plan"]
    speeds = [r["speed_mps"] for r in rows if r["speed_mps"] is not None]
    spins = [r["spin_radps"] for r in rows if r["spin_radps"] is not None]
    return {
        "miss_classes": {k: classes[k] for k in (*MISS_CLASSES, "unclassified") if classes[k]},
        "reach_ceiling": {"reachable": len(reachable), "balls": len(known),
                          "rate": len(reachable) / len(known) if known else None,
                          "within_reach": sum(bool(r["reach"]) for r in known), **(reach_meta or {})},
        "return_rate_reachable": {"returned": returned, "reachable": len(reachable),
                                  "rate": returned / len(reachable) if reachable else None, "wilson95": [lo, hi]},
        "returned_unreachable": sum(r["outcome"] == "returned" and not r["reachable"] for r in known),
        "no_plan_reasons": dict(Counter(reason_kind(r["miss_detail"]) for r in no_plan).most_common()),
        "serve_speed_mps": _spread(speeds), "serve_spin_radps": _spread(spins),
        "spin_kinds": dict(Counter(r["spin_kind"] for r in rows if r["spin_kind"]).most_common()),
    }


def _spread(x: list[float]) -> dict[str, float] | None:
    """Median and 5th-95th percentiles of `x`."""
    if not x:
        return None
    return {"median": float(np.median(x)), "p5": float(np.percentile(x, 5)), "p95": float(np.percentile(x, 95))}


def summarize(records: list[Any], meta: dict[str, Any]) -> dict[str, Any]:
    counted = [r for r in records if r.outcome != "bad_serve"]
    n = len(counted)
    returned = sum(r.outcome == "returned" for r in counted)
    lo, hi = wilson_interval(returned, n)
    classes = Counter(r.outcome for r in records)
    landing_errors = [math.dist(r.landing_W[:2], r.goal_bounce_W) for r in counted
                      if r.outcome == "returned" and r.landing_W and r.goal_bounce_W]
    rows = prediction_errors(counted)
    table = []
    for a, b in zip(PREDICTION_BINS[:-1], PREDICTION_BINS[1:], strict=True):
        sel = [(e, te) for dt, e, te in rows if a <= dt < b]
        if sel:
            es, ts = np.array([e for e, _ in sel]), np.abs(np.array([t for _, t in sel]))
            table.append({"before_hit_s": [a, b], "n": len(sel), "position_median_m": float(np.median(es)),
                          "position_p95_m": float(np.percentile(es, 95)), "time_median_s": float(np.median(ts)),
                          "time_p95_s": float(np.percentile(ts, 95))})
    return {
        **{k: v for k, v in meta.items() if k != "reach"},  # the reach levels' meta goes in reach_ceiling
        "balls": n, "returned": returned, "return_rate": returned / n if n else 0.0,
        "return_rate_wilson95": [lo, hi],
        "outcomes": {k: classes[k] for k in OUTCOMES if classes[k]},
        "landing_error_to_target_m": {"median": float(np.median(landing_errors)) if landing_errors else None,
                                      "p95": float(np.percentile(landing_errors, 95)) if landing_errors else None,
                                      "n": len(landing_errors)},
        "prediction_error_by_time_before_hit": table,
        "vision_error_m": _vision_summary(counted),
        **miss_summary(counted, meta.get("reach")),
    }


def timing_summary(samples_ms: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """Median and p99 of each core's time per call [ms]."""
    return {name: {"median": float(np.median(v)), "p99": float(np.percentile(v, 99))}
            for name, v in samples_ms.items() if v}


def _vision_summary(records: list[Any]) -> dict[str, Any]:
    errors = np.array([e for _, e in vision_errors(records)])
    observed = sum(len(r.observations) for r in records)
    seen = sum(p is not None for r in records for _, p in r.observations)
    return {"median": float(np.median(errors)) if errors.size else None,
            "p95": float(np.percentile(errors, 95)) if errors.size else None, "n": int(errors.size),
            "observations_in_play": observed, "with_a_ball": seen}


def write_results(out: Path, records: list[Any], summary: dict[str, Any], extra_plots: dict | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    ball_rows = []
    for r in records:
        d = asdict(r)
        d.pop("truth")  # large; the summary keeps what is derived from it
        row = ball_row(r)
        d.update({k: row[k] for k in ("miss_class", "miss_detail", "speed_mps", "spin_radps", "spin_kind")})
        ball_rows.append(d)
    (out / "results.json").write_text(json.dumps({"summary": summary, "balls": ball_rows}, indent=1))
    plots = _plots(out, records, summary)
    if extra_plots:
        plots.update(extra_plots)
    (out / "report.md").write_text(_report_md(summary, plots, [ball_row(r) for r in records
                                                                if r.outcome != "bad_serve"]))


def _plots(out: Path, records: list[Any], summary: dict[str, Any]) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plots = {}
    fig, ax = plt.subplots(figsize=(5, 8))
    ax.add_patch(plt.Rectangle((-TABLE_HALF_X, -TABLE_HALF_Y), 2 * TABLE_HALF_X, 2 * TABLE_HALF_Y,
                               color="#1f4e9c", alpha=0.25))
    ax.axhline(0.0, color="k", lw=2)
    colors = {"returned": "tab:green", "out": "tab:red", "net": "tab:orange", "own_side": "tab:purple"}
    for r in records:
        if r.goal_bounce_W and r.outcome != "bad_serve":
            ax.plot(*r.goal_bounce_W, "x", color="gray", ms=5)
        if r.landing_W and r.racket_contact_ns is not None:
            ax.plot(r.landing_W[0], r.landing_W[1], "o", ms=4, color=colors.get(r.outcome, "black"))
            if r.goal_bounce_W:
                ax.plot([r.goal_bounce_W[0], r.landing_W[0]], [r.goal_bounce_W[1], r.landing_W[1]], color="gray",
                        lw=0.5)
    ax.set_xlim(-1.2, 1.2)
    ax.set_ylim(-1.6, 2.4)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m] (robot's end at -1.37)")
    ax.set_title("landing points (dots) and targets (x)")
    plots["landing points and targets"] = _save(fig, out, "landing.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    classes = summary["outcomes"]
    ax.bar(list(classes), list(classes.values()), color=[colors.get(k, "gray") for k in classes])
    lo, hi = summary["return_rate_wilson95"]
    ax.set_title(f"outcomes of {summary['balls']} balls: return rate {100 * summary['return_rate']:.1f} % "
                 f"(95 % Wilson {100 * lo:.1f}-{100 * hi:.1f} %)")
    ax.set_ylabel("balls")
    plots["outcome classes and return rate"] = _save(fig, out, "outcomes.png")

    rows = prediction_errors([r for r in records if r.outcome != "bad_serve"])
    if rows:
        dt, e, te = (np.array(x) for x in zip(*rows, strict=True))
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5))
        a1.semilogy(dt, np.maximum(e, 1e-4), ".", ms=2)
        a1.set_xlabel("time before the crossing [s]")
        a1.set_ylabel("hitting point error [m]")
        a2.plot(dt, 1e3 * te, ".", ms=2)
        a2.set_xlabel("time before the crossing [s]")
        a2.set_ylabel("hit time error [ms]")
        fig.suptitle("prediction of the virtual hitting point")
        plots["prediction error against time before the hit"] = _save(fig, out, "prediction.png")

    vision = vision_errors([r for r in records if r.outcome != "bad_serve"])
    if vision:
        y, e = (1e3 * np.array(x) for x in zip(*vision, strict=True))
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5))
        a1.hist(e, bins=60, range=(0.0, max(float(np.percentile(e, 99.5)), 1.0)))
        a1.set_xlabel("3-D error [mm]")
        a1.set_ylabel("observations")
        a2.plot(y / 1e3, e, ".", ms=2)
        a2.set_yscale("log")
        a2.set_xlabel("ball y_W [m] (robot's end at -1.37)")
        a2.set_ylabel("3-D error [mm]")
        fig.suptitle(f"ball positions the planner got against ground truth ({len(e)} observations)")
        plots["vision error"] = _save(fig, out, "vision.png")
    return plots


def timing_plots(out: Path, hop_samples_ms: dict[str, list[float]] | None,
                 progress: list[tuple[float, float]] | None) -> dict[str, str]:
    """Per-hop latency histograms and sim time against wall time (the real-time factor) of a multi-process
    run; nothing for what was not measured."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plots = {}
    out.mkdir(parents=True, exist_ok=True)
    if hop_samples_ms:
        fig, axes = plt.subplots(1, len(hop_samples_ms), figsize=(4 * len(hop_samples_ms), 3.2), squeeze=False)
        for ax, (name, d) in zip(axes[0], hop_samples_ms.items(), strict=True):
            d = np.maximum(np.asarray(d), 1e-3)
            ax.hist(d, bins=np.logspace(-2, 2.5, 60))
            ax.set_xscale("log")
            ax.axvline(np.median(d), color="k", lw=1)
            ax.axvline(np.percentile(d, 99), color="tab:red", lw=1)
            ax.set_title(f"{name}\nmedian {np.median(d):.2f}, p99 {np.percentile(d, 99):.1f} ms", fontsize=9)
            ax.set_xlabel("wall time [ms]")
        plots["per-hop latency (black: median, red: p99)"] = _save(fig, out, "latency.png")
    if progress and len(progress) > 2:
        wall, sim = (np.array(x) for x in zip(*progress, strict=True))
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5))
        a1.plot(wall, sim)
        a1.plot(wall, wall, "k--", lw=0.8, label="real time")
        a1.set_xlabel("wall time [s]")
        a1.set_ylabel("sim time [s]")
        a1.legend()
        window = max(1, len(wall) // 50)
        rtf = (sim[window:] - sim[:-window]) / np.maximum(wall[window:] - wall[:-window], 1e-9)
        a2.plot(wall[window:], rtf)
        a2.axhline(1.0, color="k", ls="--", lw=0.8)
        a2.set_xlabel("wall time [s]")
        a2.set_ylabel(f"real-time factor (over {window * 0.5:g} s)")
        fig.suptitle(f"real-time factor {sim[-1] / wall[-1]:.2f} over the run")
        plots["real-time factor"] = _save(fig, out, "rtf.png")
    return plots


def _save(fig: Any, out: Path, name: str) -> str:
    """Write a figure as a PNG in `out` and close it; returns the file name for report.md."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(out / name, dpi=120)
    plt.close(fig)
    return name


def _reach_lines(s: dict[str, Any]) -> list[str]:
    """The report's head lines on the reach ceiling and the return rate among reachable balls."""
    rc, rr = s.get("reach_ceiling"), s.get("return_rate_reachable")
    if not rc or not rc.get("balls"):
        return ["- reach ceiling: not computed"]
    lines = [f"- **reach ceiling {100 * rc['rate']:.1f} %** ({rc['reachable']}/{rc['balls']} balls reachable from "
             f"ground truth; {rc['within_reach']} come within the links' reach at all)"]
    if rr and rr["reachable"]:
        lo, hi = rr["wilson95"]
        lines.append(f"- **return rate among reachable balls {100 * rr['rate']:.1f} %** ({rr['returned']}/"
                     f"{rr['reachable']}), 95 % Wilson interval {100 * lo:.1f}-{100 * hi:.1f} %; "
                     f"{s.get('returned_unreachable', 0)} returned though classed unreachable")
    classes = ", ".join(f"{k} {v}" for k, v in s.get("miss_classes", {}).items())
    lines.append(f"- why: {classes} (section \"Why balls were lost\")")
    sp, sw = s.get("serve_speed_mps"), s.get("serve_spin_radps")
    if sp and sw:
        lines.append(f"- serves: speed |v| median {sp['median']:.1f} m/s (5-95 % {sp['p5']:.1f}-{sp['p95']:.1f}), "
                     f"spin |w| median {sw['median']:.0f} rad/s ({sw['p5']:.0f}-{sw['p95']:.0f}); "
                     + ", ".join(f"{k} {v}" for k, v in s.get("spin_kinds", {}).items()))
    return lines


def _miss_section(s: dict[str, Any], balls: list[dict[str, Any]]) -> list[str]:
    """Classes with their meanings, the no_plan reasons, the definition of reachable, and the per-ball table."""
    if not s.get("miss_classes"):
        return []
    lines = ["", "## Why balls were lost", "", "| class | balls | meaning |", "| --- | --- | --- |"]
    lines += [f"| {k} | {v} | {MISS_CLASS_MEANINGS.get(k, '')} |" for k, v in s["miss_classes"].items()]
    if s.get("no_plan_reasons"):
        lines += ["", "The planner's last reason of the no_plan balls, by kind: "
                  + ", ".join(f"{k} {v}" for k, v in s["no_plan_reasons"].items()) + "."]
    rc = s.get("reach_ceiling") or {}
    if rc.get("definition"):
        lines += ["", f"Definition: {rc['definition']}."]
    if rc.get("cpu_s") is not None:
        lines += ["", f"The reach levels cost {rc['cpu_s']:.1f} s of CPU for {rc.get('serves', 0)} serves "
                      f"({1e3 * rc['cpu_s'] / max(rc.get('serves', 0), 1):.0f} ms a serve)."]
    if balls:
        lines += ["", "## Balls", "", "| ball | class | outcome | speed [m/s] | spin [rad/s] | spin kind | reach | "
                  "reachable | hit planned | detail |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for b in balls:
            speed = "-" if b["speed_mps"] is None else f"{b['speed_mps']:.2f}"
            spin = "-" if b["spin_radps"] is None else f"{b['spin_radps']:.0f}"
            detail = str(b["miss_detail"] or "").replace("|", "/")[:160]
            lines.append(f"| {b['ball_id']} | {b['miss_class']} | {b['outcome']} | {speed} | {spin} | "
                         f"{b['spin_kind'] or '-'} | {_yes(b['reach'])} | {_yes(b['reachable'])} | "
                         f"{_yes(b['hit_planned'])} | {detail} |")
    return lines


#: Threads below this share of one core are summed into "the rest" in the report's table [%].
THREAD_SHARE_SHOWN = 0.5


def _thread_section(s: dict[str, Any]) -> list[str]:
    """Where each process's CPU went, by thread (`tt bench` multi-process runs: cpu_threads_s), as shares of
    one core over the run's wall time, with the process's total from cpu_s beside it."""
    threads, wall = s.get("cpu_threads_s"), s.get("wall_time_s")
    if not threads or not wall:
        return []
    lines = ["", "## CPU by thread", "",
             "Share of one core over the run, per thread alive at its end (the main thread is `main`; Zenoh's "
             "network threads are `rx-*`, `tx-*`, `net-*`, `acc-*`; threads of one name summed). The process's "
             "total also counts threads that ended and its child processes.", "",
             "| process | total | threads |", "| --- | --- | --- |"]
    totals = s.get("cpu_s") or {}
    for process, used in sorted(threads.items(), key=lambda kv: -totals.get(kv[0], 0.0)):
        shown = [(name, 100 * cpu / wall) for name, cpu in used.items() if 100 * cpu / wall >= THREAD_SHARE_SHOWN]
        rest = 100 * sum(used.values()) / wall - sum(share for _, share in shown)
        cells = [f"{name} {share:.1f} %" for name, share in shown]
        if rest >= 0.05:
            cells.append(f"the rest {rest:.1f} %")
        total = f"{100 * totals[process] / wall:.1f} %" if process in totals else "-"
        lines.append(f"| {process} | {total} | {', '.join(cells) or '-'} |")
    return lines


def _yes(x: bool | None) -> str:
    return "-" if x is None else ("yes" if x else "no")


def _report_md(s: dict[str, Any], plots: dict[str, str], balls: list[dict[str, Any]] | None = None) -> str:
    lo, hi = s["return_rate_wilson95"]
    serves = (f"replayed from {s['serves_file']}" if s.get("serves_file")
              else f"{s.get('serve_protocol')} launcher draws")
    lines = [f"# Benchmark: {s['balls']} balls", "",
             f"- command: `{s.get('command', '')}`",
             f"- mode {s.get('mode')}, ball source {s.get('ball_source')}, seed {s.get('seed')}, "
             f"{'in one process' if s.get('inprocess') else 'multi-process over Zenoh'}, serves: "
             f"{serves}",
             f"- **return rate {100 * s['return_rate']:.1f} %** ({s['returned']}/{s['balls']}), 95 % Wilson "
             f"interval {100 * lo:.1f}-{100 * hi:.1f} % (the paper: 73 %)",
             *_reach_lines(s),
             f"- sim time {s.get('sim_time_s', 0):.1f} s in {s.get('wall_time_s', 0):.1f} s wall: real-time factor "
             f"{s.get('real_time_factor', 0):.2f}"]
    if s.get("workers"):  # tt bench --workers: chunks of fresh stacks (tt/workers.py)
        w = s["workers"]
        lines.append(f"- {w['chunks']} chunks of up to {w['chunk_balls']} balls, each a fresh stack with launcher "
                     f"seed `{w['chunk_seed']}` (seed {w['seed']}), {w['workers']} at a time on {w['engine']}; "
                     f"{s.get('chunk_wall_s_sum', 0):.1f} s of chunk time in {s.get('wall_time_s', 0):.1f} s wall "
                     f"({w['chunks_at_once']:.2f} chunks at once; engine start {w['engine_start_s']:.1f} s)")
    if s.get("cpu_s") and s.get("wall_time_s"):
        wall, cores = s["wall_time_s"], s.get("cores") or 1
        per = ", ".join(f"{name} {used:.0f} s ({100 * used / wall:.0f} %)" for name, used in s["cpu_s"].items())
        lines.append(f"- CPU over the run (share of one core): {per}; all together "
                     f"{100 * sum(s['cpu_s'].values()) / (wall * cores):.0f} % of the machine's {cores} cores")
    rt = s.get("realtime")
    if rt and rt.get("ticks"):  # the issue-14 figures of a realtime run, in one line
        rendered, dropped = rt.get("frame_sets_rendered", 0), rt.get("frame_sets_dropped", 0)
        lines.append(f"- realtime: {rt['driver_deadline_misses']} driver deadline misses of {rt['ticks']} ticks "
                     f"({100 * rt['driver_deadline_misses'] / rt['ticks']:.2f} %), {rt['slips']} slips, "
                     f"{dropped} of {rendered + dropped} frame sets dropped")
        if rt.get("steal_s") is not None:  # a VM's whole-machine stalls: what no scheduling inside it prevents
            lines.append(f"- steal (the hypervisor's time on this machine's vCPUs) over the run: "
                         f"{1e3 * rt['steal_s']:.0f} ms of the {s.get('cores') or 1} cores' time")
    if rt and rt.get("frame_to_trajectory_ms"):  # from the driver's stamps (WamStatus.trajectory_latency_ns)
        ft = rt["frame_to_trajectory_ms"]
        lines.append("- frame -> trajectory at the driver: " + (
            f"median {ft['median']:.1f} ms, p99 {ft['p99']:.1f} ms (n = {ft['n']} trajectories)" if ft["n"]
            else "no trajectory taken in"))
    elif s.get("lockstep"):
        lines.append("- frame -> trajectory at the driver: not measured in lockstep (sim time does not follow the "
                     "wall clock there; the configured latencies stand for it)")
    if rt and rt.get("plan_ms"):  # the planner's own counters: the largest stage of frame -> trajectory
        pm = rt["plan_ms"]
        lines.append(f"- planner, an update that sent a trajectory: mean {pm['wall']:.2f} ms of wall time, "
                     f"{pm['cpu']:.2f} ms of CPU ({pm['n']} updates)")
    le = s["landing_error_to_target_m"]
    if le["median"] is not None:
        lines.append(f"- landing point to target: median {100 * le['median']:.1f} cm, p95 {100 * le['p95']:.1f} cm "
                     f"({le['n']} returns)")
    ve = s.get("vision_error_m") or {}
    if ve.get("median") is not None:
        lines.append(f"- ball position the planner got against ground truth: median {1e3 * ve['median']:.1f} mm, "
                     f"p95 {1e3 * ve['p95']:.1f} mm; {ve['with_a_ball']} of {ve['observations_in_play']} "
                     f"observations while a ball was in play had one")
    lines += ["", "## Outcomes", "", "| outcome | balls |", "| --- | --- |"]
    lines += [f"| {k} | {v} |" for k, v in s["outcomes"].items()]
    lines += _miss_section(s, balls or [])
    if s["prediction_error_by_time_before_hit"]:
        lines += ["", "## Hitting-point prediction against time before the hit", "",
                  "Against the ball's real crossing of the predicted point's plane (ground truth).", "",
                  "| before hit [s] | n | position median [mm] | p95 [mm] | time median [ms] | p95 [ms] |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for row in s["prediction_error_by_time_before_hit"]:
            a, b = row["before_hit_s"]
            lines.append(f"| {a:.2f}-{b:.2f} | {row['n']} | {1e3 * row['position_median_m']:.1f} | "
                         f"{1e3 * row['position_p95_m']:.1f} | {1e3 * row['time_median_s']:.1f} | "
                         f"{1e3 * row['time_p95_s']:.1f} |")
    lines += _thread_section(s)
    if s.get("chunks"):
        lines += ["", "## Chunks", "",
                  "| chunk | launcher seed | ball ids | serves | wall [s] | worker CPU [s] | sim [s] | worker |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for c in s["chunks"]:
            ids = f"{c['first_ball_id']}-{c['first_ball_id'] + c['records'] - 1}"
            serves = "-" if c["serves"] is None else f"{c['serves'][0]}-{c['serves'][1] - 1}"
            lines.append(f"| {c['chunk']} | {c['seed']} | {ids} | {serves} | {c['wall_s']:.1f} | "
                         f"{c.get('cpu_s', 0):.1f} | {c['sim_s'] or 0:.1f} | {c['worker']} |")
    for key in ("hop_latency_ms", "realtime", "lockstep", "timings_ms", "counters"):
        if s.get(key):
            title = key.replace("_", " ")
            if key == "hop_latency_ms" and s.get("hop_latency_window_sim_s"):
                title += f" (listened for the first {s['hop_latency_window_sim_s']:.1f} s of sim time)"
            lines += ["", f"## {title}", "", "```", json.dumps(s[key], indent=1), "```"]
    lines += ["", "## Plots", ""] + [f"![{title}]({path})" for title, path in plots.items()]
    return "\n".join(lines) + "\n"
