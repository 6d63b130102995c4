"""Realtime against lockstep, seed by seed: the acceptance run of the realtime figures (docs/results.md).

For each seed it runs the README's bench twice, as a user would (`tt bench --mode realtime` and then
`tt bench --mode lockstep`, the multi-process stack with vision, each in its own output folder), and
compares the two runs ball by ball: the launcher gives both the same serves (checked), so any ball whose
outcome differs is a ball that realtime's timing won or lost. It prints, per seed, the realtime figures
the issue asks for (return rate, frame sets dropped, driver deadline misses, slips, CPU of every process
as a share of the machine, frame -> trajectory latency) and the balls that differ.

    python benchmarks/realtime_vs_lockstep.py --seeds 1 2 3 --balls 24 --out out/rt_vs_ls
    python benchmarks/realtime_vs_lockstep.py --seeds 4 --balls 24 --hog --realtime-only   # a busy core beside it

`--hog` runs one unrelated busy loop (a process spinning on one core) beside the realtime run, as a
compile or a browser would. The summary is written to OUT/summary.json.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def _spin() -> None:
    """The CPU hog: one core busy with nothing useful."""
    x = 0
    while True:
        x = (x * 1103515245 + 12345) % 2**31


def run_bench(mode: str, seed: int, balls: int, out: Path, config: str | None) -> dict[str, Any]:
    """One `tt bench` run as a subprocess (the real command); its results.json."""
    cmd = [sys.executable, "-m", "tt.cli", "bench", "--mode", mode, "--balls", str(balls), "--seed", str(seed),
           "--out", str(out)]
    if config:
        cmd += ["--config", config]
    print("$", " ".join(cmd[2:]), flush=True)
    done = subprocess.run(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    (out.parent / f"{out.name}.log").write_text(done.stdout)
    if done.returncode != 0:
        raise SystemExit(f"tt bench --mode {mode} --seed {seed} failed ({done.returncode}); log: "
                         f"{out.parent / (out.name + '.log')}\n{done.stdout[-2000:]}")
    return json.loads((out / "results.json").read_text())


def realtime_figures(results: dict[str, Any]) -> dict[str, Any]:
    """The issue's realtime figures from one run's results.json."""
    s = results["summary"]
    rt = s.get("realtime") or {}
    wall, cores = s["wall_time_s"], s.get("cores") or 1
    cpu = s.get("cpu_s") or {}
    lat = rt.get("frame_to_trajectory_ms") or {}
    ticks = rt.get("ticks") or 0
    return {"returned": s["returned"], "balls": s["balls"], "return_rate": s["return_rate"],
            "frame_sets_dropped": rt.get("frame_sets_dropped"), "frame_sets_rendered": rt.get("frame_sets_rendered"),
            "driver_deadline_misses": rt.get("driver_deadline_misses"), "ticks": ticks,
            "deadline_miss_pct": 100 * rt.get("driver_deadline_misses", 0) / ticks if ticks else math.nan,
            "slips": rt.get("slips"), "machine_cpu_pct": 100 * sum(cpu.values()) / (wall * cores),
            "cpu_pct_of_a_core": {k: round(100 * v / wall, 1) for k, v in cpu.items()},
            "frame_to_trajectory_ms": lat or None}


def compare(rt: dict[str, Any], ls: dict[str, Any]) -> dict[str, Any]:
    """Ball-by-ball comparison of two runs of the same seed; the serves must be the same."""
    by_id = {b["ball_id"]: b for b in ls["balls"]}
    differ, same_serve = [], True
    for b in rt["balls"]:
        other = by_id.get(b["ball_id"])
        if other is None:
            continue
        if b["serve_W"] != other["serve_W"]:
            same_serve = False
        if b["outcome"] != other["outcome"]:
            differ.append({"ball_id": b["ball_id"], "realtime": b["outcome"], "lockstep": other["outcome"]})
    common = len(set(by_id) & {b["ball_id"] for b in rt["balls"]})
    return {"balls_compared": common, "same_serves": same_serve, "differ": differ}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--balls", type=int, default=24)
    parser.add_argument("--out", type=Path, default=REPO / "out" / "rt_vs_ls")
    parser.add_argument("--config", help="deployment TOML (default: tt bench's)")
    parser.add_argument("--hog", action="store_true", help="one busy core beside the realtime run")
    parser.add_argument("--realtime-only", action="store_true", help="skip the lockstep runs")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"balls": args.balls, "hog": args.hog, "seeds": {}}
    for seed in args.seeds:
        hog = multiprocessing.Process(target=_spin, daemon=True) if args.hog else None
        if hog is not None:
            hog.start()
        try:
            rt = run_bench("realtime", seed, args.balls, args.out / f"realtime_seed{seed}", args.config)
        finally:
            if hog is not None:
                hog.terminate()
                hog.join()
        entry: dict[str, Any] = {"realtime": realtime_figures(rt)}
        if not args.realtime_only:
            ls = run_bench("lockstep", seed, args.balls, args.out / f"lockstep_seed{seed}", args.config)
            entry["lockstep"] = {"returned": ls["summary"]["returned"], "balls": ls["summary"]["balls"]}
            entry["comparison"] = compare(rt, ls)
        summary["seeds"][seed] = entry
        f = entry["realtime"]
        lat = f["frame_to_trajectory_ms"] or {}
        print(f"seed {seed}{' (CPU hog beside it)' if args.hog else ''}: realtime {f['returned']}/{f['balls']} "
              f"({100 * f['return_rate']:.1f} %); frame sets dropped {f['frame_sets_dropped']} of "
              f"{(f['frame_sets_rendered'] or 0) + (f['frame_sets_dropped'] or 0)}; deadline misses "
              f"{f['driver_deadline_misses']} of {f['ticks']} ticks ({f['deadline_miss_pct']:.3f} %); slips "
              f"{f['slips']}; CPU {f['machine_cpu_pct']:.0f} % of the machine {f['cpu_pct_of_a_core']}; "
              f"frame -> trajectory at the driver median {lat.get('median') or math.nan:.1f} ms, "
              f"p99 {lat.get('p99') or math.nan:.1f} ms (n {lat.get('n', 0)})", flush=True)
        if "comparison" in entry:
            c = entry["comparison"]
            print(f"    lockstep {entry['lockstep']['returned']}/{entry['lockstep']['balls']}; same serves: "
                  f"{c['same_serves']}; {len(c['differ'])} of {c['balls_compared']} balls differ {c['differ']}",
                  flush=True)
        (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"summary: {args.out / 'summary.json'}")


if __name__ == "__main__":
    main()
