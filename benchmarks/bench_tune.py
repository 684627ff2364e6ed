"""Tuning figures: batched simulation speed and agreement, margin-check cost, and tune's wall time.

Prints one JSON document. Not a test: nothing here asserts.

- ``batch``: wall time per simulated run of the batched loop for N runs of the 150 s paper scenario
  under realistic actuation (measured on a shorter run and scaled), next to the scalar path.
- ``agreement``: largest relative ISE difference and final-state difference between the batched and
  the scalar path, quantization off and on, over ffc/lqr-paper/lqr x cases 1-5 (``--agree-seconds``).
- ``checks``: time of one constraint check (margins + robustness) per controller kind.
- ``tune`` (with ``--tune``): ``tdfh-rt tune`` with the default budget, timed as a subprocess (the
  figure the 10-minute target is about). It takes minutes.

Usage: python benchmarks/bench_tune.py [--tune] [--agree-seconds S]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tune", action="store_true", help="also time tdfh-rt tune with the default budget")
    ap.add_argument("--agree-seconds", type=float, default=20.0)
    ap.add_argument("--speed-seconds", type=float, default=5.0)
    args = ap.parse_args()

    from tdfh_rt import config
    from tdfh_rt.sim.batch import RunSpec, simulate_batch
    from tdfh_rt.controllers import make_controller
    from tdfh_rt.design.margins import Timing
    from tdfh_rt.sim.scalar import simulate
    from tdfh_rt.design.tune import Constraints, check_constraints

    real = {"actuation": dict(config.REALISTIC), "plant": {"stops": True}}
    cfg, scen = config.load(None, "paper", real)
    out: dict = {"python": sys.version.split()[0], "cores": os.cpu_count()}

    # ---------------------------------------------------------------- speed
    dur = args.speed_seconds
    speed = {}
    t0 = time.perf_counter()
    simulate(cfg, scen, 3, "ffc", duration=dur)
    scalar = (time.perf_counter() - t0) * scen.duration / dur
    speed["scalar_s_per_150s_run"] = scalar
    for n in (1, 40, 160, 320):
        runs = [RunSpec("ffc", case=1 + i % 5, seed=i) for i in range(n)]
        t0 = time.perf_counter()
        simulate_batch(cfg, scen, runs, duration=dur)
        w = (time.perf_counter() - t0) * scen.duration / dur
        speed[f"N={n}"] = {"batch_s_per_150s": w, "s_per_run": w / n, "speedup_vs_scalar": scalar * n / w}
    out["batch"] = speed

    # ---------------------------------------------------------------- agreement
    agree = {}
    for label, act in (("quantization_off", dict(config.REALISTIC, counts_per_rev=0)), ("quantization_on", config.REALISTIC)):
        c2, s2 = config.load(None, "paper", {"actuation": act, "plant": {"stops": True}})
        runs = [RunSpec(ctrl, case=k, seed=k) for ctrl in ("ffc", "lqr-paper", "lqr") for k in (1, 2, 3, 4, 5)]
        res = simulate_batch(c2, s2, runs, duration=args.agree_seconds)
        worst_ise = worst_state = 0.0
        for r, b in zip(runs, res):
            s = simulate(c2, s2, r.case, r.controller, seed=r.seed, duration=args.agree_seconds)
            for k in ("ise_theta", "ise_psi", "ise_theta_true", "ise_psi_true"):
                worst_ise = max(worst_ise, abs(b[k] - s[k]) / abs(s[k]))
            worst_state = max(worst_state, abs(b["final_theta"] - s["final_theta"]),
                              abs(b["final_psi"] - s["final_psi"]))
        agree[label] = {"runs": len(runs), "seconds": args.agree_seconds, "max_rel_ise_diff": worst_ise,
                        "max_final_state_diff_rad": worst_state}
    out["agreement"] = agree

    # ---------------------------------------------------------------- checks
    timing = Timing.from_config(cfg)
    checks = {}
    for name in ("ffc-tuned", "lqr-tuned"):
        ctrl = make_controller(name, cfg)
        check_constraints(ctrl, cfg.plant.params(), timing, Constraints())
        t0 = time.perf_counter()
        for _ in range(5):
            check_constraints(ctrl, cfg.plant.params(), timing, Constraints())
        checks[name] = {"seconds_per_check": (time.perf_counter() - t0) / 5}
    out["checks"] = checks

    # ---------------------------------------------------------------- tune, default budget
    if args.tune:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "tdfh_rt", "tune", "--no-progress", "--json",
                                "--out", os.path.join(d, "t.toml")], capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if r.returncode:
                raise SystemExit(r.stderr)
            doc = json.loads(r.stdout)
        out["tune"] = {"wall_seconds": wall, "target_seconds": 600, "meta": doc["meta"],
                       "best_J": {k: (v or {}).get("J") for k, v in doc["best"].items()}}
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
