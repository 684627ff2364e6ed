"""The shipped unit under a real systemd as PID 1: a Debian container booted with systemd-nspawn.

Run it with ``python -m pytest -q -m container tests/test_container.py`` as root (``.ci/run`` does);
the default run leaves it out. It needs ``systemd-nspawn`` (Debian package ``systemd-container``),
``debootstrap`` and ``nsenter``, and it skips with the reason when one is missing, when the Debian
mirror or the package registry cannot be reached, or when the container does not boot here.

How it works (docs/service.md, "Tested under systemd"):

- **Root file system.** ``debootstrap --variant=minbase`` of Debian 12 with systemd, dbus, python3
  and python3-venv, cached in ``$TDFH_TEST_CACHE`` (default ``/var/cache/tdfh-rt-test``) under a name
  that hashes the suite and the package list. It is built in a temporary folder beside it and
  renamed when complete, so an interrupted build leaves no half root file system behind.
- **Boot.** ``systemd-nspawn --register=no --keep-unit --volatile=overlay -D ROOT -b``. The two
  first flags because the host has no systemd to register with; ``--volatile=overlay`` puts a tmpfs
  over the cached root, so the cache stays pristine and all mounts live and die in nspawn's own
  mount namespace. The source tree is bind-mounted read-only; the pip cache of
  ``$TDFH_TEST_CACHE/pip`` is bind-mounted so that a second run downloads no package again, and
  so is the host's CA bundle (pip trusts it: a host behind a TLS proxy works).
- **Talking to it.** The container's PID 1 is a child of the nspawn process and visible on the host;
  every command runs through ``nsenter -t PID -a`` (all its namespaces) with a clean environment, as
  root or, through ``setpriv``, as a container user. Files in the container are read from the host
  through ``/proc/PID/root`` (the MCAP log, with the mcap library of this venv).
- **Install.** As docs/service.md says: the source copied to ``/usr/src/tdfh-rt``, a venv in
  ``/opt/tdfh-rt`` with ``pip install`` from the package registry, user ``tdfh``, the environment
  file with ``TDFH_BACKEND=sim://``, an empty config, the unit rendered with
  ``python -m tdfh_rt.service render``. Operator ``alice`` is in group ``tdfh``; ``bob`` is not.
- **Clean-up.** ``systemctl poweroff`` in the container, then SIGKILL of its PID 1 and of nspawn if
  they do not end in time; the fixture then checks that no mount of the root is left on the host.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shlex
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from tdfh_rt.control.actuation import ESC_ZERO_US

pytestmark = pytest.mark.container

REPO = Path(__file__).resolve().parents[1]
SUITE = "bookworm"
INCLUDE = "systemd,systemd-sysv,dbus,python3,python3-venv"
MIRROR = os.environ.get("TDFH_TEST_MIRROR", "http://deb.debian.org/debian")
CACHE = Path(os.environ.get("TDFH_TEST_CACHE") or "/var/cache/tdfh-rt-test")
PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
UNIT = "tdfh-rt"
SRC = "/mnt/tdfh-rt-src"
ARM_WAIT = 20      # arm_time is 2 s of loop ticks; an unprivileged loop on a busy machine skips slots
CA = "/etc/tdfh-rt-test-ca.crt"


def host_ca() -> str | None:
    """The host's CA bundle, which pip in the container then trusts too (a host behind a TLS proxy)."""
    for cand in (os.environ.get("PIP_CERT"), os.environ.get("SSL_CERT_FILE"),
                 os.environ.get("REQUESTS_CA_BUNDLE"), "/etc/ssl/certs/ca-certificates.crt"):
        if cand and os.path.isfile(cand):
            return cand
    return None


def _tail(text: str, n: int = 15) -> str:
    return "\n".join(text.strip().splitlines()[-n:])


# ----------------------------------------------------------------------------- the root file system

def rootfs() -> Path:
    """The cached Debian root for the container, built once (atomically) when missing."""
    key = hashlib.sha256(f"{SUITE} minbase {INCLUDE}".encode()).hexdigest()[:10]
    root = CACHE / f"rootfs-{SUITE}-{key}"
    if (root / "usr/bin/python3").exists():
        return root
    CACHE.mkdir(parents=True, exist_ok=True)
    with open(CACHE / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)          # a parallel run builds it once
        if (root / "usr/bin/python3").exists():
            return root
        build = Path(tempfile.mkdtemp(prefix=".build-", dir=CACHE))
        try:
            p = subprocess.Popen(["debootstrap", "--variant=minbase", f"--include={INCLUDE}", SUITE,
                                  str(build / "root"), MIRROR], stdin=subprocess.DEVNULL,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 start_new_session=True)
            try:
                out, _ = p.communicate(timeout=900)
            finally:
                _end_group(p)
            if p.returncode != 0:
                pytest.skip(f"debootstrap of Debian {SUITE} from {MIRROR} failed (exit {p.returncode}), "
                            f"so there is no root file system to boot:\n{_tail(out)}")
            os.rename(build / "root", root)
        finally:
            # debootstrap mounts /proc and /sys in the target; an interrupted one can leave them
            if not _unmount_under(build):
                shutil.rmtree(build, ignore_errors=True)
    return root


def _end_group(p: subprocess.Popen) -> None:
    """End ``p`` and its process group: SIGTERM (debootstrap's trap unmounts), then SIGKILL."""
    for sig, wait in ((signal.SIGTERM, 30), (signal.SIGKILL, 10)):
        if p.poll() is not None:
            return
        try:
            os.killpg(p.pid, sig)
            p.wait(timeout=wait)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass


def mounts_under(path: Path) -> list[str]:
    """Mount points at or below ``path`` (field 5 of /proc/self/mountinfo)."""
    top = str(path)
    points = [ln.split()[4] for ln in Path("/proc/self/mountinfo").read_text().splitlines()]
    return [m for m in points if m == top or m.startswith(top + "/")]


def _unmount_under(path: Path) -> list[str]:
    """Lazily unmount everything below ``path``, deepest first; returns what is still mounted."""
    for m in sorted(mounts_under(path), reverse=True):
        subprocess.run(["umount", "-l", m], capture_output=True)
    return mounts_under(path)


# ----------------------------------------------------------------------------- the container

class Container:
    """A booted systemd-nspawn container; ``sh()`` runs a command in it through nsenter."""

    def __init__(self, root: Path, log: Path):
        self.root = root
        self.log = log
        self.nspawn: subprocess.Popen | None = None
        self.leader: int | None = None

    def boot(self) -> None:
        pip_cache = CACHE / "pip"
        pip_cache.mkdir(parents=True, exist_ok=True)
        binds = [f"--bind-ro={REPO}:{SRC}", f"--bind={pip_cache}:/root/.cache/pip"]
        if host_ca():
            binds.append(f"--bind-ro={host_ca()}:{CA}")
        with open(self.log, "wb") as out:
            self.nspawn = subprocess.Popen(
                ["systemd-nspawn", "--register=no", "--keep-unit", "--quiet", "--volatile=overlay",
                 "-D", str(self.root), *binds, "--console=pipe", "-b"],
                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 60
        while self.leader is None:
            if self.nspawn.poll() is not None or time.monotonic() > deadline:
                pytest.skip("systemd-nspawn could not boot the container here:\n"
                            + _tail(self.log.read_text(errors="replace")))
            self.leader = self._find_leader()
            time.sleep(0.1)
        # Right after the exec of PID 1, systemctl says "offline" (no /run/systemd/system yet) or
        # cannot connect; --wait waits only once it can: retry until then.
        while True:
            p = self.sh("systemctl is-system-running --wait", timeout=120, check=False)
            state = p.stdout.strip()
            if state not in ("", "offline") or time.monotonic() > deadline + 60:
                break
            time.sleep(0.5)
        if state not in ("running", "degraded"):
            pytest.skip(f"the container's systemd did not reach multi-user.target ({state!r}): "
                        f"{p.stderr.strip()}\n" + _tail(self.log.read_text(errors="replace")))

    def _find_leader(self) -> int | None:
        """The container's PID 1: the child of nspawn that is PID 1 in its own PID namespace."""
        pid = self.nspawn.pid
        try:
            children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        except OSError:       # a kernel without CONFIG_PROC_CHILDREN: the parent in /proc/X/stat
            children = []
            for d in Path("/proc").iterdir():
                try:
                    if d.name.isdigit() and (d / "stat").read_text().rsplit(")", 1)[1].split()[1] == str(pid):
                        children.append(d.name)
                except (OSError, IndexError):
                    pass
        for c in children:
            try:
                status = Path(f"/proc/{c}/status").read_text()
            except OSError:
                continue
            nspid = next((ln.split()[1:] for ln in status.splitlines() if ln.startswith("NSpid:")), [])
            if len(nspid) >= 2 and nspid[-1] == "1":
                return int(c)
        return None

    def sh(self, cmd: str, *, user: str | None = None, timeout: float = 60, check: bool = True,
           env: dict | None = None) -> subprocess.CompletedProcess:
        """``cmd`` by ``sh -c`` in the container, as root or as ``user``, with a clean environment."""
        argv = ["nsenter", "-t", str(self.leader), "-a", "--", "env", "-i", f"PATH={PATH}",
                "LANG=C.UTF-8", "HOME=/root" if user is None else "HOME=/tmp"]
        argv += [f"{k}={v}" for k, v in (env or {}).items()]
        if user is not None:
            argv += ["setpriv", f"--reuid={user}", f"--regid={user}", "--init-groups", "--"]
        argv += ["sh", "-c", cmd]
        p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout,
                           stdin=subprocess.DEVNULL)
        if check and p.returncode != 0:
            raise AssertionError(f"in the container{' as ' + user if user else ''}: {cmd!r} exited "
                                 f"{p.returncode}\nstdout: {_tail(p.stdout)}\nstderr: {_tail(p.stderr)}")
        return p

    def path(self, inside: str) -> Path:
        """A path of the container's file system, seen from the host."""
        return Path(f"/proc/{self.leader}/root") / inside.lstrip("/")

    def shutdown(self) -> None:
        if self.nspawn is None:
            return
        if self.leader is not None and self.nspawn.poll() is None:
            try:
                self.sh("systemctl poweroff --no-block", timeout=20, check=False)
            except subprocess.TimeoutExpired:
                pass
            try:
                self.nspawn.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
        for pid in (self.leader, self.nspawn.pid):   # killing the namespace's PID 1 ends all in it
            if pid is not None and self.nspawn.poll() is None:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                try:
                    self.nspawn.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    pass


INSTALL = f"""
set -eu
mkdir -p /usr/src/tdfh-rt
tar -C {SRC} --exclude=./.venv --exclude=./.git --exclude=__pycache__ --exclude=./build \
    --exclude='*.egg-info' -cf - . | tar -C /usr/src/tdfh-rt -xf -
python3 -m venv /opt/tdfh-rt
/opt/tdfh-rt/bin/pip install -q --no-compile --disable-pip-version-check /usr/src/tdfh-rt
ln -sf /opt/tdfh-rt/bin/tdfh-rt /usr/local/bin/tdfh-rt
"""

SETUP = """
set -eu
useradd --system --user-group --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin tdfh
useradd --user-group --no-create-home alice
usermod -aG tdfh alice
useradd --user-group --no-create-home bob
install -d -m 0755 /etc/tdfh-rt
install -m 0644 /usr/src/tdfh-rt/systemd/tdfh-rt.env /etc/tdfh-rt/tdfh-rt.env
sed -i 's|^TDFH_BACKEND=.*|TDFH_BACKEND=sim://|' /etc/tdfh-rt/tdfh-rt.env
touch /etc/tdfh-rt/config.toml
/opt/tdfh-rt/bin/python -m tdfh_rt.service render --template /usr/src/tdfh-rt/systemd/tdfh-rt.service \
    -o /etc/systemd/system/tdfh-rt.service
systemd-analyze verify /etc/systemd/system/tdfh-rt.service
systemctl daemon-reload
"""

REGISTRY_CHECK = ("python3 -c \"import urllib.request, os; urllib.request.urlopen("
                  "os.environ.get('PIP_INDEX_URL') or 'https://pypi.org/simple/pip/', timeout=15)\"")


@pytest.fixture(scope="module")
def ct(tmp_path_factory):
    if os.geteuid() != 0:
        pytest.skip("the container test needs root (systemd-nspawn, debootstrap, nsenter)")
    missing = [t for t in ("systemd-nspawn", "debootstrap", "nsenter", "setpriv")
               if shutil.which(t) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (Debian: apt-get install systemd-container "
                    "debootstrap util-linux)")
    c = Container(rootfs(), tmp_path_factory.mktemp("container") / "nspawn.log")
    try:
        c.boot()
        pip_env = {k: os.environ[k] for k in ("PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL") if k in os.environ
                   and not os.environ[k].startswith("file:")}
        if host_ca():
            pip_env.update(PIP_CERT=CA, SSL_CERT_FILE=CA)
        p = c.sh(INSTALL, timeout=900, check=False, env=pip_env)
        if p.returncode != 0:
            if c.sh(REGISTRY_CHECK, check=False, env=pip_env, timeout=60).returncode != 0:
                pytest.skip("the package registry is unreachable from the container, so the project "
                            f"cannot be installed there:\n{_tail(p.stderr)}")
            raise AssertionError(f"pip install of the project in the container failed:\n{_tail(p.stderr)}")
        c.sh(SETUP)
        yield c
    finally:
        c.shutdown()
        left = mounts_under(c.root)
        assert c.nspawn is None or c.nspawn.poll() is not None, "systemd-nspawn is still running"
        assert not left, f"mounts of the container left on the host: {left}"


# ----------------------------------------------------------------------------- what the tests share

def show(ct: Container, *props: str) -> dict:
    out = ct.sh(f"systemctl show -p {','.join(props)} {UNIT}").stdout
    return dict(ln.split("=", 1) for ln in out.splitlines() if "=" in ln)


def wait_for(what: str, pred, timeout: float, step: float = 0.1):
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(step)


def active(ct: Container) -> dict | None:
    s = show(ct, "ActiveState", "SubState", "MainPID", "StatusText", "NRestarts")
    return s if (s["ActiveState"], s["SubState"]) == ("active", "running") else None


def ctl(ct: Container, action: str, user: str = "alice", check: bool = True):
    return ct.sh(f"tdfh-rt ctl {action}", user=user, check=check, timeout=30)


def state(ct: Container) -> str:
    """The daemon's state from ``ctl status --json``; a daemon that has not yet handed its first
    record to the sidecar answers ``null``, so that is waited out (10 s at most)."""
    deadline = time.monotonic() + 10.0
    while True:
        st = json.loads(ctl(ct, "status --json").stdout)["state"]
        if st is not None or time.monotonic() > deadline:
            return st
        time.sleep(0.2)


def journal(ct: Container, since_cursor: str | None = None) -> str:
    after = f"--after-cursor={shlex.quote(since_cursor)}" if since_cursor else ""
    return ct.sh(f"journalctl --no-pager -o cat {after} -u {UNIT}").stdout


def cursor(ct: Container) -> str:
    out = ct.sh("journalctl --no-pager -n 0 --show-cursor").stdout
    return out.strip().split("cursor: ", 1)[1]


def running(ct: Container) -> dict:
    """The service started from a clean slate (good config, no failed state), active and answering."""
    ct.sh("truncate -s 0 /etc/tdfh-rt/config.toml")
    if not active(ct):
        ct.sh(f"systemctl reset-failed {UNIT}; systemctl start {UNIT}", timeout=90)
    s = wait_for("the unit to be active (running)", lambda: active(ct), 60)
    wait_for("the control socket to answer", lambda: ctl(ct, "status", check=False).returncode == 0, 30)
    if state(ct) != "DISARMED":      # armed or latched by an earlier test: start afresh
        ct.sh(f"systemctl restart {UNIT}", timeout=90)
        return running(ct)
    return s


def procs(ct: Container, main_pid: int) -> dict:
    """For the main process and each descendant: uid, groups, capabilities, limits and, per thread,
    the scheduling policy and priority (/proc/PID/task/TID/stat fields 41 and 40)."""
    script = f"""
import json, os
def kids(p):
    out = []
    for t in os.listdir(f"/proc/{{p}}/task"):
        for c in open(f"/proc/{{p}}/task/{{t}}/children").read().split():
            out += [int(c)] + kids(int(c))
    return out
res = {{}}
for p in [{main_pid}] + kids({main_pid}):
    st = dict(l.split(":", 1) for l in open(f"/proc/{{p}}/status").read().splitlines())
    threads = []
    for t in os.listdir(f"/proc/{{p}}/task"):
        f = open(f"/proc/{{p}}/task/{{t}}/stat").read().rsplit(")", 1)[1].split()
        threads.append({{"tid": int(t), "policy": int(f[38]), "rtprio": int(f[37])}})
    lim = [l for l in open(f"/proc/{{p}}/limits") if l.startswith("Max realtime priority")]
    res[p] = {{"cmd": open(f"/proc/{{p}}/cmdline").read().replace("\\0", " ").strip(),
              "uid": st["Uid"].split(), "gid": st["Gid"].split(), "groups": st["Groups"].split(),
              "cap_eff": st["CapEff"].strip(), "cap_prm": st["CapPrm"].strip(),
              "rtprio_limit": lim[0].split()[3:5] if lim else None, "threads": threads}}
print(json.dumps(res))
"""
    return {int(k): v for k, v in json.loads(ct.sh(f"python3 -c {shlex.quote(script)}").stdout).items()}


def ticks_and_events(path: Path) -> tuple[list[dict], list[dict]]:
    from mcap.reader import make_reader
    from tdfh_rt.logs.ticks import decode_one
    ticks, events = [], []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic == "/tdfh/tick":
                ticks.append(decode_one(channel.message_encoding, message.data))
            elif channel.topic == "/tdfh/events":
                events.append(json.loads(message.data))
    ticks.sort(key=lambda r: r["seq"])
    return ticks, events


def newest_log(ct: Container) -> str:
    out = ct.sh("ls -t $(find /var/log/tdfh-rt -name '*.mcap')").stdout.split()
    assert out, "no MCAP file under /var/log/tdfh-rt"
    return out[0]


# ----------------------------------------------------------------------------- the tests

def test_type_notify_is_active_only_after_ready_and_status_shows_the_status_text(ct):
    """The unit stays ``activating (start)`` while the process sets up; ``active (running)`` comes with
    READY=1, which carries the STATUS= text ``systemctl status`` shows."""
    ct.sh(f"systemctl stop {UNIT}; systemctl reset-failed {UNIT} || true", timeout=30)
    ct.sh(f"systemctl start --no-block {UNIT}")
    seen = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        s = show(ct, "ActiveState", "SubState", "MainPID", "StatusText")
        seen.append(s)
        if s["ActiveState"] in ("active", "failed"):
            break
    before = [s for s in seen if s["ActiveState"] == "activating"]
    assert seen[-1]["ActiveState"] == "active" and seen[-1]["SubState"] == "running", seen[-1]
    assert any(s["SubState"] == "start" and s["MainPID"] != "0" for s in before), \
        f"never saw the started process waiting for READY=1: {seen[:5]}"
    assert all(s["StatusText"] == "" for s in before), "a STATUS= before READY=1?"
    text = seen[-1]["StatusText"]
    assert text.startswith("sim://") and "ffc case 1" in text, text
    status = ct.sh(f"systemctl status --no-pager {UNIT}", check=False).stdout
    assert "active (running)" in status and f'Status: "{text}"' in status, status
    assert "Type=notify" in ct.sh(f"systemctl cat {UNIT}").stdout


def test_the_daemon_runs_as_tdfh_without_capabilities_and_its_children_are_not_realtime(ct):
    s = running(ct)
    main = int(s["MainPID"])
    info = procs(ct, main)
    tdfh_uid = ct.sh("id -u tdfh").stdout.strip()
    dialout = ct.sh("getent group dialout | cut -d: -f3").stdout.strip()
    m = info[main]
    assert set(m["uid"]) == {tdfh_uid}, m["uid"]
    assert dialout in m["groups"], m["groups"]
    assert int(m["cap_eff"], 16) == 0 and int(m["cap_prm"], 16) == 0, (m["cap_eff"], m["cap_prm"])
    assert show(ct, "LimitRTPRIO")["LimitRTPRIO"] == "95"
    children = {p: v for p, v in info.items() if p != main}
    assert children, "no sidecar process under the daemon"
    for p, v in children.items():
        assert all(t["policy"] == 0 and t["rtprio"] == 0 for t in v["threads"]), (v["cmd"], v["threads"])
        assert set(v["uid"]) == {tdfh_uid} and int(v["cap_eff"], 16) == 0, v


CAP_SYS_RESOURCE = 24


def test_the_loop_gets_sched_fifo_through_limitrtprio(ct):
    s = running(ct)
    main = int(s["MainPID"])
    m = procs(ct, main)[main]
    report = [ln for ln in journal(ct).splitlines() if "SCHED_FIFO" in ln or "RLIMIT_RTPRIO" in ln]
    if int(m["rtprio_limit"][1]) < 95:
        # systemd sets LimitRTPRIO= as root before the exec; it cannot raise a hard limit beyond its
        # own without CAP_SYS_RESOURCE. Then this machine cannot show the granted side; the refused
        # side must still be reported as such.
        init = Path(f"/proc/{ct.leader}/status").read_text()
        bnd = int(next(ln.split()[1] for ln in init.splitlines() if ln.startswith("CapBnd:")), 16)
        init_hard = Path(f"/proc/{ct.leader}/limits").read_text()
        init_hard = next(ln.split()[4] for ln in init_hard.splitlines()
                         if ln.startswith("Max realtime priority"))
        assert not bnd >> CAP_SYS_RESOURCE & 1 and init_hard != "unlimited" and int(init_hard) < 95, \
            f"the container could grant LimitRTPRIO=95 but the daemon got {m['rtprio_limit']}"
        assert any("RLIMIT_RTPRIO is" in ln and "LimitRTPRIO=" in ln for ln in report), report
        assert all(t["policy"] == 0 for t in m["threads"]), m["threads"]
        pytest.skip(f"this machine cannot grant LimitRTPRIO=95: the container's PID 1 has a hard "
                    f"RLIMIT_RTPRIO of {init_hard} and no CAP_SYS_RESOURCE to raise it; the daemon "
                    f"reported: {report[-1] if report else '-'}")
    assert m["rtprio_limit"] == ["95", "95"], m["rtprio_limit"]
    fifo = [t for t in m["threads"] if t["policy"] == 1]          # SCHED_FIFO
    assert fifo and all(t["rtprio"] == 80 for t in fifo), m["threads"]
    assert any("SCHED_FIFO priority 80: applied" in ln for ln in report), report


def test_the_control_socket_is_for_group_tdfh_and_ctl_arm_and_stop_work(ct):
    running(ct)
    folder = ct.sh("stat -c '%U:%G %a' /run/tdfh-rt /run/tdfh-rt/ctl.sock").stdout.split("\n")
    assert folder[0] == "tdfh:tdfh 750", folder
    assert folder[1].split()[1] == "660", folder
    p = ctl(ct, "status", user="bob", check=False)
    assert p.returncode == 2 and "permission denied" in p.stderr, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr
    assert state(ct) == "DISARMED"
    p = ctl(ct, "arm", user="bob", check=False)
    assert p.returncode == 2 and "permission denied" in p.stderr
    assert state(ct) == "DISARMED"
    assert "arm: ok" in ctl(ct, "arm").stdout
    wait_for("ACTIVE after ctl arm", lambda: state(ct) == "ACTIVE", ARM_WAIT)
    n0 = show(ct, "NRestarts")["NRestarts"]
    mark = cursor(ct)
    assert "stop: ok" in ctl(ct, "stop").stdout
    s = wait_for("the unit to end after ctl stop",
                 lambda: (lambda v: v if v["ActiveState"] in ("inactive", "failed") else None)(
                     show(ct, "ActiveState", "Result", "NRestarts")), 30)
    # The run ended in FAILSAFE (operator stop), exit 3; SuccessExitStatus=3 makes that a clean stop.
    assert s["ActiveState"] == "inactive" and s["Result"] == "success", s
    assert "final state FAILSAFE (operator stop)" in journal(ct, mark)
    time.sleep(3)     # RestartSec=2: an unwanted restart would have begun by now
    assert show(ct, "ActiveState", "NRestarts") == {"ActiveState": "inactive", "NRestarts": n0}


def test_systemctl_stop_sends_the_zero_command_and_leaves_a_log_that_replay_verifies(ct):
    running(ct)
    ctl(ct, "arm")
    wait_for("ACTIVE", lambda: state(ct) == "ACTIVE", ARM_WAIT)
    wait_for("the rotors to spin",
             lambda: json.loads(ctl(ct, "status --json").stdout)["pulse_mr"] > ESC_ZERO_US + 50, 10)
    time.sleep(1.0)
    log = newest_log(ct)
    mark = cursor(ct)
    ct.sh(f"systemctl stop {UNIT}", timeout=60)
    s = show(ct, "ActiveState", "Result")
    # Result=timeout would mean that TimeoutStopSec ran out and SIGKILL followed. The daemon ended
    # by itself in FAILSAFE (operator stop): exit 3, a success by SuccessExitStatus=3.
    assert s == {"ActiveState": "inactive", "Result": "success"}, s
    j = journal(ct, mark)
    assert "final state FAILSAFE (operator stop)" in j and "Killing" not in j, _tail(j, 30)
    ticks, events = ticks_and_events(ct.path(log))
    flying = [r for r in ticks if r["state_name"] == "ACTIVE" and r["pulse_mr"] > ESC_ZERO_US + 50]
    assert len(flying) > 500, f"only {len(flying)} ACTIVE ticks with the main rotor on"
    last = ticks[-1]
    assert last["pulse_mr"] == ESC_ZERO_US and last["pulse_tr"] == ESC_ZERO_US, last
    assert last["seq"] > flying[-1]["seq"]
    assert last["state_name"] == "FAILSAFE", last
    assert any(e["kind"] == "failsafe" and "operator stop" in e["detail"] for e in events), \
        [e for e in events if e["kind"] != "overrun"]
    p = ct.sh(f"tdfh-rt replay {shlex.quote(log)} --verify", user="alice", check=False, timeout=300)
    assert p.returncode == 0, (p.stdout, p.stderr)


def test_the_watchdog_kills_a_stopped_loop_and_the_restarted_daemon_is_disarmed(ct):
    s = running(ct)
    pid, n0 = s["MainPID"], int(s["NRestarts"])
    ctl(ct, "arm")
    wait_for("ACTIVE", lambda: state(ct) == "ACTIVE", ARM_WAIT)
    mark = cursor(ct)
    ct.sh(f"kill -STOP {pid}")
    s = wait_for("systemd to restart the stopped daemon",
                 lambda: (lambda v: v if v and v["MainPID"] not in (pid, "0") else None)(active(ct)), 60)
    assert int(s["NRestarts"]) == n0 + 1, s
    j = ct.sh(f"journalctl --no-pager --after-cursor={shlex.quote(mark)}").stdout
    assert "Watchdog timeout" in j, _tail(j, 30)
    wait_for("the restarted daemon's socket", lambda: ctl(ct, "status", check=False).returncode == 0, 30)
    assert state(ct) == "DISARMED"
    time.sleep(2)
    assert state(ct) == "DISARMED", "the restarted daemon armed by itself"


def test_restart_on_failure_after_sigkill_comes_back_disarmed(ct):
    s = running(ct)
    pid, n0 = s["MainPID"], int(s["NRestarts"])
    ctl(ct, "arm")
    ct.sh(f"kill -KILL {pid}")
    s = wait_for("the restart after SIGKILL",
                 lambda: (lambda v: v if v and v["MainPID"] not in (pid, "0") else None)(active(ct)), 60)
    assert int(s["NRestarts"]) == n0 + 1, s
    wait_for("the restarted daemon's socket", lambda: ctl(ct, "status", check=False).returncode == 0, 30)
    assert state(ct) == "DISARMED"


def test_a_bad_config_exits_2_and_is_not_restarted(ct):
    running(ct)
    ct.sh("printf '[loop]\\nperiod = \"fast\"\\n' > /etc/tdfh-rt/config.toml")
    mark = cursor(ct)
    p = ct.sh(f"systemctl restart {UNIT}", check=False, timeout=90)
    assert p.returncode != 0
    s = show(ct, "ActiveState", "Result", "ExecMainStatus", "NRestarts")
    # a start by hand resets NRestarts; an automatic restart would count 1
    assert s == {"ActiveState": "failed", "Result": "exit-code", "ExecMainStatus": "2",
                 "NRestarts": "0"}, s
    time.sleep(3)     # RestartSec=2: a restart would have begun by now
    assert show(ct, "ActiveState", "Result", "ExecMainStatus", "NRestarts") == s
    j = journal(ct, mark)
    assert "period" in j and "Traceback" not in j, _tail(j, 20)
    ct.sh(f"truncate -s 0 /etc/tdfh-rt/config.toml; systemctl reset-failed {UNIT}")


def loaded_pydantic(ct: Container, pid: int) -> bool:
    """Whether process ``pid`` has mapped pydantic-core's extension (it imported pydantic)."""
    return "pydantic_core" in ct.sh(f"cat /proc/{pid}/maps").stdout


def test_the_service_keeps_its_caches_and_a_restart_does_not_validate_again(ct):
    """``CacheDirectory=tdfh-rt`` (``$CACHE_DIRECTORY``): a start keeps its validated
    config and its FFC designs in /var/cache/tdfh-rt (tdfh's, 0750), and the next start reads them
    back, so its loop process never imports pydantic, where a start with an empty cache does. Under
    ``ProtectSystem=strict`` and ``ProtectHome=yes`` the daemon had no cache it could write."""
    running(ct)
    ct.sh(f"systemctl stop {UNIT}; rm -rf /var/cache/tdfh-rt/configs /var/cache/tdfh-rt/ffc-designs.json",
          timeout=30)
    first = running(ct)
    assert loaded_pydantic(ct, int(first["MainPID"])), "a start with an empty cache validated nothing"
    # the folder comes from systemd as $CACHE_DIRECTORY; no XDG_CACHE_HOME for the service's programs
    environ = ct.sh(f"tr '\\0' '\\n' < /proc/{first['MainPID']}/environ").stdout.splitlines()
    assert "CACHE_DIRECTORY=/var/cache/tdfh-rt" in environ, environ
    assert not any(e.startswith("XDG_CACHE_HOME=") for e in environ), environ
    assert ct.sh("stat -c '%U %G %a' /var/cache/tdfh-rt").stdout.split() == ["tdfh", "tdfh", "750"]
    entries = ct.sh("ls /var/cache/tdfh-rt/configs").stdout.split()
    assert entries and all(e.endswith(".json") for e in entries), entries
    ct.sh("test -s /var/cache/tdfh-rt/ffc-designs.json")
    ct.sh(f"systemctl restart {UNIT}", timeout=90)
    second = wait_for("the restarted unit",
                      lambda: (lambda v: v if v and v["MainPID"] != first["MainPID"] else None)(active(ct)),
                      60)
    assert not loaded_pydantic(ct, int(second["MainPID"])), \
        "the restarted daemon validated its config again instead of reading the cache"
    wait_for("the restarted daemon's socket", lambda: ctl(ct, "status", check=False).returncode == 0, 30)
    assert state(ct) == "DISARMED"
    # an edited config is validated again, and a bad one is still refused (never cached)
    ct.sh("printf '[loop]\\nperiod = \"fast\"\\n' > /etc/tdfh-rt/config.toml")
    assert ct.sh(f"systemctl restart {UNIT}", check=False, timeout=90).returncode != 0
    assert show(ct, "ExecMainStatus")["ExecMainStatus"] == "2"
    ct.sh(f"truncate -s 0 /etc/tdfh-rt/config.toml; systemctl reset-failed {UNIT}")
