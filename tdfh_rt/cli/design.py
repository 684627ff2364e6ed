"""``tdfh-rt tune`` and ``tdfh-rt study robustness|effort|identify``: their arguments and checks
(bad input exits 2 with one line), the designs and studies of ``tdfh_rt.design``, and their tables
and files (docs/tuning.md, docs/study.md)."""

from __future__ import annotations

import json
import math
import os
import sys
import tomllib

from tdfh_rt.cli.options import actuation_overrides
from tdfh_rt.cli.identify import register_identify_study
from tdfh_rt.errors import EXIT_FAILED, EXIT_OK, UsageError
from tdfh_rt.fileio import backups_since, previous_note, writable_dir, writable_file, write_output

#: tune's default: the smallest budget whose designs reach every target the shipped presets reach
#: (docs/tuning.md, "Budget and time"); study effort keeps 320 per weight
DEFAULT_BUDGET = 640
STUDY_EFFORT_BUDGET = 320
DEFAULT_POPSIZE = 32
STUDY_CONTROLLERS = "ffc-paper,lqr-paper,ffc-tuned,lqr-tuned"


# ------------------------------------------------------------------------------------ checks

def _range(text: str, flag: str, lo_allowed: float, hi_allowed: float) -> tuple[float, float]:
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise UsageError(f"{flag}: '{text}' is not a range LO:HI (two numbers)") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise UsageError(f"{flag}: '{text}' (allowed: finite numbers)")
    if not lo_allowed <= lo < hi <= hi_allowed:
        raise UsageError(f"{flag}: '{text}' (allowed: {lo_allowed:g} <= LO < HI <= {hi_allowed:g})")
    return lo, hi


def _positive_int(v: int, flag: str, lo: int, hi: int, lo_is: str = "") -> int:
    """``v`` in lo..hi, else a UsageError; ``lo_is`` names where the lower limit comes from."""
    if not lo <= v <= hi:
        allowed = f"{lo_is} ({lo}) to {hi}" if lo_is else f"{lo}-{hi}"
        raise UsageError(f"{flag}: {v} (allowed: {allowed})")
    return v


def _float_in(v: float, flag: str, lo: float, hi: float, *, lo_open: bool = False) -> float:
    ok = math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi
    if not ok:
        sym = "<" if lo_open else "<="
        raise UsageError(f"{flag}: {v:g} (allowed: {lo:g} {sym} value <= {hi:g})")
    return v


def _duration(v):
    if v is not None and not (math.isfinite(v) and 0 < v <= 86400):
        raise UsageError(f"--duration: {v} (allowed: 0 < S <= 86400)")
    return v


def _executor(args):
    from tdfh_rt.sim.executors import make_executor   # lazy: numpy kept off --help
    jobs = args.jobs if args.jobs else min(2, os.cpu_count() or 1)
    _positive_int(jobs, "--jobs", 1, 256)
    try:
        return make_executor(args.executor, jobs)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _load(args):
    from tdfh_rt import config   # lazy: pydantic kept off --help
    over = actuation_overrides(getattr(args, "actuation", None) or "realistic")
    return config.load(args.config, args.scenario, over)


# ------------------------------------------------------------------------------------ tune

def cmd_tune(args) -> int:
    from tdfh_rt.design.tune import (Constraints, FFCSpace, LQRSpace, Objective,  # lazy: numpy, scipy
                                     result_toml, tune)

    kinds = [k.strip() for k in args.controller.split(",") if k.strip()]
    if not kinds or any(k not in ("ffc", "lqr") for k in kinds) or len(set(kinds)) != len(kinds):
        raise UsageError(f"--controller: '{args.controller}' (allowed: ffc, lqr or ffc,lqr)")
    _positive_int(args.popsize, "--popsize", 4, 10000)
    _positive_int(args.budget, "--budget", args.popsize, 10_000_000, "--popsize")
    if args.seed < 0 or args.sim_seed < 0:
        raise UsageError(f"--seed/--sim-seed: {min(args.seed, args.sim_seed)} (allowed: >= 0)")
    _duration(args.duration)
    _float_in(args.effort_weight, "--effort-weight", 0.0, 1e6)
    _float_in(args.chatter_weight, "--chatter-weight", 0.0, 1e6)
    out = writable_file(args.out, "--out")
    report = writable_file(args.report, "--report") if args.report else None
    cfg, scen = _load(args)
    nyquist = math.pi / cfg.loop.period
    poles = _range(args.pole_range, "--pole-range", 1e-3, 0.5 * nyquist)
    weights = _range(args.weight_range, "--weight-range", 1e-9, 1e12)
    cutoff = _range(args.cutoff_range, "--cutoff-range", 0.1, 3000.0)
    _positive_int(args.ffc_order, "--ffc-order", 1, 4)
    _positive_int(args.alternatives, "--alternatives", 1, 100)
    navg = _output_average(args, cfg)
    spaces = {"ffc": FFCSpace(pole_range=poles, order=args.ffc_order, output_average=navg),
              "lqr": LQRSpace(weight_range=weights, cutoff_range=cutoff, output_average=navg)}
    objective = Objective(effort_weight=args.effort_weight, chatter_weight=args.chatter_weight,
                          sim_seed=args.sim_seed)
    with _executor(args) as ex:
        res = tune(cfg, scen, kinds=kinds, budget=args.budget, popsize=args.popsize, seed=args.seed,
                   alternatives=args.alternatives,
                   executor=ex, objective=objective, constraints=Constraints(), spaces=spaces,
                   duration=args.duration, progress=not args.no_progress)
    res.meta["executor"] = args.executor
    missing = [k for k in kinds if not res.best.get(k)]
    text = result_toml(res)
    from tdfh_rt import config   # lazy: pydantic kept off --help
    config.validate_config(_parse(text), source="tune output")   # the file is a valid config
    # nothing found: no preset to write (it would hold no design); the report still shows the search
    none = len(missing) == len(kinds)
    kept = [] if none else [write_output(out, text + "\n")]
    if report:
        doc = {"meta": res.meta, "best": res.best, "history": res.history}
        kept.append(write_output(report, json.dumps(doc, indent=1, allow_nan=False) + "\n"))
    summary = {"meta": res.meta, "best": {k: _brief(v) for k, v in res.best.items()},
               "out": None if none else str(out)}
    wrote = (f"not written: {out} (no design)" + (f"; wrote {report}" if report else "") if none else
             f"wrote {out}" + (f" and {report}" if report else "")) + previous_note(kept)
    if args.json:
        json.dump(summary, sys.stdout, indent=1, allow_nan=False)
        sys.stdout.write("\n")
        if any(kept):             # stdout is the JSON document: the backups are named on stderr
            print(wrote, file=sys.stderr)
    else:
        print(_tune_table(res))
        print(wrote)
    if missing:
        print(f"{'error' if none else 'warning'}: no feasible design found for {', '.join(missing)} "
              "within the budget; raise --budget or widen the ranges", file=sys.stderr)
    return EXIT_FAILED if none else EXIT_OK


def _output_average(args, cfg) -> int:
    """--output-average, or by default the ESC frame (esc_period_ticks) when the ESC holds."""
    from tdfh_rt.config import OUTPUT_AVERAGE_MAX   # lazy: pydantic kept off --help
    if args.output_average is None:
        return min(cfg.actuation.esc_period_ticks if cfg.actuation.esc_hold else 1, OUTPUT_AVERAGE_MAX)
    return _positive_int(args.output_average, "--output-average", 1, OUTPUT_AVERAGE_MAX)


def _parse(text: str) -> dict:
    return tomllib.loads(text)


def _brief(e):
    if not e:
        return None
    keep = ("f", "J", "ise", "effort", "chatter", "design", "cases")
    out = {k: e[k] for k in keep if k in e}
    chk = e.get("check") or {}
    out["margins"] = {k: chk.get(k) for k in ("gm_upper_db", "gm_lower_db", "pm_deg")}
    r = chk.get("robust") or {}
    out["robust_max_rho"] = r.get("max_rho")
    return out


def _tune_table(res) -> str:
    lines = [f"tune: seed {res.meta['seed']}, budget {res.meta['budget']} per controller, "
             f"{res.meta['wall_seconds']:.0f} s wall"]
    for k, e in res.best.items():
        if not e:
            lines.append(f"{k}: no feasible design")
            continue
        chk = e["check"]
        lines.append(f"{k}-tuned: J = {e['J']:.4g} (ISE {e['ise']:.4g}, effort {e['effort']:.4g}, "
                     f"chatter {e['chatter']:.4g}); GM +{_g(chk['gm_upper_db'])}/-{_g(chk['gm_lower_db'])} dB, "
                     f"PM {_g(chk['pm_deg'])} deg, robust rho {_g((chk.get('robust') or {}).get('max_rho'))}")
        lines.append("  case  ISE_theta   ISE_psi     saturated")
        for c, r in sorted(e["cases"].items()):
            lines.append(f"  {c:<5} {r['ise_theta_true']:<11.4g} {r['ise_psi_true']:<11.4g} "
                         f"{100 * r['saturated_fraction']:.2f} %")
    return "\n".join(lines)


def _g(v) -> str:
    if v is None:
        return "-"
    return v if isinstance(v, str) else f"{v:.3g}"


# ------------------------------------------------------------------------------------ study

def cmd_study_robustness(args) -> int:
    from tdfh_rt.controllers import ALL_NAMES   # lazy: numpy kept off --help
    from tdfh_rt.design.study import format_table, robustness, write_outputs   # lazy: numpy

    names = [s.strip() for s in args.controller.split(",") if s.strip()]
    if not names:
        raise UsageError("--controller: empty list")
    for n in names:
        if n not in ALL_NAMES:
            raise UsageError(f"--controller: unknown controller '{n}' (allowed: {', '.join(ALL_NAMES)})")
    _positive_int(args.samples, "--samples", 1, 1_000_000)
    if args.seed < 0:
        raise UsageError(f"--seed: {args.seed} (allowed: >= 0)")
    _float_in(args.spread, "--spread", 0.0, 0.9, lo_open=True)
    _float_in(args.phi_max, "--phi-max", 0.0, 1.3)
    _positive_int(args.chunk, "--chunk", 1, 100_000)
    _duration(args.duration)
    out_dir = writable_dir(args.out, "--out") if args.out else None
    cfg, scen = _load(args)
    with _executor(args) as ex:
        res = robustness(cfg, scen, names, samples=args.samples, seed=args.seed, spread=args.spread,
                         phi_max=args.phi_max, duration=args.duration, executor=ex, chunk=args.chunk,
                         progress=not args.no_progress)
    res["meta"]["executor"] = args.executor
    res["meta"]["actuation"] = args.actuation or "realistic"
    return _report(args, out_dir, res, write_outputs, format_table,
                   {"meta": res["meta"], "summary": res["summary"]})


def cmd_study_effort(args) -> int:
    from tdfh_rt.design.study import effort_curve, format_effort_table, write_effort_outputs  # lazy: numpy
    from tdfh_rt.design.tune import FFCSpace, LQRSpace   # lazy: numpy, scipy

    try:
        weights = [float(v) for v in args.weights.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--weights: '{args.weights}' (allowed: comma-separated numbers, e.g. "
                         "0.0005,0.002,0.008)") from None
    if len(weights) < 2 or any(not (0.0 <= w <= 1e6) or w != w for w in weights):
        raise UsageError(f"--weights: '{args.weights}' (allowed: at least two effort weights in 0..1e6)")
    _positive_int(args.popsize, "--popsize", 4, 10000)
    _positive_int(args.budget, "--budget", args.popsize, 10_000_000, "--popsize")
    if args.seed < 0:
        raise UsageError(f"--seed: {args.seed} (allowed: >= 0)")
    _duration(args.duration)
    out_dir = writable_dir(args.out, "--out") if args.out else None
    cfg, scen = _load(args)
    navg = _output_average(args, cfg)
    spaces = {"ffc": FFCSpace(output_average=navg), "lqr": LQRSpace(output_average=navg)}
    with _executor(args) as ex:
        res = effort_curve(cfg, scen, weights, budget=args.budget, popsize=args.popsize, seed=args.seed,
                           executor=ex, duration=args.duration, progress=not args.no_progress,
                           spaces=spaces)
    res["meta"]["output_average"] = navg
    res["meta"]["executor"] = args.executor
    return _report(args, out_dir, res, write_effort_outputs, format_effort_table, res)


def _report(args, out_dir, res: dict, write, fmt, json_out: dict) -> int:
    """A study's ending: its files into ``out_dir`` (if given), then ``json_out`` (--json) or the
    table ``fmt(res)`` on stdout."""
    kept = []
    if out_dir:
        before = set(os.listdir(out_dir))
        write(res, out_dir)
        kept = backups_since(out_dir, before)
    if args.json:
        json.dump(json_out, sys.stdout, indent=1, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(fmt(res))
    if out_dir:
        print(f"wrote {out_dir}/{previous_note(kept)}", file=sys.stderr)
    return EXIT_OK


# ------------------------------------------------------------------------------------ parser

def _common(p, *, actuation: bool) -> None:
    p.add_argument("--config", metavar="FILE", help="config TOML")
    p.add_argument("--scenario", default="paper", metavar="NAME|FILE", help="scenario (default: paper)")
    if actuation:
        p.add_argument("--actuation", choices=("ideal", "realistic"), default=None,
                       help="actuation/sensing effects (default: realistic)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="override the scenario length")
    p.add_argument("--executor", default="local", metavar="local|dask://HOST:PORT",
                   help="where the simulations run (default: local processes)")
    p.add_argument("--jobs", type=int, default=0, help="local worker processes (default: min(2, cores))")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")


def register(sub) -> None:
    t = sub.add_parser("tune", help="tune FFC poles and LQR weights under realistic actuation")
    _common(t, actuation=False)
    t.add_argument("--controller", default="ffc,lqr", metavar="ffc,lqr", help="what to tune (default: both)")
    t.add_argument("--budget", type=int, default=DEFAULT_BUDGET,
                   help=f"designs evaluated per controller (default {DEFAULT_BUDGET})")
    t.add_argument("--popsize", type=int, default=DEFAULT_POPSIZE,
                   help=f"differential-evolution population (default {DEFAULT_POPSIZE})")
    t.add_argument("--alternatives", type=int, default=6,
                   help="trial points per member screened by the cheap checks (default 6)")
    t.add_argument("--ffc-order", type=int, default=1, help="FFC extended-state order m (default 1)")
    t.add_argument("--output-average", type=int, default=None, metavar="N",
                   help="ticks of the controllers' output moving average, the ESC anti-alias filter, "
                        "the same for both (default: the ESC frame, esc_period_ticks = 20; 1 = off)")
    t.add_argument("--seed", type=int, default=0, help="optimizer seed (default 0)")
    t.add_argument("--sim-seed", type=int, default=0, help="noise seed of the simulations (default 0)")
    t.add_argument("--effort-weight", type=float, default=0.002,
                   help="w_u of the effort penalty (default 0.002)")
    t.add_argument("--chatter-weight", type=float, default=1e-8,
                   help="w_r of the chatter penalty (default 1e-8)")
    t.add_argument("--pole-range", default="0.1:300", metavar="LO:HI",
                   help="FFC pole magnitudes, rad/s (default 0.1:300)")
    t.add_argument("--weight-range", default="0.001:1e5", metavar="LO:HI",
                   help="LQR Q diagonal entries, with R = diag(1, r) (default 0.001:1e5)")
    t.add_argument("--cutoff-range", default="5:500", metavar="LO:HI",
                   help="LQR velocity-filter cut-off, rad/s (default 5:500)")
    t.add_argument("--out", default="tuned.toml", metavar="FILE", help="config TOML to write (default tuned.toml)")
    t.add_argument("--report", metavar="FILE", help="also write the full search record as JSON")
    t.set_defaults(func=cmd_tune)

    s = sub.add_parser("study", help="studies of the controllers (robustness, effort) and of identify")
    ss = s.add_subparsers(dest="study", metavar="STUDY", parser_class=sub._parser_class)
    r = ss.add_parser("robustness", help="plant +-spread (Latin hypercube) x phi amplitude sweep")
    _common(r, actuation=True)
    r.add_argument("--controller", default=STUDY_CONTROLLERS, metavar="NAME[,NAME...]",
                   help=f"controllers (default {STUDY_CONTROLLERS})")
    r.add_argument("--samples", type=int, default=256, help="plant x phi samples (default 256)")
    r.add_argument("--seed", type=int, default=0, help="sampling and noise seed (default 0)")
    r.add_argument("--spread", type=float, default=0.3, help="relative plant error, +- (default 0.3)")
    r.add_argument("--phi-max", type=float, default=0.8, help="largest phi amplitude, rad (default 0.8)")
    r.add_argument("--chunk", type=int, default=128, help="runs per batched task (default 128)")
    r.add_argument("--out", metavar="DIR", help="write table.md, results.json and PNGs there")
    r.set_defaults(func=cmd_study_robustness)

    e = ss.add_parser("effort", help="ISE against effort: both controllers tuned at several effort weights")
    _common(e, actuation=True)
    e.add_argument("--weights", default="0.0005,0.002,0.008,0.032", metavar="W,W,...",
                   help="effort weights, one tuning of each controller per weight "
                        "(default 0.0005,0.002,0.008,0.032)")
    e.add_argument("--budget", type=int, default=STUDY_EFFORT_BUDGET,
                   help=f"designs per controller and weight (default {STUDY_EFFORT_BUDGET})")
    e.add_argument("--popsize", type=int, default=DEFAULT_POPSIZE, help=f"(default {DEFAULT_POPSIZE})")
    e.add_argument("--seed", type=int, default=0, help="optimizer seed (default 0)")
    e.add_argument("--output-average", type=int, default=None, metavar="N",
                   help="as for tune (default: the ESC frame)")
    e.add_argument("--out", metavar="DIR", help="write table.md, results.json and ise_vs_effort.png there")
    e.set_defaults(func=cmd_study_effort)

    register_identify_study(ss)

    def no_study(args) -> int:
        raise UsageError("study: name a study (allowed: robustness, effort, identify)")
    s.set_defaults(func=no_study)
