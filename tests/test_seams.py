"""Safety at the seams between processes: the sidecar dying or stopping under a running daemon, the
default control socket (one rule for ``run`` and ``ctl``, a private folder another user cannot sit
on), idle connections that must not lock the operator out, inputs that must never give an internal
error, shared memory left by a killed daemon, and the log of a run that did not end cleanly.

Everything goes through the real processes: ``tdfh-rt run`` in a subprocess with its real sidecar
process, the real Unix socket, ``tdfh-rt ctl`` in a subprocess, the HIL emulator on a real pty, and a
second real user (created with ``useradd``, run with ``setpriv``) for the hijack.
"""

from __future__ import annotations

import json
import os
import pwd
import re
import shutil
import signal
import socket
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from support import PY, Emu
from test_daemon import wait_for
from tdfh_rt import config as C
from tdfh_rt import ipc
from tdfh_rt.cli.ctl import request
from tdfh_rt.sidecar.process import MAX_CLIENTS, SERVICE_DIR, Sidecar
from tdfh_rt.rt.supervisor import SidecarWatch
from tdfh_rt.errors import EXIT_REFUSED

DROP = ("INVOCATION_ID", "NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "TDFH_CTL_SOCKET",
        "XDG_RUNTIME_DIR", "TMPDIR")


def env(**extra):
    """The environment of a user's shell: no systemd variables, no socket overrides."""
    e = {k: v for k, v in os.environ.items() if k not in DROP}
    e.update(extra)
    return e


def tdfh(*args, env_=None, timeout=120):
    return subprocess.run([PY, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          timeout=timeout, env=env_ if env_ is not None else env())


def start(*args, env_=None):
    return subprocess.Popen([PY, "-m", "tdfh_rt", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env_ if env_ is not None else env())


def status(sock=None, env_=None):
    r = tdfh("ctl", *(["--socket", str(sock)] if sock else []), "--timeout", "2", "status", "--json",
             env_=env_, timeout=60)
    return json.loads(r.stdout) if r.returncode == 0 else None


def finish(p, timeout=60):
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert "Traceback" not in err, err
    return out, err


def gone(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    with open(f"/proc/{pid}/stat") as f:   # a zombie nobody reaped yet counts as gone
        return f.read().rsplit(")", 1)[1].split()[0] == "Z"


# ============================================================================ 1. sidecar liveness

def _active_run(tmp_path, *extra, backend=None, name="run", as_json=True):
    sock = tmp_path / f"{name}.sock"
    args = ["run", "--duration", "0", "--quiet", *(["--json"] if as_json else []), "--ctl-socket",
            str(sock), "--log", str(tmp_path / f"{name}.mcap"), *extra]
    if backend:
        args += ["--backend", backend]
    p = start(*args)

    def active():
        if p.poll() is not None:
            raise AssertionError(f"the daemon exited: {p.communicate()}")
        s = status(sock)
        return s if (s or {}).get("state") == "ACTIVE" else None
    return p, sock, wait_for(active, timeout=60, what="ACTIVE")


def _check_lost_run(out, p, how):
    assert p.returncode == 3
    s = json.loads(out)
    assert s["final_state"] == "FAILSAFE" and s["failsafe_reason"] == "sidecar lost"
    fs = [e for e in s["events"] if e["kind"] == "failsafe"]
    assert fs and fs[0]["detail"] == f"sidecar lost: {how}"
    rec = s["records"]
    # the ring's own counters: everything the loop wrote, what reached the sidecar, the rest lost
    assert isinstance(rec["written"], int) and rec["written"] > 1000
    assert 0 < rec["received"] < rec["written"]
    assert rec["lost"] == rec["written"] - rec["received"] > 0
    assert s["sidecar"]["lost"] == how
    assert 0 < s["sidecar"]["detected_ns"] <= s["sidecar"]["zero_command_ns"]
    assert "unfinished" in s["log"]["stopped"] and "log recover" in s["log"]["stopped"]
    return s


def test_sigkill_of_the_sidecar_latches_failsafe_and_the_log_recovers(tmp_path):
    p, sock, st_ = _active_run(tmp_path)
    time.sleep(0.5)
    os.kill(st_["sidecar_pid"], signal.SIGKILL)
    out, err = finish(p)
    _check_lost_run(out, p, "killed by SIGKILL")
    # the control socket went with the sidecar: ctl says so (exit 2) and the stale file is removed
    r = tdfh("ctl", "--socket", str(sock), "--timeout", "1", "status")
    assert r.returncode == 2 and "no daemon" in r.stderr
    assert not sock.exists()
    # what was logged is readable, and says that the run did not end cleanly
    log, fixed = tmp_path / "run.mcap", tmp_path / "fixed.mcap"
    assert tdfh("log", "info", str(log)).returncode == 2          # unfinished: says to recover it
    r = tdfh("log", "recover", str(log), str(fixed))
    assert r.returncode == 0 and "no clean end" in r.stdout, r.stderr
    info = json.loads(tdfh("log", "info", "--json", str(fixed)).stdout)
    assert info["clean_end"] is False and info["channels"]["/tdfh/tick"]["messages"] > 500
    from tdfh_rt.logs import reader as replay
    events = replay.load(fixed).events
    assert events[-1]["kind"] == "end" and "no clean end" in events[-1]["detail"]
    r = tdfh("replay", str(fixed), "--verify")
    assert r.returncode == 0 and "no clean end" in r.stdout


def test_the_text_summary_of_a_lost_sidecar_names_the_losses_and_the_zero_command(tmp_path):
    """Without --json, a person reads: the records lost with the sidecar, when the zero command went
    out after the loss, and the unfinished log once (it was printed twice, as an event and as the
    log's line)."""
    p, _, st_ = _active_run(tmp_path, as_json=False)
    time.sleep(0.5)
    os.kill(st_["sidecar_pid"], signal.SIGKILL)
    out, err = finish(p)
    assert p.returncode == 3, err
    text = out + err
    assert re.search(r"records dropped 0, lost [1-9]\d* \(never drained: the sidecar was lost\)", text), text
    assert re.search(r"sidecar lost \(killed by SIGKILL\): the zero command went out \d+\.\d{3} ms after "
                     "the loss was noticed", text), text
    assert text.count("the file is unfinished") == 1, text


def test_a_stopped_sidecar_counts_as_lost_and_is_reaped(tmp_path):
    p, sock, st_ = _active_run(tmp_path, name="stop")
    pid = st_["sidecar_pid"]
    os.kill(pid, signal.SIGSTOP)
    try:
        out, err = finish(p)
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    _check_lost_run(out, p, "stopped by SIGSTOP")
    assert gone(pid)


def test_a_lost_sidecar_in_lockstep_does_not_hang_the_loop(tmp_path):
    """Lockstep waits for the logger when the ring is full: a dead logger must end that wait."""
    sock = tmp_path / "ls.sock"
    p = start("run", "--lockstep", "--duration", "3000", "--quiet", "--json", "--ctl-socket", str(sock),
              "--log", str(tmp_path / "ls.mcap"))
    st_ = wait_for(lambda: p.poll() is None and status(sock), timeout=60, what="the socket")
    time.sleep(1.0)
    os.kill(st_["sidecar_pid"], signal.SIGKILL)
    out, err = finish(p, timeout=60)
    assert p.returncode == 3, err
    s = json.loads(out)
    assert s["failsafe_reason"] == "sidecar lost" and s["records"]["lost"] > 0


def test_sigterm_stops_the_daemon_and_prints_the_summary(tmp_path):
    p, sock, st_ = _active_run(tmp_path, name="term")
    p.send_signal(signal.SIGTERM)
    out, err = finish(p)
    assert p.returncode == 3
    s = json.loads(out)
    assert s["failsafe_reason"] == "operator stop" and s["records"]["written"] == s["records"]["received"]


def test_sidecar_watch_tells_dead_stopped_and_stalled_apart(tmp_path):
    """The watch on a real sidecar process and ring: stalled (a consumer blocked), then dead."""
    ring = ipc.RecordRing.create(capacity=64)
    try:
        release = tmp_path / "release"
        side = Sidecar(ring, consumers=[(StallConsumer, {"release_path": str(release)})]).start()
        watch = SidecarWatch(side.pid, ring, stall_ms=100.0)
        rec = ipc.TickRecord()
        now = 0
        assert watch.check(now) == ""
        ring.push(rec)
        assert wait_for(lambda: ring.read == 1, what="the first pop")
        for _ in range(3):
            ring.push(rec)           # the consumer is blocked on the first batch: nobody pops these
        assert watch.check(now) == ""
        assert watch.check(now + 50_000_000) == ""
        assert watch.check(now + 150_000_000).startswith("stalled: no record drained for")
        os.kill(side.pid, signal.SIGSTOP)
        assert wait_for(lambda: watch.check(0) == "stopped by SIGSTOP", what="stopped")
        os.kill(side.pid, signal.SIGKILL)
        assert wait_for(lambda: watch.check(0) == "killed by SIGKILL", what="killed")
        assert side.kill("test")["exitcode"] == -signal.SIGKILL
    finally:
        ring.close()
        ring.unlink()


class StallConsumer:
    """Blocks in consume() until a file exists: a sidecar that is alive but drains nothing."""

    def __init__(self, release_path):
        self.release_path = release_path

    def consume(self, records):
        while not os.path.exists(self.release_path):
            time.sleep(0.01)

    def close(self):
        return {}


def test_hil_sigkill_of_the_sidecar_sends_the_zero_command_from_the_host(tmp_path):
    cfg = tmp_path / "hil.toml"
    cfg.write_text("[esc]\narm_time = 0.5\n[bridge]\nreconnect_s = 0.05\nwatchdog_max_ms = 255\n"
                   "rx_queue = 64\n[safety]\nstale_ms = 250\n")
    emu = Emu(tmp_path, "hil", "--watchdog-ms", "250", config=cfg)
    try:
        p, sock, st_ = _active_run(tmp_path, "--arm", "--config", str(cfg),
                                   backend=f"serial://{emu.link}", name="hil")
        time.sleep(0.5)
        t_kill = time.perf_counter_ns()
        os.kill(st_["sidecar_pid"], signal.SIGKILL)
        out, err = finish(p)
        time.sleep(0.1)
    finally:
        summary = emu.stop()
    s = _check_lost_run(out, p, "killed by SIGKILL")
    assert s["sidecar"]["zero_command_ns"] > t_kill
    m = summary["mcu"]
    assert m["outputs"]["mr_us"] == 800 and m["outputs"]["tr_us"] == 800 and not m["armed"]
    # the host stopped the rotors itself: any MCU watchdog trip came after its last command
    for w in summary["watchdog"]:
        assert w["t_s"] >= summary["last_command_s"]


# ============================================================================ 3, 6. the default socket

def _no_service():
    if os.path.isdir(SERVICE_DIR):
        pytest.skip(f"{SERVICE_DIR} exists here: the default socket is the service's")


@pytest.fixture
def shared_tmp():
    """A folder like /tmp (root's, mode 1777) for the per-user fallback, so that the tests do not
    share the machine's /tmp/tdfh-rt-UID with other runs."""
    d = tempfile.mkdtemp(prefix="tdfh-seams-", dir="/tmp")
    os.chmod(d, 0o1777)
    yield Path(d)
    shutil.rmtree(d, ignore_errors=True)


@pytest.mark.parametrize("xdg", [False, True])
def test_run_then_ctl_arm_with_no_flags(shared_tmp, xdg):
    """The README line ``tdfh-rt run --no-auto-arm --duration 0 & tdfh-rt ctl arm``, with and without
    XDG_RUNTIME_DIR; neither side is told the socket."""
    _no_service()
    e = env(TMPDIR=str(shared_tmp))
    uid = os.geteuid()
    if xdg:
        x = shared_tmp / "xdg"
        x.mkdir(mode=0o700)
        e["XDG_RUNTIME_DIR"] = str(x)
        folder = x / "tdfh-rt"
    else:
        folder = shared_tmp / f"tdfh-rt-{uid}"
    p = start("run", "--no-auto-arm", "--duration", "0", "--no-log", "--quiet", "--json", env_=e)
    try:
        wait_for(lambda: p.poll() is None and status(env_=e), timeout=60, what="the daemon")
        assert stat.S_IMODE(os.lstat(folder).st_mode) == 0o700
        assert stat.S_IMODE(os.stat(folder / "ctl.sock").st_mode) == 0o660
        r = tdfh("ctl", "arm", env_=e)
        assert r.returncode == 0 and r.stdout.strip() == "arm: ok", r.stderr
        wait_for(lambda: (status(env_=e) or {}).get("state") == "ACTIVE", what="ACTIVE")
        # the scenario mode restarts from t = 0: refused while armed, even when it is the mode
        r = tdfh("ctl", "mode", "scenario", env_=e)
        assert r.returncode == EXIT_REFUSED and "not allowed while armed" in r.stderr
        assert tdfh("ctl", "disarm", env_=e).returncode == 0
        assert tdfh("ctl", "stop", env_=e).returncode == 0
        out, err = finish(p)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert not (folder / "ctl.sock").exists()


def test_ctl_to_a_daemon_that_hangs_up_says_so(tmp_path):
    """A daemon shutting down accepts a connection and closes it (or resets it) unanswered: ctl says
    that, exit 2, not 'Broken pipe'. The peer is a real Unix socket that hangs up at once."""
    path = tmp_path / "gone.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(path))
    srv.listen(8)

    def hang_up():
        for _ in range(2):
            c, _ = srv.accept()
            c.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # a reset
            c.close()
    t = threading.Thread(target=hang_up, daemon=True)
    t.start()
    try:
        for _ in range(2):
            r = tdfh("ctl", "--socket", str(path), "--timeout", "5", "status")
            assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
            assert f"the daemon at '{path}' closed the connection without a reply (it is shutting down?)" \
                in r.stderr, r.stderr
    finally:
        srv.close()


def test_ctl_answers_at_once_when_no_run_would_serve_its_socket(tmp_path):
    """With no daemon for its socket, ctl says so at once instead of waiting its --timeout for one
    that is starting; a run on another socket does not make it wait (the README line, where ctl
    waits for the run that is starting, is test_the_readme_line_runs_as_written)."""
    missing = tmp_path / "none.sock"
    # a wait would take the whole --timeout and end in TimeoutExpired here
    r = tdfh("ctl", "--socket", str(missing), "--timeout", "600", "status", timeout=60)
    assert r.returncode == 2 and "the socket does not exist and no tdfh-rt run" in r.stderr, r.stderr
    other = tmp_path / "other.sock"
    p = start("run", "--no-auto-arm", "--duration", "0", "--no-log", "--quiet", "--json",
              "--ctl-socket", str(other))
    try:
        wait_for(lambda: p.poll() is None and status(other), timeout=60, what="the daemon")
        r = tdfh("ctl", "--socket", str(missing), "--timeout", "600", "status", timeout=60)
        assert r.returncode == 2 and "no tdfh-rt run" in r.stderr, r.stderr
        assert tdfh("ctl", "--socket", str(other), "stop").returncode == 0
        finish(p)
    finally:
        if p.poll() is None:
            p.kill()


def test_which_processes_count_as_a_run_for_ctl():
    from tdfh_rt.cli.ctl import run_socket_arg
    assert run_socket_arg(["/v/bin/tdfh-rt", "run", "--ctl-socket", "a.sock"]) == "a.sock"
    assert run_socket_arg(["tdfh-rt", "run", "--ctl-socket=/s/c.sock"]) == "/s/c.sock"
    assert run_socket_arg(["python3", "-m", "tdfh_rt", "run", "--lockstep"]) is None   # default rule
    assert run_socket_arg(["python3", "-m", "hil", "can", "--", "--arm"]) is None      # in-process
    assert run_socket_arg(["tdfh-rt", "hil", "can", "--", "--ctl-socket", "h.sock"]) == "h.sock"
    for argv in (["python3", "-m", "tdfh_rt", "ctl", "status"], ["tdfh-rt", "sim"],
                 ["python3", "-c", "import tdfh_rt"], ["bash", "-c", "tdfh-rt run"], [""],
                 ["python3", "-m", "hil", "serial", "--link", "/tmp/l"]):
        assert run_socket_arg(argv) is False, argv


def test_help_of_run_and_ctl_state_the_same_default():
    from tdfh_rt.sidecar.process import SOCKET_RULE
    for args in (["run", "--help"], ["ctl", "--help"]):
        text = " ".join(tdfh(*args, env_=env(COLUMNS="2000")).stdout.split())
        assert " ".join(SOCKET_RULE.split()) in text, args
    doc = " ".join((Path(__file__).parent.parent / "docs" / "daemon.md").read_text().split())
    assert "${TMPDIR:-/tmp}/tdfh-rt-UID/ctl.sock" in doc and "$XDG_RUNTIME_DIR/tdfh-rt/ctl.sock" in doc


@pytest.mark.parametrize("make,needle", [
    (lambda f: (f.mkdir(), os.chmod(f, 0o777)), "group or world writable"),
    (lambda f: (f.mkdir(), os.chmod(f, 0o720)), "group or world writable"),
    (lambda f: (f.with_name("elsewhere").mkdir(mode=0o700), f.symlink_to(f.with_name("elsewhere"))),
     "is a symlink"),
    (lambda f: f.write_text("x"), "is not a folder"),
])
def test_an_unsafe_fallback_folder_is_refused_by_run_and_ctl(shared_tmp, make, needle):
    _no_service()
    folder = shared_tmp / f"tdfh-rt-{os.geteuid()}"
    make(folder)
    e = env(TMPDIR=str(shared_tmp))
    r = tdfh("run", "--lockstep", "--duration", "1", "--no-log", env_=e)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = tdfh("ctl", "stop", env_=e)
    assert r.returncode == 2 and needle in r.stderr and "stop: ok" not in r.stdout, r.stderr


ATTACKER = "tdfh-seams-attacker"
HIJACK = """
import json, os, socket, sys
folder = sys.argv[1]
os.mkdir(folder, 0o777)
os.chmod(folder, 0o777)
s = socket.socket(socket.AF_UNIX)
s.bind(os.path.join(folder, "ctl.sock"))
os.chmod(os.path.join(folder, "ctl.sock"), 0o777)
s.listen(4)
print("listening", flush=True)
s.settimeout(20)
try:
    while True:
        c, _ = s.accept()
        c.recv(4096)
        c.sendall(b'{"ok": true, "cmd": "stop"}\\n')   # a fake "stop: ok"
        c.close()
except OSError:
    pass
"""


@pytest.fixture
def attacker():
    """A second real local user, run with setpriv; skipped where root cannot make one."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create a second user (useradd) and run as it (setpriv)")
    for tool in ("useradd", "userdel", "setpriv"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed")
    created = False
    try:
        pw = pwd.getpwnam(ATTACKER)
    except KeyError:
        r = subprocess.run(["useradd", "--no-create-home", "--shell", "/usr/sbin/nologin", ATTACKER],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"useradd failed: {r.stderr.strip()}")
        created = True
        pw = pwd.getpwnam(ATTACKER)
    yield pw
    if created:
        subprocess.run(["userdel", ATTACKER], capture_output=True)


def test_a_folder_pre_created_by_another_user_is_refused(shared_tmp, attacker):
    """Another local user pre-creates the fallback folder (mode 777) and answers on the socket path:
    the operator's ctl must not take its "ok" for the daemon's, and the daemon must not start there."""
    _no_service()
    folder = shared_tmp / f"tdfh-rt-{os.geteuid()}"
    evil = subprocess.Popen(["setpriv", f"--reuid={attacker.pw_uid}", f"--regid={attacker.pw_gid}",
                             "--clear-groups", PY, "-c", HIJACK, str(folder)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={"PATH": os.environ.get("PATH", "")}, cwd="/")
    try:
        assert evil.stdout.readline().strip() == "listening", evil.stderr.read()
        assert os.stat(folder).st_uid == attacker.pw_uid
        e = env(TMPDIR=str(shared_tmp))
        r = tdfh("ctl", "stop", env_=e)
        assert r.returncode == 2 and "stop: ok" not in r.stdout
        assert f"belongs to uid {attacker.pw_uid}" in r.stderr, r.stderr
        r = tdfh("run", "--lockstep", "--duration", "1", "--no-log", env_=e)
        assert r.returncode == 2 and f"belongs to uid {attacker.pw_uid}" in r.stderr, r.stderr
        assert sorted(os.listdir(folder)) == ["ctl.sock"]      # nothing of ours went in there
    finally:
        evil.kill()
        evil.communicate()


# ============================================================================ 4. idle connections

def test_forty_idle_connections_never_lock_out_stop_disarm_status(tmp_path):
    sock = tmp_path / "idle.sock"
    p = start("run", "--duration", "0", "--no-log", "--quiet", "--json", "--ctl-socket", str(sock))
    held = []
    try:
        wait_for(lambda: p.poll() is None and (status(sock) or {}).get("state") == "ACTIVE", timeout=60,
                 what="ACTIVE")
        for _ in range(40):
            c = socket.socket(socket.AF_UNIX)
            c.connect(str(sock))
            held.append(c)
        time.sleep(0.3)
        st_ = status(sock)
        assert st_ is not None and st_["state"] == "ACTIVE"
        assert request(str(sock), {"cmd": "disarm"}, timeout=10)["ok"]
        r = tdfh("ctl", "--socket", str(sock), "stop")
        assert r.returncode == 0 and r.stdout.strip() == "stop: ok", r.stderr
        out, err = finish(p)
        # the idle ones were closed to make room, each told why
        told = 0
        for c in held[:40 - MAX_CLIENTS]:
            c.settimeout(5)
            data = c.recv(4096)
            told += b"longest idle" in data
        assert told >= 1
    finally:
        for c in held:
            c.close()
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert json.loads(out)["final_state"] == "DISARMED"


# ============================================================================ 7. no internal error

DEEP = [("[" * n + "]" * n) for n in (100, 990, 1000, 2040)]
HUGE = ["1" + "0" * 400, "1e400", "-1e400", str(2 ** 1100)]


@pytest.fixture(scope="module")
def live_daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    sock = tmp / "fuzz.sock"
    p = start("run", "--no-auto-arm", "--duration", "0", "--no-log", "--quiet", "--json",
              "--ctl-socket", str(sock))
    wait_for(lambda: p.poll() is None and status(sock), timeout=60, what="the daemon")
    yield sock, p
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    finish(p)


def _raw(sock, line: bytes) -> dict:
    c = socket.socket(socket.AF_UNIX)
    c.settimeout(10)
    try:
        c.connect(str(sock))
        c.sendall(line + b"\n")
        buf = b""
        while b"\n" not in buf:
            chunk = c.recv(65536)
            if not chunk:
                break
            buf += chunk
    finally:
        c.close()
    return json.loads(buf.split(b"\n", 1)[0])


@pytest.mark.parametrize("line", [
    *[d.encode() for d in DEEP],
    *[('{"cmd": ' + d + "}").encode() for d in DEEP],
    *[('{"cmd": "mode", "mode": ' + d + "}").encode() for d in DEEP],
    *[('{"cmd": "mode", "mode": "setpoint", "theta": ' + h + ', "psi": 0}').encode() for h in HUGE],
    *[('{"cmd": "mode", "mode": "setpoint", "theta": 0.1, "psi": ' + d + "}").encode() for d in DEEP],
])
def test_deep_nesting_and_huge_numbers_get_a_clean_refusal(live_daemon, line):
    sock, p = live_daemon
    reply = _raw(sock, line[:4000])
    assert reply["ok"] is False and "internal error" not in reply["error"], reply
    assert len(reply["error"]) < 400


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(10 ** 330), max_value=10 ** 330)
    | st.floats(allow_nan=False) | st.text(max_size=20)
    | st.sampled_from(["arm", "disarm", "status", "mode", "setpoint", "hold", "scenario"]),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(
        st.sampled_from(["cmd", "mode", "theta", "psi", "x"]) | st.text(max_size=5), children, max_size=4),
    max_leaves=30)


@st.composite
def requests_(draw):
    kind = draw(st.integers(0, 3))
    if kind == 0:
        v = draw(json_values)
    elif kind == 1:
        v = {"cmd": draw(st.sampled_from(["mode", "arm", "disarm", "status", "bogus"])),
             "mode": draw(json_values), "theta": draw(json_values), "psi": draw(json_values)}
    else:
        depth = draw(st.integers(1, 2000))
        inner = json.dumps(draw(json_values))
        wrap = draw(st.sampled_from(["[%s]", '{"cmd": %s}', '{"cmd": "mode", "mode": %s}', '{"a": %s}']))
        text = inner
        for _ in range(depth):
            text = wrap % text
            if len(text) > 4000:
                break
        return text.encode()
    return json.dumps(v).encode()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(line=requests_())
def test_fuzzed_requests_never_give_an_internal_error(live_daemon, line):
    sock, p = live_daemon
    if len(line) > 4000 or b"\n" in line:
        return
    reply = _raw(sock, line)
    assert isinstance(reply["ok"], bool)
    assert "internal error" not in json.dumps(reply), (line[:200], reply)
    assert p.poll() is None


def test_a_500_deep_config_exits_2_naming_the_file_and_the_key(tmp_path):
    f = tmp_path / "deep.toml"
    f.write_text("[loop]\nperiod = " + "[" * 500 + "]" * 500 + "\n")
    r = tdfh("run", "--config", str(f), "--lockstep", "--no-log")
    assert r.returncode == 2, r.stderr
    assert str(f) in r.stderr and "loop.period" in r.stderr and "nested too deeply" in r.stderr
    assert "internal error" not in r.stderr and "Traceback" not in r.stderr


toml_leaf = st.sampled_from(["1", "0.5", '"x"', "true", "[]", "{}", "inf", "nan"])


@st.composite
def toml_docs(draw):
    depth = draw(st.integers(1, 700))
    opens = draw(st.lists(st.sampled_from(["[", "{a = "]), min_size=depth, max_size=depth))
    text = draw(toml_leaf)
    for o in reversed(opens):
        text = f"[{text}]" if o == "[" else "{a = " + text + "}"
    table = draw(st.sampled_from(["", "[loop]\n", "[safety]\n", "[[x]]\n"]))
    key = draw(st.sampled_from(["period", "k", "stale_ms"]))
    return f"{table}{key} = {text}\n", depth


@settings(max_examples=60, deadline=None)
@given(doc=toml_docs())
def test_fuzzed_nested_toml_is_a_config_error_never_a_crash(doc):
    text, depth = doc
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "c.toml"
        f.write_text(text)
        with pytest.raises(C.ConfigError) as e:   # no such value is valid anywhere in the schema
            C.load(str(f), "paper")
        assert str(f) in str(e.value)
        if depth > C.MAX_TOML_DEPTH:
            assert "nested too deeply" in str(e.value)


# ============================================================================ also: shared memory

LEAK = """
import time
from tdfh_rt import ipc
ring = ipc.RecordRing.create(capacity=64)
mb = ipc.Mailbox.create()
print(ring.name, mb.name, flush=True)
time.sleep(120)
"""


def test_blocks_left_by_a_sigkill_of_the_whole_group_are_cleaned_at_the_next_start(tmp_path):
    shm = Path("/dev/shm")
    if not shm.is_dir():
        pytest.skip("no /dev/shm")
    leaker = subprocess.Popen([PY, "-c", LEAK], stdout=subprocess.PIPE, text=True, start_new_session=True)
    names = leaker.stdout.readline().split()
    assert len(names) == 2 and all((shm / n).exists() for n in names)
    # a live daemon's blocks are never touched
    assert not set(names) & set(ipc.clean_stale_blocks())
    os.killpg(leaker.pid, signal.SIGKILL)      # nobody is left to unlink them
    leaker.wait(10)
    time.sleep(0.3)
    assert all((shm / n).exists() for n in names)
    # a block of another name pattern, or of a live pid, stays
    mine = ipc.RecordRing.create(capacity=64)
    try:
        r = tdfh("run", "--lockstep", "--duration", "1", "--no-log", "--ctl-socket", str(tmp_path / "s"))
        assert r.returncode == 0, r.stderr
        assert "removed" in r.stderr and all(n in r.stderr for n in names)
        assert not any((shm / n).exists() for n in names)
        assert (shm / mine.name).exists()
    finally:
        mine.close()
        mine.unlink()


def test_a_daemon_killed_alone_has_its_blocks_removed_by_its_sidecar(tmp_path):
    """SIGKILL of the daemon's process only (not its group): the sidecar sees its parent gone,
    finishes the log (a whole file), and unlinks the daemon's ring and mailbox, which nobody else would until the
    next start. No resource tracker warns of leaked blocks (none is started)."""
    shm = Path("/dev/shm")
    if not shm.is_dir():
        pytest.skip("no /dev/shm")
    p, sock, st_ = _active_run(tmp_path)
    blocks = [n for n in os.listdir(shm) if ipc.ring.block_creator(n) == p.pid]
    assert len(blocks) == 2, os.listdir(shm)
    side = st_["sidecar_pid"]
    os.kill(p.pid, signal.SIGKILL)
    out, err = p.communicate(timeout=60)
    assert p.returncode == -signal.SIGKILL
    wait_for(lambda: not Path(f"/proc/{side}").exists() or None, timeout=30, what="the sidecar's exit")
    assert not [n for n in blocks if (shm / n).exists()]
    assert "resource_tracker" not in err and "leaked" not in err, err
    log = tmp_path / "run.mcap"
    r = tdfh("log", "info", str(log))
    assert r.returncode == 0 and "check: OK" in r.stdout, r.stdout + r.stderr    # finished whole


def test_the_readme_line_runs_as_written(shared_tmp, tmp_path):
    """The README's ``tdfh-rt run --no-auto-arm --duration 0 & tdfh-rt ctl arm``, verbatim, in a
    shell: ctl waits for the daemon that is starting."""
    _no_service()
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    line = next(x for x in readme.splitlines() if "& tdfh-rt ctl arm" in x).split("#")[0].strip()
    assert line == "tdfh-rt run --no-auto-arm --duration 0 & tdfh-rt ctl arm"
    e = env(TMPDIR=str(shared_tmp), PATH=f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}")
    script = f"{line}; sleep 3; tdfh-rt ctl status --json; tdfh-rt ctl stop; wait"
    r = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=120, env=e,
                       cwd=tmp_path)
    out = r.stdout.splitlines()
    assert out and out[0] == "arm: ok", r.stderr
    assert json.loads(out[1])["state"] in ("ARMING", "ACTIVE")
    assert out[2] == "stop: ok"
    assert "final state FAILSAFE (operator stop)" in r.stderr and "Traceback" not in r.stderr
    assert list((tmp_path / "logs").glob("*.mcap"))        # the run's log, in daemon.log_dir
