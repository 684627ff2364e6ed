"""The seam between the daemon and the MCU, end to end: ``tdfh-rt run`` against ``python -m hil serial``
over a real pty. An MCU that reboots mid-flight (its counts going on or restarting, its boot HELLO
sent or lost) latches FAILSAFE with "MCU reset" and never drives the rotors again by itself; a lossy
link keeps time with the MCU, logs its losses as events, and trips "link degraded" above the limit."""

from __future__ import annotations

import json
import subprocess
import time

import pytest

from support import PY, Emu, env
from test_hil import TOLERANT, TOLERANT_EMU, daemon_cmd, log_is_intact
from tdfh_rt.errors import EXIT_REFUSED

RESETS = ("reset", "reset-zero", "reset-silent")


@pytest.fixture(scope="module")
def tolerant(tmp_path_factory):
    p = tmp_path_factory.mktemp("seamcfg") / "tolerant.toml"
    p.write_text(TOLERANT)
    return p


def fly(tmp, name, emu_args, daemon_args, config, timeout=120):
    """One emulator + daemon pair; returns the daemon's exit code, summary, stderr, the emulator's
    summary and the log path."""
    emu = Emu(tmp, name, *emu_args, config=config)
    p = subprocess.run(daemon_cmd(tmp, name, emu.link, *daemon_args, config=config),
                       capture_output=True, text=True, timeout=timeout, env=env())
    time.sleep(0.1)
    return {"rc": p.returncode, "out": json.loads(p.stdout) if p.stdout.strip() else None,
            "err": p.stderr, "emu": emu.stop(), "log": tmp / f"{name}.mcap"}


@pytest.fixture(scope="module")
def reset_runs(tmp_path_factory, tolerant):
    tmp = tmp_path_factory.mktemp("resets")
    return {k: fly(tmp, k, ["--fault", f"{k}@1.5", *TOLERANT_EMU],
                   ["--arm", "--case", "3", "--duration", "6"], tolerant) for k in RESETS}


@pytest.mark.parametrize("kind", RESETS)
def test_an_mcu_reset_mid_flight_latches_failsafe_and_the_rebooted_mcu_never_drives(reset_runs, kind):
    r = reset_runs[kind]
    assert "Traceback" not in r["err"], r["err"]
    assert r["rc"] == 3, r["err"]
    out = r["out"]
    assert out["final_state"] == "FAILSAFE" and out["failsafe_reason"] == "MCU reset", out["events"]
    fs = [e for e in out["events"] if e["kind"] == "failsafe"]
    assert len(fs) == 1 and "rebooted" in fs[0]["detail"] and fs[0]["t"] > 0.5
    assert out["backend_health"]["mcu_resets"] >= 1
    f = r["emu"]["faults"][0]
    assert f["kind"] == kind and f["injected_s"] is not None
    assert f["boot_hello"] is (kind != "reset-silent")
    assert f["counts"] == ("restart" if kind == "reset-zero" else "continue")
    # the rebooted MCU refused the host's armed commands: its ESC outputs never left 800 us
    assert f["max_esc_us_after"] == 800 and f["armed_after"] is False, f
    # and the host's zero command reached it within a few frames of the reboot
    assert f["zero_command_ms"] is not None and f["zero_command_ms"] <= 20, f
    assert r["emu"]["mcu"]["armed"] is False
    log = log_is_intact(r["log"])
    last = log["ticks"][-1]
    assert last["state_name"] == "FAILSAFE" and last["pulse_mr"] == 800 and last["pulse_tr"] == 800
    assert any(e["kind"] == "failsafe" and e["detail"] == "MCU reset" for e in log["events"])
    assert log["verify"]["ok"], log["verify"]


def ctl(sock, *args):
    return subprocess.run([PY, "-m", "tdfh_rt", "ctl", "--socket", str(sock), *args], capture_output=True,
                          text=True, timeout=30, env=env())


def wait_state(sock, daemon, want, timeout=60.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout and daemon.poll() is None:
        s = ctl(sock, "status", "--json")
        if s.returncode == 0 and json.loads(s.stdout).get("state") == want:
            return
        time.sleep(0.1)
    raise AssertionError(f"not {want} within {timeout:g} s (daemon exit {daemon.poll()})")


def test_after_a_reset_with_the_counts_restarting_no_way_of_arming_flies_on_the_wrong_zero(tmp_path):
    """reset-zero mid-flight: the encoder counts restart at 0 wherever the body was, so the host's
    angles are off. After the FAILSAFE "MCU reset", ``ctl disarm`` clears the failsafe, but ``ctl arm``
    and a signed MAVLink arm are refused for the rest of the daemon's process, naming the cause and
    the remedy, and the rebooted MCU never drives the rotors above 800 us."""
    from test_telemetry import KEY, PASSPHRASE, SYSID, Peer, mavlink2
    key = tmp_path / "tdfh.key"
    assert subprocess.run([PY, "-m", "tdfh_rt", "keygen", str(key)], input=PASSPHRASE + "\n", text=True,
                          capture_output=True, timeout=60, env=env()).returncode == 0
    cfg = tmp_path / "c.toml"
    # the daemon stays up in FAILSAFE (a run by hand exits after failsafe_linger) for the operator
    cfg.write_text(TOLERANT + "failsafe_linger = 60\n"
                   f'[telemetry]\nkey_file = "{key}"\nsystem_id = {SYSID}\n')
    gcs = Peer(KEY)
    emu = Emu(tmp_path, "rearm", "--fault", "reset-zero@1.5", *TOLERANT_EMU, config=cfg)
    sock = tmp_path / "rearm.sock"
    d = subprocess.Popen(daemon_cmd(tmp_path, "rearm", emu.link, "--arm", "--case", "3", "--duration", "30",
                                    "--mavlink", f"udpout:127.0.0.1:{gcs.port}", config=cfg),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        wait_state(sock, d, "FAILSAFE")
        assert ctl(sock, "disarm").returncode == 0
        wait_state(sock, d, "DISARMED")
        r = ctl(sock, "arm")
        assert r.returncode == EXIT_REFUSED and "Traceback" not in r.stderr, r.stderr
        assert "ctl arm: refused: the MCU rebooted under this daemon (MCU reset)" in r.stderr
        assert "restarted" in r.stderr and "check sensors" in r.stderr
        gcs.wait("HEARTBEAT", 20.0)
        gcs.drain(0.5)
        ack, texts = gcs.command("signed", mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, wait=5.0)
        assert ack is not None and ack.result == mavlink2.MAV_RESULT_DENIED, (ack, texts)
        assert "the MCU rebooted under this daemon (MCU reset)" in "".join(texts), texts
        time.sleep(1.0)   # had anything armed, ARMING lasts 0.5 s, then ACTIVE
        st = json.loads(ctl(sock, "status", "--json").stdout)
        assert st["state"] == "DISARMED", st
        assert ctl(sock, "arm").returncode == EXIT_REFUSED
        assert ctl(sock, "stop").returncode == 0
        out, err = d.communicate(timeout=60)
    finally:
        if d.poll() is None:
            d.kill()
            d.communicate()
        summary = emu.stop()
    assert "Traceback" not in err, err
    assert d.returncode == 0, err            # stopped while disarmed
    out = json.loads(out)
    assert out["final_state"] == "DISARMED" and out["arming_locked"] == "MCU reset", out["events"]
    fs = [e for e in out["events"] if e["kind"] == "failsafe"]
    assert len(fs) == 1 and fs[0]["detail"].startswith("MCU reset: "), fs
    # the rebooted MCU: never armed, its ESC outputs never left 800 us
    f = summary["faults"][0]
    assert f["kind"] == "reset-zero" and f["counts"] == "restart" and f["injected_s"] is not None
    assert f["max_esc_us_after"] == 800 and f["armed_after"] is False, f
    assert not summary["mcu"]["armed"] and summary["mcu"]["outputs"]["mr_us"] == 800
    # (a long run on a loaded machine may drop records; what was logged is checked, gaps allowed)
    from tdfh_rt.logs import reader as replay
    run = replay.load(tmp_path / "rearm.mcap")
    log = {"events": run.events, "ticks": run.ticks}
    arms = [e["detail"] for e in log["events"] if e["kind"] == "command" and ": arm: " in e["detail"]]
    assert [a.split(":")[0] for a in arms] == ["ctl", "mavlink 255/190", "ctl"], arms
    assert all(": arm: refused: the MCU rebooted under this daemon" in a for a in arms), arms
    k_reset = next(i for i, t in enumerate(log["ticks"]) if t["state_name"] == "FAILSAFE")
    after = log["ticks"][k_reset:]
    assert all(t["state_name"] in ("FAILSAFE", "DISARMED") for t in after)
    assert all(t["pulse_mr"] == 800 and t["pulse_tr"] == 800 for t in after)


def test_reset_faults_are_checked_at_the_command_line(tmp_path):
    from support import PY
    r = subprocess.run([PY, "-m", "hil", "serial", "--link", str(tmp_path / "x.pty"), "--fault",
                        "reset@2:5"], capture_output=True, text=True, timeout=60, env=env())
    assert r.returncode == 2 and "'reset' takes no argument" in r.stderr and "Traceback" not in r.stderr


# ----------------------------------------------------------------------------- a lossy link

@pytest.fixture(scope="module")
def loss_runs(tmp_path_factory, tolerant):
    tmp = tmp_path_factory.mktemp("loss")
    # 50 % loss from the start can lose every HELLO of the handshake (exit 2 at start, seen in CI):
    # it starts 1 s after the first armed command instead, as a link that degrades in flight
    lossy = {0.1: ["--drop", "0.1"], 0.5: ["--fault", "drop@1:0.5"]}
    return {p: fly(tmp, f"drop{p}", [*lossy[p], *TOLERANT_EMU],
                   ["--arm", "--case", "3", "--duration", "6"], tolerant) for p in (0.1, 0.5)}


def test_with_10_percent_loss_the_flight_keeps_the_mcus_time_and_logs_the_losses(loss_runs):
    r = loss_runs[0.1]
    assert r["rc"] == 0 and "Traceback" not in r["err"], r["err"]
    out = r["out"]
    assert out["completed"] and out["final_state"] == "DISARMED", out["events"]
    # the run ends on the first sample at or after 6 s of MCU time (a late burst may overshoot,
    # within the stale limit of this config, 250 ms)
    assert 6.0 <= out["sim_seconds"] <= 6.25
    assert 0.05 < out["link"]["lost"] / (out["link"]["samples"] + out["link"]["lost"]) < 0.2
    assert out["held_ticks"] > 0
    log = log_is_intact(r["log"])
    act = [d for d in log["ticks"] if d["state_name"] == "ACTIVE"]
    # the 6 s of scenario are 6 s of the MCU's clock (its sequence), not 6000 samples received
    span = act[-1]["sample_seq"] - act[0]["sample_seq"]
    assert 5999 <= span <= 6250 and act[-1]["t"] == pytest.approx(span * 1e-3)
    assert len({d["sample_seq"] for d in act}) < 0.95 * span    # the samples received are fewer
    # the losses are events with counts, rate-limited (about one a second), not one per frame
    link = [e for e in log["events"] if e["kind"] == "link"]
    assert 3 <= len(link) <= 12 and all("MCU sample(s) lost in the last" in e["detail"] for e in link)
    assert sum(int(e["detail"].split()[0]) for e in link) >= out["link"]["lost"] * 0.9
    assert log["verify"]["ok"], log["verify"]


def test_with_50_percent_loss_the_link_is_degraded_and_the_failsafe_latches(loss_runs):
    r = loss_runs[0.5]
    assert r["rc"] == 3 and "Traceback" not in r["err"], r["err"]
    out = r["out"]
    assert out["final_state"] == "FAILSAFE" and out["failsafe_reason"] == "link degraded", out["events"]
    detail = [e["detail"] for e in out["events"] if e["kind"] == "failsafe"][0]
    assert "of the last 1000 MCU samples lost (limit 0.3)" in detail
    log = log_is_intact(r["log"])
    last = log["ticks"][-1]
    assert last["state_name"] == "FAILSAFE" and last["pulse_mr"] == 800 and last["pulse_tr"] == 800
    assert any(e["kind"] == "failsafe" and e["detail"] == "link degraded" for e in log["events"])
    assert r["emu"]["mcu"]["outputs"]["mr_us"] == 800
