"""End to end: the daemon (``tdfh-rt run``) against the HIL emulator (``python -m hil``) over a real pty,
and over python-can's virtual bus with both in one process. Tracking against the lockstep simulation
with the same imperfections, every fault kind with its documented reaction, SIGKILL and the MCU
watchdog, the handshake refusals, and the run's MCAP log (intact, and ``replay --verify`` passes)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from support import PY, Emu, env
from tdfh_rt.logs import reader as replay

CONFIG = """\
# short arming and fast reconnects keep the fault runs short
[esc]
arm_time = 0.5

[bridge]
reconnect_s = 0.05
"""
WD_MS = 50
STALE_MS = 20

# The runs that are not about the timing checks give them slack. Here the MCU is an ordinary process
# and the pty's bytes pass through a kernel worker of ordinary priority: on a loaded machine either can
# pause for 20 ms or more, which the default limits rightly take for a dead MCU (stale sample) or a
# dead daemon (MCU watchdog). The timing checks have their own fault runs, with the default limits.
TOLERANT_WD_MS = 250
TOLERANT = """\
# as hil.toml, with slack for a loaded machine
[esc]
arm_time = 0.5

[bridge]
reconnect_s = 0.05
watchdog_max_ms = 255
rx_queue = 64
link_loss_max = 0.3    # a 250 ms pause (the stale limit below) plus random loss is not a degraded link

[safety]
stale_ms = 250
"""
TOLERANT_EMU = ("--watchdog-ms", str(TOLERANT_WD_MS))


@pytest.fixture(scope="module")
def cfgfile(tmp_path_factory):
    p = tmp_path_factory.mktemp("hilcfg") / "hil.toml"
    p.write_text(CONFIG)
    return p


@pytest.fixture(scope="module")
def tolerant(tmp_path_factory):
    p = tmp_path_factory.mktemp("hilcfg") / "tolerant.toml"
    p.write_text(TOLERANT)
    return p


def daemon_cmd(tmp: Path, name: str, link, *args, config: Path | None = None):
    log = [] if "--no-log" in args else ["--log", str(tmp / f"{name}.mcap")]
    cmd = [PY, "-m", "tdfh_rt", "run", "--backend", f"serial://{link}", "--json", *log,
           "--ctl-socket", str(tmp / f"{name}.sock"), *args]
    if config:
        cmd += ["--config", str(config)]
    return cmd


def run_daemon(tmp, name, link, *args, config=None, timeout=180):
    r = subprocess.run(daemon_cmd(tmp, name, link, *args, config=config), capture_output=True,
                       text=True, timeout=timeout, env=env())
    assert "Traceback" not in r.stderr, r.stderr
    return r


def wait_link(link: Path, emu, timeout: float = 30.0) -> None:
    """Until the emulator ``emu`` (a Popen) has made its link (the first start builds the firmware)."""
    deadline = time.monotonic() + timeout
    while not link.is_symlink() and emu.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert link.is_symlink(), emu.stderr.read() if emu.poll() is not None else "no link"


def log_is_intact(path: Path) -> dict:
    log = replay.load(path)
    seqs = [d["seq"] for d in log.ticks]
    assert seqs == list(range(len(seqs))), "the log has gaps"
    return {"ticks": log.ticks, "events": log.events, "verify": replay.verify(path)}


# ----------------------------------------------------------------------------- tracking

def lockstep_case3(tmp: Path, duration: float, config: Path) -> dict:
    """The lockstep simulation of case 3 with the HIL's imperfections: the reference of a flight."""
    sim = subprocess.run([PY, "-m", "tdfh_rt", "run", "--lockstep", "--backend",
                          "sim://?actuation=realistic", "--case", "3", "--duration", str(duration), "--json",
                          "--no-log", "--config", str(config), "--ctl-socket", str(tmp / "s.sock")],
                         capture_output=True, text=True, timeout=300, env=env())
    assert sim.returncode == 0, sim.stderr
    return json.loads(sim.stdout)


@pytest.mark.long_hil
def test_hil_case3_tracks_like_the_lockstep_sim_and_replay_verifies(tmp_path, tolerant):
    """20 s of case 3 over a pty, with the MCU clock and sequence starting just before their wraps:
    the ISE is within 20 % of the lockstep simulation with the same imperfections (realistic
    actuation: 50 Hz ESC, 50 ms lag, 4096 counts, 1 count noise, 1 ms delay; stops on)."""
    ref = lockstep_case3(tmp_path, 20, tolerant)
    emu = Emu(tmp_path, "case3", "--t0-us", str(2**32 - 5_000_000), "--seq0", "60000",
              "--servo-slew", "0", *TOLERANT_EMU, config=tolerant)
    try:
        r = run_daemon(tmp_path, "case3", emu.link, "--arm", "--case", "3", "--duration", "20",
                       config=tolerant)
    finally:
        summary = emu.stop()
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["final_state"] == "DISARMED" and out["completed"] and not out["failsafe_reason"]
    for key in ("ise_theta", "ise_psi"):
        assert out[key] == pytest.approx(ref[key], rel=0.20), (key, out[key], ref[key])
    h = out["backend_health"]
    # the 16-bit sequence (from 60000) and the 32-bit MCU clock each wrapped once: nothing lost or
    # doubled but ticks an emulator woken more than 100 ms late skipped in the run (its sequence
    # skips with its clock; those before the run start are flushed, not lost).
    # (A queue overflow is the loop dropping samples that the pty delivered in a late burst.)
    assert h["lost"] <= summary["skipped_ticks"] and h["duplicates"] == 0
    assert h["overflow"] <= 0.005 * h["samples"] and h["mcu_resets"] == 0
    # nearly every sample the MCU made arrived: those of the ticks it skipped while it ran late (a
    # loaded machine: its summary counts them) were never made, and the loop ticked on without them
    made = out["ticks"] - summary["skipped_ticks"]
    assert h["samples"] >= 0.9 * made and h["hello_ok"] and h["decoder"]["bad"] == 0, (h["samples"], made)
    assert summary["watchdog_trips"] == 0 and summary["commands_seen"] >= out["ticks"]
    # the log of an HIL run replays bit for bit
    log = log_is_intact(tmp_path / "case3.mcap")
    assert log["verify"]["ok"], log["verify"]
    cli = subprocess.run([PY, "-m", "tdfh_rt", "replay", str(tmp_path / "case3.mcap"), "--verify"],
                         capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0 and cli.stdout.startswith("OK:"), cli.stdout + cli.stderr


def test_hil_short_run_replays_bit_for_bit(tmp_path, tolerant):
    emu = Emu(tmp_path, "short", *TOLERANT_EMU, config=tolerant)
    try:
        r = run_daemon(tmp_path, "short", emu.link, "--arm", "--case", "3", "--duration", "3",
                       config=tolerant)
    finally:
        summary = emu.stop()
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["completed"] and out["backend_health"]["lost"] == 0
    lat = out["backend_health"]["arrival_to_write_us"]
    assert lat["count"] > 3000 and lat["p50"] < 1000
    assert summary["commands_armed"] > 3000
    cli = subprocess.run([PY, "-m", "tdfh_rt", "replay", str(tmp_path / "short.mcap"), "--verify"],
                         capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0 and cli.stdout.startswith("OK:"), cli.stdout + cli.stderr


# ----------------------------------------------------------------------------- faults that trip

#: kind -> (emulator args, failsafe reason, bound on zero_command_ms, bound on outputs_zero_ms). The
#: first three do not depend on the stale limit or the MCU watchdog, so they run with the slack
#: (TOLERANT); the last three are about those limits and run with the defaults.
TRIPS = {
    "estop": (["--fault", "estop@1.5", *TOLERANT_EMU], "MCU e-stop", 20, 2),
    "envelope": (["--fault", "envelope@1.5", *TOLERANT_EMU], "theta out of range", 20, 25),
    "freeze": (["--fault", "freeze@1.5", *TOLERANT_EMU], "invalid sample", 500 + 30, 500 + 35),
    "stall": (["--fault", "stall@1.5:200"], "stale sample", STALE_MS + 15, STALE_MS + 20),
    "drop-all": (["--fault", "drop@1.5:1"], "stale sample", None, WD_MS + 10),
    "disconnect": (["--fault", "disconnect@1.5:300"], "backend error", 800, WD_MS + 10),
}


@pytest.fixture(scope="module")
def trip_runs(tmp_path_factory, cfgfile, tolerant):
    """Every tripping fault kind, two emulator + daemon pairs at a time (one per core here)."""
    tmp = tmp_path_factory.mktemp("trips")
    results = {}
    kinds = list(TRIPS)
    config = {k: tolerant if TOLERANT_EMU[0] in TRIPS[k][0] else cfgfile for k in kinds}
    for i in range(0, len(kinds), 2):
        batch = kinds[i:i + 2]
        emus = {k: Emu(tmp, k, *TRIPS[k][0], config=config[k]) for k in batch}
        procs = {k: subprocess.Popen(daemon_cmd(tmp, k, emus[k].link, "--arm", "--case", "3",
                                                "--duration", "6", config=config[k]),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
                 for k in batch}
        for k in batch:
            out, err = procs[k].communicate(timeout=120)
            time.sleep(0.1)
            results[k] = {"rc": procs[k].returncode, "out": out, "err": err,
                          "emu": emus[k].stop(), "log": tmp / f"{k}.mcap"}
    return results


@pytest.mark.parametrize("kind", list(TRIPS))
def test_fault_trips_the_failsafe_and_the_zero_command_follows(trip_runs, kind):
    _, reason, zero_ms, outputs_ms = TRIPS[kind]
    r = trip_runs[kind]
    assert "Traceback" not in r["err"], r["err"]
    assert r["rc"] == 3, r["err"]
    out = json.loads(r["out"])
    assert out["final_state"] == "FAILSAFE" and out["failsafe_reason"] == reason, out["events"]
    f = r["emu"]["faults"][0]
    assert f["kind"] == kind.split("-")[0] and f["injected_s"] is not None
    if kind == "freeze" and "zero_command_ticks" in f:
        # the frozen encoder is found by the MCU's 500-tick detector: over SITL those ticks are the
        # firmware's, which a loaded host slows (it waits for its world), so both bounds are on the
        # firmware's clock (docs/hil.md)
        assert f["zero_command_ticks"] is not None and f["zero_command_ticks"] <= zero_ms, f
        assert f["outputs_zero_ticks"] is not None and f["outputs_zero_ticks"] <= outputs_ms, f
    else:
        if zero_ms is not None:
            assert f["zero_command_ms"] is not None and f["zero_command_ms"] <= zero_ms, f
        assert f["outputs_zero_ms"] is not None and f["outputs_zero_ms"] <= outputs_ms, f
    # the trip came after the fault, not before
    t_trip = [e["t"] for e in out["events"] if e["kind"] == "failsafe"][0]
    assert t_trip > 0.5
    # the run's log is intact: every tick, the failsafe reason, the zero command at the end
    log = log_is_intact(r["log"])
    last = log["ticks"][-1]
    assert last["state_name"] == "FAILSAFE" and last["pulse_mr"] == 800 and last["pulse_tr"] == 800
    assert any(e["kind"] == "failsafe" for e in log["events"])
    assert log["verify"]["ok"], log["verify"]


def test_mcu_watchdog_and_reconnect_after_disconnect(trip_runs):
    emu = trip_runs["disconnect"]["emu"]
    assert emu["watchdog_trips"] == 1 and len(emu["ptys"]) == 2
    assert emu["watchdog"][0]["mcu_ticks_since_last_command"] == WD_MS + 1
    h = json.loads(trip_runs["disconnect"]["out"])["backend_health"]
    assert h["disconnects"] == 1 and h["reconnects"] >= 1 and h["hellos"] >= 2


# ----------------------------------------------------------------------------- faults that do not trip

def test_soft_faults_are_counted_and_the_run_goes_on(tmp_path, tolerant):
    """1 % frame loss and 1 % bit flips both ways, garbage bursts, a stuck servo, a 8 ms stall (under
    the stale limit): counted, dropped, and the flight completes."""
    emu = Emu(tmp_path, "soft", "--drop", "0.01", "--bitflip", "0.01", "--garbage", "20",
              "--fault", "servo-stuck@1.0", "--fault", "stall@2.0:8", "--fault", "garbage@2.5:300",
              *TOLERANT_EMU, config=tolerant)
    try:
        r = run_daemon(tmp_path, "soft", emu.link, "--arm", "--case", "3", "--duration", "4",
                       config=tolerant)
    finally:
        summary = emu.stop()
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["completed"] and out["final_state"] == "DISARMED" and not out["failsafe_reason"]
    h = out["backend_health"]
    assert h["decoder"]["bad"] > 0 and h["decoder"]["discarded_bytes"] > 300 and h["lost"] > 0
    # the waits that ended without a frame (the 8 ms stall) are counted, not read as a lateness
    lp = out["loop"]
    assert lp["paced_by"] == "device" and lp["frame_timeouts"] >= 3
    assert lp["missed_gt_1ms"] >= lp["frame_timeouts"]
    assert summary["bitflips_rx"] > 0 and summary["commands_dropped"] > 0
    assert summary["frames_dropped"] > 0 and 8 <= summary["frames_stalled"] <= 9
    assert summary["mcu"]["rx_bad"] > 0 and summary["watchdog_trips"] == 0
    assert {f["kind"] for f in summary["faults"] if f["injected_s"]} == {"servo-stuck", "stall", "garbage"}
    log = log_is_intact(tmp_path / "soft.mcap")
    assert log["verify"]["ok"]


# ----------------------------------------------------------------------------- SIGKILL

def test_sigkill_of_the_daemon_and_the_mcu_watchdog_zeroes_the_pulses(tmp_path, tolerant):
    """With the slack of TOLERANT (the MCU watchdog at 250 ms): the disconnect run above checks the
    default 50 ms."""
    emu = Emu(tmp_path, "kill", *TOLERANT_EMU, config=tolerant)
    sock = tmp_path / "kill.sock"
    d = subprocess.Popen(daemon_cmd(tmp_path, "kill", emu.link, "--arm", "--duration", "30",
                                    config=tolerant),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        t0 = time.monotonic()
        state = None
        while time.monotonic() - t0 < 60 and state != "ACTIVE" and d.poll() is None:
            s = subprocess.run([PY, "-m", "tdfh_rt", "ctl", "--socket", str(sock), "status", "--json"],
                               capture_output=True, text=True, timeout=30)
            if s.returncode == 0:
                state = json.loads(s.stdout).get("state")
            time.sleep(0.1)
        assert state == "ACTIVE", (d.poll(), state, d.poll() is not None and d.communicate())
        time.sleep(0.5)
        d.send_signal(signal.SIGKILL)
        d.wait(10)
        emu.wait_log("MCU watchdog tripped", 30)
    finally:
        if d.poll() is None:
            d.kill()
        summary = emu.stop()
    assert summary["watchdog_trips"] == 1
    w = summary["watchdog"][0]
    assert w["mcu_ticks_since_last_command"] == TOLERANT_WD_MS + 1
    # in wall-clock time: the MCU's 251 ticks, plus however late the emulator's own ticks ran
    assert w["since_last_command_ms"] <= TOLERANT_WD_MS + 10 + summary["max_late_ms"], \
        (w, summary["max_late_ms"])
    m = summary["mcu"]
    assert m["outputs"]["mr_us"] == 800 and m["outputs"]["tr_us"] == 800 and m["outputs"]["servo_us"] == 1500
    assert m["flags"] & 0x04 and not m["armed"]


# ----------------------------------------------------------------------------- handshake refusals

@pytest.mark.parametrize("args,needle", [
    (["--protocol-version", "2"], "protocol version mismatch"),
    (["--counts-per-rev", "2048"], "counts per revolution mismatch"),
])
def test_handshake_mismatch_exits_2_and_never_arms(tmp_path, args, needle):
    emu = Emu(tmp_path, "hs", *args)
    try:
        r = run_daemon(tmp_path, "hs", emu.link, "--arm", "--no-log", timeout=120)
    finally:
        summary = emu.stop()
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "refusing to arm" in r.stderr and str(emu.link) in r.stderr
    assert summary["commands_armed"] == 0 and summary["commands_seen"] >= 1   # the zero command


def test_emulator_bad_input_exits_2(tmp_path):
    (tmp_path / "a-file").write_text("")
    for args, needle in (
            (["serial", "--link", str(tmp_path / "x.pty"), "--fault", "meteor@3"], "unknown fault 'meteor'"),
            (["serial", "--link", str(tmp_path / "x.pty"), "--fault", "stall@3"], "needs an argument"),
            (["serial", "--link", str(tmp_path / "a-file" / "x.pty")], "is not a folder"),
            (["serial", "--link", str(tmp_path / "x.pty"), "--drop", "2"], "--drop"),
            (["serial", "--link", str(tmp_path / "x.pty"), "--schedule", str(tmp_path / "no.toml")],
             "no such file"),
            (["can"], "give the daemon's arguments after --"),
            (["can", "--interface", "nosuch"], "unknown python-can interface"),
            (["can", "--interface", "socketcan", "--", "--arm"], "for --interface virtual only"),
            (["serial", "--link", str(tmp_path / "x.pty"), "--wait-for-host", "0"], "--wait-for-host: 0.0"),
            (["can", "--wait-for-host", "5", "--", "--arm"], "starts its own daemon"),
            (["serial", "--link", str(tmp_path / "x.pty"), "--schedule", str(tmp_path)],
             f"--schedule: '{tmp_path}' is a folder, not a file"),
            (["can", "--", "--arm", "--bogus"], "the daemon's arguments (after --): unrecognized arguments: --bogus"),
            (["can", "--", "--arm", "--case", "9"], "--case: '9' is not a disturbance case")):
        r = subprocess.run([PY, "-m", "hil", *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert r.stdout == "", (args, r.stdout)        # a refused start: no summary


def test_schedule_file_and_duration(tmp_path):
    sched = tmp_path / "s.toml"
    sched.write_text('[[fault]]\nkind = "estop"\nat = 0.2\narg = 100\n\n[[fault]]\nkind = "garbage"\n'
                     'at = 0.3\narg = 50\n')
    r = subprocess.run([PY, "-m", "hil", "serial", "--link", str(tmp_path / "d.pty"), "--duration", "0.6",
                        "--schedule", str(sched), "--fault-clock", "start"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert "PTY /dev/pts/" in r.stderr and s["pty"].startswith("/dev/pts/")
    assert 500 <= s["ticks"] <= 700 and s["frames_sent"] + s["frames_stalled"] >= 500
    assert [f["kind"] for f in s["faults"]] == ["estop", "garbage"]
    assert s["faults"][0]["ended_s"] is not None and s["garbage_bytes"] >= 50
    assert not (tmp_path / "d.pty").exists()       # the link goes away with the emulator


# ----------------------------------------------------------------------------- CAN

def test_can_end_to_end_in_one_process(tmp_path, tolerant):
    r = subprocess.run([PY, "-m", "hil", "can", "--channel", "e2e", "--summary-json",
                        str(tmp_path / "can.json"), "--config", str(tolerant), *TOLERANT_EMU, "--",
                        "--arm", "--case", "3", "--duration", "3", "--json", "--config", str(tolerant),
                        "--log", str(tmp_path / "can.mcap"), "--ctl-socket", str(tmp_path / "can.sock")],
                       capture_output=True, text=True, timeout=180, env=env())
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    out = json.loads(r.stdout.splitlines()[0])
    assert out["completed"] and out["backend"] == "can://virtual/e2e" and not out["failsafe_reason"]
    h = out["backend_health"]
    assert h["samples"] > 3000 and h["pair_errors"] == 0 and h["hello_ok"]
    s = json.loads((tmp_path / "can.json").read_text())
    assert s["transport"] == "can" and s["commands_armed"] > 3000 and s["watchdog_trips"] == 0
    assert s["mcu"]["outputs"]["mr_us"] == 800
    assert log_is_intact(tmp_path / "can.mcap")["verify"]["ok"]


def test_socketcan_end_to_end_across_processes(tmp_path, tolerant):
    can = pytest.importorskip("can")
    try:
        can.Bus(interface="socketcan", channel="vcan0").shutdown()
    except Exception as e:
        pytest.skip(f"SocketCAN vcan0 is not available here ({type(e).__name__}: {e}); this machine "
                    "cannot create vcan devices")
    emu = subprocess.Popen([PY, "-m", "hil", "can", "--interface", "socketcan", "--channel", "vcan0",
                            "--summary-json", str(tmp_path / "sc.json"), "--config", str(tolerant),
                            *TOLERANT_EMU], stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.0)
        r = subprocess.run([PY, "-m", "tdfh_rt", "run", "--backend", "can://socketcan/vcan0", "--arm",
                            "--duration", "2", "--json", "--no-log", "--config", str(tolerant),
                            "--ctl-socket", str(tmp_path / "sc.sock")], capture_output=True, text=True,
                           timeout=120, env=env())
    finally:
        emu.send_signal(signal.SIGINT)
        emu.communicate(timeout=30)
    assert r.returncode == 0, r.stderr


def test_emulator_creates_the_link_folder_and_exits_when_the_host_leaves(tmp_path):
    """The README's HIL lines from a fresh clone: ``run/`` does not exist yet, and with
    --exit-when-host-leaves the emulator ends by itself once the daemon has gone."""
    link = tmp_path / "run" / "tdfh.pty"
    emu = subprocess.Popen([PY, "-m", "hil", "serial", "--link", str(link), "--exit-when-host-leaves", "0.5",
                            "--summary-json", str(tmp_path / "s.json")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        wait_link(link, emu)
        r = subprocess.run([PY, "-m", "tdfh_rt", "run", "--backend", f"serial://{link}", "--arm",
                            "--duration", "1", "--quiet", "--no-log"],
                           capture_output=True, text=True, timeout=60, env=env())
        assert r.returncode == 0, r.stderr
        emu.wait(timeout=30)       # without the option it would run until killed
    finally:
        if emu.poll() is None:
            emu.kill()
            emu.wait()
    assert emu.returncode == 0, emu.stderr.read()
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["ended"] == "host gone" and s["commands_armed"] > 0
    assert s["mcu"]["outputs"]["mr_us"] == 800 and s["mcu"]["outputs"]["tr_us"] == 800


def test_a_second_emulator_on_a_link_in_use_is_refused_and_leaves_it_alone(tmp_path):
    """Two emulators on one --link: the second is refused (exit 2, the first's pid named) and the
    link still leads to the first one's pty, which a daemon then flies against; once the first has
    ended (here killed: the lock goes with the process), the link can be served again."""
    link = tmp_path / "run" / "z.pty"
    first = subprocess.Popen([PY, "-m", "hil", "serial", "--link", str(link), "--exit-when-host-leaves", "0.5"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        wait_link(link, first)
        pty_of_first = os.readlink(link)
        r = subprocess.run([PY, "-m", "hil", "serial", "--link", str(link), "--duration", "0.5"],
                           capture_output=True, text=True, timeout=60, env=env())
        assert r.returncode == 2, r.stderr
        assert f"--link: '{link}' is served by another emulator (pid {first.pid})" in r.stderr
        assert "Traceback" not in r.stderr and os.readlink(link) == pty_of_first
        d = subprocess.run([PY, "-m", "tdfh_rt", "run", "--backend", f"serial://{link}", "--arm",
                            "--duration", "1", "--quiet", "--no-log", "--ctl-socket", str(tmp_path / "c.sock")],
                           capture_output=True, text=True, timeout=60, env=env())
        assert d.returncode == 0, d.stderr
        first.wait(timeout=30)
        assert first.returncode == 0 and not link.exists()
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    again = subprocess.Popen([PY, "-m", "hil", "serial", "--link", str(link), "--duration", "30"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        wait_link(link, again)
        again.kill()           # no clean exit: the kernel drops the lock with the process
        again.wait()
        r = subprocess.run([PY, "-m", "hil", "serial", "--link", str(link), "--duration", "0.3"],
                           capture_output=True, text=True, timeout=60, env=env())
        assert r.returncode == 0, r.stderr
    finally:
        if again.poll() is None:
            again.kill()
            again.wait()


def test_emulator_whose_host_never_comes_exits_1(tmp_path):
    """An emulator put in the background for a daemon whose start was refused (or never typed)
    does not run on forever: with --exit-when-host-leaves it waits --wait-for-host S (default 60)
    for a host's loop, then ends with code 1, its outputs at the zero command."""
    t0 = time.monotonic()
    r = subprocess.run([PY, "-m", "hil", "serial", "--link", str(tmp_path / "x.pty"),
                        "--exit-when-host-leaves", "--wait-for-host", "1", "--summary-json",
                        str(tmp_path / "s.json")], capture_output=True, text=True, timeout=60, env=env())
    took = time.monotonic() - t0
    assert r.returncode == 1, r.stderr
    assert "no host ran its loop within 1 s" in r.stderr and "Traceback" not in r.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["ended"] == "no host" and s["commands_seen"] == 0 and 1.0 <= s["duration_s"] < took
    assert s["mcu"]["outputs"]["mr_us"] == 800 and s["mcu"]["outputs"]["tr_us"] == 800


def test_emulator_summary_is_short_on_a_terminal_and_full_when_piped(tmp_path):
    import os
    import pty
    master, slave = pty.openpty()
    try:
        r = subprocess.run([PY, "-m", "hil", "serial", "--link", str(tmp_path / "t.pty"), "--duration", "0.3"],
                           stdout=slave, stderr=subprocess.PIPE, timeout=60, env=env())
        os.close(slave)
        slave = -1
        out = b""
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:          # EIO: the terminal's other side is closed and drained
                break
            if not chunk:
                break
            out += chunk
    finally:
        if slave >= 0:
            os.close(slave)
        os.close(master)
    text = out.decode()
    assert r.returncode == 0, r.stderr
    assert "hil: ended (duration)" in text and "--summary-json" in text and "{" not in text, text
    assert len(text.splitlines()) <= 6
    piped = subprocess.run([PY, "-m", "hil", "serial", "--link", str(tmp_path / "p.pty"), "--duration", "0.3"],
                           capture_output=True, text=True, timeout=60, env=env())
    assert piped.returncode == 0 and json.loads(piped.stdout)["ended"] == "duration"
