"""The 1 kHz loop on this machine: `tdfh-rt run` on sim:// in real time, with the record consumer.

Prints one JSON document with the loop figures of each configuration, interleaved and repeated:
- ``fifo``: SCHED_FIFO, mlockall, timer slack, gc.freeze (the default real-time setup);
- ``no_fifo``: the same loop without SCHED_FIFO (no target; for comparison);
- ``lockstep``: the simulated clock, reported as a multiple of real time (target >= 50x), with the
  supervisor, actuation and the record hand-off to the counting consumer (no MCAP file: see
  bench_logging.py for logging).

Targets with SCHED_FIFO (issue: the daemon): wake lateness p99 <= 5 us and p99.9 <= 100 us; tick
completion p99 <= 100 us; misses over 1 ms <= 1e-4 of ticks over a 10-minute run.

A run that does not exit 0 (FAILSAFE on a loaded machine, say) is listed with its exit code and the
end of its stderr, counted in ``failed``, and left out of the medians.

Usage: python benchmarks/bench_loop.py [--seconds 600] [--repeat 1] [--margins 400,800]
Run as root (or with LimitRTPRIO) on a quiet machine; nothing here asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time


def run(seconds: float, *, fifo: bool, margin_us: float, lockstep: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as d:
        cfg = os.path.join(d, "c.toml")
        with open(cfg, "w") as f:
            f.write(f"[realtime]\nsched_fifo = {'true' if fifo else 'false'}\nspin_margin_us = {margin_us}\n")
        cmd = [sys.executable, "-m", "tdfh_rt", "run", "--config", cfg, "--duration", str(seconds),
               "--case", "3", "--json", "--no-log", "--ctl-socket", os.path.join(d, "c.sock")]
        if lockstep:
            cmd.append("--lockstep")
        env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
    if r.returncode != 0:
        # a run that ends in FAILSAFE (exit 3, for example an overrun trip on a loaded machine) is
        # a figure too: it is reported and left out of the medians instead of ending the benchmark
        return {"failed": True, "exit_code": r.returncode, "wall_s": wall,
                "stderr_tail": r.stderr[-600:]}
    s = json.loads(r.stdout)
    lp = s["loop"]
    out = {k: lp[k] for k in ("wake_lateness_us", "compute_us", "completion_us", "sample_age_us",
                              "overruns", "missed_gt_1ms")}
    out["ticks"] = s["ticks"]
    out["missed_fraction"] = lp["missed_gt_1ms"] / s["ticks"]
    out["records"] = s["records"]
    out["sched_fifo"] = lp["realtime"].get("sched_fifo", {}).get("applied") if isinstance(
        lp["realtime"].get("sched_fifo"), dict) else None
    out["wall_s"] = wall
    if lockstep:
        out["realtime_factor"] = s["ticks"] * 1e-3 / s["wall_seconds"]   # the loop itself
        out["realtime_factor_with_startup"] = s["ticks"] * 1e-3 / wall
    return out


def med(runs: list[dict], key: str, q: str) -> float:
    return statistics.median(r[key][q] for r in runs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--margins", default="800", help="comma list of spin margins (us) for the FIFO runs")
    args = ap.parse_args()
    margins = [float(m) for m in args.margins.split(",")]
    results: dict[str, list[dict]] = {}
    for _ in range(args.repeat):       # interleaved: one of each per round
        for m in margins:
            results.setdefault(f"fifo_margin_{m:g}us", []).append(run(args.seconds, fifo=True, margin_us=m))
        results.setdefault("no_fifo", []).append(run(args.seconds, fifo=False, margin_us=margins[-1]))
        results.setdefault("lockstep", []).append(run(150.0, fifo=False, margin_us=0, lockstep=True))
    summary = {}
    for name, all_runs in results.items():
        runs = [r for r in all_runs if not r.get("failed")]
        summary[name] = {"runs": len(all_runs), "failed": len(all_runs) - len(runs)}
        if not runs:
            continue
        summary[name] |= {
            "wake_p99_us": med(runs, "wake_lateness_us", "p99"),
            "wake_p999_us": med(runs, "wake_lateness_us", "p999"),
            "completion_p99_us": med(runs, "completion_us", "p99"),
            "compute_p50_us": med(runs, "compute_us", "p50"),
            "missed_fraction": statistics.median(r["missed_fraction"] for r in runs),
            "dropped": sum(r["records"]["dropped"] or 0 for r in runs),
        }
        if name == "lockstep":
            summary[name]["realtime_factor"] = statistics.median(r["realtime_factor"] for r in runs)
    json.dump({"seconds": args.seconds, "repeat": args.repeat, "summary": summary, "runs": results,
               "targets": {"wake_p99_us": 5, "wake_p999_us": 100, "completion_p99_us": 100,
                           "missed_fraction": 1e-4, "lockstep_realtime_factor": 50}},
              sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
