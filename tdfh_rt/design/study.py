"""Robustness study (``tdfh-rt study robustness``): plant errors and tail-rotor amplitude, seeded.

Design side (numpy). Takes the controllers, the scenario and the sampling settings (samples, seed,
spread, phi_max, tail); gives, per controller, the batched runs over the same seeded Latin hypercube
of plant factors and tilt amplitudes with two verdicts per run (stayed stable, held), their tables
and figures. An instability found is a result, never an error. See docs/tuning.md (section
"``tdfh-rt study robustness``").
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tdfh_rt.sim.batch import RunSpec, build_controller
from tdfh_rt.sim.executors import LocalExecutor, run_batches
from tdfh_rt.design.tune import Constraints, Objective, tune
from tdfh_rt.fileio import write_output
from tdfh_rt.design.margins import ROBUST_PARAMS, Timing, spectral_radius, tick_model

TAIL_ERR_MAX = 0.5
TAIL_SAT_MAX = 0.2
PERCENTILES = (50, 90, 99)
AMP_BINS = (0.0, 0.2, 0.4, 0.6, 0.8)
#: phi(t) = A sin(t) is case 3 (0.6 sin t) scaled by A / 0.6
_CASE = 3
_CASE_AMP = 0.6


def draw_samples(n: int, seed: int, spread: float, phi_max: float) -> list[dict]:
    """The seeded Latin-hypercube samples: plant factors, phi amplitude and noise seed."""
    from scipy.stats import qmc  # lazy: scipy, kept off --help and the run start-up
    u = qmc.LatinHypercube(d=len(ROBUST_PARAMS) + 1, rng=np.random.default_rng(seed)).random(n)
    noise_seeds = np.random.SeedSequence(seed).generate_state(n)
    out = []
    for i, row in enumerate(u):
        factors = {p: 1.0 + spread * (2.0 * x - 1.0) for p, x in zip(ROBUST_PARAMS, row[:-1])}
        out.append({"index": i, "factors": factors, "phi_amp": phi_max * float(row[-1]),
                    "seed": int(noise_seeds[i])})
    return out


def run_stable(r: dict) -> bool:
    """Stayed stable: no divergence, and the frozen linearized loops at the run's plant are stable."""
    return not r["diverged"] and bool(r["linear_stable"])


def run_held(r: dict) -> bool:
    """Held: the last seconds stayed within TAIL_ERR_MAX on both axes, off the rotor limits."""
    return (not r["diverged"] and r["tail_max_err_theta"] < TAIL_ERR_MAX
            and r["tail_max_err_psi"] < TAIL_ERR_MAX and r["tail_saturated_fraction"] < TAIL_SAT_MAX)


def linear_stability(cfg, ctrl_name: str, plants, amps) -> np.ndarray:
    """Largest frame spectral radius per sample over phi0 in {-A, 0, A} and theta0 in {-0.8, 0.2}."""
    ctrl = build_controller(ctrl_name, cfg)
    timing = Timing.from_config(cfg)
    amps = np.asarray(amps, dtype=float)
    rho = np.zeros(len(plants))
    for th in (-0.8, 0.2):
        for sgn in (-1.0, 0.0, 1.0):
            tm = tick_model(ctrl, plants, timing, th, sgn * amps)
            rho = np.maximum(rho, spectral_radius(tm.monodromy()))
    return rho


def _pct(values, q):
    v = np.asarray([math.inf if x is None else x for x in values], dtype=float)
    if v.size == 0:
        return None
    x = float(np.percentile(v, q, method="inverted_cdf"))
    return x if math.isfinite(x) else "inf"


def robustness(cfg, scenario, controllers, *, samples: int = 256, seed: int = 0, spread: float = 0.3,
               phi_max: float = 0.8, duration: float | None = None, executor=None, chunk: int = 256,
               tail: float = 30.0, progress: bool = True) -> dict:
    """Run the study; returns {"meta", "samples", "runs", "summary"} (JSON-ready)."""

    n = samples
    smp = draw_samples(n, seed, spread, phi_max)
    nominal = cfg.plant.params()
    plants = [nominal.scaled(**s["factors"]) for s in smp]
    runs = [RunSpec(name, case=_CASE, phi_scale=s["phi_amp"] / _CASE_AMP, plant=p, seed=s["seed"],
                    tag={"sample": s["index"]})
            for name in controllers for s, p in zip(smp, plants)]
    own = executor is None
    executor = executor or LocalExecutor(1)
    bar = tqdm(total=len(runs), unit="run", desc="study", disable=not progress,
               file=__import__("sys").stderr)
    wall0 = time.perf_counter()
    try:
        res = run_batches(executor, cfg, scenario, runs, chunk=chunk, duration=duration, tail=tail,
                          progress=bar.update)
    finally:
        bar.close()
        if own:
            executor.close()
    wall = time.perf_counter() - wall0
    amps = [s["phi_amp"] for s in smp]
    summary = {}
    out_runs = []
    for ci, name in enumerate(controllers):
        rr = res[ci * n:(ci + 1) * n]
        rho = linear_stability(cfg, name, plants, amps)
        stable, held = [], []
        for r, s, rh in zip(rr, smp, rho):
            r = dict(r)
            r.pop("tag", None)
            r.pop("wall_seconds", None)
            r.update(sample=s["index"], phi_amp=s["phi_amp"], linear_rho=float(rh),
                     linear_stable=bool(rh < 1.0))
            r["stable"] = run_stable(r)
            r["held"] = run_held(r)
            stable.append(r["stable"])
            held.append(r["held"])
            out_runs.append(r)
        tot = [None if r["ise_theta_true"] is None else r["ise_theta_true"] + r["ise_psi_true"] for r in rr]
        bins = []
        for lo, hi in zip(AMP_BINS[:-1], AMP_BINS[1:]):
            idx = [i for i, a in enumerate(amps) if lo <= a < hi or (hi == AMP_BINS[-1] and a == hi)]
            bins.append({"phi_amp": [lo, hi], "runs": len(idx),
                         "stable_fraction": (sum(stable[i] for i in idx) / len(idx)) if idx else None,
                         "held_fraction": (sum(held[i] for i in idx) / len(idx)) if idx else None})
        summary[name] = {
            "runs": n,
            "stable_fraction": sum(stable) / n,
            "held_fraction": sum(held) / n,
            "diverged_fraction": sum(bool(r["diverged"]) for r in rr) / n,
            "linear_stable_fraction": float(np.mean(rho < 1.0)),
            "ise_theta": {f"p{q}": _pct([r["ise_theta_true"] for r in rr], q) for q in PERCENTILES},
            "ise_psi": {f"p{q}": _pct([r["ise_psi_true"] for r in rr], q) for q in PERCENTILES},
            "ise_total": {f"p{q}": _pct(tot, q) for q in PERCENTILES},
            "effort_p50": _pct([r["effort"] for r in rr], 50),
            "chatter_p50": _pct([r["chatter"] for r in rr], 50),
            "saturated_p90": _pct([r["saturated_fraction"] for r in rr], 90),
            "by_amplitude": bins,
            "unstable_samples": [s["index"] for s, st in zip(smp, stable) if not st],
        }
    meta = {"study": "robustness", "controllers": list(controllers), "samples": n, "seed": seed,
            "spread": spread, "phi_max": phi_max, "params": list(ROBUST_PARAMS),
            "disturbance": "phi = A sin(t)", "scenario": scenario.name,
            "duration": duration if duration is not None else scenario.duration, "tail": tail,
            "stable_rule": {"tail_err_max": TAIL_ERR_MAX, "tail_sat_max": TAIL_SAT_MAX},
            "chunk": chunk, "wall_seconds": wall}
    return {"meta": meta, "samples": smp, "runs": out_runs, "summary": summary}


def _f(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    return f"{v:.3g}"


def format_table(res: dict) -> str:
    """A Markdown table: stability and ISE percentiles per controller."""
    m = res["meta"]
    head = (f"Robustness study: {m['samples']} samples, plant +-{100 * m['spread']:.0f} % on "
            f"{', '.join(m['params'])}, {m['disturbance']} with A in [0, {m['phi_max']:g}] rad, "
            f"seed {m['seed']}, {m['duration']:g} s per run")
    cols = ["controller", "stayed stable", "held", "diverged", "ISE total p50", "p90", "p99",
            "ISE theta p50", "p90", "ISE psi p50", "p90", "effort p50", "chatter p50"]
    lines = [head, "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for name, s in res["summary"].items():
        row = [name, f"{100 * s['stable_fraction']:.1f} %", f"{100 * s['held_fraction']:.1f} %",
               f"{100 * s['diverged_fraction']:.1f} %",
               _f(s["ise_total"]["p50"]), _f(s["ise_total"]["p90"]), _f(s["ise_total"]["p99"]),
               _f(s["ise_theta"]["p50"]), _f(s["ise_theta"]["p90"]), _f(s["ise_psi"]["p50"]),
               _f(s["ise_psi"]["p90"]), _f(s["effort_p50"]), _f(s["chatter_p50"])]
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    bins = next(iter(res["summary"].values()))["by_amplitude"] if res["summary"] else []
    cols = ["controller"] + [f"A in [{b['phi_amp'][0]:g}, {b['phi_amp'][1]:g}]" for b in bins]
    lines += ["Runs that stayed stable / held, by phi amplitude (number of runs in brackets):", "",
              "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for name, s in res["summary"].items():
        cells = [name] + ["-" if b["stable_fraction"] is None else
                          f"{100 * b['stable_fraction']:.0f} % / {100 * b['held_fraction']:.0f} % ({b['runs']})"
                          for b in s["by_amplitude"]]
        lines.append("| " + " | ".join(cells) + " |")
    m = res["meta"]
    # runs shorter than the tail are judged over their whole length (sim.batch: tail_start >= 0)
    over = (f"over the last {m['tail']:g} s" if m["duration"] > m["tail"] else
            f"over the whole {m['duration']:g} s run")
    lines += ["", f"stayed stable: no divergence and the linearized sampled loop at the run's plant is "
              f"stable with phi frozen at -A, 0, +A; held: {over} the true error "
              f"stayed below {TAIL_ERR_MAX} rad on both axes with the command saturated less than "
              f"{100 * TAIL_SAT_MAX:.0f} % of the time."]
    return "\n".join(lines)


def _write_results(res: dict, out_dir, table: str):
    """results.json and table.md into ``out_dir``, each written atomically; returns the directory."""
    out = Path(out_dir)
    write_output(out / "results.json", json.dumps(res, indent=1, allow_nan=False) + "\n")
    write_output(out / "table.md", table + "\n")
    return out


def write_outputs(res: dict, out_dir) -> None:
    """results.json, table.md and the figures."""
    figures(res, _write_results(res, out_dir, format_table(res)))


def figures(res: dict, out) -> None:
    from tdfh_rt.logs.plots import _save, plt  # lazy: matplotlib, only when figures are written
    names = list(res["summary"])
    by = {n: [r for r in res["runs"] if r["controller"] == n] for n in names}

    def total(r):
        if r["ise_theta_true"] is None:
            return math.nan
        return r["ise_theta_true"] + r["ise_psi_true"]

    fig, ax = plt.subplots(figsize=(8, 5))
    for name in names:
        rr = by[name]
        a = [r["phi_amp"] for r in rr]
        t = [total(r) for r in rr]
        line = ax.semilogy([x for x, r in zip(a, rr) if r["stable"]],
                           [y for y, r in zip(t, rr) if r["stable"]], ".", ms=4, label=name)[0]
        bad = [(x, y) for x, y, r in zip(a, t, rr) if not r["stable"] and math.isfinite(y)]
        if bad:
            ax.semilogy(*zip(*bad), "x", ms=6, color=line.get_color())
        lost = [(x, y) for x, y, r in zip(a, t, rr) if r["stable"] and not r["held"] and math.isfinite(y)]
        if lost:
            ax.semilogy(*zip(*lost), "o", ms=5, mfc="none", color=line.get_color())
    ax.set_xlabel("phi amplitude A [rad]  (phi = A sin t)")
    ax.set_ylabel("ISE theta + psi (true)")
    ax.set_title("Robustness: plant +-%.0f %%; x: not stable, o: stable but not held"
                 % (100 * res["meta"]["spread"]), fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, out / "ise_vs_phi.png")

    fig, ax = plt.subplots(figsize=(8, 5))
    for name in names:
        t = np.sort(np.array([total(r) for r in by[name]], dtype=float))
        t = t[np.isfinite(t)]
        if t.size:
            ax.semilogx(t, np.arange(1, t.size + 1) / len(by[name]), lw=1.5, label=name)
    ax.set_xlabel("ISE theta + psi (true)")
    ax.set_ylabel("fraction of runs")
    ax.set_title("Empirical distribution of the ISE over the plant and phi samples")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, out / "ise_cdf.png")

    fig, ax = plt.subplots(figsize=(8, 4.5))
    width = 0.8 / max(1, len(names))
    for i, name in enumerate(names):
        bins = res["summary"][name]["by_amplitude"]
        x = np.arange(len(bins)) + i * width
        bar = ax.bar(x, [100 * (b["stable_fraction"] or 0.0) for b in bins], width, label=name, alpha=0.35)
        ax.bar(x, [100 * (b["held_fraction"] or 0.0) for b in bins], width * 0.5,
               color=bar.patches[0].get_facecolor()[:3])
    labels = [f"{b['phi_amp'][0]:g}-{b['phi_amp'][1]:g}" for b in res["summary"][names[0]]["by_amplitude"]]
    ax.set_xticks(np.arange(len(labels)) + 0.4 - width / 2, labels)
    ax.set_xlabel("phi amplitude A [rad]")
    ax.set_ylabel("runs [%]: stayed stable (wide), held (narrow)")
    ax.set_ylim(0, 105)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, out / "stable_vs_phi.png")


# --------------------------------------------------------------------------------------------------
# ISE against effort: the FFC and the LQR tuned at several prices of effort
# --------------------------------------------------------------------------------------------------

def effort_curve(cfg, scenario, weights, *, budget: int, popsize: int = 32, seed: int = 0,
                 executor=None, duration: float | None = None, progress: bool = True,
                 spaces: dict | None = None, objective_kw: dict | None = None) -> dict:
    """Tune both controllers once per effort weight (same seed, budget, constraints and output stage
    for both), and return each chosen design's ISE, effort and chatter: two curves of ISE against
    the effort actually spent, so that the two structures can be compared at equal effort rather
    than at an equal price of it. Lifecycle side (design and reports)."""
    points = {"ffc": [], "lqr": []}
    wall0 = time.perf_counter()
    for w in weights:
        obj = Objective(effort_weight=float(w), **(objective_kw or {}))
        res = tune(cfg, scenario, kinds=("ffc", "lqr"), budget=budget, popsize=popsize, seed=seed,
                   executor=executor, objective=obj, constraints=Constraints(), spaces=spaces,
                   duration=duration, progress=progress)
        for k in ("ffc", "lqr"):
            b = res.best.get(k)
            if not b:
                points[k].append({"effort_weight": float(w), "feasible": False})
                continue
            chk = b.get("check") or {}
            points[k].append({"effort_weight": float(w), "feasible": True, "ise": b["ise"],
                              "effort": b["effort"], "chatter": b["chatter"], "design": b["design"],
                              "cases": b.get("cases"),
                              "pm_deg": chk.get("pm_deg"), "gm_upper_db": chk.get("gm_upper_db"),
                              "gm_lower_db": chk.get("gm_lower_db")})
    return {"meta": {"weights": [float(w) for w in weights], "budget": budget, "popsize": popsize,
                     "seed": seed, "scenario": scenario.name,
                     "duration": duration if duration is not None else scenario.duration,
                     "wall_seconds": time.perf_counter() - wall0},
            "points": points, "equal_effort": equal_effort(points)}


def equal_effort(points: dict) -> list[dict]:
    """For each FFC point, the LQR's ISE at the same effort, interpolated along the LQR's curve
    (linear in log effort and log ISE between its two neighbouring points); None outside its span."""
    lqr = sorted((p["effort"], p["ise"]) for p in points["lqr"] if p.get("feasible"))
    out = []
    for p in points["ffc"]:
        if not p.get("feasible"):
            continue
        e = p["effort"]
        at = None
        for (e0, i0), (e1, i1) in zip(lqr, lqr[1:]):
            if e0 <= e <= e1 and e1 > e0:
                s = (math.log(e) - math.log(e0)) / (math.log(e1) - math.log(e0))
                at = math.exp(math.log(i0) + s * (math.log(i1) - math.log(i0)))
                break
        out.append({"effort": e, "ise_ffc": p["ise"], "ise_lqr": at,
                    "ratio_lqr_over_ffc": (at / p["ise"]) if at is not None else None})
    return out


def format_effort_table(res: dict) -> str:
    lines = ["| effort weight | FFC effort | FFC ISE | LQR effort | LQR ISE |", "|---|---|---|---|---|"]
    for pf, pl in zip(res["points"]["ffc"], res["points"]["lqr"]):
        def cells(p):
            if not p.get("feasible"):
                return "no feasible design | -"
            return f"{p['effort']:.2f} | {p['ise']:.4g}"
        lines.append(f"| {pf['effort_weight']:g} | {cells(pf)} | {cells(pl)} |")
    eq = [q for q in res["equal_effort"] if q["ise_lqr"] is not None]
    if eq:
        lines += ["", "At the FFC's effort, the LQR curve (interpolated) gives:", "",
                  "| effort | FFC ISE | LQR ISE | LQR / FFC |", "|---|---|---|---|"]
        lines += [f"| {q['effort']:.2f} | {q['ise_ffc']:.4g} | {q['ise_lqr']:.4g} | "
                  f"{q['ratio_lqr_over_ffc']:.2f} |" for q in eq]
    m = res["meta"]
    lines += ["", f"(budget {m['budget']} designs per controller and weight, seed {m['seed']}, "
              f"scenario {m['scenario']}, {m['duration']:g} s per case, {m['wall_seconds']:.0f} s wall)"]
    return "\n".join(lines)


def write_effort_outputs(res: dict, out_dir) -> None:
    """results.json, table.md and ise_vs_effort.png."""
    from tdfh_rt.logs.plots import _save, plt  # lazy: matplotlib, only when figures are written
    out = _write_results(res, out_dir, format_effort_table(res))
    fig, ax = plt.subplots(figsize=(7, 5))
    for k, label in (("ffc", "FFC (tuned)"), ("lqr", "LQR (tuned)")):
        labels: dict = {}          # weights that chose the same design share one point
        for p in res["points"][k]:
            if p.get("feasible"):
                labels.setdefault((p["effort"], p["ise"]), []).append(f"{p['effort_weight']:g}")
        pts = sorted(labels)
        if not pts:
            continue
        line = ax.loglog([p[0] for p in pts], [p[1] for p in pts], "o-", label=label)[0]
        for e, i in pts:
            ax.annotate(", ".join(labels[(e, i)]), (e, i), textcoords="offset points", xytext=(4, 4),
                        fontsize=7, color=line.get_color())
    ax.set_xlabel("effort, sum over cases 1-5 (% PWM^2 s)")
    ax.set_ylabel("ISE_theta + ISE_psi, sum over cases 1-5")
    ax.set_title("ISE against effort at equal constraints (labels: effort weight)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    _save(fig, out / "ise_vs_effort.png")
