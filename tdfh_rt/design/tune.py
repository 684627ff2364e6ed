"""Tuning of the FFC poles and the LQR weights under the realistic actuation set (``tdfh-rt tune``).

Design side (numpy, off the real-time path). Takes the search settings (budget, seed, ranges, weights,
output average) and an executor; gives the best FFC and LQR designs with their scores and margins, a
seeded differential evolution over batched simulations (``sim/batch.py``) behind the linear checks of
``margins.py``. The objective, constraints, search spaces and timings are in docs/tuning.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from tdfh_rt.control.lqr import design_lqr
from tdfh_rt.sim.batch import ControllerSpec, RunSpec, simulate_batch
from tdfh_rt.sim.executors import LocalExecutor
from tdfh_rt.design.margins import THETAS, Timing, loop_margins, robust_stability

CASES = (1, 2, 3, 4, 5)
#: the output average of the tuned designs (ticks): the ESC frame at 1 kHz / 50 Hz (see the module doc)
OUTPUT_AVERAGE = 20


@dataclass(frozen=True)
class Objective:
    effort_weight: float = 0.002
    chatter_weight: float = 1e-8
    cases: tuple[int, ...] = CASES
    sim_seed: int = 0

    def score(self, sims: list[dict]) -> dict:
        ise = sum(s["ise_theta_true"] + s["ise_psi_true"] for s in sims)
        effort = sum(s["effort"] for s in sims)
        chatter = sum(s["chatter"] for s in sims)
        return {"ise": ise, "effort": effort, "chatter": chatter,
                "J": ise + self.effort_weight * effort + self.chatter_weight * chatter}


@dataclass(frozen=True)
class Constraints:
    gm_db: float = 6.0
    pm_deg: float = 30.0
    spread: float = 0.3
    phi_max: float = 0.6
    sat_max: float = 0.01
    thetas: tuple[float, ...] = THETAS
    robust_thetas: tuple[float, ...] = (-0.8, 0.2)


# --------------------------------------------------------------------------------------------------
# search spaces
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FFCSpace:
    """Per axis, m + 3 poles: m + 1 real ones -a_i and a complex pair of natural frequency w and
    damping zeta, searched as log10 a_i, log10 w and zeta (2 (m + 3) numbers for both axes)."""

    pole_range: tuple[float, float] = (0.1, 300.0)
    zeta_range: tuple[float, float] = (0.2, 0.99)
    order: int = 1
    output_average: int = OUTPUT_AVERAGE
    kind: str = "ffc"

    @property
    def names(self) -> list[str]:
        per = [f"log10_a{i + 1}" for i in range(self.order + 1)] + ["log10_w", "zeta"]
        return [f"{ax}_{n}" for ax in ("pitch", "yaw") for n in per]

    @property
    def bounds(self) -> np.ndarray:
        lo, hi = math.log10(self.pole_range[0]), math.log10(self.pole_range[1])
        one = [(lo, hi)] * (self.order + 2) + [self.zeta_range]
        return np.array(one + one, dtype=float)

    @staticmethod
    def axis_poles(reals, w, zeta) -> list[complex]:
        re = -zeta * w
        im = w * math.sqrt(max(0.0, 1.0 - zeta * zeta))
        return [complex(-a, 0.0) for a in reals] + [complex(re, im), complex(re, -im)]

    def decode(self, x, nominal, name: str = "ffc-tuned") -> tuple[ControllerSpec, dict]:
        x = [float(v) for v in x]
        n = self.order + 3
        axes = []
        for i in (0, n):
            reals = [10.0 ** v for v in x[i:i + self.order + 1]]
            axes.append(self.axis_poles(reals, 10.0 ** x[i + self.order + 1], x[i + n - 1]))
        spec = ControllerSpec("ffc", name=name, pitch=tuple(axes[0]), yaw=tuple(axes[1]),
                              output_average=self.output_average)
        design = {"m": self.order, "pitch_poles": [[p.real, p.imag] for p in axes[0]],
                  "yaw_poles": [[p.real, p.imag] for p in axes[1]],
                  "output_average": self.output_average}
        return spec, design


@dataclass(frozen=True)
class LQRSpace:
    """log10 of Q (6), log10 r with R = diag(1, r), log10 deriv_cutoff."""

    weight_range: tuple[float, float] = (1e-3, 1e5)
    r_range: tuple[float, float] = (1e-2, 1e2)
    cutoff_range: tuple[float, float] = (5.0, 500.0)
    output_average: int = OUTPUT_AVERAGE
    kind: str = "lqr"

    @property
    def names(self) -> list[str]:
        return ["log10_q_th", "log10_q_ps", "log10_q_thd", "log10_q_psd", "log10_q_ith", "log10_q_ips",
                "log10_r_psi", "log10_deriv_cutoff"]

    @property
    def bounds(self) -> np.ndarray:
        q = (math.log10(self.weight_range[0]), math.log10(self.weight_range[1]))
        r = (math.log10(self.r_range[0]), math.log10(self.r_range[1]))
        c = (math.log10(self.cutoff_range[0]), math.log10(self.cutoff_range[1]))
        return np.array([q] * 6 + [r, c], dtype=float)

    def decode(self, x, nominal, name: str = "lqr-tuned") -> tuple[ControllerSpec, dict]:
        x = [float(v) for v in x]
        Q = [10.0 ** v for v in x[:6]]
        R = [1.0, 10.0 ** x[6]]
        wc = 10.0 ** x[7]
        K = design_lqr(nominal, Q, R)
        spec = ControllerSpec("lqr", name=name, K=tuple(tuple(float(v) for v in row) for row in K),
                              deriv_cutoff=wc, output_average=self.output_average)
        return spec, {"Q": Q, "R": R, "deriv_cutoff": wc, "K": K.tolist(),
                      "output_average": self.output_average}


# --------------------------------------------------------------------------------------------------
# constraint checks
# --------------------------------------------------------------------------------------------------

def check_constraints(ctrl, nominal, timing: Timing, cons: Constraints, *, full: bool = False) -> dict:
    """Margins at the operating pitches, then (if they pass) the +-spread robustness check.

    ``violation`` is 0 for a feasible design and grows with the distance from feasibility. The quick
    form (``full = False``, used inside the search) stops at the first requirement missed and sweeps
    the gain only 1 dB past the required margin; ``full`` gives the complete margins and adds 64
    interior plant samples and phi0 = +-phi_max/2 to the robustness check (the chosen design).
    """
    if full:
        m = loop_margins(ctrl, nominal, timing, cons.thetas)
    else:
        m = loop_margins(ctrl, nominal, timing, cons.thetas, stop=(cons.gm_db, cons.pm_deg),
                         span_db=cons.gm_db + 1.0, n_w=300)
    out = {"gm_upper_db": m["gm_upper_db"], "gm_lower_db": m["gm_lower_db"], "pm_deg": m["pm_deg"],
           "nominal_stable": bool(m["stable"]), "margins_complete": m["complete"], "points": m["points"]}
    if not m["stable"] or m["gm_upper_db"] == -math.inf:
        # unstable as designed: the distance is how far the worst frame pole is outside the circle
        out.update(ok=False, violation=100.0 + 1000.0 * max(0.0, m["rho"] - 1.0), robust=None)
        return out
    v = (max(0.0, cons.gm_db - m["gm_upper_db"]) + max(0.0, cons.gm_db - m["gm_lower_db"])
         + max(0.0, cons.pm_deg - m["pm_deg"]) / 5.0)
    if v > 0.0 or not (m["pm_deg"] >= cons.pm_deg):
        out.update(ok=False, violation=max(v, 1e-3), robust=None)
        return out
    pm = cons.phi_max
    phis = (-pm, -pm / 2, 0.0, pm / 2, pm) if full else (-pm, 0.0, pm)
    r = robust_stability(ctrl, nominal, timing, cons.spread, phis=phis, thetas=cons.robust_thetas,
                         n_interior=64 if full else 0)
    out["robust"] = r
    if not r["stable"]:
        out.update(ok=False, violation=10.0 + 100.0 * (r["max_rho"] - 1.0))
        return out
    out.update(ok=True, violation=0.0)
    return out


def _finite(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, (np.floating,)):
        return _finite(float(x))
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


#: designs per executor task in ``tune``: the progress bar's step
PROGRESS_CHUNK = 4


def evaluate_candidates(task) -> list[dict]:
    """Worker task: score one generation (picklable; runs on any executor).

    ``task = (cfg, scenario, space, X, objective, constraints, duration)`` with X of shape (P, K, D):
    K alternative points per member. For each member the first alternative that passes the
    constraint checks is simulated (``alt`` says which); if none passes, the one nearest to
    feasibility is scored as infeasible. All feasible members are simulated together in one batch.
    """
    cfg, scenario, space, X, obj, cons, duration = task
    nominal = cfg.plant.params()
    timing = Timing.from_config(cfg)
    X = np.asarray(X, dtype=float)
    if X.ndim == 2:
        X = X[:, None, :]
    out = []
    to_sim = []
    for i, alts in enumerate(X):
        best = None
        for j, x in enumerate(alts):
            entry = {"x": [float(v) for v in x], "alt": j}
            try:
                spec, design = space.decode(x, nominal)
                ctrl = spec.build(cfg)
            except (ValueError, np.linalg.LinAlgError, ArithmeticError) as e:
                entry.update(f=1e7, feasible=False, reason=f"design failed: {e}")
                best = entry if best is None or entry["f"] < best["f"] else best
                continue
            entry["design"] = design
            chk = check_constraints(ctrl, nominal, timing, cons)
            entry["check"] = {k: v for k, v in chk.items() if k != "points"}
            if chk["ok"]:
                best = entry
                to_sim.append((i, spec))
                break
            entry.update(f=1e6 + chk["violation"], feasible=False, reason="margins or robustness")
            if best is None or entry["f"] < best["f"]:
                best = entry
        out.append(best)
    runs = [RunSpec(spec, case=c, seed=obj.sim_seed) for _, spec in to_sim for c in obj.cases]
    sims = simulate_batch(cfg, scenario, runs, duration=duration) if runs else []
    nc = len(obj.cases)
    for j, (i, _) in enumerate(to_sim):
        s = sims[j * nc:(j + 1) * nc]
        entry = out[i]
        entry["cases"] = {str(r["case"]): {k: r[k] for k in ("ise_theta_true", "ise_psi_true", "ise_theta",
                                                              "ise_psi", "effort", "chatter",
                                                              "saturated_fraction", "diverged")}
                          for r in s}
        if any(r["diverged"] for r in s):
            entry.update(f=1e5 + sum(r["diverged"] for r in s), feasible=False, reason="diverged")
            continue
        sc = obj.score(s)
        entry.update(sc)
        excess = sum(max(0.0, r["saturated_fraction"] - cons.sat_max) for r in s)
        if excess > 0.0:
            entry.update(f=1e4 + min(sc["J"], 1e3) + 1e3 * excess, feasible=False,
                         reason="saturates more than allowed")
        else:
            entry.update(f=sc["J"], feasible=True)
    return [_finite(e) for e in out]


# --------------------------------------------------------------------------------------------------
# the optimizer
# --------------------------------------------------------------------------------------------------

class DifferentialEvolution:
    """Seeded differential evolution, best/1/bin with dither, deferred updating, on [0, 1]^D.

    ``ask(k)`` gives k alternative points per member, shape (P, k, D): the Latin-hypercube initial
    population first (P k points), then k independent trials per member (their own mutation and
    crossover draws). The evaluator scores one alternative per member (the first that passes the
    cheap constraint checks) and ``tell(f, alt)`` takes the scores and which alternative each one
    is. This rejection of infeasible trials before simulation is the only change from the textbook
    algorithm; with k = 1 it is exactly best/1/bin. Coordinates that leave [0, 1] are redrawn
    uniformly, as scipy does.
    """

    def __init__(self, dim: int, popsize: int, rng: np.random.Generator,
                 mutation: tuple[float, float] = (0.5, 1.0), crossover: float = 0.7) -> None:
        if popsize < 4:
            raise ValueError("popsize must be >= 4")
        self.dim = dim
        self.n = popsize
        self.rng = rng
        self.mutation = mutation
        self.cr = crossover
        self.pop: np.ndarray | None = None
        self.fit: np.ndarray | None = None
        self._asked: np.ndarray | None = None

    def ask(self, k: int = 1) -> np.ndarray:
        from scipy.stats import qmc  # lazy: scipy, kept off --help and the run start-up
        rng = self.rng
        if self.fit is None:
            pts = qmc.LatinHypercube(d=self.dim, rng=rng).random(self.n * k)
            self._asked = pts.reshape(k, self.n, self.dim).transpose(1, 0, 2).copy()
            return self._asked.copy()
        best = self.pop[int(np.argmin(self.fit))]
        F = rng.uniform(*self.mutation)
        trial = np.empty((self.n, k, self.dim))
        for j in range(k):
            for i in range(self.n):
                choices = [c for c in range(self.n) if c != i]
                r1, r2 = rng.choice(choices, size=2, replace=False)
                mutant = best + F * (self.pop[r1] - self.pop[r2])
                cross = rng.random(self.dim) < self.cr
                cross[rng.integers(self.dim)] = True
                t = np.where(cross, mutant, self.pop[i])
                bad = (t < 0.0) | (t > 1.0)
                if bad.any():
                    t[bad] = rng.random(int(bad.sum()))
                trial[i, j] = t
        self._asked = trial
        return trial.copy()

    def tell(self, f, alt=None) -> None:
        f = np.asarray(f, dtype=float)
        alt = np.zeros(self.n, dtype=int) if alt is None else np.asarray(alt, dtype=int)
        chosen = self._asked[np.arange(self.n), alt]
        if self.fit is None:
            self.pop = chosen.copy()
            self.fit = f.copy()
        else:
            better = f <= self.fit
            self.pop[better] = chosen[better]
            self.fit[better] = f[better]
        self._asked = None

    @property
    def best(self) -> tuple[np.ndarray, float]:
        i = int(np.argmin(self.fit))
        return self.pop[i].copy(), float(self.fit[i])


def _record(e: dict) -> dict:
    """What the report keeps of a scored design: its score, the point and, if simulated, its cases
    (so that the design a smaller budget would have chosen can be read back from a larger run)."""
    out = {"f": e["f"], "feasible": e["feasible"], "alt": e["alt"], "x": e["x"]}
    for k in ("J", "ise", "effort", "chatter", "reason", "cases"):
        if k in e:
            out[k] = e[k]
    return out


def choose(cfg, space, entries, constraints: Constraints, check=None) -> dict | None:
    """The chosen design: of the 10 best feasible entries by score, the first that also passes the
    full check (``check_constraints(..., full=True)``), with that check; None if none does.

    ``check(entry)`` may stand for the full check's verdict (a dict with ``ok``), for instance from a
    cache when the same entries are ranked again (``benchmarks/bench_tune.py --budgets``).
    """
    timing = Timing.from_config(cfg)
    nominal = cfg.plant.params()
    ranked = sorted((e for e in entries if e["feasible"]), key=lambda e: e["f"])
    for e in ranked[:10]:
        if check is not None:
            chk = check(e)
        else:
            spec, _ = space.decode(e["x"], nominal)
            chk = check_constraints(spec.build(cfg), nominal, timing, constraints, full=True)
        if chk["ok"]:
            chosen = dict(e)
            chosen["check"] = _finite(chk)
            return chosen
    return None


def _to_unit(bounds: np.ndarray, u: np.ndarray) -> np.ndarray:
    return bounds[:, 0] + u * (bounds[:, 1] - bounds[:, 0])


@dataclass
class TuneResult:
    best: dict = field(default_factory=dict)       # kind -> entry (chosen, fully re-checked design)
    history: dict = field(default_factory=dict)    # kind -> list of generations (list of entries)
    meta: dict = field(default_factory=dict)


def tune(cfg, scenario, *, kinds=("ffc", "lqr"), budget: int = 640, popsize: int = 32, seed: int = 0,
         alternatives: int = 6,
         executor=None, objective: Objective | None = None, constraints: Constraints | None = None,
         spaces: dict | None = None, duration: float | None = None, progress: bool = True) -> TuneResult:
    """Search each controller kind with its own seeded DE; generations of the kinds run side by side."""
    objective = objective or Objective()
    constraints = constraints or Constraints()
    spaces = spaces or {"ffc": FFCSpace(), "lqr": LQRSpace()}
    own = executor is None
    executor = executor or LocalExecutor(1)
    if budget < popsize:
        raise ValueError(f"budget {budget} is smaller than the population {popsize}")
    gens = budget // popsize          # including the initial population
    seqs = np.random.SeedSequence(seed).spawn(len(kinds))
    opts = {k: DifferentialEvolution(len(spaces[k].names), popsize, np.random.default_rng(s))
            for k, s in zip(kinds, seqs)}
    result = TuneResult()
    result.history = {k: [] for k in kinds}
    everything = {k: [] for k in kinds}
    wall0 = time.perf_counter()
    bar = tqdm(total=gens * popsize * len(kinds), unit="design", desc="tune", disable=not progress,
               file=__import__("sys").stderr)
    try:
        for g in range(gens):
            futs = {}
            for k in kinds:
                U = opts[k].ask(alternatives)
                X = _to_unit(spaces[k].bounds, U)
                # a few designs per task, so that the bar (and its ETA) moves per evaluated design
                # from the first tasks on, not once per generation
                futs[k] = []
                for lo in range(0, len(X), PROGRESS_CHUNK):
                    part = X[lo:lo + PROGRESS_CHUNK]
                    f = executor.submit(evaluate_candidates, (cfg, scenario, spaces[k], part, objective,
                                                              constraints, duration))
                    f.add_done_callback(lambda _f, n=len(part): bar.update(n))
                    futs[k].append(f)
            for k in kinds:
                entries = [e for f in futs[k] for e in f.result()]
                for e in entries:
                    e["generation"] = g
                opts[k].tell([e["f"] for e in entries], [e["alt"] for e in entries])
                result.history[k].append([_record(e) for e in entries])
                everything[k].extend(entries)
            bar.set_postfix({k: f"{opts[k].best[1]:.4g}" for k in kinds})
        for k in kinds:
            result.best[k] = choose(cfg, spaces[k], everything[k], constraints)
    finally:
        bar.close()
        if own:
            executor.close()
    result.meta = {"seed": seed, "budget": budget, "popsize": popsize, "generations": gens,
                   "alternatives": alternatives,
                   "output_average": {k: int(getattr(spaces[k], "output_average", 1)) for k in kinds},
                   "order": int(getattr(spaces.get("ffc"), "order", 1)) if "ffc" in kinds else None,
                   "evaluations": {k: len(everything[k]) for k in kinds},
                   "simulated": {k: sum(1 for e in everything[k] if "cases" in e) for k in kinds},
                   "feasible": {k: sum(1 for e in everything[k] if e["feasible"]) for k in kinds},
                   "wall_seconds": time.perf_counter() - wall0,
                   "objective": {"effort_weight": objective.effort_weight,
                                 "chatter_weight": objective.chatter_weight,
                                 "cases": list(objective.cases), "sim_seed": objective.sim_seed},
                   "constraints": {"gm_db": constraints.gm_db, "pm_deg": constraints.pm_deg,
                                   "spread": constraints.spread, "phi_max": constraints.phi_max,
                                   "sat_max": constraints.sat_max},
                   "duration": duration if duration is not None else scenario.duration,
                   "scenario": scenario.name}
    return result


# --------------------------------------------------------------------------------------------------
# output: a config file
# --------------------------------------------------------------------------------------------------

def _num(v: float) -> str:
    return repr(float(v))


def result_toml(result: TuneResult, header: list[str] | None = None) -> str:
    """The tuned gains as a config TOML ([ffc.pitch], [ffc.yaw], [lqr]); comments carry the scores."""
    lines = [f"# {h}" for h in (header or [])]
    meta = result.meta
    lines.append(f"# tdfh-rt tune: seed {meta.get('seed')}, budget {meta.get('budget')} designs per "
                 f"controller (population {meta.get('popsize')}), scenario {meta.get('scenario')}, "
                 f"{meta.get('duration')} s per case, realistic actuation")
    navg = sorted(set((meta.get("output_average") or {}).values()))
    if navg:
        lines.append(f"# output average (anti-alias filter for the 50 Hz ESC latch): "
                     f"{', '.join(str(v) for v in navg)} ticks, the same for each controller")
    ob = meta.get("objective", {})
    lines.append(f"# objective: sum over cases {ob.get('cases')} of ISE_theta + ISE_psi (true) + "
                 f"{ob.get('effort_weight')} x effort + {ob.get('chatter_weight')} x chatter")
    lines.append("")
    ffc = result.best.get("ffc")
    if ffc:
        lines.append(f"# ffc-tuned: J = {ffc['J']:.6g} (ISE {ffc['ise']:.6g}, effort {ffc['effort']:.6g}, "
                     f"chatter {ffc['chatter']:.6g})")
        lines.append("# " + _margin_line(ffc["check"]))
        lines.append("[ffc]")
        lines.append(f"output_average = {int(ffc['design'].get('output_average', 1))}")
        lines.append("")
        for ax in ("pitch", "yaw"):
            lines.append(f"[ffc.{ax}]")
            poles = ffc["design"][f"{ax}_poles"]
            lines.append("poles = [" + ", ".join(f"[{_num(re)}, {_num(im)}]" for re, im in poles) + "]")
            lines.append("")
    lqr = result.best.get("lqr")
    if lqr:
        d = lqr["design"]
        lines.append(f"# lqr-tuned: J = {lqr['J']:.6g} (ISE {lqr['ise']:.6g}, effort {lqr['effort']:.6g}, "
                     f"chatter {lqr['chatter']:.6g})")
        lines.append("# " + _margin_line(lqr["check"]))
        lines.append("# K = " + "; ".join(", ".join(f"{v:.6g}" for v in row) for row in d["K"]))
        lines.append("[lqr]")
        lines.append("Q = [" + ", ".join(_num(v) for v in d["Q"]) + "]")
        lines.append("R = [" + ", ".join(_num(v) for v in d["R"]) + "]")
        lines.append(f"deriv_cutoff = {_num(d['deriv_cutoff'])}")
        lines.append(f"output_average = {int(d.get('output_average', 1))}")
        lines.append("")
    return "\n".join(lines)


def _margin_line(chk: dict) -> str:
    r = chk.get("robust") or {}
    return (f"margins: GM +{_fmt(chk['gm_upper_db'])} / -{_fmt(chk['gm_lower_db'])} dB, PM "
            f"{_fmt(chk['pm_deg'])} deg; +-30 % robust max rho {_fmt(r.get('max_rho'))} "
            f"over {r.get('checked')} cases")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    return f"{v:.4g}"
