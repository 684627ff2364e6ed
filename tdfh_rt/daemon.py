"""The daemon that flies the bench: ``run(plan) -> summary`` builds and wires the parts around
``tdfh_rt.rt.loop`` (backend, record ring and mailbox, sidecar and its consumers, signals, real-time
setup, the Loop) in the start-up order of docs/daemon.md, and sends the zero command on every exit
path. It parses no arguments and prints nothing: ``tdfh_rt.cli.run`` builds the ``RunPlan`` and
formats the summary. Lifecycle side (the 1 kHz step is ``Loop.run``)."""

from __future__ import annotations

import os
import signal
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from tdfh_rt.backends.base import Command
from tdfh_rt.control.actuation import servo_from_config
from tdfh_rt.control.disturbance import phi_case
from tdfh_rt.control.reference import excitation as excitation_references
from tdfh_rt.controllers import loop_settings, make_controller
from tdfh_rt.errors import EXIT_INTERNAL, SetupError, TdfhError
from tdfh_rt import ipc
from tdfh_rt.rt import rtsetup, sdnotify
from tdfh_rt.rt.loop import Loop, StopFlag
from tdfh_rt.rt.supervisor import SidecarWatch, supervisor_from_config
from tdfh_rt.states import FAILSAFE_REASONS
from tdfh_rt.rt.timing import RealClock, SimClock
from tdfh_rt.sidecar import foxglove, telemetry
from tdfh_rt.sidecar.mcaplog import logger_spec, rotate
from tdfh_rt.sidecar.process import Sidecar, SidecarError, clear_stale_socket


class RunError(TdfhError):
    """The run failed after the backend opened, for a reason that is not bad input (the zero
    command was sent); exit 1."""

    exit_code = EXIT_INTERNAL


@dataclass
class RunPlan:
    """Everything ``run`` needs, checked and resolved by the command line: the validated config and
    scenario, a backend built but not opened, and the run's choices."""

    cfg: object
    scen: object
    backend: object
    controller: str
    case: int
    seed: int = 0
    mode: str = "scenario"
    setpoint: tuple | None = None
    excitation: str | None = None
    lockstep: bool = False
    duration: float | None = None          # ACTIVE time; None = until stopped
    auto_arm: bool = False
    service: bool = False                  # under systemd
    no_realtime: bool = False
    socket_path: str = ""
    log_path: Path | None = None           # None = no MCAP log
    log_named: bool = False                # --log FILE given (else auto-named, the folder rotated)
    log_replace: bool = False              # --force
    status_line: bool = True               # the sidecar's live status line on stderr
    telemetry: dict | None = None          # tdfh_rt.sidecar.telemetry.check_telemetry, or None
    choices: list | None = None            # what MAV_CMD_USER_1 may select (with telemetry)
    foxglove: tuple | None = None          # (host, port) or None
    say: Callable[[str], None] = lambda line: None   # the operator's notes (stale blocks, RT setup)
    #: a sidecar interpreter started early (``tdfh_rt.sidecar.process.launch``), or None: ``run``
    #: configures it, or ends it when the start is refused before the sidecar step
    sidecar_launch: object = None


@dataclass
class _Parts:
    """What ``run`` built, for the steps and the clean-up."""

    ring: object = None
    mailbox: object = None
    sidecar: object = None
    loop: object = None
    rt_report: dict | None = None
    tick: str = "python"      # lockstep: which tick ran the ACTIVE ticks (tdfh_rt.sim.burst)


def run(plan: RunPlan) -> dict:
    """Open the backend, start the sidecar, set up real time, run the loop; return the summary.

    A refused start raises a ``SetupError`` (the log this run created is removed if it has no
    tick); a failure after that raises ``RunError``. Every path sends the zero command. Lifecycle
    side."""
    parts = _Parts()
    controller = make_controller(plan.controller, plan.cfg)
    if plan.telemetry is not None:
        # a MAVLink PARAM_SET may change an FFC gain while DISARMED, and the redesign needs numpy,
        # which an FFC run with a cached design has not imported: it is imported now, before the
        # first tick, not in that tick (over 0.1 s; docs/daemon.md, "Start-up")
        import numpy  # noqa: F401  # lazy: only for the redesign of a PARAM_SET
    stop = StopFlag()
    refused = started = False
    summary = None
    failure = ""
    try:
        _open_backend(plan)
        _create_ipc(plan, parts)
        _start_sidecar(plan, parts, _consumers(plan, controller))
        _install_signals(stop)
        clock = _realtime_setup(plan, parts)
        notifier = sdnotify.Notifier()
        parts.loop = _build_loop(plan, parts, controller, clock, notifier, stop)
        notifier.ready(f"{plan.backend.url} {plan.controller} case {plan.case}")
        arm_note = ("arming now" if plan.auto_arm
                    else f"waiting for 'tdfh-rt ctl --socket {plan.socket_path} arm'")
        plan.say(f"run: {plan.backend.url}  {plan.scen.name} case {plan.case}  {plan.controller}  "
                 f"{'lockstep' if plan.lockstep else 'real time'}  ({arm_note})")
        t_start = time.perf_counter()
        started_unix = time.time()     # the first tick's wall clock: benchmarks time start-up to it
        started = True
        summary = parts.loop.run()
        summary["loop_started_unix"] = started_unix
        summary["wall_seconds"] = time.perf_counter() - t_start
        summary["loop"]["realtime"] = parts.rt_report
        notifier.stopping()
    except Exception as e:  # a refused start, or a failure after the backend opened: zero command
        if isinstance(e, SetupError) and not started:
            refused = True
            raise
        failure = f"{type(e).__name__}: {e}"
        if os.environ.get("TDFH_DEBUG"):
            traceback.print_exc()
    finally:
        side, counts = _shut_down(plan, parts, refused)
    if summary is None:
        raise RunError(f"the run failed: {failure} (the zero command was sent)")
    return _complete_summary(plan, parts, summary, side, counts)


# ---------------------------------------------------------------------------------- the steps

def _open_backend(plan: RunPlan) -> None:
    plan.backend.open()      # a BackendError is a SetupError about --backend


def _create_ipc(plan: RunPlan, parts: _Parts) -> None:
    stale = ipc.clean_stale_blocks()      # left by a daemon killed with its whole group
    if stale:
        plan.say(f"run: removed {len(stale)} stale shared-memory block(s) of dead daemons: "
                 f"{', '.join(stale)}")
    parts.ring = ipc.RecordRing.create()
    parts.mailbox = ipc.Mailbox.create()


def _consumers(plan: RunPlan, controller) -> list:
    """The sidecar's consumer specs, the MCAP logger last (a refused start creates no log)."""
    cfg = plan.cfg
    consumers = ["counting"]
    if plan.status_line:
        consumers.append(("tdfh_rt.sidecar.consumers:StatusLine", {"period": cfg.daemon.status_period}))
    if plan.telemetry is not None:
        consumers.append(telemetry.consumer_spec(cfg, plan.telemetry, controller=controller,
                                                 choices=plan.choices, case=plan.case, reasons=FAILSAFE_REASONS))
    if plan.foxglove is not None:
        consumers.append(foxglove.consumer_spec(*plan.foxglove, period=cfg.loop.period, reasons=FAILSAFE_REASONS))
    if plan.log_path is not None:
        consumers.append(logger_spec(plan.log_path, cfg, plan.scen, controller=plan.controller,
                                     case=plan.case, backend=plan.backend.url, seed=plan.seed,
                                     lockstep=plan.lockstep, reasons=FAILSAFE_REASONS,
                                     excitation=plan.excitation, replace=plan.log_replace,
                                     unique=not plan.log_named))
    return consumers


def _start_sidecar(plan: RunPlan, parts: _Parts, consumers: list) -> None:
    """Start the sidecar before any real-time setup (it inherits none); then rotate the log folder
    (after the start succeeded: a refused start deletes nothing; the run's own log is kept)."""
    if not Path(plan.socket_path).parent.is_dir():     # never created here (tdfh_rt.cli.run checks)
        raise SetupError(f"folder '{Path(plan.socket_path).parent}' does not exist",
                         where="--ctl-socket")
    parts.sidecar = Sidecar(parts.ring, parts.mailbox, socket_path=plan.socket_path,
                            consumers=consumers, cpus=None, launched=plan.sidecar_launch)
    parts.sidecar.start()
    if plan.log_path is not None and not plan.log_named:
        d = plan.cfg.daemon
        rotate(plan.log_path.parent, d.log_keep_files - 1, d.log_max_mb, protect=plan.log_path)


def _install_signals(stop) -> None:
    def on_signal(signum, frame):
        stop.set = True
        stop.why = signal.Signals(signum).name

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)


def _realtime_setup(plan: RunPlan, parts: _Parts):
    """The clock of the loop, after the real-time setup of this process (none in lockstep)."""
    if plan.lockstep:
        parts.rt_report = {"skipped": "lockstep"}
        return SimClock()
    rc = plan.cfg.realtime
    off = plan.no_realtime
    if off and rc.require_realtime:
        raise SetupError("the config sets realtime.require_realtime = true", where="--no-realtime")
    clock = RealClock(margin_ns=0 if off else int(rc.spin_margin_us * 1000))
    parts.rt_report = rtsetup.apply_realtime(priority=rc.fifo_priority if rc.sched_fifo and not off else None,
                                             cpus=rc.cpus or None, lock_memory=rc.lock_memory and not off,
                                             require=rc.require_realtime)
    for line in rtsetup.describe(parts.rt_report):
        plan.say(f"realtime: {line}")
    return clock


def _build_loop(plan: RunPlan, parts: _Parts, controller, clock, notifier, stop) -> Loop:
    cfg = plan.cfg
    refs = None
    if plan.excitation:
        refs = excitation_references(plan.excitation, plan.scen.theta0, plan.scen.psi0,
                                     plan.duration or 60.0)
    loop = Loop(settings=loop_settings(cfg), scenario=plan.scen, controller=controller, backend=plan.backend,
                supervisor=supervisor_from_config(cfg), servo=servo_from_config(cfg),
                phi_of=phi_case(plan.case), clock=clock, ring=parts.ring, record=ipc.TickRecord(),
                mailbox=parts.mailbox, notifier=notifier, duration=plan.duration, mode=plan.mode,
                setpoint=tuple(plan.setpoint) if plan.setpoint else None, auto_arm=plan.auto_arm,
                service=plan.service, stop=stop, references=refs, case=plan.case,
                choices=plan.choices,
                watch=SidecarWatch(parts.sidecar.pid, parts.ring, stall_ms=cfg.safety.sidecar_stall_ms))
    if plan.lockstep:
        from tdfh_rt.sim import burst  # lazy: lockstep's C tick; a real-time run never loads it
        loop.burst, parts.tick = burst.for_loop(loop)
    return loop


def _shut_down(plan: RunPlan, parts: _Parts, refused: bool) -> tuple[dict, tuple]:
    """Zero command, close the backend, undo the RT setup, stop the sidecar, free the shared memory.
    Returns the sidecar's figures and the ring's counters."""
    loop, ring, sidecar = parts.loop, parts.ring, parts.sidecar
    if loop is not None:
        loop.send_zero()
    else:
        _zero(plan.backend)
    if plan.sidecar_launch is not None:
        plan.sidecar_launch.discard()     # not taken (refused before the sidecar step): end it
    try:
        plan.backend.close()
    except Exception:
        pass
    if not plan.lockstep:
        rtsetup.restore()
    side = {}
    lost = loop.sidecar_lost if loop is not None else ""
    counts = (ring.written, ring.read, ring.dropped) if ring is not None else (None, None, None)
    if sidecar is not None:
        try:
            side = sidecar.kill(lost) if lost else sidecar.stop(timeout=120.0)
        except Exception as e:  # the run's own figures still get reported
            side = {"error": str(e)}
        if refused:   # a refused start: remove the log this run created, if no tick is in it
            _remove_log(side, plan.log_path)
        if lost:
            remove_stale_socket(plan.socket_path)
    for obj in (parts.mailbox, ring):
        if obj is not None:
            for step in (obj.close, obj.unlink):   # a failed close still unlinks the block
                try:
                    step()
                except Exception:
                    pass
    return side, counts


def _complete_summary(plan: RunPlan, parts: _Parts, summary: dict, side: dict, counts: tuple) -> dict:
    """The loop's summary plus what the sidecar, the log and the backend report."""
    loop = parts.loop
    lost = loop.sidecar_lost
    consumers = side.get("consumers") or {}
    summary["records"] = {"written": side.get("written"), "received": side.get("received"),
                          "dropped": side.get("dropped"),
                          "gaps": consumers.get("counting", {}).get("gaps")}
    t_end = round(summary["ticks"] * plan.cfg.loop.period, 6)
    if lost:
        # the sidecar took its counters with it: the ring's own counters say what reached it
        written, popped, dropped = counts
        summary["records"] = {"written": written, "received": popped, "dropped": dropped,
                              "lost": None if written is None else written - popped, "gaps": None}
        summary["sidecar"] = {"lost": lost, "detected_ns": loop.sidecar_lost_ns,
                              "zero_command_ns": loop.sidecar_zero_ns}
        failsafe_t = [e["t"] for e in summary["events"] if e["kind"] in ("failsafe", "sidecar")]
        t_end = failsafe_t[-1] if failsafe_t else t_end
    log = consumers.get("mcap")
    log_path = plan.log_path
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
    summary["scenario"] = loop.scenario.name
    summary["case"] = loop.case
    if consumers.get("mavlink") is not None:
        summary["telemetry"] = consumers["mavlink"]
    if consumers.get("foxglove") is not None:
        summary["foxglove"] = consumers["foxglove"]
    summary["controller"] = plan.controller
    summary["backend"] = plan.backend.url
    try:
        summary["backend_health"] = plan.backend.health()
    except Exception as e:
        summary["backend_health"] = {"error": str(e)}
    summary["lockstep"] = bool(plan.lockstep)
    if plan.lockstep:
        b = parts.loop.burst if parts.loop is not None else None
        summary["tick"] = {"kernel": parts.tick, "compiled_ticks": b.ticks if b is not None else 0}
    return summary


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
    try:
        clear_stale_socket(path)
    except (SidecarError, OSError):
        pass


def _zero(backend) -> None:
    try:
        backend.write(Command())
    except Exception:
        pass
