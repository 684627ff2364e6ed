"""The sidecar process, its consumers and the control socket, against real processes and sockets.

The fake loop here is a working stand-in, not a mock: a thread that polls the real Mailbox every
millisecond, keeps a small DISARMED/ACTIVE/FAILSAFE state, acks by the same rules a loop would, and
pushes one real record per tick into the real ring. The control socket lives in pytest's tmp folder.
"""

import functools
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tdfh_rt import ipc
from tdfh_rt.cli.ctl import request
from tdfh_rt.ipc import Mailbox, RecordRing, TickRecord
from tdfh_rt.sidecar.consumers import CountingConsumer
from tdfh_rt.sidecar.process import OLD_SPECS, Sidecar, SidecarError, resolve_spec
from tdfh_rt.errors import EXIT_REFUSED

CTL = ("import sys, tdfh_rt.cli.main as c\n"
       "assert c.ctl in c.COMMANDS\n"
       "sys.exit(c.main(sys.argv[1:]))")


def ctl(*args, env=None):
    """`tdfh-rt ctl ...` in a real subprocess."""
    return subprocess.run([sys.executable, "-c", CTL, "ctl", *args], capture_output=True, text=True,
                          timeout=60, env=env)


@pytest.fixture
def shm():
    ring = RecordRing.create(capacity=1024)
    mb = Mailbox.create()
    yield ring, mb
    ring.close()
    ring.unlink()
    mb.close()
    mb.unlink()


@pytest.fixture
def sock_path(tmp_path):
    return str(tmp_path / "ctl.sock")


class StallConsumer:
    """Blocks in consume() until a file exists: a consumer that has fallen behind."""

    name = "stall"

    def __init__(self, release_path):
        self.release_path = release_path
        self.batches = 0

    def consume(self, records):
        self.batches += 1
        deadline = time.monotonic() + 60
        while not os.path.exists(self.release_path) and time.monotonic() < deadline:
            time.sleep(0.01)

    def close(self):
        return {"batches": self.batches}


class BrokenConsumer:
    name = "broken"

    def consume(self, records):
        raise RuntimeError("disk full")

    def close(self):
        return {}


class FakeLoop(threading.Thread):
    """Polls the mailbox and pushes a record every ~1 ms, with the loop's acceptance rules."""

    def __init__(self, ring, mb):
        super().__init__(daemon=True)
        self.ring, self.mb = ring, mb
        self.rec = TickRecord()
        self.halt = threading.Event()
        self.commands = []
        self.stopped = False

    def run(self):
        rec, mb = self.rec, self.mb
        seq = 0
        while not self.halt.is_set():
            code = mb.poll()
            if code:
                self.commands.append((code, mb.mode, mb.arg1, mb.arg2))
                self.handle(code)
            rec.seq = seq
            rec.t_loop = seq * 1e-3
            seq += 1
            self.ring.push(rec)
            time.sleep(0.001)

    def handle(self, code):
        rec, mb = self.rec, self.mb
        if code == ipc.ARM:
            if rec.state == ipc.STATE_FAILSAFE:
                return mb.ack(ipc.ACK_REFUSED, ipc.REFUSED_FAILSAFE_LATCHED)
            if rec.state != ipc.STATE_DISARMED:
                return mb.ack(ipc.ACK_REFUSED, ipc.REFUSED_NOT_DISARMED)
            rec.state = ipc.STATE_ACTIVE
        elif code == ipc.DISARM:
            rec.state = ipc.STATE_DISARMED
        elif code == ipc.STOP:
            self.stopped = True
            rec.state = ipc.STATE_FAILSAFE
        elif code == ipc.MODE:
            if mb.mode > ipc.MODE_SETPOINT:
                return mb.ack(ipc.ACK_REFUSED, ipc.REFUSED_BAD_MODE)
            rec.mode = mb.mode
            if mb.mode == ipc.MODE_SETPOINT:
                rec.theta_ref, rec.psi_ref = mb.arg1, mb.arg2
        mb.ack(ipc.ACK_OK)

    def close(self):
        self.halt.set()
        self.join(5)


@pytest.fixture
def daemon(shm, sock_path):
    """A sidecar with its control socket and a fake loop behind the mailbox."""
    ring, mb = shm
    sc = Sidecar(ring, mb, socket_path=sock_path, mailbox_timeout=2.0).start()
    loop = FakeLoop(ring, mb)
    loop.start()
    yield sc, loop, sock_path
    loop.close()
    sc.stop()


@pytest.fixture(scope="module")
def shared_daemon(tmp_path_factory):
    """One sidecar + fake loop shared by the many bad-request cases (they never reach the loop)."""
    ring = RecordRing.create(capacity=1024)
    mb = Mailbox.create()
    path = str(tmp_path_factory.mktemp("shared") / "ctl.sock")
    sc = Sidecar(ring, mb, socket_path=path).start()
    loop = FakeLoop(ring, mb)
    loop.start()
    yield sc, loop, path
    loop.close()
    sc.stop()
    for obj in (ring, mb):
        obj.close()
        obj.unlink()


def wait_for(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def status(path):
    reply = request(path, {"cmd": "status"})
    assert reply["ok"] is True, reply
    return reply["status"]


# ------------------------------------------------------------------------------------ consumers

def records(*seqs, overrun=()):
    out = []
    for s in seqs:
        rec = TickRecord()
        rec.seq = s
        rec.flags = ipc.FLAG_OVERRUN if s in overrun else 0
        out.append(tuple(getattr(rec, n) for n in ipc.FIELD_NAMES))
    return out


def test_counting_consumer_counts_gaps_and_tells_skipped_slots_apart():
    c = CountingConsumer()
    c.consume(records(0, 1, 2))
    c.consume(records(4, 5))                 # 3 is missing
    c.consume(records(5, 6))                 # a repeat
    c.consume(records(10, 11, overrun={10}))  # 7-9: slots the loop skipped, not lost records
    c.consume([])
    assert c.close() == {"received": 9, "gaps": 2, "missing": 1, "skipped": 1, "skipped_ticks": 3,
                         "first_seq": 0, "last_seq": 11}


def test_bad_consumer_specs_are_refused(shm):
    ring, _ = shm
    with pytest.raises(SidecarError, match="not a registered name"):
        Sidecar(ring, consumers=["nope"])
    with pytest.raises(SidecarError, match="no_such_module"):
        Sidecar(ring, consumers=["no_such_module:Thing"]).start()


def push_through(sc, ring, n: int) -> dict:
    """Push records 0..n-1 into the ring of the started sidecar ``sc``; stop it; its summary."""
    rec = TickRecord()
    for i in range(n):
        rec.seq = i
        assert ring.push(rec)
    return sc.stop()


def test_the_consumer_specs_of_earlier_versions_still_resolve(shm):
    """Older logs and scripts name consumers by their module before the package moved into folders
    (tdfh_rt.mcaplog:McapLogger, ...): each maps to the class of the same name in its new home, and
    a real sidecar builds and runs one given by its old name."""
    import importlib
    assert {"tdfh_rt.mcaplog:McapLogger", "tdfh_rt.consumers:StatusLine",
            "tdfh_rt.telemetry:MavlinkTelemetry", "tdfh_rt.viz:FoxgloveLive",
            "tdfh_rt.sidecar:CountingConsumer"} <= set(OLD_SPECS)
    for old in OLD_SPECS:
        mod, _, attr = resolve_spec(old).partition(":")
        assert mod != old.partition(":")[0] and attr == old.partition(":")[2]
        assert getattr(importlib.import_module(mod), attr).__name__ == attr
    assert resolve_spec("counting") == "tdfh_rt.sidecar.consumers:CountingConsumer"
    ring, _ = shm
    summary = push_through(Sidecar(ring, consumers=["tdfh_rt.sidecar:CountingConsumer"]).start(), ring, 10)
    assert summary["consumers"]["counting"]["received"] == 10


def test_a_failing_consumer_is_reported_and_the_others_go_on(shm):
    ring, _ = shm
    summary = push_through(Sidecar(ring, consumers=[BrokenConsumer, "counting"]).start(), ring, 100)
    assert summary["consumers"]["counting"]["received"] == 100
    assert "disk full" in summary["consumers"]["broken"]["error"]


# ------------------------------------------------------------------------------------ no loss

def paced_producer(ring, n, period_ns=1_000_000, spin_ns=200_000):
    """Push n records on absolute deadlines (sleep, then a short spin). Returns push times (ns)."""
    rec = TickRecord()
    pc = time.perf_counter_ns
    push_ns = [0] * n
    t0 = pc()
    deadline = t0 + period_ns
    for i in range(n):
        while True:
            rem = deadline - pc()
            if rem <= 0:
                break
            if rem > spin_ns:
                time.sleep((rem - spin_ns) * 1e-9)
        now = pc()
        rec.seq = i
        rec.t_loop = (now - t0) * 1e-9
        rec.wake_ns = now - deadline
        a = pc()
        ring.push(rec)
        push_ns[i] = pc() - a
        deadline += period_ns
    return push_ns


def test_no_record_lost_at_1khz_over_20_s():
    """The ring at the loop's pace for 20 s (2.4 times its capacity): every record arrives, in order.
    The daemon's own 60 s run is tests/test_daemon.py::test_no_record_lost_at_1khz_over_60s."""
    ring = RecordRing.create()  # the default capacity
    try:
        threads = threading.active_count()
        sc = Sidecar(ring, consumers=["counting"]).start()
        assert threading.active_count() == threads  # the loop's process gets no thread
        push_ns = paced_producer(ring, 20_000)
        summary = sc.stop()
        push_ns.sort()
        print(f"1 kHz x 20 s: push median {push_ns[10_000]} ns, p99 {push_ns[19_800]} ns, "
              f"max {push_ns[-1]} ns; {summary['batches']} batches")
        counting = summary["consumers"]["counting"]
        assert counting["received"] == 20_000
        assert counting["gaps"] == 0
        assert (counting["first_seq"], counting["last_seq"]) == (0, 19_999)
        assert summary["dropped"] == 0 and ring.dropped == 0
        assert summary["received"] == summary["written"] == 20_000
    finally:
        ring.close()
        ring.unlink()


def test_a_stalled_consumer_makes_the_producer_drop_not_wait(tmp_path):
    ring = RecordRing.create(capacity=256)
    release = tmp_path / "release"
    try:
        sc = Sidecar(ring, consumers=[functools.partial(StallConsumer, str(release)), "counting"]).start()
        rec = TickRecord()
        ring.push(rec)  # seq 0: the sidecar takes it and then hangs in StallConsumer.consume
        assert wait_for(lambda: ring.read == 1)
        n = 20 * ring.capacity
        accepted, slowest = 0, 0
        for i in range(1, n + 1):
            rec.seq = i
            t0 = time.perf_counter_ns()
            accepted += ring.push(rec)
            slowest = max(slowest, time.perf_counter_ns() - t0)
        # all n pushes returned while the consumer was still stuck: push never waited for it
        assert not release.exists() and ring.read == 1
        assert accepted == ring.capacity
        assert ring.dropped == n - ring.capacity
        release.touch()
        assert wait_for(lambda: ring.pending() == 0)
        for i in range(n + 1, n + 11):  # the loop goes on after the consumer catches up
            rec.seq = i
            assert ring.push(rec)
        summary = sc.stop()
        print(f"stalled consumer: slowest push {slowest} ns")
        counting = summary["consumers"]["counting"]
        assert counting["received"] == 1 + ring.capacity + 10
        assert counting["gaps"] == 1 and counting["missing"] == ring.dropped  # counted, not lost
        assert counting["received"] + summary["dropped"] == n + 11
        assert summary["consumers"]["stall"]["batches"] >= 2
    finally:
        ring.close()
        ring.unlink()


# ------------------------------------------------------------------------------------ lifecycle

def test_sigterm_drains_reports_and_writes_the_summary_file(shm, tmp_path):
    ring, _ = shm
    out = tmp_path / "summary.json"
    sc = Sidecar(ring, summary_path=str(out), quiet_time=0.1).start()
    rec = TickRecord()
    for i in range(300):
        rec.seq = i
        ring.push(rec)
    os.kill(sc.pid, signal.SIGINT)  # ignored: Ctrl-C is the loop's to handle
    os.kill(sc.pid, signal.SIGTERM)
    assert wait_for(lambda: not sc.alive)
    summary = sc.stop()
    assert summary["exit"] == "SIGTERM"
    assert summary["consumers"]["counting"]["received"] == 300
    assert json.loads(out.read_text()) == summary


PARENT_DIES = """
import os, sys
from tdfh_rt.ipc import Mailbox, RecordRing
from tdfh_rt.sidecar.process import Sidecar
ring = RecordRing.create(capacity=64)
mb = Mailbox.create()
sc = Sidecar(ring, mb, socket_path=sys.argv[1]).start()
print(sc.pid, flush=True)
os._exit(0)
"""


def gone(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def test_the_sidecar_exits_when_its_parent_dies(sock_path):
    r = subprocess.run([sys.executable, "-c", PARENT_DIES, sock_path], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    pid = int(r.stdout.split()[0])
    assert wait_for(lambda: gone(pid), timeout=10)
    assert not os.path.exists(sock_path)  # it went through its shutdown, which removes the socket


# ------------------------------------------------------------------------------------ control socket

def test_socket_is_0660_and_every_command_round_trips(daemon):
    sc, loop, path = daemon
    st = os.stat(path)
    assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o660

    assert wait_for(lambda: status(path)["state"] == "DISARMED")
    assert request(path, {"cmd": "arm"}) == {"ok": True, "cmd": "arm"}
    assert wait_for(lambda: status(path)["state"] == "ACTIVE")
    again = request(path, {"cmd": "arm"})
    assert again["ok"] is False and again["error"] == ipc.REFUSAL_REASONS[ipc.REFUSED_NOT_DISARMED]

    assert request(path, {"cmd": "mode", "mode": "hold"})["ok"]
    assert wait_for(lambda: status(path)["mode"] == "hold")
    assert request(path, {"cmd": "mode", "mode": "setpoint", "theta": 0.1, "psi": -0.2})["ok"]
    assert wait_for(lambda: status(path)["mode"] == "setpoint")
    s = status(path)
    assert (s["theta_ref"], s["psi_ref"]) == (0.1, -0.2)
    assert request(path, {"cmd": "mode", "mode": "scenario"})["ok"]
    assert request(path, {"cmd": "disarm"})["ok"]
    assert wait_for(lambda: status(path)["state"] == "DISARMED")
    assert request(path, {"cmd": "stop"})["ok"]
    assert loop.stopped

    codes = [c[0] for c in loop.commands]
    assert codes == [ipc.ARM, ipc.ARM, ipc.MODE, ipc.MODE, ipc.MODE, ipc.DISARM, ipc.STOP]
    assert loop.commands[3] == (ipc.MODE, ipc.MODE_SETPOINT, 0.1, -0.2)

    s = status(path)
    for key in ("state", "mode", "t", "theta", "psi", "e_theta", "e_psi", "u_theta", "u_psi",
                "ticks", "dropped", "received"):
        assert key in s, key
    assert s["theta_true"] is None  # NaN is not JSON
    assert s["ticks"] >= s["received"] > 0 and s["dropped"] == 0
    summary = sc.stop()
    assert summary["consumers"]["counting"]["gaps"] == 0
    assert not os.path.exists(path)


@pytest.mark.parametrize("line,needle", [
    (b"{not json", "bad JSON"),
    (b"[1, 2]", "one JSON object"),
    (b'{"command": "arm"}', "missing 'cmd'"),
    (b'{"cmd": "fly"}', 'unknown command "fly"'),
    (b'{"cmd": 3}', "unknown command 3"),
    (b'{"cmd": "arm", "force": true}', "unknown key(s) 'force'"),
    (b'{"cmd": "mode"}', "mode: null is not a mode"),
    (b'{"cmd": "mode", "mode": "acro"}', 'mode: "acro" is not a mode'),
    (b'{"cmd": "mode", "mode": "setpoint", "theta": 0.1}', "'psi' must be a finite number"),
    (b'{"cmd": "mode", "mode": "setpoint", "theta": NaN, "psi": 0}', "'theta' must be a finite number"),
    (b'{"cmd": "mode", "mode": "setpoint", "theta": true, "psi": 0}', "'theta' must be a finite number"),
    (b'{"cmd": "mode", "mode": "hold", "theta": 0.1}', "takes no theta/psi"),
    (b"\xff\xfe", "bad JSON"),
])
def test_bad_requests_get_ok_false_naming_the_problem(shared_daemon, line, needle):
    _, loop, path = shared_daemon
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10)
        s.connect(path)
        s.sendall(line + b"\n" + b'{"cmd": "status"}\n')  # two requests in one write
        f = s.makefile("rb")
        bad = json.loads(f.readline())
        good = json.loads(f.readline())
    assert bad["ok"] is False and needle in bad["error"], bad
    assert good["ok"] is True  # the connection and the server are still fine
    assert loop.commands == []  # nothing reached the loop


def test_an_overlong_request_is_refused(shared_daemon):
    _, loop, path = shared_daemon
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10)
        s.connect(path)
        s.sendall(b"x" * 10_000)
        reply = json.loads(s.makefile("rb").readline())
    assert reply["ok"] is False and "longer than" in reply["error"]
    assert status(path)["ticks"] >= 0 and loop.commands == []


def test_no_loop_behind_the_mailbox_is_an_answer_not_a_hang(shm, sock_path):
    ring, mb = shm
    sc = Sidecar(ring, mb, socket_path=sock_path, mailbox_timeout=0.1).start()
    try:
        assert request(sock_path, {"cmd": "arm"}) == {"ok": False, "cmd": "arm",
                                                      "error": "no answer from the loop"}
        s = status(sock_path)
        assert s["state"] is None and s["ticks"] == 0  # no tick yet: status still answers
        r = ctl("arm", "--socket", sock_path)
        assert r.returncode == EXIT_REFUSED and "no answer from the loop" in r.stderr
    finally:
        sc.stop()


class StallingLoop(FakeLoop):
    """A FakeLoop whose tick stalls for ``stall`` s after it took a command, before it acts and acks
    (a tick descheduled or paused past the command's timeout)."""

    def __init__(self, ring, mb, stall):
        super().__init__(ring, mb)
        self.stall = stall

    def handle(self, code):
        time.sleep(self.stall)
        super().handle(code)


def test_a_command_the_loop_took_is_answered_even_when_its_tick_stalls_past_the_timeout(shm, sock_path):
    # the loop takes the arm within the sidecar's 0.1 s timeout, then stalls 0.4 s (well past the
    # timeout and its 50 ms grace) before it arms and acks: the operator is told the truth, that it
    # was accepted, and not "no answer" for a command the loop acted on
    ring, mb = shm
    sc = Sidecar(ring, mb, socket_path=sock_path, mailbox_timeout=0.1).start()
    loop = StallingLoop(ring, mb, stall=0.4)
    loop.start()
    try:
        assert wait_for(lambda: ring.written > 0)
        t0 = time.monotonic()
        r = ctl("arm", "--socket", sock_path)
        assert r.returncode == 0, r.stderr
        assert time.monotonic() - t0 >= 0.4
        assert [c[0] for c in loop.commands] == [ipc.ARM] and loop.rec.state == ipc.STATE_ACTIVE
        assert status(sock_path)["state"] == "ACTIVE"
    finally:
        loop.close()
        sc.stop()


def test_a_stale_socket_is_replaced_and_a_live_one_refused(shm, sock_path):
    ring, mb = shm
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(sock_path)
    stale.close()  # the file stays, nobody listens: what a killed daemon leaves
    assert os.path.exists(sock_path)
    sc = Sidecar(ring, mb, socket_path=sock_path).start()
    try:
        assert status(sock_path)["sidecar_pid"] == sc.pid
        with pytest.raises(SidecarError, match="another daemon answers"):
            Sidecar(ring, mb, socket_path=sock_path).start()
        assert status(sock_path)["sidecar_pid"] == sc.pid  # the first one is untouched
    finally:
        sc.stop()
    plain = Path(sock_path)
    plain.write_text("not a socket")
    with pytest.raises(SidecarError, match="is not a socket"):
        Sidecar(ring, mb, socket_path=sock_path).start()


# ------------------------------------------------------------------------------------ tdfh-rt ctl

def test_ctl_commands_through_a_real_subprocess(daemon):
    _, loop, path = daemon
    r = ctl("status", "--socket", path, "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["state"] in ipc.STATE_NAMES and isinstance(doc["ticks"], int)
    r = ctl("status", "--socket", path)          # for a person: a block, not a JSON line
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith(f"state     {doc['state']}") and not r.stdout.lstrip().startswith("{")
    assert any(line.startswith("records ") for line in lines) and max(map(len, lines)) < 120

    r = ctl("arm", "--socket", path)
    assert r.returncode == 0 and r.stdout.strip() == "arm: ok", r.stderr
    r = ctl("arm", "--socket", path)
    assert r.returncode == EXIT_REFUSED and ipc.REFUSAL_REASONS[ipc.REFUSED_NOT_DISARMED] in r.stderr and r.stdout == ""

    env = dict(os.environ, TDFH_CTL_SOCKET=path)
    r = ctl("mode", "setpoint", "-0.25", "0.5", env=env)
    assert r.returncode == 0, r.stderr
    assert loop.commands[-1] == (ipc.MODE, ipc.MODE_SETPOINT, -0.25, 0.5)
    r = ctl("status", "--json", env=env)
    assert r.returncode == 0 and json.loads(r.stdout)["mode"] in ipc.MODE_NAMES


@pytest.mark.parametrize("args,needle", [
    (["fly"], "invalid choice"),
    (["mode"], "give a mode"),
    (["mode", "acro"], "'acro' is not a mode"),
    (["mode", "setpoint", "0.1"], "needs THETA PSI"),
    (["mode", "setpoint", "x", "0.1"], "THETA 'x' is not a number"),
    (["mode", "setpoint", "nan", "0.1"], "is not finite"),
    (["mode", "hold", "0.1", "0.2"], "takes no THETA PSI"),
    (["arm", "now"], "takes no arguments"),
    (["status", "--timeout", "0"], "--timeout"),
])
def test_ctl_bad_input_exits_2(args, needle, sock_path, capsys):
    import tdfh_rt.cli.main as cli
    assert cli.main(["ctl", *args, "--socket", sock_path]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_ctl_without_a_daemon_exits_2_with_a_clear_message(tmp_path):
    missing = str(tmp_path / "nobody.sock")
    r = ctl("status", "--socket", missing)
    assert r.returncode == 2
    assert f"no daemon at '{missing}'" in r.stderr and "does not exist" in r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(missing)
    stale.close()
    r = ctl("arm", "--socket", missing)
    assert r.returncode == 2 and "connection refused" in r.stderr and "Traceback" not in r.stderr


def test_the_pipe_carries_whole_objects_and_says_when_the_other_end_is_gone():
    """``sidecar.pipe.Pipe`` over a socket pair: objects arrive whole and in order (one larger
    than the socket's buffer too, sent from a thread), ``poll`` waits for one, a close is EOFError
    (also in the middle of a message), and a length beyond the limit is refused unread."""
    import socket
    import struct
    import threading
    from tdfh_rt.sidecar.pipe import MAX_MESSAGE, Pipe
    a, b = socket.socketpair()
    pa, pb = Pipe(a), Pipe(b)
    assert not pb.poll(0.01)
    big = {"summary": list(range(300_000))}
    t = threading.Thread(target=lambda: (pa.send(["hints"]), pa.send(big), pa.send("stop")))
    t.start()
    assert pb.poll(5) and pb.recv() == ["hints"]
    assert pb.recv() == big and pb.recv() == "stop"
    t.join()
    a.sendall(struct.pack("!I", 100) + b"only part")   # the sender dies in the middle
    pa.close()
    with pytest.raises(EOFError):
        pb.recv()
    pb.close()
    a, b = socket.socketpair()
    a.sendall(struct.pack("!I", MAX_MESSAGE + 1))
    with pytest.raises(OSError, match="allowed"):
        Pipe(b).recv()
    a.close()
    b.close()


def test_the_pipe_refuses_an_oversized_message_before_sending_it_and_a_closed_end(monkeypatch):
    """A message over the limit is refused on the sending side with nothing written (the next one
    still arrives whole); ``poll`` with a negative timeout does not wait, and on a closed end it is
    OSError, which the sidecar's callers handle."""
    import socket
    from tdfh_rt.sidecar import pipe
    a, b = socket.socketpair()
    pa, pb = pipe.Pipe(a), pipe.Pipe(b)
    monkeypatch.setattr(pipe, "MAX_MESSAGE", 100)
    with pytest.raises(OSError, match="at most 100"):
        pa.send("x" * 1000)
    assert not pb.poll(-1)
    pa.send("ok")
    assert pb.poll(5) and pb.recv() == "ok"
    pb.close()
    with pytest.raises(OSError, match="closed"):
        pb.poll(0)
    pa.close()
