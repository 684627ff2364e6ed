"""Tuning figures: batched simulation speed and agreement, margin-check cost, and tune's wall time.

Prints one JSON document. Not a test: nothing here asserts.

- ``batch``: wall time per simulated run of the batched loop for N runs of the 150 s paper scenario
  under realistic actuation (measured on a shorter run and scaled), next to the scalar path.
- ``agreement``: largest relative ISE difference and final-state difference between the batched and
  the scalar path, quantization off and on, over ffc/lqr-paper/lqr x cases 1-5 (``--agree-seconds``).
- ``checks``: time of one constraint check (margins + robustness) per controller kind.
- ``tune`` (with ``--tune``): ``tdfh-rt tune`` with the default budget, timed as a subprocess (the
  figure the 10-minute target is about). At the default budget, 640, it takes about half an hour.
- ``split`` (with ``--split BUDGET``, and then only it): where the time of ``tune`` goes, run in this
  process on one worker at that budget (seed 0, population 32): wall and CPU seconds in the batched
  simulations (the scenario signals, the runs in C, the rest), the linear checks (robustness, phase
  and gain margins, the rest of the margins: tick models and frame maps), the LQR designs (its
  Riccati equation) and everything else (the optimizer, the final full check of the chosen designs
  is inside the checks). docs/tuning.md, "Budget and time", quotes it.
- ``budgets`` (with ``--budgets REPORT``, and then only it): from the ``--report`` of one ``tune`` run,
  the design every shorter budget (each prefix of its generations) would have chosen, its per-case
  pitch and yaw ISE and the targets of docs/tuning.md it misses among those the shipped preset
  reaches: how the default budget was chosen.

Usage: python benchmarks/bench_tune.py [--tune] [--agree-seconds S] | --split BUDGET | --budgets REPORT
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
    ap.add_argument("--split", type=int, metavar="BUDGET", help="only the time split of tune at BUDGET")
    ap.add_argument("--budgets", metavar="REPORT", help="only the choice of each shorter budget in REPORT")
    args = ap.parse_args()
    if args.budgets:
        json.dump(budgets(args.budgets), sys.stdout, indent=1)
        sys.stdout.write("\n")
        return
    if args.split:
        json.dump(split(args.split), sys.stdout, indent=1)
        sys.stdout.write("\n")
        return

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


#: per case, the (pitch, yaw) true-ISE targets for the tuned designs (docs/tuning.md, "Per case")
TARGETS = {1: (0.004, 0.036), 2: (0.0066, 0.039), 3: (0.0848, 0.115), 4: (0.0081, 0.037), 5: (0.0887, 0.118)}


def budgets(report: str) -> dict:
    """What each prefix of the generations in a ``tune --report`` would choose (tune's rule: the best
    feasible design by score, of the 10 best the first that passes the full check) and its targets."""
    from tdfh_rt import config
    from tdfh_rt.design.margins import Timing
    from tdfh_rt.design.tune import Constraints, FFCSpace, LQRSpace, check_constraints, choose
    from tdfh_rt.sim.batch import RunSpec, simulate_batch

    with open(report) as f:
        doc = json.load(f)
    pop = doc["meta"]["popsize"]
    cfg, scen = config.load(None, "paper", {"actuation": config.REALISTIC, "plant": {"stops": True}})
    nominal, timing, cons = cfg.plant.params(), Timing.from_config(cfg), Constraints()
    spaces = {"ffc": FFCSpace(), "lqr": LQRSpace()}
    out: dict = {}
    for kind, gens in doc["history"].items():
        preset = simulate_batch(cfg, scen, [RunSpec(f"{kind}-tuned", case=c) for c in TARGETS])
        reach = [(c, ax) for c, r in zip(TARGETS, preset)
                 for ax, key in enumerate(("ise_theta_true", "ise_psi_true")) if r[key] <= TARGETS[c][ax]]
        verdicts: dict = {}

        def full_check(e, space=spaces[kind]):
            key = tuple(e["x"])
            if key not in verdicts:
                spec, _ = space.decode(e["x"], nominal)
                verdicts[key] = {"ok": check_constraints(spec.build(cfg), nominal, timing, cons, full=True)["ok"]}
            return verdicts[key]

        rows = []
        for g in range(1, len(gens) + 1):
            chosen = choose(cfg, spaces[kind], [e for gen in gens[:g] for e in gen], cons, check=full_check)
            row = {"budget": g * pop, "J": None if chosen is None else chosen["J"]}
            if chosen is not None:
                cs = chosen["cases"]
                row["ise_theta_true"] = [cs[str(c)]["ise_theta_true"] for c in TARGETS]
                row["ise_psi_true"] = [cs[str(c)]["ise_psi_true"] for c in TARGETS]
                row["misses"] = [f"case {c} {('pitch', 'yaw')[ax]}" for c, ax in reach
                                 if not cs[str(c)][("ise_theta_true", "ise_psi_true")[ax]] <= TARGETS[c][ax]]
            rows.append(row)
        out[kind] = {"preset_reaches": [f"case {c} {('pitch', 'yaw')[ax]}" for c, ax in reach], "budgets": rows,
                     "smallest_budget_reaching_them": next((r["budget"] for r in rows if r.get("misses") == []
                                                            and all(q.get("misses") == [] for q in rows
                                                                    if q["budget"] >= r["budget"])), None)}
    return out


def split(budget: int) -> dict:
    """Time of one in-process tune (LocalExecutor(1)) by part, from timers wrapped around the parts."""
    from tdfh_rt import config
    from tdfh_rt.design import margins, tune as tn
    from tdfh_rt.sim import batch, ckernel
    from tdfh_rt.sim.executors import LocalExecutor

    acc: dict = {}

    def timed(owner, name, label):
        f = getattr(owner, name)

        def w(*a, **k):
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return f(*a, **k)
            finally:
                e = acc.setdefault(label, [0.0, 0.0, 0])
                e[0] += time.perf_counter() - t0
                e[1] += time.process_time() - c0
                e[2] += 1
        setattr(owner, name, w)

    timed(batch, "_scenario_signals", "sim_signals")
    timed(ckernel, "batch_run", "sim_c_runs")
    timed(tn, "simulate_batch", "sim_total")
    timed(tn, "robust_stability", "check_robust")
    timed(margins, "phase_margin", "check_phase_margin")
    timed(margins, "gain_margins", "check_gain_margins")
    timed(tn, "loop_margins", "check_margins_total")
    timed(tn, "check_constraints", "check_total")
    timed(tn, "design_lqr", "lqr_design")
    timed(tn, "evaluate_candidates", "tasks_total")
    cfg, scen = config.load(None, "paper", {"actuation": config.REALISTIC, "plant": {"stops": True}})
    t0, c0 = time.perf_counter(), time.process_time()
    res = tn.tune(cfg, scen, budget=budget, popsize=32, seed=0, executor=LocalExecutor(1), progress=False)
    out = {"budget": budget, "wall_seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
           "load_average": os.getloadavg(), "simulated": res.meta["simulated"],
           "parts": {k: {"wall_seconds": v[0], "cpu_seconds": v[1], "calls": v[2]} for k, v in sorted(acc.items())}}
    return out


if __name__ == "__main__":
    main()
