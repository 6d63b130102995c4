"""Results of a benchmark run: results.json, report.md and the plots, from per-ball records.

Shared by `tt bench` (multi-process) and in-process runs, so both report the same way.
"""

from __future__ import annotations

import json
import math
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
        **meta,
        "balls": n, "returned": returned, "return_rate": returned / n if n else 0.0,
        "return_rate_wilson95": [lo, hi],
        "outcomes": {k: classes[k] for k in OUTCOMES if classes[k]},
        "landing_error_to_target_m": {"median": float(np.median(landing_errors)) if landing_errors else None,
                                      "p95": float(np.percentile(landing_errors, 95)) if landing_errors else None,
                                      "n": len(landing_errors)},
        "prediction_error_by_time_before_hit": table,
        "vision_error_m": _vision_summary(counted),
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
        ball_rows.append(d)
    (out / "results.json").write_text(json.dumps({"summary": summary, "balls": ball_rows}, indent=1))
    plots = _plots(out, records, summary)
    if extra_plots:
        plots.update(extra_plots)
    (out / "report.md").write_text(_report_md(summary, plots))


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


def _report_md(s: dict[str, Any], plots: dict[str, str]) -> str:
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
    if rt and rt.get("frame_to_trajectory_ms"):  # from the driver's stamps (WamStatus.trajectory_latency_ns)
        ft = rt["frame_to_trajectory_ms"]
        lines.append("- frame -> trajectory at the driver: " + (
            f"median {ft['median']:.1f} ms, p99 {ft['p99']:.1f} ms (n = {ft['n']} trajectories)" if ft["n"]
            else "no trajectory taken in"))
    elif s.get("lockstep"):
        lines.append("- frame -> trajectory at the driver: not measured in lockstep (sim time does not follow the "
                     "wall clock there; the configured latencies stand for it)")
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
