"""The ``tdfh-rt`` command: the parser, the offline commands (``sim``, ``bode``, ``check-config``), and
the command list; each command family has its own module in ``tdfh_rt.cli`` and other packages add
theirs through the ``tdfh_rt.commands`` entry point (hil). Failures become a message and an exit code
in ``tdfh_rt.cli.parser`` (docs/daemon.md lists the codes); ``TDFH_DEBUG=1`` shows tracebacks."""

from __future__ import annotations

import gc
import importlib
import json
import os
import sys

from tdfh_rt import __version__
from tdfh_rt.cli.options import actuation_label, actuation_overrides, parse_cases
from tdfh_rt.cli.parser import Parser, run_parser
from tdfh_rt.errors import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, UsageError
from tdfh_rt.fileio import previous_note, writable_dir, writable_file
from tdfh_rt.sidecar.launch import prelaunch_for

# ------------------------------------------------------------------------------------ commands

def cmd_check_config(args) -> int:
    from tdfh_rt.config import check_file   # lazy: pydantic kept off --help
    errors = check_file(args.file)
    if errors:
        for line in errors:
            print(line, file=sys.stderr)
        print(f"{len(errors)} error(s)", file=sys.stderr)
        return EXIT_USAGE
    print("OK")
    return EXIT_OK


def cmd_sim(args) -> int:
    from tdfh_rt import config                           # lazy: pydantic kept off --help
    from tdfh_rt.controllers import expand              # lazy: numpy kept off --help
    from tdfh_rt.sim.table import format_table, run_many  # lazy: numpy kept off --help

    cases = parse_cases(args.case)
    try:
        controllers = expand(args.controller)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.seed < 0:
        raise UsageError(f"--seed: {args.seed} (allowed: >= 0)")
    if args.duration is not None and not (0 < args.duration <= 86400):
        raise UsageError(f"--duration: {args.duration} (allowed: 0 < S <= 86400)")
    if args.jobs < 0:
        raise UsageError(f"--jobs: {args.jobs} (allowed: >= 1, or 0 = all cores)")
    if args.force and not args.log:
        raise UsageError("--force applies to --log DIR (it lets the runs replace their files there)")
    if args.plot and args.log:
        raise UsageError("--plot and --log: give one of them per run (--log runs the daemon's loop, "
                         "--plot the plain simulation)")
    plot_dir = writable_dir(args.plot, "--plot") if args.plot else None
    cfg, scen = config.load(args.config, args.scenario, actuation_overrides(args.actuation))
    label = actuation_label(cfg)
    jobs = args.jobs if args.jobs else (os.cpu_count() or 1)
    specs = [(case, ctrl) for case in cases for ctrl in controllers]
    log_dir = writable_dir(args.log, "--log") if args.log else None
    if log_dir and not args.force:
        from tdfh_rt.sim.logged import log_name     # lazy: numpy kept off --help
        taken = [str(log_dir / n) for n in (log_name(scen.name, case, ctrl, label, args.seed)
                                            for case, ctrl in specs) if os.path.lexists(log_dir / n)]
        if taken:
            what = "exists (the log of an earlier run)" if len(taken) == 1 else \
                "exist (the logs of earlier runs)"
            raise UsageError(f"{', '.join(taken)} {what}; choose another folder, or add --force "
                             f"to overwrite {'it' if len(taken) == 1 else 'them'}", where="--log")
    runs = run_many(cfg, scen, specs, seed=args.seed, actuation=label, duration=args.duration,
                    jobs=jobs, trace_every=10 if plot_dir else 0,
                    progress=not args.no_progress, log_dir=str(log_dir) if log_dir else None,
                    replace=bool(args.force))
    if plot_dir:
        from tdfh_rt.logs.plots import overlay_figure, run_figure   # lazy: matplotlib
        for r in runs:
            path = plot_dir / f"{r['scenario']}_case{r['case']}_{r['controller']}.png"
            print(f"wrote {path}{previous_note([run_figure(r, path)])}", file=sys.stderr)
        if len(controllers) > 1:     # per case, every controller on shared axes
            for case in cases:
                path = plot_dir / f"{scen.name}_case{case}_overlay.png"
                bak = overlay_figure([r for r in runs if r["case"] == case], path)
                print(f"wrote {path}{previous_note([bak])}", file=sys.stderr)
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
    from tdfh_rt import config                             # lazy: pydantic kept off --help
    from tdfh_rt.design.analysis import attenuation_report  # lazy: scipy kept off --help
    out = writable_file(args.plot, "--plot") if args.plot else None
    cfg = config.load_file(args.config) if args.config else config.Config()
    data = attenuation_report(cfg)
    bak = None
    if out:
        from tdfh_rt.logs.plots import bode_figure   # lazy: matplotlib
        bak = bode_figure(data, out)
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
        print(f"wrote {out}{previous_note([bak])}", file=sys.stderr)
    return EXIT_OK


# ------------------------------------------------------------------------------------ parser

def build_parser(command: str | None = None) -> Parser:
    """The whole command line, or only what ``command`` needs when it is one of this package's
    commands (``COMMAND_MODULES``): ``tdfh-rt run`` then imports neither the other command modules
    nor the entry points of other packages (start-up time; docs/daemon.md, "Start-up")."""
    p = Parser(prog="tdfh-rt", description="Flat filtering controller for the 2-DOF helicopter bench.")
    p.add_argument("--version", action="version", version=f"tdfh-rt {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)

    s = sub.add_parser("sim", help="offline closed-loop simulation (Table 4 of the paper)")
    s.add_argument("--config", metavar="FILE", help="config TOML")
    s.add_argument("--scenario", default="paper", metavar="NAME|FILE",
                   help="built-in scenario (paper, paper-yaw-move) or a TOML file (default: paper)")
    s.add_argument("--case", default="1", metavar="N|all", help="disturbance case 1-5, list or all")
    s.add_argument("--controller", default="ffc", metavar="NAME[,NAME...]|all",
                   help="ffc, ffc-paper, lqr-paper, lqr, ffc-tuned, lqr-tuned, or all "
                   "(= ffc,lqr-paper,lqr)")
    s.add_argument("--actuation", choices=("ideal", "realistic"), default=None,
                   help="actuation/sensing effects (default: as the scenario says)")
    s.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    s.add_argument("--duration", type=float, default=None, metavar="S", help="override the scenario length")
    s.add_argument("--json", action="store_true", help="one JSON document on stdout")
    s.add_argument("--plot", metavar="DIR", help="write a PNG per run and, with several controllers, "
                   "an overlay PNG per case")
    s.add_argument("--log", metavar="DIR", help="write one MCAP file per run (through the daemon's "
                   "lockstep loop: the same ISE); a file that exists is refused unless --force")
    s.add_argument("--force", action="store_true", help="--log DIR may overwrite the files of "
                   "earlier runs")
    s.add_argument("--jobs", type=int, default=0, metavar="N",
                   help="parallel processes (default 0: all cores)")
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

    if command in ("sim", "bode", "check-config"):
        return p
    if command in COMMAND_MODULES:
        command_module(COMMAND_MODULES[command]).register(sub)
        return p
    for name in MODULE_ORDER:
        command_module(name).register(sub)
    from importlib.metadata import entry_points   # lazy: 40-150 ms, only for --help and other packages' commands
    for ep in entry_points(group=ENTRY_POINT_GROUP):   # other packages' commands (hil)
        ep.load()(sub)
    return p


#: command -> the module of ``tdfh_rt.cli`` that registers it (``register(subparsers)``;
#: ``build_parser`` imports only that one), in the order of ``--help``
COMMAND_MODULES = {"run": "run", "ctl": "ctl", "log": "logs", "replay": "logs", "report": "logs",
                   "service": "service", "identify": "identify", "tune": "design", "study": "design",
                   "keygen": "telemetry", "calibrate": "bench", "check": "bench"}
#: the command modules, each once, in that order; heavy imports stay in their handlers so that
#: ``--help`` imports no numpy or pydantic
MODULE_ORDER = tuple(dict.fromkeys(COMMAND_MODULES.values()))
#: the entry-point group through which another installed package adds a command (``register(sub)``)
ENTRY_POINT_GROUP = "tdfh_rt.commands"


def command_module(name: str):
    """``tdfh_rt.cli.<name>``, one of ``MODULE_ORDER``, imported on first use."""
    return importlib.import_module(f"tdfh_rt.cli.{name}")


def __getattr__(name: str):
    """``COMMANDS`` (the command modules, imported) and each command module by name, on demand."""
    if name == "COMMANDS":
        return tuple(command_module(m) for m in MODULE_ORDER)
    if name in MODULE_ORDER:
        return command_module(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def entry() -> None:
    """The ``tdfh-rt`` program after ``tdfh_rt.cli.entry``: ``main``, then the exit. The command's
    objects are frozen out of the garbage collector first (``gc.freeze``): the interpreter's exit
    would otherwise walk every object the command built for cycles, which took 90 ms at the end of
    a run; every file and socket of a command is closed before it returns."""
    code = main()
    gc.freeze()
    raise SystemExit(code)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    first = args[0] if args and not args[0].startswith("-") else None
    # the sidecar's interpreter of a run starts before anything else (``tdfh_rt.cli.entry`` started
    # it before this module was imported): it imports on the other core while this process imports
    # and reads its config (docs/daemon.md, "Start-up")
    early = prelaunch_for(args)
    try:
        try:
            parser = build_parser(first)   # imports the command modules: Ctrl-C can land here
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        return run_parser(parser, argv)
    finally:
        if early is not None:
            early.discard()        # a no-op once the run's sidecar took it
