"""The ``identify`` and ``study identify`` commands: their arguments, checks and output.

The fits themselves are ``tdfh_rt.design.identify`` and ``tdfh_rt.design.identify_study``; the
numeric modules are imported when a command runs, so building the parser (``tdfh-rt --help``) imports
no numpy. See docs/identification.md.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile

from tdfh_rt.errors import UsageError
from tdfh_rt.fileio import backups_since, previous_note, writable_dir, writable_file, write_output
from tdfh_rt.design import identify_study


def register(sub) -> None:
    p = sub.add_parser("identify", help="identify J, B and k of eq. (10) from logged runs")
    p.add_argument("files", nargs="+", metavar="FILE.mcap", help="excitation runs (run --excitation)")
    p.add_argument("--mass", type=float, required=True, metavar="KG", help="m, measured on a scale")
    p.add_argument("--length", type=float, required=True, metavar="M",
                   help="L_cm, distance from the pitch axis to the centre of mass (balance point)")
    p.add_argument("--g", type=float, default=9.81, metavar="M/S2",
                   help="gravitational acceleration (default 9.81)")
    p.add_argument("--lag", type=float, default=0.0, metavar="S",
                   help="first-order rotor thrust lag to model (s; 0 = none)")
    p.add_argument("--esc-hold-ticks", type=int, default=0, metavar="N",
                   help="the ESC latches a new pulse every N ticks (20 at 50 Hz; 0 = none)")
    p.add_argument("--delay-ticks", type=int, default=0, metavar="N", help="ticks of input delay")
    p.add_argument("--config", metavar="FILE", help="the plant to validate next to the estimate "
                   "(default: the config logged with the first run)")
    p.add_argument("--strict", action="store_true", help="exit 1 (and write no --out) on any warning")
    p.add_argument("--out", metavar="FILE", help="write the [plant] section as TOML")
    p.add_argument("--json", action="store_true", help="the fit as one JSON document")
    p.set_defaults(func=cmd_identify)


def cmd_identify(args) -> int:
    from tdfh_rt.design.identify import (  # lazy: numpy and scipy, kept off tdfh-rt --help
        IdentifyError, format_report, identify, plant_toml)
    from tdfh_rt.logs.reader import LogError, load  # lazy: numpy, kept off tdfh-rt --help
    if not (0 < args.mass <= 50):
        raise UsageError(f"--mass: {args.mass} kg (allowed: 0 < m <= 50)")
    if not (0 < args.length <= 2):
        raise UsageError(f"--length: {args.length} m (allowed: 0 < L <= 2)")
    if not (0 < args.g <= 20):
        raise UsageError(f"--g: {args.g} (allowed: 0 < g <= 20)")
    if not (0 <= args.lag <= 2):
        raise UsageError(f"--lag: {args.lag} s (allowed: 0 <= S <= 2)")
    if not (0 <= args.esc_hold_ticks <= 1000):
        raise UsageError(f"--esc-hold-ticks: {args.esc_hold_ticks} (allowed: 0-1000)")
    if not (0 <= args.delay_ticks <= 100):
        raise UsageError(f"--delay-ticks: {args.delay_ticks} (allowed: 0-100)")
    out = writable_file(args.out, "--out") if args.out else None
    compare = None
    if args.config:
        from tdfh_rt.config import load_file  # lazy: pydantic and numpy, kept off tdfh-rt --help
        compare = load_file(args.config).plant.model_dump()
    try:
        logs = [load(f) for f in args.files]
    except LogError as e:
        raise UsageError(str(e)) from None
    for f, lg in zip(args.files, logs):
        if not isinstance(lg.config, dict) or "loop" not in (lg.config.get("config") or {}):
            raise UsageError(f"{f}: not a tdfh-rt run log (no loop settings in its config)")
    if len(set(args.files)) != len(args.files):
        raise UsageError("the same log is given twice: each run counts once")
    try:
        r = identify(logs, args.mass, args.length, args.g, delay=args.delay_ticks,
                     hold=args.esc_hold_ticks, lag=args.lag, compare=compare, names=list(args.files))
    except IdentifyError as e:
        raise UsageError(f"identify: {e}") from None
    wrote = bak = None
    if out is not None and not (args.strict and r.warnings):
        bak = write_output(out, plant_toml(r, args.mass, args.length, args.g))
        wrote = out
    code = 1 if (args.strict and r.warnings) else 0
    if args.json:
        print(json.dumps({"values": r.values, "ci95": r.ci95, "least_squares": r.ls_values,
                          "windows": r.windows, "held_out": r.held_out,
                          "validation_fit_percent": {k: {"pitch": a, "yaw": b}
                                                     for k, (a, b) in r.validation.items()},
                          "undetermined": r.undetermined, "per_log": r.per_log,
                          "warnings": r.warnings, "residual_rms": r.residual_rms,
                          "out": str(wrote) if wrote else None,
                          "previous": str(bak) if bak else None}))
        return code
    print(format_report(r, len(logs), args.mass, args.length))
    if wrote is not None:
        print(f"wrote {wrote}{previous_note([bak])}")
    elif out is not None:
        print(f"not written: {out} (--strict and warnings)")
    return code


def register_identify_study(ss) -> None:
    """``study identify`` under the ``study`` command (called by ``tdfh_rt.cli.design``)."""
    p = ss.add_parser("identify", help="coverage and accuracy of identify over seeded runs on several plants")
    p.add_argument("--seeds", type=int, default=20, help="seeds per plant (default 20; each case has its own noise)")
    p.add_argument("--first-seed", type=int, default=1, help="the first seed (default 1)")
    p.add_argument("--plants", default=",".join(identify_study.PLANTS), metavar="NAME[,NAME...]",
                   help=f"plants (default {','.join(identify_study.PLANTS)})")
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="length of each run (default 60)")
    p.add_argument("--one-run-seeds", type=int, default=5, metavar="N",
                   help="also identify the chirp run alone for the first N seeds of each plant (default 5)")
    p.add_argument("--jobs", type=int, default=1, help="cases in parallel (default 1)")
    p.add_argument("--out", metavar="DIR", help="keep the logs and each case's result there (reused by "
                   "the next study with the same code) and write results.json and table.md")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.set_defaults(func=cmd_study_identify)


def cmd_study_identify(args) -> int:
    plants = [p for p in args.plants.split(",") if p]
    bad = [p for p in plants if p not in identify_study.PLANTS]
    if bad or not plants:
        raise UsageError(f"--plants: {','.join(bad) or 'empty'} (allowed: {', '.join(identify_study.PLANTS)})")
    if not 1 <= args.seeds <= 1000:
        raise UsageError(f"--seeds: {args.seeds} (allowed: 1-1000)")
    if not 0 <= args.first_seed <= 10 ** 6:
        raise UsageError(f"--first-seed: {args.first_seed} (allowed: 0-1000000)")
    if not 20 <= args.duration <= 600:
        raise UsageError(f"--duration: {args.duration} s (allowed: 20-600)")
    if not 0 <= args.one_run_seeds <= args.seeds:
        raise UsageError(f"--one-run-seeds: {args.one_run_seeds} (allowed: 0-{args.seeds}, the --seeds)")
    if not 1 <= args.jobs <= 64:
        raise UsageError(f"--jobs: {args.jobs} (allowed: 1-64)")

    def progress(i, n):
        print(f"\rstudy identify: {i}/{n} cases", end="" if i < n else "\n", file=sys.stderr, flush=True)

    def go(folder):
        return identify_study.study(args.seeds, plants, args.duration, folder, args.jobs, args.one_run_seeds,
                     args.first_seed, progress)

    if args.out:
        d = writable_dir(args.out, "--out")
        before = set(os.listdir(d))
        res = go(str(d))
        write_output(d / "results.json", json.dumps(res, indent=1))
        write_output(d / "table.md", identify_study.format_tables(res) + "\n")
        print(f"wrote {d}/{previous_note(backups_since(d, before))}", file=sys.stderr)
    else:
        with tempfile.TemporaryDirectory(prefix="tdfh-study-identify-") as tmp:
            res = go(tmp)
    if args.json:
        print(json.dumps(res))
    else:
        print(identify_study.format_tables(res))
    return 0
