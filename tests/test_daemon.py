"""`tdfh-rt run` and `tdfh-rt ctl` as a user runs them: real processes, a real control socket,
a real sd_notify datagram socket, signals, exit codes."""

import json
import os
import signal
import socket
import stat
import subprocess
import sys
import time

import pytest
from tdfh_rt.errors import EXIT_REFUSED


def _no_log(args):
    # runs write no MCAP file unless a test asks for one (tests/test_logging.py does)
    if args and args[0] == "run" and "--log" not in args:
        return [*args, "--no-log"]
    return list(args)


def tdfh(*args, env=None, timeout=180):
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *_no_log(args)], capture_output=True,
                          text=True, timeout=timeout, env=env)


def start(*args, env=None):
    return subprocess.Popen([sys.executable, "-m", "tdfh_rt", *_no_log(args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


def ctl(sock, *args):
    return tdfh("ctl", "--socket", str(sock), *args, timeout=30)


def wait_for(pred, timeout=20.0, what="condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def status(sock):
    r = ctl(sock, "status", "--json")
    if r.returncode != 0:
        return None
    return json.loads(r.stdout)


def stopped(p, sock, timeout=30) -> dict:
    """``ctl stop`` to the run ``p``, then its exit code (0) and its JSON summary."""
    assert ctl(sock, "stop").returncode == 0
    out, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, err
    return json.loads(out)


def clean_env(**extra):
    env = {k: v for k, v in os.environ.items()
           if k not in ("INVOCATION_ID", "NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    env.update(extra)
    return env


@pytest.mark.parametrize("sim_args,url", [
    (["--case", "3", "--controller", "ffc"], "sim://"),
    (["--case", "5", "--controller", "lqr-paper", "--actuation", "realistic", "--seed", "3"],
     "sim://?actuation=realistic&seed=3"),
])
def test_lockstep_run_is_bit_identical_to_sim(sim_args, url, tmp_path):
    s = tdfh("sim", "--duration", "30", "--json", *sim_args)
    assert s.returncode == 0, s.stderr
    ref = json.loads(s.stdout)["runs"][0]
    case = sim_args[sim_args.index("--case") + 1]
    ctrl = sim_args[sim_args.index("--controller") + 1]
    r = tdfh("run", "--lockstep", "--backend", url, "--case", case, "--controller", ctrl,
             "--duration", "30", "--json", "--ctl-socket", str(tmp_path / "c.sock"), env=clean_env())
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["ise_theta"] == ref["ise_theta"] and out["ise_psi"] == ref["ise_psi"]
    assert out["ise_theta_true"] == ref["ise_theta_true"]
    assert out["final_state"] == "DISARMED" and out["completed"]
    for key in ("ise_theta", "ise_psi", "ticks", "overruns", "final_state", "events", "loop"):
        assert key in out
    for key in ("wake_lateness_us", "compute_us", "completion_us", "sample_age_us"):
        assert set(out["loop"][key]) == {"p50", "p99", "p999", "max"}
    assert {"overruns", "missed_gt_1ms", "realtime"} <= set(out["loop"])
    # every tick's record plus the final one (final state, zero command) reached the consumer
    assert out["records"]["dropped"] == 0 and out["records"]["received"] == out["ticks"] + 1
    assert all({"t", "t_scenario", "kind", "detail"} <= set(e) for e in out["events"])


def test_failsafe_run_exits_3_and_reports_it(tmp_path):
    r = tdfh("run", "--lockstep", "--backend", "sim://?fault=estop@1.5", "--duration", "10", "--json",
             "--stats-json", str(tmp_path / "stats.json"), "--ctl-socket", str(tmp_path / "c.sock"),
             env=clean_env())
    assert r.returncode == 3, r.stderr
    out = json.loads(r.stdout)
    assert out["final_state"] == "FAILSAFE" and out["failsafe_reason"] == "MCU e-stop"
    trip = [e for e in out["events"] if e["kind"] == "failsafe"][0]
    assert trip["t"] == pytest.approx(3.5, abs=0.002)            # loop time: 2 s of ARMING first
    assert trip["t_scenario"] == pytest.approx(1.5, abs=0.002)   # the time the operator sees
    human = tdfh("run", "--lockstep", "--backend", "sim://?fault=estop@1.5", "--duration", "10",
                 "--ctl-socket", str(tmp_path / "h.sock"), env=clean_env())
    assert human.returncode == 3 and "failsafe at t = 1.500 s: MCU e-stop" in human.stderr, human.stderr
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert set(stats) >= {"wake_lateness_us", "compute_us", "completion_us", "sample_age_us",
                          "overruns", "missed_gt_1ms", "realtime"}


@pytest.mark.parametrize("args,needle", [
    (["--backend", "tcp://x"], "unknown scheme 'tcp://'"),
    (["--backend", "sim://?seed=-1"], "seed must be"),
    (["--case", "9"], "--case: '9'"),
    (["--controller", "pid"], "unknown controller 'pid'"),
    (["--duration", "-5"], "--duration"),
    (["--mode", "setpoint"], "needs --setpoint"),
    (["--mode", "setpoint", "--setpoint", "2.0", "0"], "--setpoint: theta 2.0"),
    (["--config", "/nonexistent.toml"], "no such file"),
    (["--stats-json", "/nonexistent/dir/s.json"], "does not exist"),
    (["--stats-json", f"{__file__}/s.json"], f"'{__file__}' is not a folder"),
    (["--log", f"{__file__}/x.mcap"], f"'{__file__}' is not a folder"),
    (["--no-log", "--log", "x.mcap"], "--log and --no-log contradict each other"),
    (["--frobnicate"], "unrecognized arguments"),
])
def test_bad_input_exits_2(args, needle):
    r = tdfh("run", "--lockstep", *args, env=clean_env())
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert needle in r.stderr and "Traceback" not in r.stderr


def test_a_ctl_socket_in_a_missing_folder_is_refused_and_nothing_is_created(tmp_path):
    """As --log FILE: the folder of an explicit --ctl-socket (or $TDFH_CTL_SOCKET) must exist; the
    start is refused (exit 2, the folder named) before the sidecar starts, and no folder appears."""
    sock = tmp_path / "nodir" / "sub" / "ctl.sock"
    r = tdfh("run", "--lockstep", "--duration", "1", "--quiet", "--ctl-socket", str(sock),
             env=clean_env())
    assert r.returncode == 2, r.stderr
    assert f"--ctl-socket: folder '{sock.parent}' does not exist" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "nodir").exists()
    r = tdfh("run", "--lockstep", "--duration", "1", "--quiet",
             env=dict(clean_env(), TDFH_CTL_SOCKET=str(sock)))
    assert r.returncode == 2 and "$TDFH_CTL_SOCKET: folder" in r.stderr, r.stderr
    assert not (tmp_path / "nodir").exists()
    # hil can runs the daemon in its own process through the same command: the same rule
    r = subprocess.run([sys.executable, "-m", "hil", "can", "--channel", "nodir", "--", "--arm",
                        "--duration", "1", "--no-log", "--ctl-socket", str(sock)],
                       capture_output=True, text=True, timeout=180, env=clean_env())
    assert r.returncode == 2 and f"folder '{sock.parent}' does not exist" in r.stderr, r.stderr
    assert not (tmp_path / "nodir").exists()
    # the default socket's private folder is still made by the daemon (tests/test_seams.py too)
    env = dict(clean_env(), TMPDIR=str(tmp_path), XDG_RUNTIME_DIR="")
    env.pop("TDFH_CTL_SOCKET", None)
    r = tdfh("run", "--lockstep", "--duration", "0.5", "--quiet", env=env)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / f"tdfh-rt-{os.geteuid()}").is_dir()


def test_ctl_on_a_path_that_is_not_a_socket_says_so(tmp_path):
    r = ctl(tmp_path, "status")
    assert r.returncode == 2 and "exists and is not a socket (a folder" in r.stderr, r.stderr
    assert "stale" not in r.stderr
    f = tmp_path / "plain"
    f.write_text("")
    r = ctl(f, "status")
    assert r.returncode == 2 and "exists and is not a socket (a file" in r.stderr, r.stderr


def test_a_refused_start_names_where_and_leaves_nothing(tmp_path):
    """Setup errors raised deep in the start-up (after the backend opened and the sidecar started)
    reach the operator as one line, ``tdfh-rt: error: WHERE: MESSAGE``, exit 2, and the log the
    refused run created is gone."""
    cfg = tmp_path / "rt.toml"
    cfg.write_text("[realtime]\nrequire_realtime = true\n")
    log = tmp_path / "refused.mcap"
    r = tdfh("run", "--no-realtime", "--config", str(cfg), "--duration", "1", "--log", str(log),
             "--ctl-socket", str(tmp_path / "c.sock"), env=clean_env())
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "tdfh-rt: error: --no-realtime: the config sets realtime.require_realtime = true" in r.stderr
    assert "Traceback" not in r.stderr and not log.exists()
    r = tdfh("run", "--lockstep", "--mavlink", "tcp:1.2.3.4", "--no-log", env=clean_env())
    assert r.returncode == 2 and "tdfh-rt: error: --mavlink: " in r.stderr, r.stderr


def test_bad_config_exits_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[safety]\nstale_ms = -1\n[realtime]\nspin_margin_us = 990\n")
    r = tdfh("run", "--lockstep", "--config", str(bad), env=clean_env())
    assert r.returncode == 2 and "safety.stale_ms" in r.stderr and "Traceback" not in r.stderr


def test_arm_is_refused_under_systemd():
    r = tdfh("run", "--arm", env=clean_env(INVOCATION_ID="0123"))
    assert r.returncode == 2 and "refused under systemd" in r.stderr


def test_ctl_drives_a_real_time_run(tmp_path):
    sock = tmp_path / "ctl.sock"
    p = start("run", "--no-auto-arm", "--duration", "0", "--quiet", "--json", "--ctl-socket", str(sock),
              env=clean_env())
    try:
        st = wait_for(lambda: sock.exists() and status(sock), what="the control socket")
        assert stat.S_IMODE(os.stat(sock).st_mode) == 0o660
        assert st["state"] == "DISARMED"
        time.sleep(0.3)
        assert status(sock)["state"] == "DISARMED"   # sim:// with --no-auto-arm never arms by itself
        assert ctl(sock, "arm").returncode == 0
        assert wait_for(lambda: (status(sock) or {}).get("state") == "ACTIVE", timeout=10, what="ACTIVE")
        r = ctl(sock, "arm")
        assert r.returncode == EXIT_REFUSED and "not DISARMED" in r.stderr
        assert ctl(sock, "mode", "hold").returncode == 0
        assert ctl(sock, "mode", "setpoint", "-0.5", "0.1").returncode == 0
        st = status(sock)
        assert st["mode"] == "setpoint" and st["state"] == "ACTIVE"
        r = ctl(sock, "mode", "setpoint", "3", "0")     # beyond the stops: refused with the range
        assert r.returncode == EXIT_REFUSED and "outside the allowed range" in r.stderr
        assert "-0.9 to 0.9 rad" in r.stderr and "plant.theta_max" in r.stderr
        r = ctl(sock, "status")                         # the readable block, in scenario time
        assert r.returncode == 0 and r.stdout.startswith("state     ACTIVE   mode setpoint   t ")
        assert "(scenario time)" in r.stdout.splitlines()[0]
        assert ctl(sock, "disarm").returncode == 0
        assert wait_for(lambda: (status(sock) or {}).get("state") == "DISARMED", what="DISARMED")
        summary = stopped(p, sock)
    finally:
        if p.poll() is None:
            p.kill()
    assert summary["final_state"] == "DISARMED"
    kinds = [e["detail"] for e in summary["events"] if e["kind"] == "state"]
    assert kinds == ["ARMING", "ACTIVE", "DISARMED"]
    assert summary["records"]["dropped"] == 0
    assert not sock.exists()


def test_an_arm_that_would_trip_at_once_is_refused_with_its_reason(tmp_path):
    """An arm that the last sample would trip on its first tick is refused instead (ctl exits 4,
    the check and the angles named), the run stays DISARMED and logs it, and it ends cleanly. The
    sensor reads theta 1.5 rad from 1 s of ACTIVE time on (sim:// fault=range@1), beyond
    safety.theta_max: FAILSAFE, disarm, then the arm. As a service (INVOCATION_ID set), so that the
    FAILSAFE does not end the run. Through the real daemon and ctl."""
    sock = tmp_path / "ctl.sock"
    p = start("run", "--lockstep", "--backend", "sim://?fault=range@1", "--duration", "100000",
              "--quiet", "--json", "--ctl-socket", str(sock), env=clean_env(INVOCATION_ID="0123"))
    try:
        wait_for(lambda: sock.exists() and status(sock), what="the control socket")
        assert ctl(sock, "arm").returncode == 0
        wait_for(lambda: (status(sock) or {}).get("state") == "FAILSAFE", what="FAILSAFE")
        assert ctl(sock, "disarm").returncode == 0
        r = ctl(sock, "arm")
        assert r.returncode == EXIT_REFUSED, r.stderr
        assert "the body is not ready to arm: theta out of range (theta 1.500 rad, psi " in r.stderr, r.stderr
        assert "would latch FAILSAFE" in r.stderr
        assert status(sock)["state"] == "DISARMED"
        summary = stopped(p, sock)
    finally:
        if p.poll() is None:
            p.kill()
    assert summary["final_state"] == "DISARMED" and summary["failsafe_reason"] == ""
    refused = [e["detail"] for e in summary["events"] if e["kind"] == "arm refused"]
    assert refused == [refused[0]] and refused[0].startswith("theta out of range: theta 1.500 rad"), refused
    assert [e["detail"] for e in summary["events"] if e["kind"] == "state"] == ["ARMING", "ACTIVE", "DISARMED"]


def test_a_body_disarmed_in_the_air_rests_on_its_stop_and_arms_again(tmp_path):
    """The paper scenario flies without end stops (its idealization); outside ACTIVE the simulated
    plant has them, so a body disarmed in the air falls onto its lower stop, as on the bench,
    instead of swinging past it, and the next arm flies again."""
    sock = tmp_path / "ctl.sock"
    p = start("run", "--lockstep", "--no-auto-arm", "--duration", "100000", "--quiet", "--json",
              "--ctl-socket", str(sock), env=clean_env())
    try:
        wait_for(lambda: sock.exists() and status(sock), what="the control socket")
        assert ctl(sock, "arm").returncode == 0
        wait_for(lambda: (status(sock) or {}).get("state") == "ACTIVE", what="ACTIVE")
        assert ctl(sock, "mode", "setpoint", "0.3", "0").returncode == 0
        wait_for(lambda: (status(sock) or {}).get("theta", -1.0) > 0.2, what="the body up at 0.3 rad")
        assert ctl(sock, "disarm").returncode == 0
        rest = wait_for(lambda: (st := status(sock)) and st["theta"] == -0.9 and st, what="the body on its stop")
        assert rest["state"] == "DISARMED"
        r = ctl(sock, "arm")
        assert r.returncode == 0, r.stderr
        wait_for(lambda: (status(sock) or {}).get("state") == "ACTIVE", what="ACTIVE again")
        assert ctl(sock, "disarm").returncode == 0
        summary = stopped(p, sock)
    finally:
        if p.poll() is None:
            p.kill()
    states = [e["detail"] for e in summary["events"] if e["kind"] == "state"]
    assert states == ["ARMING", "ACTIVE", "DISARMED", "ARMING", "ACTIVE", "DISARMED"], states


def test_sigint_is_an_operator_stop_and_the_zero_command_goes_out(tmp_path):
    sock = tmp_path / "ctl.sock"
    p = start("run", "--duration", "0", "--quiet", "--json", "--ctl-socket", str(sock), env=clean_env())
    try:
        wait_for(lambda: (sock.exists() and status(sock) or {}).get("state") == "ACTIVE", timeout=15,
                 what="ACTIVE")
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 3, err
    s = json.loads(out)
    assert s["final_state"] == "FAILSAFE" and s["failsafe_reason"] == "operator stop"
    assert "Traceback" not in err


def test_under_systemd_ready_watchdog_and_no_auto_arm(tmp_path):
    ns = tmp_path / "notify.sock"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(ns))
    rx.settimeout(15)
    sock = tmp_path / "ctl.sock"
    env = clean_env(INVOCATION_ID="abc", NOTIFY_SOCKET=str(ns), WATCHDOG_USEC="400000")
    p = start("run", "--duration", "0", "--quiet", "--json", "--ctl-socket", str(sock), env=env)
    try:
        msgs = []
        while not any(m.startswith("READY=1") for m in msgs):
            msgs.append(rx.recv(4096).decode())
        t0 = time.monotonic()
        pings = 0
        while time.monotonic() - t0 < 1.0:
            if rx.recv(4096).decode() == "WATCHDOG=1":
                pings += 1
        assert pings >= 3   # about every 200 ms, from the loop's own progress
        assert status(sock)["state"] == "DISARMED"   # never arms by itself under systemd
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=20)
    finally:
        rx.close()
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    s = json.loads(out)
    assert s["final_state"] == "DISARMED"
    assert not [e for e in s["events"] if e["detail"] == "ARMING"]


@pytest.mark.slow
def test_no_record_lost_at_1khz_over_60s(tmp_path):
    r = tdfh("run", "--duration", "60", "--case", "4", "--quiet", "--json", "--ctl-socket",
             str(tmp_path / "c.sock"), env=clean_env(), timeout=150)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    rec = s["records"]
    # every tick that ran handed its record over and the consumer got all of them; slots skipped by
    # overruns (a loaded machine) produce no record, are counted as overruns, and are no loss
    assert rec["dropped"] == 0 and rec["gaps"] == 0
    assert rec["written"] == rec["received"] == s["ticks"] - s["overruns"] + 1   # + the final record
    assert s["active_ticks"] + s["overruns"] >= 60000 - 1


def test_status_line_shows_arming_as_such_and_no_realtime_turns_fifo_and_mlock_off(tmp_path):
    r = tdfh("run", "--duration", "1.5", "--no-realtime", "--ctl-socket", str(tmp_path / "c.sock"),
             env=clean_env(), timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert "realtime: SCHED_FIFO: not requested" in lines and "realtime: mlockall: not requested" in lines
    status = [line for line in lines if line.split()[:1] in (["ARMING"], ["ACTIVE"], ["DISARMED"])]
    assert any(line.startswith("ARMING   arming ") for line in status), status
    assert not any(line.startswith("ARMING   t ") for line in status), status
    assert any(line.startswith("ACTIVE   t ") for line in status), status
