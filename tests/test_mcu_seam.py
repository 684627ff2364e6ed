"""The seam between the daemon and the MCU, end to end: ``tdfh-rt run`` against ``python -m hil serial``
over a real pty. An MCU that reboots mid-flight (its counts going on or restarting, its boot HELLO
sent or lost) latches FAILSAFE with "MCU reset" and never drives the rotors again by itself; a lossy
link keeps time with the MCU, logs its losses as events, and trips "link degraded" above the limit."""

from __future__ import annotations

import json
import subprocess
import time

import pytest

from support import Emu, env
from test_hil import TOLERANT, TOLERANT_EMU, daemon_cmd, log_is_intact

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


def test_reset_faults_are_checked_at_the_command_line(tmp_path):
    from support import PY
    r = subprocess.run([PY, "-m", "hil", "serial", "--link", str(tmp_path / "x.pty"), "--fault",
                        "reset@2:5"], capture_output=True, text=True, timeout=60, env=env())
    assert r.returncode == 2 and "'reset' takes no argument" in r.stderr and "Traceback" not in r.stderr


# ----------------------------------------------------------------------------- a lossy link

@pytest.fixture(scope="module")
def loss_runs(tmp_path_factory, tolerant):
    tmp = tmp_path_factory.mktemp("loss")
    return {p: fly(tmp, f"drop{p}", ["--drop", str(p), *TOLERANT_EMU],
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
