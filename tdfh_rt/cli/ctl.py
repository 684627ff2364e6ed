"""``tdfh-rt ctl arm|disarm|stop|status|mode ...``: one request to a running daemon over its control
socket (one JSON object per line each way, ``tdfh_rt.sidecar.process``), at ``--socket`` or the one
default rule ``default_socket``; it waits ``--timeout`` for a daemon that is starting, and answers at
once when no ``tdfh-rt run`` is running. Exit codes: 0
accepted, 4 refused by the daemon (the reason on stderr), 2 bad input or no daemon (docs/daemon.md)."""

from __future__ import annotations

import json
import math
import os
import socket
import stat
import sys
import time

from tdfh_rt.errors import EXIT_OK, EXIT_REFUSED, SetupError, UsageError
from tdfh_rt.sidecar.process import ENV_SOCKET, SOCKET_RULE, SocketPathError, default_socket

ACTIONS = ("arm", "disarm", "stop", "status", "mode")
#: default --timeout: how long ctl waits for a daemon that is starting (a ``tdfh-rt run`` process
#: whose socket does not exist yet), so that ``tdfh-rt run ... & tdfh-rt ctl arm`` works on a
#: loaded machine, and for a reply
TIMEOUT_S = 15.0
MODES = ("scenario", "hold", "setpoint")


class CtlError(SetupError):
    """No daemon answers at the socket, or it answered something that is not a reply (exit 2)."""


def request(path: str, obj: dict, timeout: float = 5.0, wait_start: float = 0.0) -> dict:
    """Send one request object and return the reply object. Raises CtlError.

    ``wait_start``: while the socket does not exist and a ``tdfh-rt run`` process is there (a
    daemon starting: ``daemon_starting``), retry for this long; with none running, fail at once."""
    give_up = time.monotonic() + wait_start
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    starting = None
    try:
        try:
            while True:
                try:
                    s.connect(path)
                    break
                except FileNotFoundError:
                    if time.monotonic() >= give_up or not (starting := daemon_starting(path)):
                        raise
                    time.sleep(0.05)
        except FileNotFoundError:
            why = ("no tdfh-rt run that would serve it is running" if starting is False else
                   f"a tdfh-rt run did not create it within {wait_start:g} s")
            raise CtlError(f"no daemon at '{path}': the socket does not exist and {why} "
                           f"(see --socket or ${ENV_SOCKET})") from None
        except ConnectionRefusedError:
            kind = _not_a_socket(path)
            if kind:
                raise CtlError(f"no daemon at '{path}': it exists and is not a socket ({kind}; "
                               f"see --socket or ${ENV_SOCKET})") from None
            raise CtlError(f"no daemon at '{path}': connection refused (a stale socket?)") from None
        except PermissionError:
            raise CtlError(f"cannot connect to '{path}': permission denied "
                           "(the socket is 0660: run as its owner or group)") from None
        except TimeoutError:
            raise CtlError(f"no answer from the daemon at '{path}' within {timeout:g} s") from None
        except OSError as e:
            raise CtlError(f"cannot connect to '{path}': {e.strerror or e}") from None
        try:
            s.sendall((json.dumps(obj) + "\n").encode())
            buf = b""
            while b"\n" not in buf:
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
        except TimeoutError:
            raise CtlError(f"no answer from the daemon at '{path}' within {timeout:g} s") from None
        except (BrokenPipeError, ConnectionResetError):
            raise CtlError(_closed(path)) from None
        except OSError as e:
            raise CtlError(f"connection to '{path}' failed: {e.strerror or e}") from None
    finally:
        s.close()
    line = buf.split(b"\n", 1)[0]
    if not line:
        raise CtlError(_closed(path))
    try:
        reply = json.loads(line)
    except ValueError:
        raise CtlError(f"the daemon at '{path}' sent a reply that is not JSON: {line[:200]!r}") from None
    if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
        raise CtlError(f"the daemon at '{path}' sent an unexpected reply: {line[:200]!r}")
    return reply


def _closed(path: str) -> str:
    return f"the daemon at '{path}' closed the connection without a reply (it is shutting down?)"


def _not_a_socket(path: str) -> str | None:
    """What ``path`` is when it is there and not a socket (Linux refuses a connect to a folder or a
    file as to a stale socket: ECONNREFUSED), else None."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if stat.S_ISSOCK(mode):
        return None
    return "a folder" if stat.S_ISDIR(mode) else "a file" if stat.S_ISREG(mode) else "another kind of file"


def _angle(text: str, name: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise UsageError(f"ctl mode setpoint: {name} '{text}' is not a number (rad)") from None
    if not math.isfinite(v):
        raise UsageError(f"ctl mode setpoint: {name} '{text}' is not finite")
    return v


def build_request(action: str, args: list[str]) -> dict:
    """The request object for an action and its arguments. Raises UsageError."""
    if action not in ACTIONS:
        raise UsageError(f"ctl: unknown action '{action}' (allowed: {', '.join(ACTIONS)})")
    if action != "mode":
        if args:
            raise UsageError(f"ctl {action}: takes no arguments, got {' '.join(args)}")
        return {"cmd": action}
    if not args:
        raise UsageError(f"ctl mode: give a mode ({', '.join(MODES)}); setpoint also takes THETA PSI")
    mode, rest = args[0], args[1:]
    if mode not in MODES:
        raise UsageError(f"ctl mode: '{mode}' is not a mode (allowed: {', '.join(MODES)})")
    if mode != "setpoint":
        if rest:
            raise UsageError(f"ctl mode {mode}: takes no THETA PSI (only setpoint does)")
        return {"cmd": "mode", "mode": mode}
    if len(rest) != 2:
        raise UsageError(f"ctl mode setpoint: needs THETA PSI in rad, got {len(rest)} value(s)")
    return {"cmd": "mode", "mode": "setpoint", "theta": _angle(rest[0], "THETA"),
            "psi": _angle(rest[1], "PSI")}


#: what the daemon's loop takes for ``mode setpoint`` (tdfh_rt.rt.loop: the pitch stops of its config)
SETPOINT_RANGE = ("allowed: plant.theta_min <= THETA <= plant.theta_max of the daemon's config, "
                  "-0.9 to 0.9 rad by default, the stops; |PSI| < 1000 rad")


def _num(v, fmt: str) -> str:
    return "-" if not isinstance(v, (int, float)) or isinstance(v, bool) else format(v, fmt)


def format_status(st: dict) -> str:
    """The status reply as a block for a terminal; the time is scenario time (0 at the first
    ACTIVE tick), and before it the state says ARMING or DISARMED instead of a time."""
    state = st.get("state") or "no record yet"
    if state == "ACTIVE" or (state == "FAILSAFE" and st.get("t")):
        when = f"t {_num(st.get('t'), '.3f')} s (scenario time)"
    else:
        when = f"loop time {_num(st.get('t_loop'), '.3f')} s (the scenario starts at ACTIVE)"
    lines = [f"state     {state}   mode {st.get('mode') or '-'}   {when}   tick {st.get('seq', '-')}"]
    if st.get("theta") is not None:
        for ax in ("theta", "psi"):
            lines.append(f"{ax:<9} {_num(st.get(ax), '+.4f')} rad   ref {_num(st.get(ax + '_ref'), '+.4f')}"
                         f"   error {_num(st.get('e_' + ax), '+.4f')}")
        lines.append(f"U         theta {_num(st.get('u_theta'), '.2f')}   psi {_num(st.get('u_psi'), '.2f')} "
                     f"% PWM   phi {_num(st.get('phi'), '+.3f')} rad")
        lines.append(f"pulses    main {_num(st.get('pulse_mr'), '.0f')} us   tail "
                     f"{_num(st.get('pulse_tr'), '.0f')} us   servo {_num(st.get('pulse_servo'), '.0f')} us")
        lines.append(f"flags     {', '.join(st.get('flags') or []) or 'none'}")
        lines.append(f"tick us   wake {_num(st.get('wake_us'), '.1f')}   compute {_num(st.get('compute_us'), '.1f')}"
                     f"   completion {_num(st.get('completion_us'), '.1f')}   sample age "
                     f"{_num(st.get('sample_age_us'), '.1f')}")
    lines.append(f"records   {st.get('ticks', '-')} written, {st.get('dropped', '-')} dropped, "
                 f"{st.get('pending', '-')} pending; consumers {', '.join(st.get('consumers') or []) or 'none'}")
    errors = st.get("consumer_errors") or {}
    for name, err in errors.items():
        lines.append(f"error     {name}: {err}")
    lines.append(f"sidecar   pid {st.get('sidecar_pid', '-')}, up {_num(st.get('uptime_s'), '.1f')} s, "
                 f"last record {_num(st.get('record_age_s'), '.3f')} s ago   (--json: every field)")
    return "\n".join(lines)


def daemon_starting(path: str) -> bool:
    """Whether a ``tdfh-rt run`` process that may serve ``path`` exists on this machine (``/proc``):
    one that is starting has no socket yet, so ``ctl`` waits for it; with none, there is nothing to
    wait for. A run given another ``--ctl-socket`` does not count; one without it follows the
    default rule and does. True when the processes cannot be listed (``ctl`` then waits as asked)."""
    try:
        pids = [d for d in os.listdir("/proc") if d.isdigit()]
    except OSError:
        return True
    want = os.path.abspath(path)
    for pid in pids:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                argv = [a.decode(errors="replace") for a in f.read().split(b"\0")]
            sock = run_socket_arg(argv)
            if sock is None:
                return True       # the default rule: it may be this socket
            if sock is False:
                continue
            if not os.path.isabs(sock):   # relative to that process's folder
                sock = os.path.join(os.readlink(f"/proc/{pid}/cwd"), sock)
            if os.path.normpath(sock) == want:
                return True
        except OSError:
            continue              # gone, or not ours to read
    return False


def run_socket_arg(argv: list[str]):
    """From a process's argv: False if it runs no daemon, else its ``--ctl-socket`` value, or None
    without one. A daemon runs in ``tdfh-rt run`` (or ``python -m tdfh_rt run``) and in the one
    process of ``tdfh-rt hil can -- ...`` (or ``python -m hil can -- ...``)."""
    for i, a in enumerate(argv):
        module = i and argv[i - 1] == "-m"
        if a == "tdfh-rt" or a.endswith("/tdfh-rt") or (module and a in ("tdfh_rt", "hil")):
            rest = argv[i + 1:]
            if "run" not in rest and "can" not in rest[:2]:
                return False
            for k, b in enumerate(rest):
                if b == "--ctl-socket" and k + 1 < len(rest):
                    return rest[k + 1]
                if b.startswith("--ctl-socket="):
                    return b.split("=", 1)[1]
            return None
    return False


def socket_path(arg: str | None) -> str:
    """``--socket``, else the daemon's own default (one rule, ``sidecar.default_socket``)."""
    if arg:
        return arg
    try:
        return default_socket()
    except SocketPathError as e:
        raise UsageError(f"ctl: {e}") from None


def cmd_ctl(args) -> int:
    req = build_request(args.action, list(args.args))
    if not (args.timeout > 0):
        raise UsageError(f"--timeout: {args.timeout} (allowed: > 0 s)")
    path = socket_path(args.socket)
    reply = request(path, req, timeout=args.timeout, wait_start=args.timeout)
    if not reply["ok"]:
        reason = reply.get("error", "no reason given")
        if req.get("mode") == "setpoint" and "range" in reason:
            reason += f" ({SETPOINT_RANGE})"
        print(f"ctl {args.action}: refused: {reason}", file=sys.stderr)
        return EXIT_REFUSED
    if args.action == "status" and args.json:
        json.dump(reply.get("status", {}), sys.stdout)
        sys.stdout.write("\n")
    elif args.action == "status":
        print(format_status(reply.get("status", {})))
    else:
        print(f"{' '.join([args.action, *args.args])}: ok")
    return EXIT_OK


def register(subparsers) -> None:
    """Add ``ctl`` to the ``tdfh-rt`` command line."""
    p = subparsers.add_parser("ctl", help="command a running daemon: arm, disarm, stop, status, mode",
                              description="Talk to a running tdfh-rt daemon over its control socket.")
    p.add_argument("action", choices=ACTIONS, metavar="ACTION",
                   help="arm | disarm | stop | status | mode MODE [THETA PSI]")
    p.add_argument("args", nargs="*", metavar="ARG",
                   help="for mode: scenario, hold, or setpoint THETA PSI (rad)")
    p.add_argument("--socket", metavar="PATH", default=None,
                   help=f"control socket (default: {SOCKET_RULE}; as tdfh-rt run)")
    p.add_argument("--timeout", type=float, default=TIMEOUT_S, metavar="S",
                   help="seconds to wait for a daemon that is starting (a tdfh-rt run whose socket "
                   f"does not exist yet), and for its reply (default {TIMEOUT_S:g})")
    p.add_argument("--json", action="store_true", help="status: the status as one JSON line")
    p.set_defaults(func=cmd_ctl)
