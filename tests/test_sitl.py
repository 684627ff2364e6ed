"""The firmware in the loop, end to end: ``main.c`` built for the host board (``make sitl``) is the MCU
of ``python -m hil serial --mcu sitl``, and ``tdfh-rt run`` flies against it over real ptys. A short
case-3 flight ends as the lockstep simulation does; the e-stop input (through the world link), an MCU
reset (a restart of the firmware process) and the encoder-fault line latch FAILSAFE through the real
firmware; bad SITL options exit 2."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from support import PY, Emu, env
from test_hil import TOLERANT, TOLERANT_EMU, daemon_cmd, lockstep_case3, log_is_intact

FW = Path(__file__).resolve().parents[1] / "firmware_bridge" / "firmware"

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None or shutil.which("make") is None,
                                reason="gcc and make are needed to build the SITL firmware "
                                       "(Debian: apt-get install gcc make)")


@pytest.fixture(scope="module")
def firmware(tmp_path_factory):
    b = tmp_path_factory.mktemp("sitl")
    r = subprocess.run(["make", "-s", "-C", str(FW), f"BUILD={b}", "sitl"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return b / "tdfh-sitl"


@pytest.fixture(scope="module")
def tolerant(tmp_path_factory):
    p = tmp_path_factory.mktemp("sitlcfg") / "tolerant.toml"
    p.write_text(TOLERANT)
    return p


def test_the_sitl_binary_builds_warning_free_from_the_shared_main(firmware):
    # the same warning flags as the host tests (-Werror): a warning fails the build above
    assert firmware.is_file() and firmware.stat().st_size > 10_000
    assert "board/sitl/board.c" in (FW / "Makefile").read_text()
    assert not (FW / "board" / "nucleo_f446re" / "main.c").exists()


def start(tmp, name, firmware, emu_args, daemon_args, config):
    """An emulator with the SITL firmware and a daemon flying against it."""
    emu = Emu(tmp, name, "--mcu", "sitl", "--firmware", str(firmware), *emu_args, config=config)
    try:
        p = subprocess.Popen(daemon_cmd(tmp, name, emu.link, *daemon_args, config=config),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    except BaseException:
        emu.stop()
        raise
    return name, emu, p


def finish(tmp, run, timeout=120):
    name, emu, p = run
    try:
        out, err = p.communicate(timeout=timeout)
        time.sleep(0.1)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate(timeout=30)
        summary = emu.stop()
    assert "Traceback" not in err, err
    return {"rc": p.returncode, "out": json.loads(out) if out.strip() else None, "err": err,
            "emu": summary, "log": tmp / f"{name}.mcap"}


def test_a_short_case3_flight_over_the_firmware_ends_as_the_lockstep_sim(tmp_path, firmware, tolerant):
    ref = lockstep_case3(tmp_path, 4, tolerant)
    r = finish(tmp_path, start(tmp_path, "case3", firmware, ["--servo-slew", "0", *TOLERANT_EMU],
                               ["--arm", "--case", "3", "--duration", "4"], tolerant))
    assert r["rc"] == 0, r["err"]
    out = r["out"]
    assert out["final_state"] == "DISARMED" and out["completed"] and not out["failsafe_reason"]
    for key in ("ise_theta", "ise_psi"):
        assert out[key] == pytest.approx(ref[key], rel=0.20), (key, out[key], ref[key])
    h = out["backend_health"]
    assert h["hello_ok"] and h["mcu_resets"] == 0 and h["duplicates"] == 0 and h["decoder"]["bad"] == 0
    # every frame the firmware sent arrived (lost counts sequence gaps); a tick whose frame came late
    # waits it out (a frame timeout), more often than with the in-process MCU: one more process is in the
    # way here (docs/hil.md, the figures)
    assert h["lost"] == 0 and h["overflow"] <= 0.005 * h["samples"]
    assert h["samples"] >= 0.8 * out["ticks"]
    s = r["emu"]
    assert s["mcu_implementation"].startswith("sitl") and s["sitl"]["restarts"] == 0
    # the firmware ticked the world, and its outputs came back: the flight ends at the zero command
    assert s["sitl"]["firmware_ticks"] >= out["ticks"] and s["watchdog_trips"] == 0
    assert s["mcu"]["rx_ok"] > 0 and s["mcu"]["outputs"]["mr_us"] == 800
    assert log_is_intact(r["log"])["verify"]["ok"]


def test_clock_drift_and_transport_delay_over_the_firmware(tmp_path, firmware, tolerant):
    """--drift-ppm: the board's tick clock runs 2000 ppm fast (TDFH_SITL_DRIFT_PPB); --transport-
    delay-ms: the relay holds the host's bytes 3 ms before the firmware's UART gets them. The flight
    completes, nothing is lost, the daemon sees no reset (the timestamps count the firmware's own
    ticks); the firmware's stamps show the rate, and no command reached it sooner than the delay."""
    r = finish(tmp_path, start(tmp_path, "drift", firmware,
                               ["--drift-ppm", "2000", "--transport-delay-ms", "3", *TOLERANT_EMU],
                               ["--arm", "--case", "3", "--duration", "3"], tolerant))
    assert r["rc"] == 0, r["err"]
    out = r["out"]
    assert out["completed"] and not out["failsafe_reason"]
    h = out["backend_health"]
    assert h["mcu_resets"] == 0 and h["lost"] <= r["emu"]["skipped_ticks"] and h["hello_ok"]
    sitl = r["emu"]["sitl"]
    assert sitl["drift_ppm"] == 2000 and sitl["transport_delay_ms"] == 3
    lat = sitl["command_latency_ms"]
    assert lat["count"] > 1000 and lat["min"] >= 3.0, lat     # held at least 3 ms, whatever the load
    if sitl["tick_rate_ppm"] is None:     # skips (a host > 100 ms late) reset the measurement
        assert r["emu"]["skipped_ticks"] > 0
    else:
        assert sitl["tick_rate_ppm"] == pytest.approx(2000, abs=500), sitl


#: kind -> (failsafe reason, bound on outputs_zero_ticks: firmware ticks from the fault to zero ESC
#: widths, load-independent where the wall clock of a loaded machine is not). The e-stop reaches the
#: firmware with the world's next datagram and the firmware zeroes its outputs on that tick: 2. The
#: encoder-fault line is only flagged by the MCU; the daemon's zero command does it, within the 20 ms
#: its zero command is allowed plus a few ticks: 25. The new process after a reset drives 800 us from
#: its first tick on (and max_esc_us_after stays 800): 1.
TRIPS = {"estop": ("MCU e-stop", 2), "enc-fault": ("invalid sample", 25), "reset": ("MCU reset", 1)}


@pytest.fixture(scope="module")
def trips(tmp_path_factory, firmware, tolerant):
    """The tripping faults, one emulator + firmware + daemon set at a time (three processes that
    wake every millisecond: more at once only overloads the two cores, for no time saved)."""
    tmp = tmp_path_factory.mktemp("sitltrips")
    return {k: finish(tmp, start(tmp, k, firmware, ["--fault", f"{k}@1", *TOLERANT_EMU],
                                 ["--arm", "--case", "3", "--duration", "3"], tolerant)) for k in TRIPS}


@pytest.mark.parametrize("kind", list(TRIPS))
def test_faults_latch_failsafe_through_the_real_firmware(trips, kind):
    reason, zero_ticks = TRIPS[kind]
    r = trips[kind]
    assert r["rc"] == 3, r["err"]
    out = r["out"]
    assert out["final_state"] == "FAILSAFE" and out["failsafe_reason"] == reason, out["events"]
    fs = [e for e in out["events"] if e["kind"] == "failsafe"]
    assert len(fs) == 1 and fs[0]["t"] > 0.5
    s = r["emu"]
    f = s["faults"][0]
    assert f["kind"] == kind and f["injected_s"] is not None
    assert f["outputs_zero_ms"] is not None and f["outputs_zero_ticks"] is not None, f
    assert 0 <= f["outputs_zero_ticks"] <= zero_ticks, f
    assert f["zero_command_ms"] is not None and f["zero_command_ms"] <= 20, f
    assert s["mcu"]["armed"] is False and s["mcu"]["outputs"]["mr_us"] == 800
    if kind == "reset":
        # a new firmware process: it refused the host's armed commands and never left 800 us
        assert s["sitl"]["restarts"] == 1 and out["backend_health"]["mcu_resets"] >= 1
        assert f["max_esc_us_after"] == 800 and f["armed_after"] is False, f
    else:
        assert s["sitl"]["restarts"] == 0
    log = log_is_intact(r["log"])
    last = log["ticks"][-1]
    assert last["state_name"] == "FAILSAFE" and last["pulse_mr"] == 800 and last["pulse_tr"] == 800
    assert log["verify"]["ok"], log["verify"]


@pytest.mark.parametrize("args,needle", [
    (["--mcu", "sitl", "--firmware", "/nonexistent/tdfh-sitl"], "--firmware: '/nonexistent/tdfh-sitl' is "
     "not an executable file (build one with: make -C firmware_bridge/firmware sitl"),
    (["--mcu", "sitl", "--drift-ppm", "20000"], "--drift-ppm: 20000.0 (allowed: -10000 to 10000)"),
    (["--mcu", "core", "--firmware", "x"], "--firmware: only with --mcu sitl"),
    (["--mcu", "python"], "--mcu python: the Python twin of the MCU's rules is gone; --mcu core runs"),
    (["--mcu", "twin"], "--mcu: 'twin' (allowed: sitl, core)"),
])
def test_bad_sitl_options_exit_2_with_one_message(tmp_path, args, needle):
    r = subprocess.run([PY, "-m", "hil", "serial", "--link", str(tmp_path / "x.pty"), *args],
                       capture_output=True, text=True, timeout=60, env=env())
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "x.pty").exists()
