"""The service: sd_notify over real AF_UNIX datagram sockets (a path in a tmp folder and an abstract
name), the systemd unit rendered with the installed console script and checked by systemd-analyze,
the environment file and the udev rule."""

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from tdfh_rt.rt import sdnotify


# ================================================================================ sd_notify

from tdfh_rt import fileio, service

@pytest.fixture
def path_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    yield path, s
    s.close()


@pytest.fixture
def abstract_socket():
    name = f"tdfh-rt-test-{uuid.uuid4().hex}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    yield "@" + name, s
    s.close()


def recv(s) -> str:
    return s.recv(4096).decode()


def nothing_waiting(s) -> bool:
    s.setblocking(False)
    try:
        s.recv(4096)
        return False
    except BlockingIOError:
        return True
    finally:
        s.settimeout(2.0)


@pytest.mark.parametrize("kind", ["path", "abstract"])
def test_functions_send_one_datagram_each(kind, path_socket, abstract_socket, monkeypatch):
    addr, s = path_socket if kind == "path" else abstract_socket
    monkeypatch.setenv("NOTIFY_SOCKET", addr)
    assert sdnotify.ready() is True
    assert recv(s) == "READY=1"
    assert sdnotify.watchdog() is True
    assert recv(s) == "WATCHDOG=1"
    assert sdnotify.status("ACTIVE theta 0.1\npsi 0.2") is True
    assert recv(s) == "STATUS=ACTIVE theta 0.1 psi 0.2"
    assert sdnotify.ready("armed: no") is True
    assert recv(s) == "READY=1\nSTATUS=armed: no"
    assert sdnotify.stopping() is True
    assert recv(s) == "STOPPING=1"
    assert sdnotify.notify("EXTEND_TIMEOUT_USEC=1000000") is True
    assert recv(s) == "EXTEND_TIMEOUT_USEC=1000000"
    assert nothing_waiting(s)


@pytest.mark.parametrize("kind", ["path", "abstract"])
def test_notifier_keeps_one_socket(kind, path_socket, abstract_socket):
    addr, s = path_socket if kind == "path" else abstract_socket
    env = {"NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "2000000"}
    with sdnotify.Notifier(env) as n:
        assert n.enabled
        assert n.address == (addr if kind == "path" else b"\0" + addr[1:].encode())
        assert n.watchdog_interval_s == 2.0 and n.ping_interval_s == 1.0
        fd = n._sock.fileno()
        assert n.ready("set up") and recv(s) == "READY=1\nSTATUS=set up"
        for _ in range(3):
            assert n.watchdog() and recv(s) == "WATCHDOG=1"
        assert n.status("DISARMED") and recv(s) == "STATUS=DISARMED"
        assert n.stopping() and recv(s) == "STOPPING=1"
        assert n._sock.fileno() == fd  # the same socket throughout
        assert not n._sock.getblocking()
        assert (n.sent, n.dropped) == (6, 0)
    assert not n.enabled and n.watchdog() is False


def test_progress_pings_at_half_the_watchdog_interval(path_socket):
    addr, s = path_socket
    n = sdnotify.Notifier({"NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "2000000"})
    t0 = 5_000_000_000
    # one call per 1 ms tick over 3.5 s of loop time: pings at 0, 1, 2 and 3 s
    pinged = [t for t in range(t0, t0 + 3_500_000_000, 1_000_000) if n.progress(t)]
    assert pinged == [t0, t0 + 1_000_000_000, t0 + 2_000_000_000, t0 + 3_000_000_000]
    assert [recv(s) for _ in pinged] == ["WATCHDOG=1"] * 4
    assert nothing_waiting(s)
    n.close()


def test_progress_without_a_watchdog_sends_nothing(path_socket):
    addr, s = path_socket
    n = sdnotify.Notifier({"NOTIFY_SOCKET": addr})
    assert n.watchdog_interval_s is None and n.ping_interval_s is None
    assert not any(n.progress(t) for t in range(0, 10_000_000_000, 1_000_000_000))
    assert nothing_waiting(s)
    n.close()


def _fail_if_stuck(signum, frame):
    raise AssertionError("a notification blocked on a full receive queue")


def test_a_full_receiver_drops_the_ping_and_never_blocks(path_socket):
    addr, s = path_socket  # nobody reads: its receive queue fills up
    n = sdnotify.Notifier({"NOTIFY_SOCKET": addr})
    assert not n._sock.getblocking()
    old = signal.signal(signal.SIGALRM, _fail_if_stuck)
    signal.alarm(20)  # a blocking send would wait on the full queue forever
    try:
        results = [n.watchdog() for _ in range(5000)]
        assert results[0] is True and results[-1] is False
        assert n.dropped > 0 and n.sent + n.dropped == 5000
        # STATUS is non-blocking too; READY retries for about a second, then gives up
        assert n.status("x") is False
        t0 = time.monotonic()
        assert n.ready() is False
        assert time.monotonic() - t0 >= 0.9
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    # once the reader drains its queue, pings get through again
    s.setblocking(False)
    try:
        while s.recv(4096):
            pass
    except BlockingIOError:
        pass
    assert n.watchdog() is True
    n.close()


def test_a_vanished_socket_is_a_dropped_message_not_an_error(tmp_path):
    path = str(tmp_path / "gone.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    n = sdnotify.Notifier({"NOTIFY_SOCKET": path})
    s.close()
    os.unlink(path)
    assert n.watchdog() is False and n.dropped == 1
    assert sdnotify.notify("READY=1", {"NOTIFY_SOCKET": path}) is False


def test_not_under_systemd():
    env = {"PATH": "/usr/bin"}
    assert sdnotify.socket_address(env) is None
    assert sdnotify.notify("READY=1", env) is False
    assert sdnotify.under_systemd(env) is False
    assert sdnotify.watchdog_interval_s(env) is None
    n = sdnotify.Notifier(env)
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.progress(10**12) is False
    assert (n.sent, n.dropped) == (0, 0)
    # unsupported address kinds count as "not under systemd" for notification
    assert sdnotify.socket_address({"NOTIFY_SOCKET": "vsock:2:1234"}) is None
    assert sdnotify.socket_address({"NOTIFY_SOCKET": "@"}) is None
    assert sdnotify.socket_address({"NOTIFY_SOCKET": "relative.sock"}) is None


def test_not_under_systemd_in_a_real_process():
    env = {k: v for k, v in os.environ.items()
           if k not in ("NOTIFY_SOCKET", "INVOCATION_ID", "WATCHDOG_USEC", "WATCHDOG_PID")}
    code = ("from tdfh_rt.rt import sdnotify as n; "
            "print(n.under_systemd(), n.ready(), n.watchdog_interval_s(), n.Notifier().enabled)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["False", "False", "None", "False"], out.stderr


def test_under_systemd():
    assert sdnotify.under_systemd({"INVOCATION_ID": "0123456789abcdef0123456789abcdef"})
    assert sdnotify.under_systemd({"NOTIFY_SOCKET": "/run/systemd/notify"})
    assert not sdnotify.under_systemd({"INVOCATION_ID": ""})


def test_watchdog_interval_honours_watchdog_pid():
    me = str(os.getpid())
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": me}) == 2.0
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "2000000",
                                         "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "x"}) is None
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "500000"}) == 0.5


def test_a_child_process_sees_the_watchdog_as_not_its_own(path_socket):
    """systemd sets WATCHDOG_PID to the main process; a child that inherits the environment must
    not ping on its behalf."""
    addr, s = path_socket
    env = dict(os.environ, NOTIFY_SOCKET=addr, WATCHDOG_USEC="2000000", WATCHDOG_PID=str(os.getpid()))
    code = "from tdfh_rt.rt import sdnotify as n; print(n.watchdog_interval_s(), n.Notifier().ping_interval_s)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["None", "None"], out.stderr


# ======================================================================= the unit and its companions

ROOT = Path(__file__).resolve().parents[1]
SYSTEMD = ROOT / "systemd"
UNIT = SYSTEMD / "tdfh-rt.service"
RULES = SYSTEMD / "99-tdfh-rt.rules"
ENVFILE = SYSTEMD / "tdfh-rt.env"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed "
                                   "(.ci/run installs Debian's systemd package)")
EXEC_TAIL = " run --config ${TDFH_CONFIG} --backend ${TDFH_BACKEND} $TDFH_ARGS"


def unit_entries(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) for every assignment of a systemd unit file, in order."""
    out, section, pending = [], None, ""
    for raw in text.splitlines():
        line = pending + raw.strip() if pending else raw.strip()
        pending = ""
        if not line or line[0] in "#;":
            continue
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if line.startswith("["):
            assert line.endswith("]"), line
            section = line[1:-1]
            continue
        assert "=" in line and section, f"not an assignment: {line!r}"
        key, value = line.split("=", 1)
        out.append((section, key.strip(), value.strip()))
    return out


def service_keys(text: str) -> dict[str, list[str]]:
    keys: dict[str, list[str]] = {}
    for section, key, value in unit_entries(text):
        if section == "Service":
            keys.setdefault(key, []).append(value)
    return keys


def installed_script() -> str:
    path = service.default_exec()
    assert path, "the tdfh-rt console script is not installed"
    return path


def rendered(tmp_path: Path) -> Path:
    out = tmp_path / "tdfh-rt.service"
    out.write_text(service.render_unit(installed_script()))
    return out


def verify(unit: Path) -> tuple[int, str]:
    """systemd-analyze verify: its exit code and every line it printed."""
    p = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True,
                       cwd=unit.parent, timeout=120)
    return p.returncode, (p.stdout + p.stderr).strip()


# ------------------------------------------------------------------------------------ rendering

def test_the_installed_script_is_the_one_beside_this_interpreter():
    path = installed_script()
    assert os.path.isabs(path) and os.access(path, os.X_OK)
    beside = Path(sys.executable).parent / "tdfh-rt"
    assert path == str(beside.absolute()) or path == shutil.which("tdfh-rt")


def test_render_changes_only_the_program_of_execstart():
    exe = installed_script()
    template = UNIT.read_text()
    text = service.render_unit(exe)
    changed = [(a, b) for a, b in zip(template.splitlines(), text.splitlines()) if a != b]
    assert len(template.splitlines()) == len(text.splitlines())
    assert changed == [("ExecStart=/usr/local/bin/tdfh-rt" + EXEC_TAIL, f"ExecStart={exe}" + EXEC_TAIL)]


def test_render_escapes_and_quotes_the_path():
    tpl = "[Service]\nExecStart=/usr/local/bin/tdfh-rt run\n"
    assert "ExecStart=\"/opt/bench venv/bin/tdfh-rt\" run" in service.render_unit(
        "/opt/bench venv/bin/tdfh-rt", tpl)
    assert "ExecStart=/opt/100%%/$$HOME/tdfh-rt run" in service.render_unit("/opt/100%/$HOME/tdfh-rt", tpl)
    with pytest.raises(service.RenderError, match="absolute"):
        service.render_unit("bin/tdfh-rt", tpl)
    with pytest.raises(service.RenderError, match="exactly one ExecStart"):
        service.render_unit("/usr/bin/tdfh-rt", "[Service]\nType=notify\n")
    with pytest.raises(service.RenderError, match="exactly one ExecStart"):
        service.render_unit("/usr/bin/tdfh-rt", tpl + "ExecStart=/bin/true\n")


def test_render_command_line(tmp_path):
    out = tmp_path / "unit.service"
    p = subprocess.run([sys.executable, "-m", "tdfh_rt.service", "render", "-o", str(out)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert out.read_text() == service.render_unit(installed_script())
    # a program that is not there (a typo) is refused, exit 2, and nothing is written
    for missing in ("/nonexistent/tdfh-rt", str(tmp_path)):
        p = subprocess.run([sys.executable, "-m", "tdfh_rt.service", "render", "--exec", missing,
                            "-o", str(out)], capture_output=True, text=True)
        assert p.returncode == 2 and p.stdout == "", p.stderr
        assert f"--exec: '{missing}' is not an executable file" in p.stderr and "Traceback" not in p.stderr
        assert out.read_text() == service.render_unit(installed_script())
        assert not list(tmp_path.glob("*.bak*"))
    p = subprocess.run([sys.executable, "-m", "tdfh_rt.service", "render", "--exec", "relative"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "absolute" in p.stderr
    p = subprocess.run([sys.executable, "-m", "tdfh_rt.service", "render", "--template",
                        str(tmp_path / "missing.service")], capture_output=True, text=True)
    assert p.returncode == 2 and "cannot read the template" in p.stderr


# ----------------------------------------------------------------------------- systemd-analyze

@needs_analyze
def test_systemd_analyze_verify_accepts_the_rendered_unit(tmp_path):
    code, output = verify(rendered(tmp_path))
    assert code == 0 and output == "", output


@needs_analyze
def test_verify_catches_what_it_should(tmp_path):
    """The check above can fail: a missing program fails verify, an unknown key prints a warning."""
    good = service.render_unit(installed_script())
    missing = tmp_path / "a" / "tdfh-rt.service"
    missing.parent.mkdir()
    missing.write_text(service.render_unit("/nonexistent/bin/tdfh-rt", UNIT.read_text()))
    code, output = verify(missing)
    assert code != 0 and "/nonexistent/bin/tdfh-rt" in output
    typo = tmp_path / "b" / "tdfh-rt.service"
    typo.parent.mkdir()
    typo.write_text(good.replace("WatchdogSec=2", "WatchdogSecs=2"))
    code, output = verify(typo)
    assert "Unknown key 'WatchdogSecs'" in output


@needs_analyze
def test_security_exposure_is_low(tmp_path):
    unit = rendered(tmp_path)
    p = subprocess.run([ANALYZE, "security", "--offline=yes", str(unit)], capture_output=True,
                       text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 0, p.stderr
    m = re.search(r"Overall exposure level for tdfh-rt\.service: (\d+\.\d+)", p.stdout)
    assert m, p.stdout[-500:]
    assert float(m.group(1)) <= 2.5, p.stdout
    failed = {line.split()[1] for line in p.stdout.splitlines() if line.startswith("✗")}
    # what the unit grants on purpose (docs/service.md), and nothing of the core hardening
    assert "RestrictRealtime=" in failed and "PrivateDevices=" in failed
    for key in ("NoNewPrivileges=", "ProtectSystem=", "ProtectHome=", "PrivateTmp=", "User=/DynamicUser=",
                "ProtectKernelTunables=", "ProtectControlGroups=", "LockPersonality=",
                "MemoryDenyWriteExecute=", "SystemCallArchitectures=", "AmbientCapabilities="):
        assert key not in failed, key


def syscalls(group: str, seen=None) -> set[str]:
    """The system calls of a systemd-analyze syscall-filter group, nested groups expanded."""
    seen = set() if seen is None else seen
    if group in seen:
        return set()
    seen.add(group)
    p = subprocess.run([ANALYZE, "syscall-filter", group], capture_output=True, text=True, check=True)
    out: set[str] = set()
    for line in p.stdout.splitlines()[1:]:
        word = line.strip()
        if not word or word.startswith("#"):
            continue
        out |= syscalls(word, seen) if word.startswith("@") else {word}
    return out


@needs_analyze
def test_the_syscall_filter_keeps_what_the_realtime_setup_and_notify_need():
    keys = service_keys(UNIT.read_text())
    allowed: set[str] = set()
    denied: set[str] = set()
    for value in keys["SystemCallFilter"]:
        target = denied if value.startswith("~") else allowed
        for group in value.lstrip("~").split():
            target |= syscalls(group) if group.startswith("@") else {group}
    effective = allowed - denied
    needed = {"sched_setscheduler", "sched_getscheduler", "sched_setaffinity", "sched_getaffinity",
              "mlockall", "munlockall", "prctl", "socket", "sendto", "clock_nanosleep", "fork",
              "clone", "execve", "ioctl", "setrlimit", "prlimit64"}
    assert needed <= effective, sorted(needed - effective)
    assert "setuid" not in effective and "reboot" not in effective  # the filter does filter
    assert keys["SystemCallErrorNumber"] == ["EPERM"]


# ------------------------------------------------------------------------------------- the keys

def test_unit_keys(monkeypatch):
    keys = service_keys(UNIT.read_text())
    one = {k: v[-1] for k, v in keys.items()}
    assert one["Type"] == "notify" and one["NotifyAccess"] == "main"
    assert float(one["WatchdogSec"]) == 2.0
    assert one["Restart"] == "on-failure" and one["RestartPreventExitStatus"] == "2"
    assert 80 <= int(one["LimitRTPRIO"]) <= 99  # at least apply_realtime's default priority
    assert one["LimitMEMLOCK"] == "infinity"
    assert (one["User"], one["Group"], one["SupplementaryGroups"]) == ("tdfh", "tdfh", "dialout")
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "ProtectKernelTunables",
                "ProtectKernelModules", "ProtectControlGroups", "LockPersonality", "RestrictSUIDSGID",
                "MemoryDenyWriteExecute"):
        assert one[key] == "yes", key
    assert one["ProtectSystem"] == "strict"
    assert "/var/log/tdfh-rt" in one["ReadWritePaths"].split()
    assert one["LogsDirectory"] == "tdfh-rt" and one["WorkingDirectory"] == "/var/log/tdfh-rt"
    assert one["RuntimeDirectory"] == "tdfh-rt" and one["RuntimeDirectoryMode"] == "0750"
    # the caches of past starts: the unit's CacheDirectory=, which systemd passes as
    # $CACHE_DIRECTORY; no XDG_CACHE_HOME that every program of the service would inherit
    assert one["CacheDirectory"] == "tdfh-rt" and one["CacheDirectoryMode"] == "0750"
    env = dict(kv.split("=", 1) for kv in " ".join(keys["Environment"]).split())
    assert "XDG_CACHE_HOME" not in env and "CACHE_DIRECTORY" not in env
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("CACHE_DIRECTORY", "/var/cache/" + one["CacheDirectory"])
    assert fileio.cache_dir() == Path("/var/cache") / one["CacheDirectory"]
    # an XDG_CACHE_HOME of the user's own comes first; a relative or empty CACHE_DIRECTORY, or the
    # cache folder of another service that started this process, is not taken
    monkeypatch.setenv("XDG_CACHE_HOME", "/srv/c")
    assert fileio.cache_dir() == Path("/srv/c/tdfh-rt")
    monkeypatch.delenv("XDG_CACHE_HOME")
    for odd in ("", "cache", ":/var/cache/tdfh-rt", "/var/cache/ci-runner", "tdfh-rt"):
        monkeypatch.setenv("CACHE_DIRECTORY", odd)
        assert fileio.cache_dir() == Path.home() / ".cache" / "tdfh-rt"
    assert set(one["RestrictAddressFamilies"].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN",
                                                           "AF_NETLINK"}
    assert one["EnvironmentFile"] == "-/etc/tdfh-rt/tdfh-rt.env"
    assert one["ExecStart"] == "/usr/local/bin/tdfh-rt" + EXEC_TAIL
    assert one["CapabilityBoundingSet"] == "" and one["AmbientCapabilities"] == ""
    # the serial ports stay reachable
    assert one["DevicePolicy"] == "closed"
    assert {"char-ttyACM rw", "char-ttyUSB rw"} <= set(keys["DeviceAllow"])


def test_unit_leaves_out_what_would_break_the_realtime_loop():
    keys = service_keys(UNIT.read_text())
    for key in ("CPUSchedulingPolicy", "CPUSchedulingPriority", "CPUSchedulingResetOnFork",
                "RestrictRealtime", "PrivateDevices", "PrivateUsers", "PrivateNetwork", "DynamicUser"):
        assert key not in keys, key
    # not as a setting anywhere, in any section (the comment that explains why may name it)
    assert not re.search(r"^\s*CPUScheduling\w*\s*=", service.render_unit(installed_script()), re.M)


def test_environment_file_matches_the_unit_and_the_udev_rule():
    env = {}
    for line in ENVFILE.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, value = line.split("=", 1)
            assert re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), key
            env[key] = value
    assert {"TDFH_CONFIG", "TDFH_BACKEND", "TDFH_ARGS"} <= set(env)
    assert os.path.isabs(env["TDFH_CONFIG"])
    assert "--arm" not in env["TDFH_ARGS"].split()
    symlink = re.search(r'SYMLINK\+="([^"]+)"', RULES.read_text()).group(1)
    assert env["TDFH_BACKEND"] == f"serial:///dev/{symlink}"
    # the unit names every variable it reads, and gives each a default
    unit = UNIT.read_text()
    defaults = service_keys(unit)["Environment"][0].split()
    assert {d.split("=")[0] for d in defaults} == {"TDFH_CONFIG", "TDFH_BACKEND", "TDFH_ARGS"}


# -------------------------------------------------------------------------------------- udev

MATCH_KEYS = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "NAME", "SUBSYSTEM", "SUBSYSTEMS", "DRIVER",
              "DRIVERS", "SYMLINK", "TAG", "TAGS", "TEST", "PROGRAM", "RESULT", "ATTR", "ATTRS",
              "SYSCTL", "ENV", "CONST"}
ASSIGN_KEYS = {"NAME", "SYMLINK", "OWNER", "GROUP", "MODE", "SECLABEL", "ATTR", "SYSCTL", "ENV",
               "TAG", "RUN", "LABEL", "GOTO", "IMPORT", "OPTIONS"}
WITH_ATTR = {"ATTR", "ATTRS", "SYSCTL", "ENV", "CONST", "TEST", "IMPORT", "RUN", "SECLABEL"}
TOKEN = re.compile(r'\s*([A-Z_]+)(?:\{([^}]*)\})?\s*(==|!=|\+=|-=|:=|=)\s*"((?:[^"\\]|\\.)*)"\s*(,|$)')


def parse_udev_rules(text: str) -> list[list[tuple[str, str | None, str, str]]]:
    """udev rules syntax: each rule a comma-separated list of KEY[{attr}] OP "value"; the match keys
    take == or !=, the assignment keys = += -= :=. Raises ValueError on the first bad token."""
    rules = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        if line.rstrip().endswith("\\"):
            raise ValueError(f"line {n}: continuation lines are not used here")
        pos, rule = 0, []
        while pos < len(line.rstrip()):
            m = TOKEN.match(line, pos)
            if not m:
                raise ValueError(f"line {n}: cannot parse at column {pos + 1}: {line[pos:pos + 30]!r}")
            key, attr, op, value, _ = m.groups()
            is_match = op in ("==", "!=")
            if is_match and key not in MATCH_KEYS or not is_match and key not in ASSIGN_KEYS:
                raise ValueError(f"line {n}: {key} does not take {op}")
            if (attr is not None) != (key in WITH_ATTR) and key not in ("IMPORT", "RUN", "SECLABEL"):
                raise ValueError(f"line {n}: {key} {'needs' if attr is None else 'takes no'} {{attribute}}")
            if key == "MODE" and not re.fullmatch(r"0?[0-7]{3,4}", value):
                raise ValueError(f"line {n}: MODE {value!r} is not an octal mode")
            rule.append((key, attr, op, value))
            pos = m.end()
        rules.append(rule)
    return rules


def test_udev_rule_syntax_and_content():
    rules = parse_udev_rules(RULES.read_text())
    assert len(rules) == 1
    rule = {(k, a, op): v for k, a, op, v in rules[0]}
    assert rule[("SUBSYSTEM", None, "==")] == "tty"
    assert re.fullmatch(r"[0-9a-f]{4}", rule[("ATTRS", "idVendor", "==")])
    assert re.fullmatch(r"[0-9a-f]{4}", rule[("ATTRS", "idProduct", "==")])
    assert rule[("SYMLINK", None, "+=")] == "tdfh-mcu"
    assert rule[("GROUP", None, "=")] == "dialout"
    assert rule[("MODE", None, "=")] == "0660"
    assert rule[("ENV", "ID_MM_DEVICE_IGNORE", "=")] == "1"
    assert "placeholder" in RULES.read_text().lower()


@pytest.mark.parametrize("bad", [
    'SUBSYSTEM="tty", SYMLINK+="x"',          # a match key assigned
    'SUBSYSTEM=="tty", GROUP=="dialout"',      # an assignment key matched
    'SUBSYSTEM=="tty" SYMLINK+="x"',           # a missing comma
    'ATTRS=="1209", SYMLINK+="x"',             # ATTRS without {attribute}
    'SUBSYSTEM=="tty", MODE="rw-rw----"',      # not an octal mode
    'SUBSYSTEM=="tty", SYMLINK+="x',           # an unterminated value
])
def test_the_udev_parser_rejects_broken_rules(bad):
    with pytest.raises(ValueError):
        parse_udev_rules(bad)


def _udevadm_has_verify() -> bool:
    exe = shutil.which("udevadm")
    if not exe:
        return False
    p = subprocess.run([exe, "verify", "--help"], capture_output=True, text=True)
    return p.returncode == 0


@pytest.mark.skipif(not _udevadm_has_verify(),
                    reason="no `udevadm verify` here (udev >= 254 has it; Debian 12 ships 252)")
def test_udevadm_verify_accepts_the_rule():
    p = subprocess.run(["udevadm", "verify", str(RULES)], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr


# ----------------------------------------------------------------------------------- the sandbox

def test_the_software_runs_under_memory_deny_write_execute():
    """MemoryDenyWriteExecute=yes: numpy, scipy, ctypes (calls and callbacks) and a simulation run
    with the kernel's equivalent, prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN)."""
    code = textwrap.dedent("""
        import ctypes, sys
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(65, 1, 0, 0, 0) != 0:
            print("unsupported"); sys.exit(0)
        import numpy, scipy.linalg, scipy.signal
        from tdfh_rt.cli import main as cli
        from tdfh_rt.rt import rtsetup
        from tdfh_rt.rt import sdnotify
        assert ctypes.CFUNCTYPE(ctypes.c_int)(lambda: 7)() == 7
        rc = cli.main(["sim", "--case", "1", "--controller", "ffc,lqr", "--duration", "2",
                       "--jobs", "1", "--no-progress", "--json"])
        print("ok", rc)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    if p.stdout.strip() == "unsupported":
        pytest.skip("this kernel has no PR_SET_MDWE (Linux >= 6.3)")
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == "ok 0"


def test_no_path_of_this_checkout_in_the_shipped_files():
    root = str(ROOT)
    for f in [*SYSTEMD.iterdir(), ROOT / "docs" / "service.md"]:
        assert root not in f.read_text(), f


def test_service_render_as_a_subcommand(capsys, tmp_path):
    """register() adds `service render` to an argparse command line such as tdfh-rt's."""
    import argparse
    from tdfh_rt.cli import service as service_command
    program = tmp_path / "bin" / "tdfh-rt"
    program.parent.mkdir()
    program.write_text("#!/bin/sh\n")
    program.chmod(0o755)
    p = argparse.ArgumentParser(prog="tdfh-rt")
    service_command.register(p.add_subparsers(dest="command"))
    args = p.parse_args(["service", "render", "--exec", str(program)])
    assert args.func(args) == 0
    out = capsys.readouterr()
    assert f"ExecStart={program}" + EXEC_TAIL in out.out.splitlines()
