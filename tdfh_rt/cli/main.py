"""Command-line interface: ``tdfh-rt COMMAND ...``.

Bad input (config, scenario, argument, file) prints one clear message per problem on stderr and exits
with code 2, never with a traceback. Set ``TDFH_DEBUG=1`` to see tracebacks of internal errors.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from tdfh_rt import __version__
from tdfh_rt.errors import ConfigError   # a leaf: the parser is built without numpy or pydantic

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2


class UsageError(Exception):
    """Bad command-line input; the message names the argument and what is allowed."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # exit 2 with a one-line message, no usage dump
        raise UsageError(f"{self.prog}: {message}")


# ------------------------------------------------------------------------------------ helpers

def parse_cases(spec: str) -> list[int]:
    if spec == "all":
        return [1, 2, 3, 4, 5]
    out = []
    for part in spec.split(","):
        part = part.strip()
        if not part.isdigit() or int(part) not in (1, 2, 3, 4, 5):
            raise UsageError(f"--case: '{part}' is not a disturbance case (allowed: 1-5, a comma list, or all)")
        out.append(int(part))
    return out


def actuation_overrides(mode: str | None) -> dict:
    if mode is None:
        return {}
    from tdfh_rt.config import IDEAL, REALISTIC
    if mode == "realistic":
        return {"actuation": dict(REALISTIC), "plant": {"stops": True}}
    if mode == "ideal":
        return {"actuation": dict(IDEAL)}
    raise UsageError(f"--actuation: '{mode}' (allowed: ideal, realistic)")


def actuation_label(cfg) -> str:
    from tdfh_rt.config import IDEAL, REALISTIC
    a = cfg.actuation.model_dump()
    if all(a[k] == v for k, v in REALISTIC.items()) and cfg.plant.stops:
        return "realistic"
    if all(a[k] == v for k, v in IDEAL.items()):
        return "ideal"
    return "custom"


def _writable_dir(path: str, flag: str) -> Path:
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{flag}: '{path}' exists and is not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{flag}: cannot create folder '{path}': {e.strerror}") from None
    if not os.access(p, os.W_OK):
        raise UsageError(f"{flag}: folder '{path}' is not writable")
    return p


def _writable_file(path: str, flag: str) -> Path:
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{flag}: '{path}' is a folder, not a file")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{flag}: folder '{parent}' does not exist")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"{flag}: folder '{parent}' is not writable")
    return p


# ------------------------------------------------------------------------------------ commands

def cmd_check_config(args) -> int:
    from tdfh_rt.config import check_file
    errors = check_file(args.file)
    if errors:
        for line in errors:
            print(line, file=sys.stderr)
        print(f"{len(errors)} error(s)", file=sys.stderr)
        return EXIT_USAGE
    print("OK")
    return EXIT_OK


def cmd_sim(args) -> int:
    from tdfh_rt import config as C
    from tdfh_rt.controllers import expand
    from tdfh_rt.sim.table import format_table, run_many

    cases = parse_cases(args.case)
    try:
        controllers = expand(args.controller)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.seed < 0:
        raise UsageError(f"--seed: {args.seed} (allowed: >= 0)")
    if args.duration is not None and not (0 < args.duration <= 86400):
        raise UsageError(f"--duration: {args.duration} (allowed: 0 < S <= 86400)")
    plot_dir = _writable_dir(args.plot, "--plot") if args.plot else None
    log_dir = _writable_dir(args.log, "--log") if args.log else None
    if plot_dir and log_dir:
        raise UsageError("--plot and --log: give one of them per run (--log runs the daemon's loop, "
                         "--plot the plain simulation)")
    cfg, scen = C.load(args.config, args.scenario, actuation_overrides(args.actuation))
    label = actuation_label(cfg)
    jobs = args.jobs if args.jobs else (os.cpu_count() or 1)
    if jobs < 1:
        raise UsageError(f"--jobs: {jobs} (allowed: >= 1)")
    specs = [(case, ctrl) for case in cases for ctrl in controllers]
    runs = run_many(cfg, scen, specs, seed=args.seed, actuation=label, duration=args.duration,
                    jobs=jobs, trace_every=10 if plot_dir else 0,
                    progress=not args.no_progress, log_dir=str(log_dir) if log_dir else None)
    if plot_dir:
        from tdfh_rt.logs.plots import overlay_figure, run_figure
        for r in runs:
            path = plot_dir / f"{r['scenario']}_case{r['case']}_{r['controller']}.png"
            run_figure(r, path)
            print(f"wrote {path}", file=sys.stderr)
        if len(controllers) > 1:     # per case, every controller on shared axes
            for case in cases:
                path = plot_dir / f"{scen.name}_case{case}_overlay.png"
                overlay_figure([r for r in runs if r["case"] == case], path)
                print(f"wrote {path}", file=sys.stderr)
    for r in runs:
        if log_dir and r.get("log"):
            print(f"wrote {r['log']}", file=sys.stderr)
    for r in runs:
        r.pop("trace", None)
    if args.json:
        json.dump({"runs": runs}, sys.stdout, indent=1, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(format_table(runs, scen.name, label, args.seed))
    return EXIT_OK


def cmd_bode(args) -> int:
    from tdfh_rt import config as C
    from tdfh_rt.design.analysis import attenuation_report
    out = _writable_file(args.plot, "--plot") if args.plot else None
    cfg = C.load_file(args.config) if args.config else C.Config()
    data = attenuation_report(cfg)
    if out:
        from tdfh_rt.logs.plots import bode_figure
        bode_figure(data, out)
    if args.json:
        json.dump(data, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        for name, axis in data["axes"].items():
            print(f"{name}: poles {axis['poles']}")
            for c in axis["curves"]:
                print(f"  eps {c['eps']:<5g} peak {c['peak']:.4g} at {c['peak_w']:.3g} rad/s, "
                      f"|e/xi|(1 rad/s) = {c['at_1rad']:.4g}, stable {c['stable']}")
        if out:
            print(f"wrote {out}", file=sys.stderr)
    return EXIT_OK


# ------------------------------------------------------------------------------------ parser

def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="tdfh-rt", description="Flat filtering controller for the 2-DOF helicopter bench.")
    p.add_argument("--version", action="version", version=f"tdfh-rt {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("sim", help="offline closed-loop simulation (Table 4 of the paper)")
    s.add_argument("--config", metavar="FILE", help="config TOML")
    s.add_argument("--scenario", default="paper", metavar="NAME|FILE",
                   help="built-in scenario (paper, paper-yaw-move) or a TOML file (default: paper)")
    s.add_argument("--case", default="1", metavar="N|all", help="disturbance case 1-5, list or all")
    s.add_argument("--controller", default="ffc", metavar="NAME[,NAME...]|all",
                   help="ffc (ffc-paper), lqr-paper, lqr, ffc-tuned, lqr-tuned, or all "
                   "(= ffc,lqr-paper,lqr)")
    s.add_argument("--actuation", choices=("ideal", "realistic"), default=None,
                   help="actuation/sensing effects (default: as the scenario says)")
    s.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    s.add_argument("--duration", type=float, default=None, metavar="S", help="override the scenario length")
    s.add_argument("--json", action="store_true", help="one JSON document on stdout")
    s.add_argument("--plot", metavar="DIR", help="write a PNG per run and, with several controllers, "
                   "an overlay PNG per case")
    s.add_argument("--log", metavar="DIR", help="write one MCAP file per run (through the daemon's "
                   "lockstep loop: the same ISE)")
    s.add_argument("--jobs", type=int, default=0, help="parallel processes (default: all cores)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_sim)

    b = sub.add_parser("bode", help="disturbance attenuation (38)/(39), Fig. 3")
    b.add_argument("--config", metavar="FILE", help="config TOML whose [ffc] poles to analyse "
                   "(default: Table 2)")
    b.add_argument("--plot", metavar="FILE", help="write a PNG")
    b.add_argument("--json", action="store_true", help="the curves and peaks as one JSON document")
    b.set_defaults(func=cmd_bode)

    c = sub.add_parser("check-config", help="validate a config or scenario file")
    c.add_argument("file", metavar="FILE", help="config or scenario TOML to validate")
    c.set_defaults(func=cmd_check_config)

    import importlib
    for mod in COMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return p


#: modules that add subcommands: each has ``register(subparsers)``; heavy imports stay in handlers
COMMAND_MODULES: list[str] = ["tdfh_rt.daemon", "tdfh_rt.cli.ctl", "tdfh_rt.logs.reader", "tdfh_rt.service",
                              "tdfh_rt.cli.identify",
                              "tdfh_rt.cli.design", "tdfh_rt.sidecar.telemetry", "tdfh_rt.logs.report",
                              "tdfh_rt.cli.bench"]
COMMAND_MODULES.append("hil.cli")   # the HIL emulator: tdfh-rt hil serial|can


def run_parser(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse, dispatch to ``args.func``, and turn every failure into a message and an exit code:
    bad input 2, interrupted 130, an internal error 1 (a traceback only with TDFH_DEBUG=1)."""
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            return EXIT_USAGE
        return args.func(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except ConfigError as e:
        for line in e.errors:
            print(f"error: {line}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK
    except Exception as e:  # an internal error, not bad input: short message, traceback on request
        if os.environ.get("TDFH_DEBUG"):
            raise
        print(f"internal error: {type(e).__name__}: {e} (set TDFH_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL


def main(argv: list[str] | None = None) -> int:
    try:
        parser = build_parser()       # imports the command modules: Ctrl-C can land here
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return run_parser(parser, argv)
