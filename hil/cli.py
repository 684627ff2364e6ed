"""``python -m hil serial|can`` (also ``tdfh-rt hil serial|can``, registered through the
``tdfh_rt.commands`` entry point): run the HIL emulator on a pty or a CAN bus. The pty path goes to
stderr, a JSON summary to stdout (or ``--summary-json FILE``) at exit; bad input exits 2 with one
message. Examples and options: docs/hil.md."""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import signal
import sys
import threading
import time

from firmware_bridge import codec
from hil.faults import FaultSpecError, load_schedule, parse_flag
from tdfh_rt.cli import main as tdfh_cli
from tdfh_rt.cli.parser import Parser, run_parser
from tdfh_rt.errors import EXIT_USAGE, UsageError
from tdfh_rt.fileio import previous_note, writable_file, write_output

#: s an emulator with --exit-when-host-leaves waits for a host's loop before it exits (code 1)
HOST_WAIT_DEFAULT = 60.0


def add_arguments(p: argparse.ArgumentParser, transport: str) -> None:
    if transport == "serial":
        p.add_argument("--link", required=True, metavar="PATH",
                       help="create a pty and put a symlink to it here (the daemon opens PATH)")
    else:
        p.add_argument("--interface", default="virtual", metavar="NAME",
                       help="python-can interface: virtual (default: the daemon runs in this process) "
                            "or socketcan")
        p.add_argument("--channel", default="tdfh0", metavar="NAME", help="bus channel (default tdfh0)")
        p.add_argument("daemon_args", nargs=argparse.REMAINDER, metavar="-- RUN-ARGS",
                       help="virtual: arguments of 'tdfh-rt run' for the daemon run in this process")
    if transport == "serial":
        p.add_argument("--mcu", default="sitl", metavar="sitl|core",
                       help="the MCU: sitl (the compiled firmware, main.c on the host board, built on "
                            "demand with gcc and make; default; docs/hil.md) or core (the firmware's "
                            "C core in this process through ctypes, firmware_bridge/firmware/build/"
                            "libtdfh_mcu.so, built on demand; the MCU of hil can too)")
        p.add_argument("--firmware", metavar="PATH", help="--mcu sitl: this binary (default: "
                       "firmware_bridge/firmware/build/tdfh-sitl, built when missing or out of date)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--config", metavar="FILE", help="config TOML: plant, encoder, servo (as the daemon's)")
    p.add_argument("--scenario", default="paper", metavar="NAME|FILE", help="initial state (default paper)")
    p.add_argument("--seed", type=int, default=0, help="noise and fault seed")
    g = p.add_argument_group("the MCU")
    g.add_argument("--watchdog-ms", type=int, default=50, help="command watchdog (default 50)")
    g.add_argument("--enc-stuck-ms", type=int, default=500,
                   help="encoder-stuck detector while the rotors are driven, 0 = off (default 500)")
    g.add_argument("--counts-per-rev", type=int, default=None, metavar="N",
                   help="encoder resolution the MCU has and reports (default: the config's)")
    g.add_argument("--protocol-version", type=int, default=None, metavar="N",
                   help="protocol version the MCU reports at HELLO (default: the current one)")
    g.add_argument("--t0-us", type=int, default=0, metavar="US", help="MCU clock at start (wraps at 2^32)")
    g.add_argument("--seq0", type=int, default=0, help="first sequence number (wraps at 2^16)")
    g.add_argument("--drift-ppm", type=float, default=0.0, metavar="PPM",
                   help="the MCU's tick clock runs at (1 + PPM 1e-6) of the host's (-10000 to 10000)")
    g = p.add_argument_group("the plant's imperfections")
    g.add_argument("--noise-counts", type=float, default=1.0, help="encoder noise, counts RMS (default 1)")
    g.add_argument("--rotor-lag", type=float, default=0.05, help="s, rotor thrust lag (default 0.05)")
    g.add_argument("--esc-hz", type=float, default=50.0, help="ESC and servo input sampling (default 50)")
    g.add_argument("--servo-slew", type=float, default=5.0, help="rad/s, 0 = instant (default 5)")
    g.add_argument("--transport-delay-ms", type=int, default=0, metavar="MS",
                   help="extra ms before the host's bytes reach the MCU (the loop adds one tick by "
                        "itself)")
    g = p.add_argument_group("faults")
    g.add_argument("--drop", type=float, default=0.0, metavar="P", help="frame loss probability")
    g.add_argument("--bitflip", type=float, default=0.0, metavar="P", help="probability of one bit "
                   "flip per frame")
    g.add_argument("--garbage", type=float, default=0.0, metavar="RATE",
                   help="bursts of 1-16 garbage bytes per second")
    g.add_argument("--fault", action="append", default=[], metavar="KIND@T[:ARG]",
                   help="timed fault: stall@T:MS, disconnect@T:MS, freeze@T[:MS], garbage@T:N, "
                        "envelope@T[:MS], servo-stuck@T[:MS], estop@T[:MS], enc-fault@T[:MS], "
                        "drop@T:P, bitflip@T:P, reset@T, reset-zero@T, reset-silent@T")
    g.add_argument("--schedule", metavar="FILE", help="timed faults from a TOML file ([[fault]])")
    g.add_argument("--fault-clock", choices=("arm", "start"), default="arm",
                   help="T counts from the first armed command (default) or from the start")
    p.add_argument("--nice", type=int, default=-10, help="CFS nice value of the emulator's thread where "
                   "permitted (default -10; never a real-time policy)")
    p.add_argument("--exit-when-host-leaves", nargs="?", type=float, const=2.0, default=None,
                   metavar="S", help="exit once the host (the daemon) has run its loop (200 commands) "
                   "and then sent none for S seconds (default 2), as when it exits")
    p.add_argument("--wait-for-host", type=float, default=None, metavar="S",
                   help="exit (code 1) if no host has run its loop within S seconds of the start "
                   f"(default with --exit-when-host-leaves: {HOST_WAIT_DEFAULT:g}; else no limit)")
    p.add_argument("--summary-json", metavar="FILE", help="write the full JSON summary here instead of "
                   "stdout (on a terminal, stdout gets a short summary; piped, the full JSON)")


def register(sub) -> None:
    """``tdfh-rt hil ...`` (the ``tdfh_rt.commands`` entry point of pyproject.toml)."""
    h = sub.add_parser("hil", help="the hardware-in-the-loop emulator (serial pty or CAN)")
    _add_transports(h.add_subparsers(dest="hil_cmd", metavar="serial|can"))
    h.set_defaults(func=_missing)


def _add_transports(sub) -> None:
    """``serial`` and ``can``, for ``tdfh-rt hil`` and ``python -m hil`` alike."""
    for name, helptext in (("serial", "impersonate the MCU on a pty"),
                           ("can", "impersonate the MCU on a CAN bus")):
        p = sub.add_parser(name, help=helptext)
        add_arguments(p, name)
        p.set_defaults(func=cmd_hil, transport=name)


def _missing(args):
    raise UsageError("hil: give a transport (serial --link PATH, or can)")


def _check(args):
    for name in ("drop", "bitflip"):
        v = getattr(args, name)
        if not 0.0 <= v <= 1.0:
            raise UsageError(f"--{name}: {v} (allowed: a probability, 0 to 1)")
    if not 0.0 <= args.garbage <= 1000.0:
        raise UsageError(f"--garbage: {args.garbage} (allowed: 0 to 1000 bursts per second)")
    if args.duration is not None and not 0 < args.duration <= 1e7:
        raise UsageError(f"--duration: {args.duration} (allowed: 0 < S <= 1e7)")
    if not 1 <= args.watchdog_ms <= 255:
        raise UsageError(f"--watchdog-ms: {args.watchdog_ms} (allowed: 1-255)")
    if not 0 <= args.enc_stuck_ms <= 60000:
        raise UsageError(f"--enc-stuck-ms: {args.enc_stuck_ms} (allowed: 0-60000)")
    if args.counts_per_rev is not None and not 16 <= args.counts_per_rev < 1 << 24:
        raise UsageError(f"--counts-per-rev: {args.counts_per_rev} (allowed: 16 to 16777215)")
    if args.protocol_version is not None and not 0 <= args.protocol_version <= 255:
        raise UsageError(f"--protocol-version: {args.protocol_version} (allowed: 0-255)")
    if not 0 < args.esc_hz <= 1000 or args.servo_slew < 0 or args.rotor_lag < 0 or args.noise_counts < 0:
        raise UsageError("--esc-hz (0 < HZ <= 1000), --servo-slew, --rotor-lag and --noise-counts "
                         "(>= 0) are out of range")
    if args.exit_when_host_leaves is not None and not 0 < args.exit_when_host_leaves <= 3600:
        raise UsageError(f"--exit-when-host-leaves: {args.exit_when_host_leaves} (allowed: 0 < S <= 3600)")
    if args.wait_for_host is not None and not 0 < args.wait_for_host <= 86400:
        raise UsageError(f"--wait-for-host: {args.wait_for_host} (allowed: 0 < S <= 86400)")
    if args.wait_for_host is not None and args.transport == "can" and args.interface == "virtual":
        raise UsageError("--wait-for-host: the one-process CAN flight starts its own daemon; leave it out")
    if not -20 <= args.nice <= 19:
        raise UsageError(f"--nice: {args.nice} (allowed: -20 to 19)")
    if not 0 <= args.transport_delay_ms <= 1000 or args.seed < 0:
        raise UsageError("--transport-delay-ms (0-1000) or --seed (>= 0) out of range")
    if not -10000.0 <= args.drift_ppm <= 10000.0:
        raise UsageError(f"--drift-ppm: {args.drift_ppm} (allowed: -10000 to 10000)")
    mcu = getattr(args, "mcu", "core")
    if mcu == "python":
        raise UsageError("--mcu python: the Python twin of the MCU's rules is gone; --mcu core runs "
                         "the firmware's own C core in this process (libtdfh_mcu.so through ctypes), "
                         "--mcu sitl the whole firmware (docs/hil.md)")
    if mcu not in ("sitl", "core"):
        raise UsageError(f"--mcu: '{mcu}' (allowed: sitl, core)")
    if mcu != "sitl" and getattr(args, "firmware", None):
        raise UsageError("--firmware: only with --mcu sitl")
    try:
        faults = [parse_flag(s) for s in args.fault]
        if args.schedule:
            faults += load_schedule(args.schedule)
    except FaultSpecError as e:
        raise UsageError(str(e)) from None
    return faults


def build(args, faults):
    from hil.emulator import CanEmulator, SerialEmulator   # lazy: numpy kept off tdfh-rt --help
    from hil.fwbuild import FirmwareBuildError            # lazy: with the emulator it serves
    from tdfh_rt import config                             # lazy: pydantic kept off tdfh-rt --help
    cfg, scen = config.load(args.config, args.scenario)
    kw = dict(seed=args.seed, wd_ms=args.watchdog_ms, enc_stuck_ms=args.enc_stuck_ms,
              pitch_cpr=args.counts_per_rev, yaw_cpr=args.counts_per_rev,
              proto=codec.PROTOCOL_VERSION if args.protocol_version is None else args.protocol_version,
              rotor_lag=args.rotor_lag, esc_hz=args.esc_hz, servo_slew=args.servo_slew,
              noise_counts=args.noise_counts, transport_delay_ms=args.transport_delay_ms,
              t0_us=args.t0_us, seq0=args.seq0, drift_ppm=args.drift_ppm, drop=args.drop,
              bitflip=args.bitflip, garbage_rate=args.garbage, faults=faults,
              fault_clock=args.fault_clock, nice=args.nice)
    if args.transport == "serial":
        link = args.link
        parent = os.path.dirname(os.path.abspath(link))
        if os.path.exists(parent) and not os.path.isdir(parent):
            raise UsageError(f"--link: '{parent}' exists and is not a folder")
        try:
            os.makedirs(parent, exist_ok=True)
        except OSError as e:
            raise UsageError(f"--link: cannot create folder '{parent}': {e.strerror}") from None
        if os.path.exists(link) and not os.path.islink(link):
            raise UsageError(f"--link: '{link}' exists and is not a symlink (it is never overwritten)")
        claim_link(link)
        if args.mcu == "sitl":
            return cfg, _sitl(args, cfg, link, scen, kw)
        try:
            return cfg, SerialEmulator(cfg, scen, link, **kw)
        except FirmwareBuildError as e:
            raise UsageError(str(e)) from None
        except OSError as e:
            raise UsageError(f"--link: cannot create '{link}': {e.strerror}") from None
    try:
        import can   # lazy: python-can, an optional bus library, only for the can transport
    except ImportError:
        raise UsageError("hil can: python-can is not installed (pip install python-can)") from None
    if args.interface not in can.VALID_INTERFACES:
        raise UsageError(f"--interface: unknown python-can interface '{args.interface}' "
                         "(e.g. virtual, socketcan)")
    try:
        return cfg, CanEmulator(cfg, scen, args.interface, args.channel,
                                bitrate=cfg.bridge.can_bitrate, **kw)
    except FirmwareBuildError as e:
        raise UsageError(str(e)) from None
    except (OSError, can.CanError, ValueError) as e:
        raise UsageError(f"hil can: cannot open {args.interface}/{args.channel}: {e}") from None


#: the lock files this process holds (one per --link), kept open until it exits
_CLAIMS: list[int] = []


def claim_link(link: str) -> None:
    """Hold ``.NAME.lock`` beside the link (``flock``) for the life of this process, so that a second
    emulator on the same --link is refused (exit 2) instead of taking the link over, and removing it
    when it exits, from under the first one's daemon. The kernel releases the lock when the process
    ends, however it ends; the file stays, empty of meaning (a later emulator takes it)."""
    path = os.path.join(os.path.dirname(os.path.abspath(link)), f".{os.path.basename(link)}.lock")
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise UsageError(f"--link: cannot create the lock file '{path}': {e.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.read(fd, 32).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise UsageError(f"--link: '{link}' is served by another emulator (pid {owner}); stop it "
                             "first, or give this one another --link") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino   # not a file unlinked meanwhile
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _CLAIMS.append(fd)


def _sitl(args, cfg, link, scen, kw):
    """The SITL emulator: the binary (built on demand), one counts-per-revolution for both axes."""
    from hil.sitl import SitlEmulator, SitlError, ensure_binary   # lazy: numpy kept off --help
    enc = cfg.encoder
    if args.counts_per_rev is None and enc.pitch.counts_per_rev != enc.yaw.counts_per_rev:
        raise UsageError("--mcu sitl: the firmware has one counts-per-revolution for both encoders, the "
                         f"config has {enc.pitch.counts_per_rev} and {enc.yaw.counts_per_rev} "
                         "(give --counts-per-rev N)")
    log = lambda msg: print(f"hil: {msg}", file=sys.stderr, flush=True)  # noqa: E731
    try:
        binary = ensure_binary(args.firmware, log=log)
        return SitlEmulator(cfg, scen, link, binary=binary, **kw)
    except SitlError as e:
        raise UsageError(str(e)) from None
    except OSError as e:
        raise UsageError(f"--link: cannot create '{link}': {e.strerror}") from None


def short_summary(s: dict) -> str:
    """A few lines for a terminal: how the run ended, traffic, watchdog trips, faults, final state."""
    lines = [f"hil: ended ({s.get('ended')}) after {s['duration_s']:.3f} s: {s['frames_sent']} frames "
             f"sent, {s['frames_dropped']} dropped; {s['commands_seen']} commands, "
             f"{s['commands_armed']} armed, {s['commands_refused']} refused; "
             f"{s['watchdog_trips']} watchdog trip(s); {s['late_ticks']} late tick(s)"]
    for f in s["faults"]:
        when = ("not injected" if f.get("injected_s") is None else
                f"at scenario t {f['scenario_s']:.3f} s (emulator clock {f['injected_s']:.3f} s)"
                if f.get("scenario_s") is not None else f"at emulator clock {f['injected_s']:.3f} s")
        rest = ", ".join(f"{k} {v}" for k, v in f.items() if v is not None and k not in
                         ("kind", "at", "injected_s", "scenario_s") and not isinstance(v, (dict, list)))
        lines.append(f"hil: fault {f['kind']}@{f['at']:g} {when}" + (f": {rest}" if rest else ""))
    m = s["mcu"]["outputs"]
    lines.append(f"hil: MCU implementation: {s['mcu_implementation']}")
    lines.append(f"hil: MCU armed {s['mcu']['armed']}, outputs main {m['mr_us']} us, tail {m['tr_us']} "
                 f"us, servo {m['servo_us']} us; plant theta {s['plant']['theta']} psi "
                 f"{s['plant']['psi']} rad (full JSON: --summary-json FILE, or pipe stdout)")
    return "\n".join(lines)


def _host_wait(args) -> float | None:
    """--wait-for-host, or its default beside --exit-when-host-leaves (an emulator started in the
    background for a daemon that never came, a refused start say, does not run on forever)."""
    if args.wait_for_host is not None:
        return args.wait_for_host
    return HOST_WAIT_DEFAULT if args.exit_when_host_leaves is not None else None


def _emit(args, summary: dict) -> None:
    text = json.dumps(summary, allow_nan=False, default=str)
    if args.summary_json:
        bak = write_output(args.summary_json, text + "\n")
        if bak:
            print(f"hil: wrote {args.summary_json}{previous_note([bak])}", file=sys.stderr, flush=True)
    elif sys.stdout.isatty():
        sys.stdout.write(short_summary(summary) + "\n")
        sys.stdout.flush()
    else:
        sys.stdout.write(text + "\n")
        sys.stdout.flush()


def cmd_hil(args) -> int:
    faults = _check(args)
    rest = list(getattr(args, "daemon_args", None) or [])
    if rest and rest[0] == "--":
        rest = rest[1:]
    in_process = args.transport == "can" and args.interface == "virtual"
    if args.transport == "can" and not in_process and rest:
        raise UsageError("hil can: daemon arguments are for --interface virtual only (across "
                         "processes, start the daemon yourself with --backend can://socketcan/CHANNEL)")
    if in_process and not rest:
        raise UsageError("hil can --interface virtual: the virtual bus reaches only this process, so "
                         "give the daemon's arguments after --, e.g. python -m hil can -- --case 3 "
                         "--duration 20 --arm")
    if in_process and any(a == "--backend" or a.startswith("--backend=") for a in rest):
        raise UsageError("hil can: the daemon's --backend is can://virtual/CHANNEL here; leave it out")
    if in_process:     # the daemon's flags, before the emulator starts (their values: at its start)
        try:
            tdfh_cli.build_parser("run").parse_args(["run", *rest])
        except UsageError as e:
            raise UsageError(f"hil can: the daemon's arguments (after --): {e}") from None
    if args.summary_json:
        writable_file(args.summary_json, "--summary-json")
    cfg, emu = build(args, faults)
    if not in_process:
        def on_signal(signum, frame):
            emu.stop_requested = True
        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        try:
            summary = emu.run(args.duration, host_gone_s=args.exit_when_host_leaves,
                              host_wait_s=_host_wait(args))
        finally:
            emu.close()
        _emit(args, summary)
        return 1 if summary.get("ended") == "no host" else 0
    # one process: the emulator in a thread (SCHED_OTHER, sleeping), the daemon's loop in this one
    box = {}
    t = threading.Thread(target=lambda: box.setdefault("summary", emu.run(args.duration)),
                         name="hil-emulator", daemon=True)
    t.start()
    try:
        rc = tdfh_cli.main(["run", "--backend", f"can://virtual/{args.channel}", *rest])
    finally:
        time.sleep(0.2)       # the daemon's last zero commands reach the emulator
        emu.stop_requested = True
        t.join(timeout=10)
        emu.close()
    if rc != EXIT_USAGE:   # a refused start (bad input) leaves nothing behind: no summary
        _emit(args, box.get("summary") or emu.summary())
    return rc


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="python -m hil", description="HIL emulator of the tdfh bench MCU (docs/hil.md)")
    sub = p.add_subparsers(dest="hil_cmd", metavar="serial|can", parser_class=Parser)
    _add_transports(sub)
    return run_parser(p, argv)
