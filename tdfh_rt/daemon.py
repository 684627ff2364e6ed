"""``tdfh-rt run``: the daemon that flies the bench (lifecycle side around ``tdfh_rt.rt.loop``).

Start-up order: validate everything -> open the backend -> create the record ring and mailbox ->
start the sidecar process (before any real-time setup, so it inherits none) -> real-time setup of this
process only -> READY=1 -> the loop. Every exit path (normal end, failsafe, signal, exception) sends the
zero command before the process ends.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

from tdfh_rt.cli.main import EXIT_OK, UsageError, _writable_dir, _writable_file
from tdfh_rt.sidecar.mcaplog import logger_spec
from tdfh_rt.sidecar.process import ENV_SOCKET, SOCKET_RULE

EXIT_FAILSAFE = 3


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
                   help="ffc (ffc-paper), lqr-paper, lqr, ffc-tuned or lqr-tuned (default: ffc)")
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
    r.add_argument("--stats-json", metavar="FILE", help="write the loop figures as JSON")
    r.add_argument("--quiet", action="store_true", help="no live status line")
    r.add_argument("--log", metavar="PATH", help="MCAP file of this run (default: a timestamped file "
                   "in daemon.log_dir)")
    r.add_argument("--force", action="store_true", help="--log FILE may overwrite an existing file")
    r.add_argument("--no-log", action="store_true", help="write no MCAP file")
    r.add_argument("--mavlink", metavar="ENDPOINT", help="MAVLink 2 telemetry and signed commands, "
                   "e.g. udpout:127.0.0.1:14550 (default: the [telemetry] config; docs/telemetry.md)")
    r.add_argument("--foxglove", metavar="[HOST:]PORT", help="serve the run live to Foxglove on a "
                   "WebSocket (host default 127.0.0.1; needs pip install -e '.[foxglove]'; "
                   "docs/foxglove.md)")
    r.set_defaults(func=cmd_run)


def _validate(args, cfg, scen):
    from tdfh_rt.controllers import ALL_NAMES
    if args.controller not in ALL_NAMES:
        raise UsageError(f"--controller: unknown controller '{args.controller}' "
                         f"(allowed: {', '.join(ALL_NAMES)})")
    if not args.case.isdigit() or int(args.case) not in (1, 2, 3, 4, 5):
        raise UsageError(f"--case: '{args.case}' is not a disturbance case (allowed: 1-5)")
    if args.duration is not None and not (0 <= args.duration <= 1e7):
        raise UsageError(f"--duration: {args.duration} (allowed: 0 <= S <= 1e7; 0 = until stopped)")
    if args.seed < 0:
        raise UsageError(f"--seed: {args.seed} (allowed: >= 0)")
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
    from tdfh_rt import config as C
    from tdfh_rt.rt import sdnotify
    from tdfh_rt.backends import BackendURLError, open_backend

    cfg, scen = C.load(args.config, args.scenario)
    _validate(args, cfg, scen)
    service = sdnotify.under_systemd()
    if service and args.arm:
        raise UsageError("--arm is refused under systemd: arm with 'tdfh-rt ctl arm' "
                         "(a restart must never clear a latched failsafe)")
    stats_path = _writable_file(args.stats_json, "--stats-json") if args.stats_json else None
    try:
        backend = open_backend(args.backend, cfg, scen, seed=args.seed)
    except BackendURLError as e:
        raise UsageError(str(e)) from None
    if args.lockstep and backend.paced:
        raise UsageError(f"--lockstep needs the simulated plant (sim://), not {args.backend}")
    if backend.paced:
        auto_arm = bool(args.arm)
    else:
        if args.arm and args.no_auto_arm:
            raise UsageError("--arm and --no-auto-arm contradict each other")
        auto_arm = not args.no_auto_arm and not service
    duration = args.duration
    if duration == 0:
        duration = None
    elif duration is None and args.mode != "scenario":
        duration = None
    elif duration is None:
        duration = 60.0 if args.excitation else scen.duration
    if args.lockstep and duration is None:
        raise UsageError("--lockstep needs a finite --duration (or the scenario mode)")
    from tdfh_rt.sidecar.process import SocketPathError, default_socket
    try:
        sock = args.ctl_socket or default_socket(cfg.daemon.ctl_socket, create=True)
    except SocketPathError as e:
        raise UsageError(f"--ctl-socket: {e}") from None
    log_path = None
    if args.force and not args.log:
        raise UsageError("--force applies to --log FILE (auto-named logs never replace a file)")
    if not args.no_log:
        log_path = prepare_log(args.log, cfg, scen.name, args.controller, int(args.case),
                               force=args.force)
    from tdfh_rt.sidecar import telemetry as TM
    telemetry = TM.prepare(args, cfg)
    foxglove = prepare_foxglove(args.foxglove)
    return _run(args, cfg, scen, backend, auto_arm=auto_arm, service=service, duration=duration,
                socket_path=sock, stats_path=stats_path, log_path=log_path, telemetry=telemetry,
                foxglove=foxglove)


def prepare_foxglove(value):
    """``--foxglove [HOST:]PORT`` -> (host, port) or None; the SDK is looked up, not imported (the
    server runs in the sidecar, never in this process). Lifecycle side."""
    if value is None:
        return None
    from tdfh_rt.sidecar import foxglove as viz
    try:
        at = viz.parse_endpoint(value)
    except ValueError as e:
        raise UsageError(f"--foxglove: {e}") from None
    if not viz.sdk_available():
        raise UsageError(f"--foxglove needs the foxglove-sdk package: {viz.EXTRA_HINT}")
    return at


def prepare_log(path: str | None, cfg, scenario: str, controller: str, case: int, *,
                force: bool = False) -> Path:
    """Resolve and check the log path. An existing ``--log`` file is refused unless ``force``. The
    log folder is rotated once the run has started (``_run``), so a refused start deletes nothing
    either. Lifecycle side."""
    from tdfh_rt.sidecar.mcaplog import default_log_path
    if path:
        p = _writable_file(path, "--log")
        if p.suffix != ".mcap":
            raise UsageError(f"--log: '{path}' should end in .mcap")
        if os.path.lexists(p) and not force:
            raise UsageError(f"--log: '{path}' exists (the log of an earlier run); choose another "
                             "name, or add --force to overwrite it")
        return p
    d = _writable_dir(cfg.daemon.log_dir, "daemon.log_dir")
    return default_log_path(str(d), scenario, controller, case)


def _run(args, cfg, scen, backend, *, auto_arm, service, duration, socket_path, stats_path,
         log_path=None, telemetry=None, foxglove=None) -> int:
    from tdfh_rt.ipc import record as R
    from tdfh_rt.rt import rtsetup
    from tdfh_rt.rt import sdnotify
    from tdfh_rt.control.actuation import servo_from_config
    from tdfh_rt.backends.base import BackendError
    from tdfh_rt.controllers import make_controller
    from tdfh_rt.control.disturbance import phi_case
    from tdfh_rt.rt.loop import Loop, StopFlag
    from tdfh_rt.sidecar.process import Sidecar, SidecarError
    from tdfh_rt.rt.supervisor import SidecarWatch, supervisor_from_config
    from tdfh_rt.rt.timing import RealClock, SimClock

    controller = make_controller(args.controller, cfg)
    refused = False
    stop = StopFlag()
    ring = mailbox = sidecar = None
    loop = None
    summary = None
    out_err = ""
    try:
        try:
            backend.open()
        except BackendError as e:
            raise UsageError(f"--backend: {e}") from None
        stale = R.clean_stale_blocks()      # left by a daemon killed with its whole group
        if stale and not args.json:
            print(f"run: removed {len(stale)} stale shared-memory block(s) of dead daemons: "
                  f"{', '.join(stale)}", file=sys.stderr)
        ring = R.RecordRing.create()
        mailbox = R.Mailbox.create()
        consumers = ["counting"]
        if not args.quiet and not args.json:
            consumers.append(("tdfh_rt.sidecar.consumers:StatusLine", {"period": cfg.daemon.status_period}))
        choices = None
        if telemetry is not None:
            from tdfh_rt.sidecar import telemetry as TM
            choices = TM.selectable(args, cfg, scen)
            consumers.append(TM.consumer_spec(cfg, telemetry, controller=controller, choices=choices,
                                              case=int(args.case)))
        if foxglove is not None:
            from tdfh_rt.sidecar import foxglove as viz
            from tdfh_rt.rt.supervisor import REASONS
            consumers.append(viz.consumer_spec(*foxglove, period=cfg.loop.period,
                                               reasons=REASONS))
        if log_path is not None:   # the last consumer built: a refused start creates no log
            consumers.append(logger_spec(log_path, cfg, scen, controller=args.controller,
                                         case=int(args.case), backend=backend.url, seed=args.seed,
                                         lockstep=args.lockstep, excitation=args.excitation,
                                         replace=bool(args.force), unique=not args.log))
        try:
            Path(socket_path).parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UsageError(f"--ctl-socket: cannot create the folder of '{socket_path}': {e.strerror}")
        sidecar = Sidecar(ring, mailbox, socket_path=socket_path, consumers=consumers,
                          cpus=None)
        try:
            sidecar.start()
        except SidecarError as e:
            raise UsageError(str(e) if str(e).startswith(("--mavlink", "--log", "--foxglove")) else
                             f"--ctl-socket: {e}") from None
        if log_path is not None and not args.log:
            # after the start succeeded (a refused start deletes nothing); the run's own log is kept
            from tdfh_rt.sidecar.mcaplog import rotate
            rotate(log_path.parent, cfg.daemon.log_keep_files - 1, cfg.daemon.log_max_mb,
                   protect=log_path)

        def on_signal(signum, frame):
            stop.set = True
            stop.why = signal.Signals(signum).name

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)

        if args.lockstep:
            clock = SimClock()
            rt_report = {"skipped": "lockstep"}
        else:
            rc = cfg.realtime
            off = args.no_realtime
            if off and rc.require_realtime:
                raise UsageError("--no-realtime: the config sets realtime.require_realtime = true")
            clock = RealClock(margin_ns=0 if off else int(rc.spin_margin_us * 1000))
            try:
                rt_report = rtsetup.apply_realtime(priority=rc.fifo_priority if rc.sched_fifo and not off
                                                   else None,
                                                   cpus=rc.cpus or None,
                                                   lock_memory=rc.lock_memory and not off,
                                                   require=rc.require_realtime)
            except rtsetup.RealtimeError as e:
                raise UsageError(f"realtime.require_realtime: {e}") from None
            if not args.json:
                for line in rtsetup.describe(rt_report):
                    print(f"realtime: {line}", file=sys.stderr)
        notifier = sdnotify.Notifier()
        refs = None
        if args.excitation:
            from tdfh_rt.control.reference import excitation
            refs = excitation(args.excitation, scen.theta0, scen.psi0, duration or 60.0)
        loop = Loop(cfg=cfg, scenario=scen, controller=controller, backend=backend,
                    supervisor=supervisor_from_config(cfg), servo=servo_from_config(cfg),
                    phi_of=phi_case(int(args.case)), clock=clock, ring=ring, record=R.TickRecord(),
                    mailbox=mailbox, notifier=notifier, duration=duration, mode=args.mode,
                    setpoint=tuple(args.setpoint) if args.setpoint else None, auto_arm=auto_arm,
                    service=service, stop=stop, references=refs, case=int(args.case),
                    choices=choices,
                    watch=SidecarWatch(sidecar.pid, ring, stall_ms=cfg.safety.sidecar_stall_ms))
        notifier.ready(f"{backend.url} {args.controller} case {args.case}")
        if not args.json:
            arm_note = ("arming now" if auto_arm else f"waiting for 'tdfh-rt ctl --socket {socket_path} arm'")
            print(f"run: {backend.url}  {scen.name} case {args.case}  {args.controller}  "
                  f"{'lockstep' if args.lockstep else 'real time'}  ({arm_note})", file=sys.stderr)
        import time
        t_start = time.perf_counter()
        started_unix = time.time()     # the first tick's wall clock: benchmarks time start-up to it
        summary = loop.run()
        summary["loop_started_unix"] = started_unix
        summary["wall_seconds"] = time.perf_counter() - t_start
        summary["loop"]["realtime"] = rt_report
        notifier.stopping()
    except UsageError:
        refused = True
        raise
    except Exception as e:  # an unexpected failure after the backend opened: zero command, then report
        out_err = f"{type(e).__name__}: {e}"
        if os.environ.get("TDFH_DEBUG"):
            import traceback
            traceback.print_exc()
    finally:
        if loop is not None:
            loop._send_zero()
        else:
            _zero(backend)
        try:
            backend.close()
        except Exception:
            pass
        rtsetup.restore() if not args.lockstep else None
        side = {}
        lost = loop.sidecar_lost if loop is not None else ""
        counts = (ring.written, ring.read, ring.dropped) if ring is not None else (None, None, None)
        if sidecar is not None:
            try:
                side = sidecar.kill(lost) if lost else sidecar.stop(timeout=120.0)
            except Exception as e:  # the run's own figures still get printed
                side = {"error": str(e)}
            if refused:   # a refused start: remove the log this run created, if no tick is in it
                _remove_log(side, log_path)
            if lost:
                remove_stale_socket(socket_path)
        for obj in (mailbox, ring):
            if obj is not None:
                try:
                    obj.close()
                    obj.unlink()
                except Exception:
                    pass
    if summary is None:
        print(f"error: the run failed: {out_err} (the zero command was sent)", file=sys.stderr)
        return 1
    summary["records"] = {"written": side.get("written"), "received": side.get("received"),
                          "dropped": side.get("dropped"),
                          "gaps": (side.get("consumers") or {}).get("counting", {}).get("gaps")}
    t_end = round(summary["ticks"] * cfg.loop.period, 6)
    if lost:
        # the sidecar took its counters with it: the ring's own counters say what reached it
        written, popped, dropped = counts
        summary["records"] = {"written": written, "received": popped, "dropped": dropped,
                              "lost": None if written is None else written - popped, "gaps": None}
        summary["sidecar"] = {"lost": lost, "detected_ns": loop.sidecar_lost_ns,
                              "zero_command_ns": loop.sidecar_zero_ns}
        failsafe_t = [e["t"] for e in summary["events"] if e["kind"] in ("failsafe", "sidecar")]
        t_end = failsafe_t[-1] if failsafe_t else t_end
    log = (side.get("consumers") or {}).get("mcap")
    if log_path is not None:
        if lost:
            log = {"path": str(log_path), "stopped": f"sidecar lost ({lost}): the file is unfinished; "
                   f"read it with: tdfh-rt log recover {log_path} FIXED.mcap"}
        summary["log"] = dict(log) if log else {"path": str(log_path), "stopped": "not written"}
        err = summary["log"].get("error") or summary["log"].get("stopped")
        if err:
            summary["log"]["stopped"] = err
            t_fail = summary["log"].get("stopped_t")    # the time of the write that failed
            summary["events"].append({"t": t_end if t_fail is None else t_fail, "t_scenario": None,
                                      "kind": "log", "detail": err})
    summary["scenario"] = loop.scenario.name if loop is not None else scen.name
    summary["case"] = loop.case if loop is not None else int(args.case)
    if (side.get("consumers") or {}).get("mavlink") is not None:
        summary["telemetry"] = side["consumers"]["mavlink"]
    if (side.get("consumers") or {}).get("foxglove") is not None:
        summary["foxglove"] = side["consumers"]["foxglove"]
    summary["controller"] = args.controller
    summary["backend"] = backend.url
    try:
        summary["backend_health"] = backend.health()
    except Exception as e:
        summary["backend_health"] = {"error": str(e)}
    summary["lockstep"] = bool(args.lockstep)
    if stats_path is not None:
        _write_json(stats_path, summary["loop"])
    if args.json:
        json.dump(summary, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(format_summary(summary), file=sys.stderr)
    return EXIT_FAILSAFE if summary["final_state"] == "FAILSAFE" else EXIT_OK


def _remove_log(side: dict, log_path) -> None:
    """Remove the log file the sidecar wrote for a run refused before its first tick."""
    log = (side.get("consumers") or {}).get("mcap") or {}
    path = log.get("path")
    if log_path is None or not path or log.get("messages"):
        return
    try:
        os.unlink(path)
    except OSError:
        pass


def remove_stale_socket(path: str) -> None:
    """Remove the control socket a lost sidecar left behind, if nobody answers on it. Lifecycle side."""
    from tdfh_rt.sidecar.process import SidecarError, clear_stale_socket
    try:
        clear_stale_socket(path)
    except (SidecarError, OSError):
        pass


def _zero(backend) -> None:
    from tdfh_rt.backends.base import Command
    try:
        backend.write(Command())
    except Exception:
        pass


def _write_json(path, obj) -> None:
    from tdfh_rt.fileio import write_atomic
    write_atomic(path, json.dumps(obj, indent=1, allow_nan=False))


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
             f"{s['records']['dropped']}"]
    for key in ("wake_lateness_us", "compute_us", "completion_us", "sample_age_us"):
        v = lp[key]
        lines.append(f"{key:<17} p50 {v['p50']:8.1f}  p99 {v['p99']:8.1f}  p99.9 {v['p999']:8.1f}  "
                     f"max {v['max']:8.1f}")
    if lp.get("paced_by") == "device":
        lines.append(f"  (device-paced: wake lateness is frame arrival -> loop wake; "
                     f"{lp.get('frame_timeouts', 0)} wait(s) ended without a frame and are counted "
                     "apart, in missed > 1 ms)")
    for e in s["events"]:
        if e["kind"] in ("failsafe", "log"):
            lines.append(f"{e['kind']} {event_when(e)}: {e['detail']}")
    if s.get("log"):
        lg = s["log"]
        lines.append(f"log {lg.get('path')}: " + (lg["stopped"] if lg.get("stopped") else
                     f"{lg.get('messages')} ticks, {lg.get('bytes', 0) / 1e6:.1f} MB"))
    return "\n".join(lines)
