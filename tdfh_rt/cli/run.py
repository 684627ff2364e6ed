"""``tdfh-rt run``: its arguments, the ``RunPlan`` built from them and the config, and the summary
printed when ``tdfh_rt.daemon.run`` returns (exit 0, or 3 when the run ended in FAILSAFE)."""

from __future__ import annotations

import json
import os
import sys

from tdfh_rt.backends import open_backend
from tdfh_rt.errors import EXIT_FAILSAFE, EXIT_OK, ConfigError, UsageError
from tdfh_rt.fileio import writable_dir, writable_file, write_atomic
from tdfh_rt.rt import sdnotify
from tdfh_rt.sidecar import foxglove
from tdfh_rt.sidecar.process import ENV_SOCKET, SOCKET_RULE, SocketPathError, default_socket, launch


def register(sub) -> None:
    r = sub.add_parser("run", help="run the 1 kHz control loop (the daemon)")
    r.add_argument("--config", metavar="FILE", help="config TOML")
    r.add_argument("--backend", default="sim://", metavar="URL",
                   help="sim://[?actuation=ideal|realistic&seed=N&fault=KIND@S] (default), "
                   "serial://DEVICE[?baud=N], can://INTERFACE/CHANNEL, replay://FILE.mcap")
    r.add_argument("--scenario", default="paper", metavar="NAME|FILE",
                   help="built-in scenario (paper, paper-yaw-move) or a TOML file (default: paper)")
    r.add_argument("--case", default="1", metavar="N", help="disturbance case 1-5 (phi schedule)")
    r.add_argument("--controller", default="ffc", metavar="NAME",
                   help="ffc, ffc-paper, lqr-paper, lqr, ffc-tuned or lqr-tuned (default: ffc)")
    r.add_argument("--duration", type=float, default=None, metavar="S",
                   help="ACTIVE time of the run (default: the scenario length; 0 = until stopped)")
    r.add_argument("--mode", choices=("scenario", "hold", "setpoint"), default="scenario",
                   help="follow the scenario's references (default), hold the attitude measured at "
                   "activation, or go to --setpoint")
    r.add_argument("--setpoint", nargs=2, type=float, metavar=("THETA", "PSI"),
                   help="target of --mode setpoint, rad")
    r.add_argument("--excitation", choices=("chirp", "steps"),
                   help="identification run: pitch +-0.25 rad and yaw +-0.5 rad chirps or steps "
                   "(default duration 60 s; use --case 2-5 to excite phi too)")
    r.add_argument("--lockstep", action="store_true",
                   help="simulated clock: run the sim plant as fast as possible")
    r.add_argument("--seed", type=int, default=0, help="noise seed of the simulated plant")
    r.add_argument("--no-realtime", action="store_true", help="no SCHED_FIFO, no memory locking and, "
                   "on sim://, no spinning before each deadline (a shared machine; the timing is worse)")
    r.add_argument("--arm", action="store_true", help="arm at start (hardware backends, by hand)")
    r.add_argument("--no-auto-arm", action="store_true", help="sim:// and lockstep: wait for ctl arm")
    r.add_argument("--ctl-socket", metavar="PATH", help="control socket (default: "
                   f"{SOCKET_RULE}; a config daemon.ctl_socket comes after ${ENV_SOCKET})")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON document")
    r.add_argument("--stats-json", metavar="FILE", help="write the loop figures as JSON (an existing "
                   "FILE is refused unless --force)")
    r.add_argument("--quiet", action="store_true", help="no live status line")
    r.add_argument("--log", metavar="PATH", help="MCAP file of this run (default: a timestamped file "
                   "in daemon.log_dir)")
    r.add_argument("--force", action="store_true", help="--log FILE and --stats-json FILE may "
                   "overwrite an existing file")
    r.add_argument("--no-log", action="store_true", help="write no MCAP file")
    r.add_argument("--mavlink", metavar="ENDPOINT", help="MAVLink 2 telemetry and signed commands, "
                   "e.g. udpout:127.0.0.1:14550 (default: the [telemetry] config; docs/telemetry.md)")
    r.add_argument("--foxglove", metavar="[HOST:]PORT", help="serve the run live to Foxglove on a "
                   "WebSocket (host default 127.0.0.1; needs pip install -e '.[foxglove]'; "
                   "docs/foxglove.md)")
    r.set_defaults(func=cmd_run)


def _validate(args, cfg, scen):
    from tdfh_rt.controllers import ALL_NAMES   # lazy: numpy kept off --help
    if args.controller not in ALL_NAMES:
        raise UsageError(f"--controller: unknown controller '{args.controller}' "
                         f"(allowed: {', '.join(ALL_NAMES)})")
    if not args.case.isdigit() or int(args.case) not in (1, 2, 3, 4, 5):
        raise UsageError(f"--case: '{args.case}' is not a disturbance case (allowed: 1-5)")
    if args.duration is not None and not (0 <= args.duration <= 1e7):
        raise UsageError(f"--duration: {args.duration} (allowed: 0 <= S <= 1e7; 0 = until stopped)")
    if args.seed < 0:
        raise UsageError(f"--seed: {args.seed} (allowed: >= 0)")
    if args.no_log and args.log:
        raise UsageError("--log and --no-log contradict each other")
    if args.mode == "setpoint":
        if not args.setpoint:
            raise UsageError("--mode setpoint needs --setpoint THETA PSI")
        th, ps = args.setpoint
        lo, hi = cfg.plant.theta_min, cfg.plant.theta_max
        if not (lo <= th <= hi) or not abs(ps) < 1e3:
            raise UsageError(f"--setpoint: theta {th} (allowed: {lo} <= THETA <= {hi}, the stops)")
    elif args.setpoint:
        raise UsageError("--setpoint needs --mode setpoint")
    if args.excitation and args.mode != "scenario":
        raise UsageError("--excitation replaces the scenario's references: use it with --mode scenario")
    if args.excitation and args.duration is not None and 0 < args.duration <= 12:
        raise UsageError(f"--duration: {args.duration} s is too short for an excitation (allowed: > 12 s)")


def cmd_run(args) -> int:
    # the sidecar's interpreter (started first, by ``tdfh_rt.cli.entry``) imports what it runs on
    # the other core while this process reads the config (docs/daemon.md, "Start-up"); a refused
    # start ends it
    early = launch(_sidecar_modules(args))
    try:
        return _run(args, early)
    finally:
        early.discard()        # a no-op once the daemon took it


def _sidecar_modules(args) -> list:
    """What the sidecar of this run will import (hints: a miss costs only time)."""
    mods = ["tdfh_rt.sidecar.consumers"]
    if not args.no_log:
        mods += ["tdfh_rt.sidecar.mcaplog", "zstandard"]
    if args.mavlink:
        mods.append("tdfh_rt.sidecar.telemetry")
    return mods


def _run(args, early) -> int:
    from tdfh_rt import configcache                  # lazy: kept off --help
    from tdfh_rt import daemon                       # lazy: kept off --help

    # pydantic validates the config once; the same inputs again are read back validated
    cfg, scen = configcache.load(args.config, args.scenario)
    _validate(args, cfg, scen)
    service = sdnotify.under_systemd()
    if service and args.arm:
        raise UsageError("--arm is refused under systemd: arm with 'tdfh-rt ctl arm' "
                         "(a restart must never clear a latched failsafe)")
    if args.force and not (args.log or args.stats_json):
        raise UsageError("--force applies to --log FILE and --stats-json FILE (auto-named logs "
                         "never replace a file)")
    stats_path = prepare_stats(args.stats_json, force=args.force) if args.stats_json else None
    backend = open_backend(args.backend, cfg, scen, seed=args.seed)
    if args.lockstep and backend.paced:
        raise UsageError(f"--lockstep needs the simulated plant (sim://), not {args.backend}")
    if backend.paced:
        auto_arm = bool(args.arm)
    else:
        if args.arm and args.no_auto_arm:
            raise UsageError("--arm and --no-auto-arm contradict each other")
        auto_arm = not args.no_auto_arm and not service
    duration = run_duration(args, scen)
    if args.lockstep and duration is None:
        raise UsageError("--lockstep needs a finite --duration (or the scenario mode)")
    try:
        sock = args.ctl_socket or default_socket(cfg.daemon.ctl_socket, create=True)
    except SocketPathError as e:
        raise UsageError(str(e), where="--ctl-socket") from None
    check_socket_folder(sock, args)
    log_path = None
    if not args.no_log:
        log_path = prepare_log(args.log, cfg, scen.name, args.controller, int(args.case),
                               force=args.force)
    tele = prepare_telemetry(args, cfg)
    quiet = args.quiet or args.json
    plan = daemon.RunPlan(
        cfg=cfg, scen=scen, backend=backend, controller=args.controller, case=int(args.case),
        seed=args.seed, mode=args.mode, setpoint=tuple(args.setpoint) if args.setpoint else None,
        excitation=args.excitation, lockstep=args.lockstep, duration=duration, auto_arm=auto_arm,
        service=service, no_realtime=args.no_realtime, socket_path=sock, log_path=log_path,
        log_named=bool(args.log), log_replace=bool(args.force and args.log), status_line=not quiet,
        telemetry=tele, choices=selectable(args, cfg, scen) if tele is not None else None,
        foxglove=prepare_foxglove(args.foxglove),
        say=(lambda line: None) if args.json else (lambda line: print(line, file=sys.stderr)),
        sidecar_launch=early)
    summary = daemon.run(plan)
    if stats_path is not None:
        write_atomic(stats_path, json.dumps(summary["loop"], indent=1, allow_nan=False))
    if args.json:
        # one write (json.dump writes token by token: 400 writes when stdout is unbuffered)
        sys.stdout.write(json.dumps(summary, allow_nan=False) + "\n")
    else:
        print(format_summary(summary), file=sys.stderr)
    return EXIT_FAILSAFE if summary["final_state"] == "FAILSAFE" else EXIT_OK


def run_duration(args, scen) -> float | None:
    """The ACTIVE time of the run: ``--duration`` (0 = until stopped), else the scenario's length in
    the scenario mode (60 s for an excitation), else until stopped."""
    if args.duration == 0:
        return None
    if args.duration is not None:
        return args.duration
    if args.mode != "scenario":
        return None
    return 60.0 if args.excitation else scen.duration


def prepare_foxglove(value):
    """``--foxglove [HOST:]PORT`` -> (host, port) or None; the SDK is looked up, not imported (the
    server runs in the sidecar, never in this process)."""
    if value is None:
        return None
    try:
        at = foxglove.parse_endpoint(value)
    except ValueError as e:
        raise UsageError(f"--foxglove: {e}") from None
    if not foxglove.sdk_available():
        raise UsageError(f"--foxglove needs the foxglove-sdk package: {foxglove.EXTRA_HINT}")
    return at


def prepare_telemetry(args, cfg) -> dict | None:
    """None when telemetry is off, else what ``telemetry.consumer_spec`` needs. Bad input (endpoint,
    key file, timestamp file) raises a ``SetupError``; a missing key file only warns."""
    if args.mavlink is None and not cfg.telemetry.enabled:
        return None
    from tdfh_rt.sidecar.telemetry import check_telemetry   # lazy: numpy kept off --help
    out = check_telemetry(cfg.telemetry, args.mavlink)
    if out["warning"]:
        print(out["warning"], file=sys.stderr)
    return out


def selectable(args, cfg, scen) -> list:
    """What MAV_CMD_USER_1 may select: (scenario, ACTIVE duration or None), the run's own first, then
    every built-in scenario whose effective config is the running one (a scenario that overrides
    other config sections would need another controller). Empty for excitation runs."""
    from tdfh_rt import configbase, configcache   # lazy: kept off --help
    if args.excitation:
        return []

    def duration(s):
        d = args.duration
        if d == 0:
            return None
        if d is None:
            return s.duration if args.mode == "scenario" else None
        return d

    out = [(scen, duration(scen))]
    for name in configbase.scenario_names():
        try:
            cfg2, scen2 = configcache.load(args.config, name)
        except ConfigError:
            continue
        if scen2.name != scen.name and cfg2 == cfg:
            out.append((scen2, duration(scen2)))
    return out


def check_socket_folder(sock: str, args) -> None:
    """A control socket given by the operator (``--ctl-socket``, ``$TDFH_CTL_SOCKET``,
    ``daemon.ctl_socket``) goes into a folder that exists: none is created for it (the default's
    private folder is, by ``default_socket``). Checked before the sidecar starts."""
    where = ("--ctl-socket" if args.ctl_socket else f"${ENV_SOCKET}" if os.environ.get(ENV_SOCKET)
             else "daemon.ctl_socket")
    folder = os.path.dirname(sock) or "."
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise UsageError(f"'{folder}' is not a folder", where=where)
    if not os.path.isdir(folder):
        raise UsageError(f"folder '{folder}' does not exist", where=where)


def prepare_stats(path: str, *, force: bool = False):
    """Check ``--stats-json FILE`` before the run starts (it is written when the run ends: a refusal
    then would lose the run's figures). An existing file is refused unless ``force``."""
    p = writable_file(path, "--stats-json")
    _refuse_existing(p, path, "--stats-json", force)
    return p


def _refuse_existing(p, path: str, flag: str, force: bool, what: str = "") -> None:
    """The one rule of ``--log FILE`` and ``--stats-json FILE``: a file there is refused unless
    ``--force`` (nothing already written is lost)."""
    if os.path.lexists(p) and not force:
        raise UsageError(f"{flag}: '{path}' exists{what}; choose another name, or add --force to "
                         "overwrite it")


def prepare_log(path: str | None, cfg, scenario: str, controller: str, case: int, *,
                force: bool = False):
    """Resolve and check the log path. An existing ``--log`` file is refused unless ``force``. The
    log folder is rotated once the run has started (``tdfh_rt.daemon``), so a refused start deletes
    nothing either."""
    from tdfh_rt.sidecar.mcaplog import default_log_path   # lazy: orjson kept off --help
    if path:
        p = writable_file(path, "--log")
        if p.suffix != ".mcap":
            raise UsageError(f"--log: '{path}' should end in .mcap")
        _refuse_existing(p, path, "--log", force, " (the log of an earlier run)")
        return p
    d = writable_dir(cfg.daemon.log_dir, "daemon.log_dir")
    return default_log_path(str(d), scenario, controller, case)


def event_when(e: dict) -> str:
    """When an event happened, for a person: in scenario time (as the status line), else the phase."""
    if e.get("t_scenario") is not None:
        return f"at t = {e['t_scenario']:.3f} s"
    if e.get("phase") == "arming":
        return f"while ARMING, {e['t_arming']:.3f} s after the arm"
    return f"while {(e.get('phase') or 'not active').upper()}" if e.get("phase") else "at the end of the run"


def format_summary(s: dict) -> str:
    def f(x):
        return "-" if x is None else f"{x:.6g}"
    lp = s["loop"]
    lines = [f"final state {s['final_state']}" + (f" ({s['failsafe_reason']})" if s["failsafe_reason"] else "")
             + f", {s['active_ticks']} active ticks of {s['ticks']}",
             f"ISE theta {f(s['ise_theta'])}  psi {f(s['ise_psi'])}",
             f"overruns {lp['overruns']}, missed > 1 ms {lp['missed_gt_1ms']}, records dropped "
             f"{s['records']['dropped']}" + (f", lost {s['records']['lost']} (never drained: the sidecar "
                                             "was lost)" if s["records"].get("lost") else "")]
    side = s.get("sidecar") or {}
    if side.get("lost") and side.get("zero_command_ns") and side.get("detected_ns"):
        lines.append(f"sidecar lost ({side['lost']}): the zero command went out "
                     f"{(side['zero_command_ns'] - side['detected_ns']) / 1e6:.3f} ms after the loss "
                     "was noticed")
    for key in ("wake_lateness_us", "compute_us", "completion_us", "sample_age_us"):
        v = lp[key]
        lines.append(f"{key:<17} p50 {v['p50']:8.1f}  p99 {v['p99']:8.1f}  p99.9 {v['p999']:8.1f}  "
                     f"max {v['max']:8.1f}")
    if lp.get("paced_by") == "device":
        lines.append(f"  (device-paced: wake lateness is frame arrival -> loop wake; "
                     f"{lp.get('frame_timeouts', 0)} wait(s) ended without a frame and are counted "
                     "apart, in missed > 1 ms)")
    lg = s.get("log") or {}
    for e in s["events"]:
        if e["kind"] == "failsafe" or (e["kind"] == "log" and e["detail"] != lg.get("stopped")):
            lines.append(f"{e['kind']} {event_when(e)}: {e['detail']}")
    if lg:
        lines.append(f"log {lg.get('path')}: " + (lg["stopped"] if lg.get("stopped") else
                     f"{lg.get('messages')} ticks, {lg.get('bytes', 0) / 1e6:.1f} MB"))
    return "\n".join(lines)
