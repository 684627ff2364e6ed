"""The sidecar: the process beside the real-time loop that drains the record ring and serves ``ctl``.

Lifecycle side, all of it: the loop's process holds only the small ``Sidecar`` handle (start, stop).
The spawned process attaches to the ``RecordRing`` and ``Mailbox`` by name, hands record batches to
its consumers (``consume(records)``, ``close() -> dict``), serves the control socket and returns the
consumers' summaries at ``stop()``. The start method, the consumer interface and the shutdown rules
are in docs/daemon.md (section "The sidecar process").
"""

from __future__ import annotations

import collections
import gc
import importlib
import json
import math
import os
import pickle
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

from tdfh_rt.errors import SetupError
from tdfh_rt.fileio import write_atomic
from tdfh_rt import ipc
from tdfh_rt.sidecar.launch import Launch, SidecarError, launch  # noqa: F401  (this module's API too)

#: the kind of the log's event (``/tdfh/events``) of each gain change the loop took (SET_GAIN):
#: JSON {"tick", "index", "value"}, the tick it took effect on and the exact new value
GAIN_EVENT = "gain"
#: the sidecar's exit reasons when its daemon is gone (its summary's ``exit``)
PARENT_DIED = "parent died"
PARENT_CLOSED = "parent closed the pipe"
#: the service's folder (systemd ``RuntimeDirectory=tdfh-rt``) and its socket
SERVICE_DIR = "/run/tdfh-rt"
DEFAULT_SOCKET = SERVICE_DIR + "/ctl.sock"
#: overrides the default control socket of both ``run`` and ``ctl``
ENV_SOCKET = "TDFH_CTL_SOCKET"
#: the default, in words, for the ``--help`` of ``run`` and ``ctl`` (docs/daemon.md says the same)
SOCKET_RULE = (f"${ENV_SOCKET}, else {DEFAULT_SOCKET} if {SERVICE_DIR} exists, else "
               "$XDG_RUNTIME_DIR/tdfh-rt/ctl.sock, else ${TMPDIR:-/tmp}/tdfh-rt-UID/ctl.sock "
               "(a private folder)")
#: longest request line accepted on the control socket
MAX_LINE = 4096
#: control connections served at once; when all are taken, the longest idle one is closed
MAX_CLIENTS = 16
#: a control connection with no request for this long is closed
CLIENT_IDLE_S = 10.0
#: a command sent before the loop's first tick waits this long for the loop to start
LOOP_START_WAIT_S = 4.0
#: records handed to the consumers per batch: the ring's read count moves at least this often
DRAIN_BATCH = 256


class SocketPathError(SetupError):
    """The default control-socket folder is missing a safety property (owner, mode, symlink)."""


def _check_private(path: str, uid: int) -> None:
    """``path`` is a real folder (not a symlink), owned by ``uid``, writable by nobody else."""
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        raise SocketPathError(f"control socket folder '{path}' is a symlink: refused (remove it)")
    if not stat.S_ISDIR(st.st_mode):
        raise SocketPathError(f"control socket folder '{path}' is not a folder: refused (remove it)")
    if st.st_uid != uid:
        raise SocketPathError(f"control socket folder '{path}' belongs to uid {st.st_uid}, not to you "
                              f"(uid {uid}): refused (someone else may answer on it; remove it)")
    if st.st_mode & 0o022:
        raise SocketPathError(f"control socket folder '{path}' is group or world writable "
                              f"({stat.S_IMODE(st.st_mode):04o}): refused (chmod 700 it)")


def _check_parent(path: str, uid: int) -> None:
    """The folder holding the private folder: ours or root's, and sticky if others may write it."""
    st = os.stat(path)
    if st.st_uid not in (uid, 0):
        raise SocketPathError(f"'{path}' belongs to uid {st.st_uid}: refused as the home of the "
                              "control socket folder")
    if st.st_mode & 0o022 and not st.st_mode & stat.S_ISVTX:
        raise SocketPathError(f"'{path}' is writable by others and not sticky: refused as the home "
                              "of the control socket folder")


def default_socket(configured: str = "", *, create: bool = False) -> str:
    """The control socket when none is given on the command line: the one rule of ``run`` and
    ``ctl`` (``SOCKET_RULE``).

    ``$TDFH_CTL_SOCKET``, else ``configured`` (``daemon.ctl_socket``; only the daemon has a
    config), else ``/run/tdfh-rt/ctl.sock`` when ``/run/tdfh-rt`` exists (the service), else a
    private folder: ``$XDG_RUNTIME_DIR/tdfh-rt`` or ``${TMPDIR:-/tmp}/tdfh-rt-<uid>``. That folder
    is created 0700 (``create``, the daemon) and is refused with ``SocketPathError`` when it is a
    symlink, is not owned by this user, or is group or world writable, so that no other local user
    can sit on the path. Lifecycle side.
    """
    env = os.environ.get(ENV_SOCKET)
    if env:
        return env
    if configured:
        return configured
    if os.path.isdir(SERVICE_DIR):
        return DEFAULT_SOCKET
    uid = os.geteuid()
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isabs(xdg) and os.path.isdir(xdg):
        base, folder = xdg, os.path.join(xdg, "tdfh-rt")
    else:
        base = os.environ.get("TMPDIR") or "/tmp"
        folder = os.path.join(base, f"tdfh-rt-{uid}")
    _check_parent(base, uid)
    if create:
        try:
            os.mkdir(folder, 0o700)
        except FileExistsError:
            pass
        except OSError as e:
            raise SocketPathError(f"cannot create the control socket folder '{folder}': "
                                  f"{e.strerror}") from None
    if os.path.lexists(folder):
        _check_private(folder, uid)
    return os.path.join(folder, "ctl.sock")


#: consumer names usable in ``Sidecar(consumers=[...])``; values are "module:attr", imported lazily
CONSUMERS: dict[str, str] = {
    "counting": "tdfh_rt.sidecar.consumers:CountingConsumer",
}

#: "module:attr" spec strings of earlier versions (as older logs and scripts name them) -> their
#: home now; ``build_consumer`` and ``check_consumer_spec`` accept both
OLD_SPECS: dict[str, str] = {
    "tdfh_rt.mcaplog:McapLogger": "tdfh_rt.sidecar.mcaplog:McapLogger",
    "tdfh_rt.consumers:StatusLine": "tdfh_rt.sidecar.consumers:StatusLine",
    "tdfh_rt.telemetry:MavlinkTelemetry": "tdfh_rt.sidecar.telemetry:MavlinkTelemetry",
    "tdfh_rt.viz:FoxgloveLive": "tdfh_rt.sidecar.foxglove:FoxgloveLive",
    "tdfh_rt.sidecar:CountingConsumer": "tdfh_rt.sidecar.consumers:CountingConsumer",
    "tdfh_rt.sidecar.process:CountingConsumer": "tdfh_rt.sidecar.consumers:CountingConsumer",
}


def resolve_spec(spec: str) -> str:
    """A registered name or an old "module:attr" spec -> the "module:attr" spec of today."""
    spec = CONSUMERS.get(spec, spec)
    return OLD_SPECS.get(spec, spec)


def _resolve_path(spec: str):
    mod, _, attr = spec.partition(":")
    if not mod or not attr:
        raise SidecarError(f"consumer '{spec}': not a registered name ({', '.join(sorted(CONSUMERS))}) "
                           "nor a 'module:attr' path")
    try:
        obj = importlib.import_module(mod)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as e:
        raise SidecarError(f"consumer '{spec}': {e}") from None
    return obj


def check_consumer_spec(spec) -> None:
    """Reject a consumer spec that cannot work, in the parent, before the sidecar starts."""
    if isinstance(spec, tuple):
        if len(spec) != 2 or not isinstance(spec[1], dict):
            raise SidecarError(f"consumer {spec!r}: a pair must be (spec, kwargs dict)")
        spec = spec[0]
    if isinstance(spec, str):
        if spec not in CONSUMERS and ":" not in spec:
            raise SidecarError(f"consumer '{spec}': not a registered name "
                               f"({', '.join(sorted(CONSUMERS))}) nor a 'module:attr' path")
    elif not callable(spec):
        raise SidecarError(f"consumer {spec!r}: not a name, a path or a factory")


def build_consumer(spec):
    """Build one consumer from its spec (runs inside the sidecar)."""
    kwargs = {}
    if isinstance(spec, tuple):
        spec, kwargs = spec
    if isinstance(spec, str):
        factory = _resolve_path(resolve_spec(spec))
    else:
        factory = spec
    consumer = factory(**kwargs)
    for method in ("consume", "close"):
        if not callable(getattr(consumer, method, None)):
            raise SidecarError(f"consumer {spec!r} has no {method}() method")
    return consumer


# --------------------------------------------------------------------------------------------------
# the control socket (inside the sidecar)
# --------------------------------------------------------------------------------------------------

def _json_safe(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _show(v, limit: int = 80) -> str:
    """A request value for an error message: JSON, shortened; never raises (deep nesting)."""
    try:
        text = json.dumps(v)
    except (RecursionError, ValueError, TypeError):
        text = f"<{type(v).__name__} nested too deep>"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _finite_number(v) -> bool:
    """A JSON number that is a finite float (an int too large for a float is not)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _dump_reply(reply: dict) -> str:
    try:
        return json.dumps(reply, allow_nan=False)
    except (TypeError, ValueError) as e:
        return json.dumps({"ok": False, "error": f"reply not serializable: {e}"})


def clear_stale_socket(path: str) -> None:
    """Remove a stale socket file at ``path`` (nobody answers). A live one (another daemon answers)
    or a non-socket file is refused with SidecarError. Lifecycle side."""
    if os.path.lexists(path):
        if not stat.S_ISSOCK(os.lstat(path).st_mode):
            raise SidecarError(f"control socket: '{path}' exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(path)
        except (ConnectionRefusedError, FileNotFoundError):
            try:
                os.unlink(path)  # stale: left by a daemon that died
            except FileNotFoundError:
                pass
        except TimeoutError:
            raise SidecarError(f"control socket: another daemon is listening on '{path}' "
                               "(it accepts but does not answer)") from None
        except OSError as e:
            raise SidecarError(f"control socket: cannot check '{path}': {e.strerror or e}") from None
        else:
            raise SidecarError(f"control socket: another daemon answers on '{path}'")
        finally:
            probe.close()


def bind_control_socket(path: str) -> socket.socket:
    """Bind and listen on a Unix stream socket with permissions 0660.

    A stale socket file (nobody answers) is removed. A live one (another daemon answers) or a
    non-socket file at ``path`` is refused with SidecarError. The mode is set on the socket before
    ``bind`` (Linux gives the new file the socket's mode less the umask), never through the path,
    which could lead elsewhere by then.
    """
    p = Path(path)
    if not p.parent.is_dir():      # the folder is the caller's (default_socket makes the default's)
        raise SidecarError(f"control socket: folder '{p.parent}' does not exist")
    clear_stale_socket(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o117)  # the file is born 0660 at most ...
    try:
        os.fchmod(sock.fileno(), 0o660)  # ... and exactly 0660, before anyone can connect
        sock.bind(path)
    except OSError as e:
        sock.close()
        raise SidecarError(f"control socket: cannot bind '{path}': {e.strerror or e}") from None
    finally:
        os.umask(old)
    try:
        sock.listen(64)
    except OSError as e:
        sock.close()
        raise SidecarError(f"control socket: '{path}': {e.strerror or e}") from None
    return sock


class ControlServer:
    """Accepts control connections in a thread of the sidecar; one thread per connection.

    At most ``MAX_CLIENTS`` connections are served. When a new one arrives and all are taken, the
    connection idle the longest (no request in progress) is closed to make room, so idle or slow
    clients can never lock the operator's ``stop`` out; only ``MAX_CLIENTS`` requests in progress at
    once (each answered within the mailbox timeout, or ``TAKEN_WAIT_S`` more for a command the loop
    took in a stalled tick) can refuse one. A connection idle for ``CLIENT_IDLE_S`` is closed as
    well.
    """

    def __init__(self, path: str, handle_line) -> None:
        self.path = path
        self._handle_line = handle_line
        self._sock = bind_control_socket(path)
        self._ino = os.stat(path).st_ino
        self._stop = threading.Event()
        self._lock = threading.Lock()
        #: connection -> [monotonic time of its last activity, a request in progress]
        self._conns: dict = {}
        self.evicted = 0
        self._thread = threading.Thread(target=self._serve, name="ctl-accept", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _serve(self) -> None:
        self._sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                time.sleep(0.05)
                continue
            if not self._admit(conn):
                self._reply_and_close(conn, {"ok": False, "error": f"too many control requests in "
                                                                   f"progress (at most {MAX_CLIENTS})"})
                continue
            threading.Thread(target=self._client, args=(conn,), name="ctl-client", daemon=True).start()

    def _admit(self, conn) -> bool:
        """Take a slot for ``conn``, closing the longest idle connection if all are taken."""
        with self._lock:
            if len(self._conns) >= MAX_CLIENTS:
                idle = [(v[0], c) for c, v in self._conns.items() if not v[1]]
                if not idle:
                    return False
                _, victim = min(idle, key=lambda x: x[0])
                del self._conns[victim]
                self.evicted += 1
                try:
                    victim.send(b'{"ok": false, "error": "closed: the longest idle of '
                                + str(MAX_CLIENTS).encode() + b' connections, to make room"}\n',
                                socket.MSG_DONTWAIT)
                except OSError:
                    pass
                try:
                    victim.shutdown(socket.SHUT_RDWR)   # its thread sees the end and closes it
                except OSError:
                    pass
            self._conns[conn] = [time.monotonic(), False]
            return True

    def _mark(self, conn, busy: bool) -> bool:
        """Note activity on ``conn``; False once it was closed to make room."""
        with self._lock:
            v = self._conns.get(conn)
            if v is None:
                return False
            v[0] = time.monotonic()
            v[1] = busy
            return True

    @staticmethod
    def _reply_and_close(conn, obj) -> None:
        try:
            conn.settimeout(1.0)
            conn.sendall((json.dumps(obj) + "\n").encode())
        except OSError:
            pass
        finally:
            conn.close()

    def _client(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(CLIENT_IDLE_S)
            buf = b""
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(4096)
                except (TimeoutError, OSError):
                    break
                if not chunk:
                    break
                buf += chunk
                if not self._mark(conn, False):
                    break
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if not line.strip():
                        continue
                    if not self._mark(conn, True):
                        break
                    conn.sendall((_dump_reply(self._handle_line(line)) + "\n").encode())
                    self._mark(conn, False)
                if len(buf) > MAX_LINE:
                    conn.sendall((json.dumps({"ok": False, "error": f"request longer than {MAX_LINE} "
                                              "bytes without a newline"}) + "\n").encode())
                    break
        except OSError:
            pass
        finally:
            with self._lock:
                self._conns.pop(conn, None)
            conn.close()

    def close(self) -> None:
        self._stop.set()
        try:
            self._sock.close()
        except OSError:
            pass
        if self._thread.ident is not None:   # started
            self._thread.join(timeout=2.0)
        try:  # remove the socket file only if it is still ours
            if os.stat(self.path).st_ino == self._ino:
                os.unlink(self.path)
        except OSError:
            pass


# --------------------------------------------------------------------------------------------------
# the sidecar process
# --------------------------------------------------------------------------------------------------

_COMMANDS = ("arm", "disarm", "stop", "status", "mode")
_SIMPLE = {"arm": ipc.ARM, "disarm": ipc.DISARM, "stop": ipc.STOP}


class ConsumerLink:
    """What a consumer with ``attach(link)`` may use of the sidecar, from any of its threads.

    - ``forward(cmd, code, mode, a1, a2, detail=, source=)`` posts a mailbox command and waits for the
      loop's ack (up to the mailbox timeout, ``TAKEN_WAIT_S`` more once the loop took it):
      ``{"ok": True, "cmd"}`` or ``{"ok": False, "error"}``.
    - ``status()`` is the ``ctl status`` object (latest record, counters).
    - ``note(kind, detail)`` reaches every consumer's ``on_note`` on the draining thread.
    """

    def __init__(self, core: "_SidecarCore", name: str) -> None:
        self._core = core
        self.name = name

    def forward(self, cmd: str, code: int, mode: int = 0, a1: float = 0.0, a2: float = 0.0, *,
                detail: str = "", source: str = "") -> dict:
        return self._core.forward(cmd, code, mode, a1, a2, detail=detail, source=source or self.name)

    def status(self) -> dict:
        return self._core.status()

    def note(self, kind: str, detail: str) -> None:
        self._core.note(kind, detail)


class _SidecarCore:
    """Everything the sidecar process does; built and run inside it."""

    def __init__(self, cfg: dict) -> None:
        self.cfg = cfg
        self.ring = ipc.RecordRing.attach(cfg["ring"])
        self.mailbox = ipc.Mailbox.attach(cfg["mailbox"]) if cfg["mailbox"] else None
        self.consumers: list[tuple[str, object]] = []
        self.errors: dict[str, str] = {}
        self.server = None
        # the control socket first: a start refused because another daemon answers there must not
        # have created anything (a consumer may create a file, the MCAP log)
        if cfg["socket"]:
            self.server = ControlServer(cfg["socket"], self.handle_line)
        names: set[str] = set()
        try:
            for spec in cfg["consumers"]:
                c = build_consumer(spec)
                name = str(getattr(c, "name", None) or type(c).__name__)
                base, k = name, 2
                while name in names:
                    name = f"{base}#{k}"
                    k += 1
                names.add(name)
                self.consumers.append((name, c))
        except BaseException:
            self.discard()
            raise
        self.latest: tuple | None = None
        self.latest_at = 0.0
        self.received = 0
        self.batches = 0
        self.started = time.monotonic()
        self.closing = False
        self._notes: collections.deque = collections.deque(maxlen=10000)
        try:
            for name, c in self.consumers:
                attach = getattr(c, "attach", None)
                if callable(attach):
                    attach(ConsumerLink(self, name))
        except BaseException:
            self.discard()
            raise

    def discard(self) -> None:
        """The start failed: close the socket and let each consumer built so far remove what it
        created (``discard()``, when it has one)."""
        if self.server:
            self.server.close()
        for _, c in self.consumers:
            discard = getattr(c, "discard", None)
            if callable(discard):
                try:
                    discard()
                except Exception:
                    pass

    # ---------------------------------------------------------------- draining

    def note(self, kind: str, detail: str) -> None:
        """Queue a note for the consumers' ``on_note`` (thread-safe; delivered by ``drain``)."""
        self._notes.append((str(kind), str(detail)))

    def _deliver_notes(self) -> None:
        while self._notes:
            kind, detail = self._notes.popleft()
            for name, c in self.consumers:
                on_note = getattr(c, "on_note", None)
                if name in self.errors or not callable(on_note):
                    continue
                try:
                    on_note(kind, detail)
                except Exception as e:
                    self.errors[name] = f"on_note: {type(e).__name__}: {e}"

    def drain(self) -> int:
        if self._notes:
            self._deliver_notes()
        batch = self.ring.pop_into(DRAIN_BATCH)
        if not batch:
            return 0
        self.latest = batch[-1]
        self.latest_at = time.monotonic()
        self.received += len(batch)
        self.batches += 1
        for name, c in self.consumers:
            if name in self.errors:
                continue
            try:
                c.consume(batch)
            except Exception as e:  # a broken consumer must not stop the draining
                self.errors[name] = f"consume: {type(e).__name__}: {e}"
        return len(batch)

    def run(self, conn, term: dict) -> str:
        interval = self.cfg["drain_interval"]
        ppid = self.cfg["parent_pid"]
        while True:
            while self.drain() == DRAIN_BATCH:   # bounded batches: the read count keeps moving
                pass
            try:
                if conn.poll(interval):
                    if conn.recv() == "stop":
                        return "stop"
            except (EOFError, OSError):
                return PARENT_CLOSED
            if os.getppid() != ppid:
                return PARENT_DIED
            t_term = term.get("at")
            if t_term is not None:
                now = time.monotonic()
                quiet = now - max(self.latest_at, t_term)
                if quiet >= self.cfg["quiet_time"] or now - t_term >= self.cfg["term_grace"]:
                    return "SIGTERM"

    def finish(self, reason: str) -> dict:
        self.closing = True
        if self.server:
            self.server.close()
        for _ in range(64 + self.ring.capacity // DRAIN_BATCH):  # the producer has stopped: what is
            # pending is all there is
            if not self.drain():
                break
        self._deliver_notes()
        summaries = {}
        for name, c in self.consumers:
            try:
                s = c.close()
                summaries[name] = s if isinstance(s, dict) else {"summary": s}
            except Exception as e:
                summaries[name] = {}
                self.errors.setdefault(name, f"close: {type(e).__name__}: {e}")
            if name in self.errors:
                summaries[name]["error"] = self.errors[name]
        out = {"exit": reason, "received": self.received, "written": self.ring.written,
               "dropped": self.ring.dropped, "pending": self.ring.pending(), "batches": self.batches,
               "consumers": summaries}
        # a daemon killed (SIGKILL) or crashed cannot unlink its shared memory: its sidecar does,
        # for the blocks that dead daemon made, after the log is closed
        if reason in (PARENT_DIED, PARENT_CLOSED) and self._parent_gone():
            for block in (self.ring, self.mailbox):
                if block is not None:
                    block.unlink_orphan(self.cfg["parent_pid"])
        if self.mailbox:
            self.mailbox.close()  # waits for a command in flight
        self.ring.close()
        return out

    def _parent_gone(self, wait: float = 1.0) -> bool:
        """Whether the loop's process is dead: this one was handed to another parent (its pipe
        closes at the death a moment before that). Lifecycle side (the sidecar's exit)."""
        end = time.monotonic() + wait
        while os.getppid() == self.cfg["parent_pid"]:
            if time.monotonic() >= end:
                return False
            time.sleep(0.005)
        return True

    # ---------------------------------------------------------------- control requests

    def status(self) -> dict:
        ring = self.ring
        st = {"state": None, "mode": None, "seq": None, "t_loop": None, "t": None}
        rec = self.latest
        if rec is not None:
            d = ipc.as_dict(rec)
            s, m = d["state"], d["mode"]
            st = {
                "state": ipc.STATE_NAMES[s] if s < len(ipc.STATE_NAMES) else f"unknown({s})",
                "mode": ipc.MODE_NAMES[m] if m < len(ipc.MODE_NAMES) else f"unknown({m})",
                "seq": d["seq"], "t_loop": d["t_loop"], "t": d["t"],
                "theta": d["theta"], "psi": d["psi"],
                "theta_ref": d["theta_ref"], "psi_ref": d["psi_ref"],
                "e_theta": d["e_theta"], "e_psi": d["e_psi"],
                "u_theta": d["u_theta"], "u_psi": d["u_psi"], "phi": d["phi"],
                "pulse_mr": d["pulse_mr"], "pulse_tr": d["pulse_tr"], "pulse_servo": d["pulse_servo"],
                "theta_true": d["theta_true"], "psi_true": d["psi_true"],
                "flags": ipc.flag_names(d["flags"]),
                "wake_us": d["wake_ns"] / 1000.0, "compute_us": d["compute_ns"] / 1000.0,
                "completion_us": d["completion_ns"] / 1000.0,
                "sample_age_us": d["sample_age_ns"] / 1000.0,
                "record_age_s": round(time.monotonic() - self.latest_at, 4),
            }
        st.update(ticks=ring.written, dropped=ring.dropped, received=self.received,
                  pending=ring.pending(), consumers=[n for n, _ in self.consumers],
                  consumer_errors=dict(self.errors), sidecar_pid=os.getpid(),
                  uptime_s=round(time.monotonic() - self.started, 3))
        return {k: _json_safe(v) for k, v in st.items()}

    def handle_line(self, line: bytes) -> dict:
        """One request line to one reply object. Never raises."""
        try:
            try:
                req = json.loads(line)
            except (ValueError, UnicodeDecodeError) as e:
                return {"ok": False, "error": f"bad JSON: {e}"}
            except RecursionError:
                return {"ok": False, "error": "bad JSON: nested too deep"}
            return self.handle(req)
        except Exception as e:  # keep serving whatever a request does
            return {"ok": False, "error": f"internal error: {type(e).__name__}: {e}"}

    def handle(self, req) -> dict:
        if not isinstance(req, dict):
            return {"ok": False, "error": 'a request is one JSON object, e.g. {"cmd": "status"}'}
        cmd = req.get("cmd")
        if cmd is None:
            return {"ok": False, "error": f"missing 'cmd' (allowed: {', '.join(_COMMANDS)})"}
        if not isinstance(cmd, str) or cmd not in _COMMANDS:
            return {"ok": False, "error": f"unknown command {_show(cmd)} (allowed: {', '.join(_COMMANDS)})"}
        allowed = {"cmd"} | ({"mode", "theta", "psi"} if cmd == "mode" else set())
        extra = sorted(set(req) - allowed)
        if extra:
            return {"ok": False, "error": f"{cmd}: unknown key(s) {', '.join(map(repr, extra))}"}
        if cmd == "status":
            return {"ok": True, "status": self.status()}
        if cmd in _SIMPLE:
            return self.forward(cmd, _SIMPLE[cmd])
        mode = req.get("mode")
        if mode not in ipc.MODE_NAMES:
            return {"ok": False, "error": f"mode: {_show(mode)} is not a mode "
                                          f"(allowed: {', '.join(ipc.MODE_NAMES)})"}
        code = ipc.MODE_NAMES.index(mode)
        if code != ipc.MODE_SETPOINT:
            if "theta" in req or "psi" in req:
                return {"ok": False, "error": f"mode {mode}: takes no theta/psi (only setpoint does)"}
            return self.forward(cmd, ipc.MODE, code)
        args = []
        for key in ("theta", "psi"):
            v = req.get(key)
            if not _finite_number(v):
                return {"ok": False, "error": f"mode setpoint: '{key}' must be a finite number in rad, "
                                              f"got {_show(v)}"}
            args.append(float(v))
        return self.forward(cmd, ipc.MODE, code, args[0], args[1])

    def forward(self, cmd: str, code: int, mode: int = 0, a1: float = 0.0, a2: float = 0.0, *,
                detail: str = "", source: str = "ctl") -> dict:
        if self.mailbox is None:
            return {"ok": False, "error": f"{cmd}: this daemon takes no commands"}
        if self.closing:
            return {"ok": False, "error": ipc.REFUSAL_REASONS[ipc.REFUSED_SHUTTING_DOWN]}
        # the socket is up before the loop's first tick (real-time setup, mlockall): a command that
        # comes that early waits for the loop to run instead of timing out in the mailbox
        give_up = time.monotonic() + LOOP_START_WAIT_S
        while self.ring.written == 0 and time.monotonic() < give_up and not self.closing:
            time.sleep(0.01)
        ok, reason, detail_word = self.mailbox.post(code, mode, a1, a2, timeout=self.cfg["mailbox_timeout"])
        if not detail and code == ipc.MODE and mode < len(ipc.MODE_NAMES):
            detail = ipc.MODE_NAMES[mode] + (f" {a1:g} {a2:g}" if mode == ipc.MODE_SETPOINT else "")
        what = f"{source}: {cmd}" + (f" {detail}" if detail else "")
        self.note("command", f"{what}: accepted" if ok else f"{what}: refused: {reason}")
        if ok and code == ipc.SET_GAIN:
            # the tick it took effect on (the ack's detail) and the new value exactly (JSON floats
            # round-trip): replay --verify repeats the change there
            self.note(GAIN_EVENT, json.dumps({"tick": int(detail_word), "index": int(mode),
                                              "value": float(a1)}))
        if ok:
            return {"ok": True, "cmd": cmd}
        return {"ok": False, "cmd": cmd, "error": reason}


def _leave_realtime(cpus) -> None:
    """Drop an inherited real-time policy; set the CPU affinity if asked."""
    try:
        if os.sched_getscheduler(0) not in (os.SCHED_OTHER, getattr(os, "SCHED_BATCH", -1),
                                             getattr(os, "SCHED_IDLE", -1)):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    if cpus:
        os.sched_setaffinity(0, cpus)


def _write_json(path: str, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=1, default=str) + "\n")


def _child_main(cfg: dict, conn) -> None:
    """Entry point of the sidecar process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    term: dict = {}

    def on_term(signum, frame):
        term.setdefault("at", time.monotonic())

    signal.signal(signal.SIGTERM, on_term)
    try:
        _leave_realtime(cfg["cpus"])
        core = _SidecarCore(cfg)
    except Exception as e:
        msg = str(e) if isinstance(e, (SidecarError, ipc.RingError)) else f"{type(e).__name__}: {e}"
        try:
            conn.send({"error": msg})
        except OSError:
            pass
        return
    if core.server:
        core.server.start()
    conn.send({"ready": True, "pid": os.getpid(), "socket": cfg["socket"]})
    try:
        reason = core.run(conn, term)
    except Exception as e:
        reason = f"error: {type(e).__name__}: {e}"
    summary = core.finish(reason)
    if cfg["summary_path"]:
        try:
            _write_json(cfg["summary_path"], summary)
        except OSError as e:
            summary["summary_path_error"] = str(e)
    try:
        conn.send({"summary": summary})
    except OSError:
        pass
    # the exit: everything is closed and sent; no cyclic collection of what the consumers built
    # (a third of the time between the summary and the exit)
    gc.freeze()


def _launched_main(conn) -> None:
    """The sidecar interpreter after its boot lines: import the modules it was told it will need
    (and run their ``warm_up()``, if they have one) while the parent validates its config, then
    wait for its configuration and run. A closed pipe before that (the start was refused) ends it
    quietly."""
    try:
        try:
            warm = conn.recv()
            for name in warm:
                try:
                    warm_up = getattr(importlib.import_module(name), "warm_up", None)
                    if callable(warm_up):
                        warm_up()
                except Exception:     # a hint only: the consumer that needs it reports the error
                    pass
            cfg = conn.recv()
        except (EOFError, OSError):
            return
        _child_main(cfg, conn)
    finally:
        conn.close()


def _wait(proc, timeout: float | None) -> bool:
    """Wait for ``proc`` to end; False if it still runs after ``timeout``. Polled every millisecond:
    ``Popen.wait`` with a timeout doubles its sleeps up to 50 ms, which the end of every run waited
    for once the sidecar had exited."""
    if timeout is None:
        proc.wait()
        return True
    end = time.monotonic() + timeout
    while proc.poll() is None:
        if time.monotonic() >= end:
            return False
        time.sleep(0.001)
    return True


# --------------------------------------------------------------------------------------------------
# the handle in the loop's process (lifecycle side only)
# --------------------------------------------------------------------------------------------------

class Sidecar:
    """Handle on the sidecar process. All of it is lifecycle side: call ``start`` before the loop
    goes real-time and ``stop`` after its last tick; nothing here runs per tick.

    ``ring`` and ``mailbox`` are the objects (or their shared-memory names) created by the loop
    process. ``socket_path=None`` serves no control socket; ``mailbox=None`` forwards no commands.
    ``launched`` is an interpreter ``launch`` started earlier (else ``start`` starts one).
    """

    def __init__(self, ring, mailbox=None, *, socket_path: str | None = None,
                 consumers=("counting",), drain_interval: float = 0.004,
                 summary_path: str | None = None, term_grace: float = 2.0, quiet_time: float = 0.2,
                 mailbox_timeout: float = 1.0, cpus=None, launched: Launch | None = None) -> None:
        consumers = list(consumers)
        for spec in consumers:
            check_consumer_spec(spec)
        if not 0.0005 <= drain_interval <= 0.5:
            raise ValueError(f"drain_interval {drain_interval} s (allowed: 0.0005-0.5)")
        self._cfg = {
            "ring": getattr(ring, "name", ring),
            "mailbox": getattr(mailbox, "name", mailbox) if mailbox is not None else None,
            "socket": os.fspath(socket_path) if socket_path else None,
            "consumers": consumers,
            "drain_interval": float(drain_interval),
            "summary_path": os.fspath(summary_path) if summary_path else None,
            "term_grace": float(term_grace),
            "quiet_time": float(quiet_time),
            "mailbox_timeout": float(mailbox_timeout),
            "cpus": sorted(cpus) if cpus else None,
        }
        self._launched = launched
        self._proc = None
        self._conn = None
        self.summary: dict | None = None

    def start(self, timeout: float = 30.0) -> "Sidecar":
        """Start the sidecar (or configure the interpreter launched for it) and wait until it is
        attached and listening. Raises SidecarError."""
        if self._proc is not None:
            raise SidecarError("the sidecar is already started")
        self._cfg["parent_pid"] = os.getpid()
        got = self._launched if self._launched is not None and not self._launched.taken else Launch()
        got.taken = True
        proc, parent = got.proc, got.conn
        msg = None
        try:
            try:
                parent.send(self._cfg)
            except (pickle.PicklingError, TypeError, AttributeError) as e:
                got.taken = False
                got.discard()
                raise SidecarError(f"the sidecar's consumers cannot be sent to it: {e}") from None
            if parent.poll(timeout):
                msg = parent.recv()
        except (EOFError, OSError):
            msg = None
        if not isinstance(msg, dict) or not msg.get("ready"):
            if not _wait(proc, 2.0):
                proc.kill()
                proc.wait()
            parent.close()
            if isinstance(msg, dict) and "error" in msg:
                raise SidecarError(msg["error"])
            if proc.returncode is not None:
                raise SidecarError(f"the sidecar exited while starting (exit code {proc.returncode})")
            raise SidecarError(f"the sidecar did not start within {timeout:g} s")
        self._proc = proc
        self._conn = parent
        return self

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc else None

    @property
    def alive(self) -> bool:
        return bool(self._proc and self._proc.poll() is None)

    def stop(self, timeout: float = 10.0) -> dict:
        """Tell the sidecar to drain, close its consumers and exit; return its summary.

        Safe to call twice (the second call returns the same summary). If the sidecar does not answer
        within ``timeout`` it is killed and the summary says so.
        """
        if self.summary is not None or self._proc is None:
            return self.summary or {}
        msg = None
        try:
            self._conn.send("stop")
        except OSError:
            pass  # already gone (SIGTERM): its summary may still be in the pipe
        try:
            if self._conn.poll(timeout):
                msg = self._conn.recv()
        except (EOFError, OSError):
            msg = None
        if not _wait(self._proc, timeout):
            self._proc.kill()
            self._proc.wait()
        self._conn.close()
        if isinstance(msg, dict) and "summary" in msg:
            self.summary = msg["summary"]
        else:
            self.summary = {"exit": f"no summary from the sidecar (exit code {self._proc.returncode})"}
        return self.summary

    def kill(self, why: str = "") -> dict:
        """The sidecar is lost (dead, stopped or stalled): SIGKILL it and reap it, without waiting
        for a summary it cannot give. Returns ``{"exit": ...}``. Lifecycle side."""
        if self.summary is not None or self._proc is None:
            return self.summary or {}
        try:
            self._proc.kill()
        except OSError:
            pass
        _wait(self._proc, 10.0)
        self._conn.close()
        self.summary = {"exit": f"lost: {why}" if why else "killed",
                        "exitcode": self._proc.returncode}
        return self.summary

    def __enter__(self) -> "Sidecar":
        return self.start() if self._proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
