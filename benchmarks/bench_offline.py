"""Offline speed: simulation, the Table-4 run, lockstep with its log, replay, CLI start-up.

Runs the baseline (``benchmarks/baseline.py``: a bare scalar RK4 closed loop, the same plant and FFC)
first, in the same process run, then each figure. Every figure is a median of ``--repeat`` runs and is
printed as an absolute and as a ratio to the baseline:

- ``ratio_to_baseline`` of a real-time factor: the factor divided by the baseline's factor (above 1:
  faster than the baseline);
- ``baseline_units`` of a wall time: the wall time in units of the baseline's 150 s case (below 1:
  takes less than the baseline's case).

The machine's load averages before and after say whether it was quiet. Not a test: nothing here
asserts; the targets are printed beside the figures (issue: offline speed).

``sim_case`` gives the 150 s case with each fused kernel (``by_kernel``: ``c`` and ``python``, each
absolute and as a ratio to the baseline) and with the default one (``kernel``); ``sim_table`` the
table with the default kernel and with ``TDFH_SIM_KERNEL=python``.

Usage: python benchmarks/bench_offline.py [--repeat 3] [--only NAME[,NAME...]]
  NAMES: sim_case, sim_table, lockstep_log, replay_verify, help, run_startup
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import baseline  # noqa: E402  (the baseline beside this file)

PY = sys.executable
ENV = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
TARGETS = {"sim_case_realtime_factor": 150.0, "sim_case_ratio_to_baseline": 1.2, "sim_table_s": 10.0,
           "lockstep_log_realtime_factor_with_startup": 50.0, "replay_verify_s": 3.0, "help_s": 0.3,
           "run_startup_s": 0.3}


def _cli(args, cwd=None, check=True, ok=(0,), env=None):
    t0 = time.perf_counter()
    r = subprocess.run([PY, "-m", "tdfh_rt", *args], capture_output=True, text=True, env=env or ENV,
                       cwd=cwd)
    wall = time.perf_counter() - t0
    if check and r.returncode not in ok:
        raise SystemExit(f"tdfh-rt {' '.join(args)} failed ({r.returncode}): {r.stderr[-2000:]}")
    return r, wall


def sim_case(repeat: int) -> dict:
    """One 150 s case (5, ffc, paper) as ``tdfh-rt sim`` runs it, in this process: with each fused
    kernel (``c``: tdfh_rt/sim/ckernel.c, ``python``: tdfh_rt/sim/kernel.py), then the default (what
    the command runs here: C when a compiler is found), and the command itself once."""
    from tdfh_rt import config
    from tdfh_rt.sim import ckernel
    from tdfh_rt.sim.scalar import simulate
    cfg, scen = config.load(None, "paper")
    by = {}
    kernels = ("c", "python") if ckernel.load() is not None else ("python",)
    for kernel in kernels:
        walls = [simulate(cfg, scen, 5, "ffc", kernel=kernel)["wall_seconds"] for _ in range(repeat)]
        w = statistics.median(walls)
        by[kernel] = {"wall_median_s": w, "wall_all_s": walls, "realtime_factor": scen.duration / w}
    default = simulate(cfg, scen, 5, "ffc", duration=0.01)["kernel"]
    _, cli = _cli(["sim", "--case", "5", "--json", "--no-progress"])
    return {"sim_seconds": scen.duration, "kernel": default, **by[default], "by_kernel": by,
            "c_kernel_status": ckernel.status(), "cli_wall_s": cli}


def sim_table(repeat: int) -> dict:
    """``sim --case all --controller all`` (15 runs, both cores) with the default kernel, then with
    ``TDFH_SIM_KERNEL=python``."""
    out = {"runs": 15}
    for name, env in (("default", ENV), ("python", dict(ENV, TDFH_SIM_KERNEL="python"))):
        walls, kernels = [], set()
        for _ in range(repeat):
            r, w = _cli(["sim", "--case", "all", "--controller", "all", "--json", "--no-progress"],
                        env=env)
            walls.append(w)
            kernels.update(x["kernel"] for x in json.loads(r.stdout)["runs"])
        fig = {"wall_median_s": statistics.median(walls), "wall_all_s": walls,
               "kernels": sorted(kernels)}
        if name == "default":
            out.update(fig)
        else:
            out["python_kernel"] = fig
    return out


def lockstep_log(repeat: int, keep: str) -> dict:
    """``run --lockstep --case 3`` with its default log (``logs/`` of the working folder)."""
    walls, loops, starts, sizes, failsafes = [], [], [], [], []
    for i in range(repeat):
        d = tempfile.mkdtemp(dir=keep)
        t0 = time.time()
        # exit 3: the run ended in FAILSAFE (on a heavily loaded machine, a stalled sidecar); its
        # figures are kept, and the reasons printed
        r, wall = _cli(["run", "--lockstep", "--case", "3", "--json",
                        "--ctl-socket", os.path.join(d, "c.sock")], cwd=d, ok=(0, 3))
        s = json.loads(r.stdout)
        if r.returncode:
            failsafes.append([e for e in s.get("events", []) if e.get("kind") in ("failsafe", "sidecar")])
        walls.append(wall)
        loops.append(s["wall_seconds"])
        if "loop_started_unix" in s:
            starts.append(s["loop_started_unix"] - t0)
        logs = [os.path.join(d, "logs", f) for f in os.listdir(os.path.join(d, "logs"))]
        sizes.append(os.path.getsize(logs[0]))
        ticks = s["ticks"]
    w = statistics.median(walls)
    return {"bench_seconds": ticks * 1e-3, "wall_median_s": w, "wall_all_s": walls,
            "loop_wall_median_s": statistics.median(loops),
            "startup_median_s": statistics.median(starts) if starts else None,
            "realtime_factor_with_startup": ticks * 1e-3 / w,
            "realtime_factor_loop": ticks * 1e-3 / statistics.median(loops),
            "log_bytes": sizes[0], "log": logs[0], "failsafe_runs": failsafes}


def replay_verify(repeat: int, log: str) -> dict:
    walls = []
    for _ in range(repeat):
        r, w = _cli(["replay", log, "--verify"])
        walls.append(w)
    return {"wall_median_s": statistics.median(walls), "wall_all_s": walls,
            "output": r.stdout.strip()[-200:]}


def help_(repeat: int) -> dict:
    walls = [_cli(["--help"])[1] for _ in range(repeat)]
    bare = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run([PY, "-c", "pass"], check=True)
        bare.append(time.perf_counter() - t0)
    return {"wall_median_s": statistics.median(walls), "wall_all_s": walls,
            "python_bare_s": statistics.median(bare)}


#: a process that only validates the default config with pydantic (the models of tdfh_rt.config)
#: and prints the time it is done: the least any start that validates a config can take
_FLOOR = ("from tdfh_rt import config; config.load(None, 'paper'); import time; print(time.time())")
_BARE = "import time; print(time.time())"


def run_startup(repeat: int, keep: str) -> dict:
    """Process start to the loop's first tick of ``run --lockstep`` (default log, and no log): a
    config run before (read back from the cache of validated configs, which one run first fills),
    and a config validated by pydantic as on a first run (``TDFH_CONFIG_CACHE=0``: ``_validated``).
    Beside them, in the same rounds: ``interpreter``, a bare ``python -c`` to its first line, and
    ``pydantic_floor``, a process that does nothing but validate the default config with pydantic
    (``tdfh_rt.config.load``): no start that validates a config can be faster than that. Every round
    takes each kind once, one after the other."""
    kinds = {}
    for name, extra in (("default_log", []), ("no_log", ["--no-log"])):
        for label, env in ((name, ENV), (f"{name}_validated", {**ENV, "TDFH_CONFIG_CACHE": "0"})):
            kinds[label] = (extra, env)
    starts = {label: [] for label in (*kinds, "interpreter", "pydantic_floor")}
    for i in range(repeat + 1):
        for label, (extra, env) in kinds.items():
            d = tempfile.mkdtemp(dir=keep)
            t0 = time.time()
            r, _ = _cli(["run", "--lockstep", "--case", "3", "--duration", "0.05", "--json",
                         "--ctl-socket", os.path.join(d, "c.sock"), *extra], cwd=d, env=env)
            s = json.loads(r.stdout)
            if i:                                # the first round fills the caches
                starts[label].append(s["loop_started_unix"] - t0 if "loop_started_unix" in s else None)
        for label, code in (("interpreter", _BARE), ("pydantic_floor", _FLOOR)):
            t0 = time.time()
            r = subprocess.run([PY, "-c", code], capture_output=True, text=True, env=ENV, check=True)
            if i:
                starts[label].append(float(r.stdout) - t0)
    out = {label: {"median_s": statistics.median(xs) if None not in xs else None, "all_s": xs}
           for label, xs in starts.items()}
    floor = out["pydantic_floor"]["median_s"]
    for name in ("default_log", "no_log"):
        v = out[f"{name}_validated"]
        if v["median_s"] is not None:
            v["above_pydantic_floor_s"] = v["median_s"] - floor
            v["pydantic_floor_units"] = v["median_s"] / floor
    return out


def compile_bytecode() -> bool:
    """Compile the project's modules to bytecode first, as a user's first run leaves them: with
    PYTHONDONTWRITEBYTECODE (CI sets it) nothing is cached, and every process start would compile
    tdfh_rt from source, which the start-up figures would measure instead of the start-up."""
    import compileall
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return all(compileall.compile_dir(os.path.join(root, d), quiet=1)
               for d in ("tdfh_rt", "firmware_bridge", "hil") if os.path.isdir(os.path.join(root, d)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", default="", help="comma list of figures to take (default: all)")
    args = ap.parse_args()
    only = set(filter(None, args.only.split(",")))
    want = (lambda n: not only or n in only)
    out = {"python": sys.version.split()[0], "machine_before": baseline.machine(),
           "bytecode_compiled": compile_bytecode()}
    base = baseline.measure(5, args.repeat)
    out["baseline"] = base
    bw = base["wall_median_s"]
    bf = base["realtime_factor"]
    with tempfile.TemporaryDirectory() as keep:
        if want("sim_case"):
            r = sim_case(args.repeat)
            r["ratio_to_baseline"] = r["realtime_factor"] / bf
            for v in r["by_kernel"].values():
                v["ratio_to_baseline"] = v["realtime_factor"] / bf
            out["sim_case"] = r
        if want("sim_table"):
            r = sim_table(args.repeat)
            r["baseline_units"] = r["wall_median_s"] / bw
            r["python_kernel"]["baseline_units"] = r["python_kernel"]["wall_median_s"] / bw
            out["sim_table"] = r
        log = None
        if want("lockstep_log") or want("replay_verify"):
            r = lockstep_log(args.repeat, keep)
            r["ratio_to_baseline"] = r["realtime_factor_with_startup"] / bf
            log = r.pop("log")
            out["lockstep_log"] = r
        if want("replay_verify"):
            r = replay_verify(args.repeat, log)
            r["baseline_units"] = r["wall_median_s"] / bw
            out["replay_verify"] = r
        if want("help"):
            r = help_(args.repeat)
            r["baseline_units"] = r["wall_median_s"] / bw
            out["help"] = r
        if want("run_startup"):
            r = run_startup(args.repeat, keep)
            for v in r.values():
                v["baseline_units"] = v["median_s"] / bw if v["median_s"] is not None else None
            out["run_startup"] = r
    out["machine_after"] = baseline.machine()
    out["targets"] = TARGETS
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
