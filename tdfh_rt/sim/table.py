"""Several simulation runs in parallel processes, and the Table-4-shaped comparison."""

from __future__ import annotations

import sys
from concurrent.futures import ProcessPoolExecutor, as_completed

from tqdm import tqdm

from tdfh_rt.sim import ckernel
from tdfh_rt.sim.logged import simulate_logged
from tdfh_rt.sim.paper import TABLE4_SECONDS, paper_ise
from tdfh_rt.sim.scalar import simulate


def _one(job):
    cfg, scen, case, ctrl, seed, actuation, duration, trace_every, log_dir, replace = job
    if log_dir:
        return simulate_logged(cfg, scen, case, ctrl, seed=seed, actuation=actuation,
                               duration=duration, log_dir=log_dir, replace=replace)
    return simulate(cfg, scen, case, ctrl, seed=seed, actuation=actuation, duration=duration,
                    trace_every=trace_every)


def run_many(cfg, scen, specs, *, seed=0, actuation="custom", duration=None, jobs=1,
             trace_every=0, progress=True, log_dir=None, replace=False) -> list[dict]:
    """Run every (case, controller) in ``specs``; results keep the order of ``specs``.

    With ``log_dir`` each run goes through the daemon's lockstep loop and writes its MCAP file there
    (same ISE, bit for bit; an existing file is replaced only with ``replace``); plots then need a separate run without ``--log``. Without it the C
    kernel is built (or found in its cache) here, once, before any worker starts; a
    ``TDFH_SIM_KERNEL`` that names no kernel, or asks for C without a compiler, fails here.
    """
    if not log_dir:
        ckernel.choose()
    work = [(cfg, scen, case, ctrl, seed, actuation, duration, trace_every, log_dir, replace)
            for case, ctrl in specs]
    bar = tqdm(total=len(work), file=sys.stderr, unit="run", desc="sim",
               disable=not progress or len(work) < 2)
    results: list[dict | None] = [None] * len(work)
    try:
        if jobs <= 1 or len(work) == 1:
            for i, job in enumerate(work):
                results[i] = _one(job)
                bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=min(jobs, len(work))) as pool:
                futures = {pool.submit(_one, job): i for i, job in enumerate(work)}
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update(1)
    finally:
        bar.close()
    return results  # type: ignore[return-value]


def _fmt(x) -> str:
    return "diverged" if x is None else f"{x:.4g}"


def format_table(runs: list[dict], scenario: str, actuation: str, seed: int) -> str:
    """Rows: cases. Columns: per controller ISE theta and psi, ours | paper (Table 4)."""
    controllers = list(dict.fromkeys(r["controller"] for r in runs))
    cases = sorted({r["case"] for r in runs})
    by = {(r["case"], r["controller"]): r for r in runs}
    # Table 4 belongs to the paper scenario only, over its whole length
    compare = scenario == "paper" and all(r["sim_seconds"] == TABLE4_SECONDS for r in runs)
    head = f"ISE of the measured angles, scenario {scenario}, actuation {actuation}, seed {seed}"
    if compare:
        head += "   (ours | paper Table 4)"
    elif scenario == "paper":
        head += f"   (not compared with Table 4, whose runs are {TABLE4_SECONDS:g} s long)"
    cols = []
    for c in controllers:
        cols += [f"{c} theta", f"{c} psi"]
    width = 20
    lines = [head, "case  " + "".join(f"{h:<{width}}" for h in cols) + "lowest theta+psi"]
    for case in cases:
        cells = []
        best = None
        for c in controllers:
            r = by.get((case, c))
            paper = paper_ise(case, c) if compare else None
            for i, key in enumerate(("ise_theta", "ise_psi")):
                ours = _fmt(r[key]) if r else "-"
                if compare:
                    ours += " | " + (f"{paper[i]:g}" if paper else "-")
                cells.append(ours)
            if r and r["ise_theta"] is not None:
                total = r["ise_theta"] + r["ise_psi"]
                if best is None or total < best[0]:
                    best = (total, c)
        lines.append(f"{case:<6}" + "".join(f"{x:<{width}}" for x in cells)
                     + (best[1] if best else "-"))
    walls = [r["wall_seconds"] for r in runs]
    lines.append(f"{len(runs)} runs, {sum(r['sim_seconds'] for r in runs):.0f} s simulated, "
                 f"slowest run {max(walls):.2f} s wall, {kernel_note(runs)}")
    return "\n".join(lines)


def kernel_note(runs: list[dict]) -> str:
    """Which kernels ran (``kernel c``, ``kernel python``, ``kernel loop``: docs/simulation.md) and,
    for each but C, why."""
    used = list(dict.fromkeys(r.get("kernel", "loop") for r in runs))
    why = {}
    if "python" in used:
        if ckernel.wanted() == "python":
            why["python"] = f"{ckernel.ENV}=python"
        elif ckernel.status() != "c":
            why["python"] = ckernel.status().split(": ", 1)[1]
        else:
            why["python"] = "the C kernel covers the ideal bench only"
    if "loop" in used:
        why["loop"] = ("--log: the daemon's lockstep loop" if any(r.get("log") for r in runs) else
                       "the output average: only the loop reproduces it")
    note = "kernel " + ", ".join(f"{k} ({why[k]})" if k in why else k for k in used)
    return note
