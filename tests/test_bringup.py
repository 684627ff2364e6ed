"""Bench bring-up (``tdfh-rt calibrate esc|servo``, ``tdfh-rt check motors|sensors``) against the HIL
emulator, which runs the MCU's rules (the ESC-calibration mode, the watchdogs, arming) over a real pty,
and over python-can's virtual bus in one process. The operator is a script that waits for each prompt
and types the answer; what the emulated MCU put on its outputs is read back from its summary."""

from __future__ import annotations

import math
import os
import queue
import subprocess
import threading
import time

import numpy as np
import pytest

from firmware_bridge import codec
from support import PY, Emu, env
from tdfh_rt import bringup
from tdfh_rt.cli import bench as bench_cli
from tdfh_rt.design import servofit
from tdfh_rt import config
from tdfh_rt.errors import EXIT_FAILED, UsageError

CONFIG = """\
# a short arming time keeps the motor check short
[esc]
arm_time = 0.5
"""
OFF, ACTIVE = codec.CAL_OFF, codec.CAL_ACTIVE
#: The emulated MCU's watchdogs at 100 ms (the most a default config accepts) instead of 50. The tool
#: is an ordinary process that feeds them every 10 ms; on a loaded machine it can be held off for 50 ms,
#: which the MCU rightly takes for a dead host. What these tests check does not depend on the limit.
SLACK = ("--watchdog-ms", "100")


class Operator:
    """The tool in its own process; ``answer(prompt_part, line)`` waits for the prompt, then types."""

    def __init__(self, *args, timeout: float = 60.0):
        self.p = subprocess.Popen([PY, "-m", "tdfh_rt", *args], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(),
                                  bufsize=1)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        self.deadline = time.monotonic() + timeout
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.p.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def expect(self, part: str) -> str:
        while True:
            left = self.deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no '{part}' in time; output so far:\n{''.join(self.seen)}")
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(f"the tool ended before '{part}':\n{''.join(self.seen)}"
                                     f"{self.p.stderr.read()}")
            self.seen.append(line)
            if part in line:
                return line

    def answer(self, part: str, text: str) -> None:
        self.expect(part)
        self.type(text)

    def type(self, text: str) -> None:
        try:
            self.p.stdin.write(text + "\n")
            self.p.stdin.flush()
        except BrokenPipeError:
            self.p.wait(timeout=30)
            rest = []
            while (line := self.lines.get(timeout=5)) is not None:
                rest.append(line)
            raise AssertionError(f"the tool ended before '{text}' was typed (exit {self.p.returncode}):\n"
                                 f"{''.join(self.seen + rest)}{self.p.stderr.read()}") from None

    def finish(self) -> tuple[int, str, str]:
        try:
            self.p.stdin.close()
        except BrokenPipeError:
            pass
        rc = self.p.wait(timeout=max(1.0, self.deadline - time.monotonic()))
        rest = []
        while True:
            line = self.lines.get(timeout=5)
            if line is None:
                break
            rest.append(line)
        out = "".join(self.seen + rest)
        err = self.p.stderr.read()
        assert "Traceback" not in out + err
        return rc, out, err


@pytest.fixture
def cfgfile(tmp_path):
    p = tmp_path / "bench.toml"
    p.write_text(CONFIG)
    return p


def outputs(summary: dict) -> np.ndarray:
    """The emulated MCU's output changes: rows of t_s, mr_us, tr_us, servo_us, cal_state."""
    assert summary["output_changes_complete"]
    return np.array(summary["output_changes"], float).reshape(-1, 5)


def durations(out: np.ndarray, end: float) -> list[tuple[float, float, float, int]]:
    """(mr, tr, seconds, cal) segments of the output record, in order."""
    t = np.append(out[:, 0], end)
    return [(r[1], r[2], float(t[i + 1] - r[0]), int(r[4])) for i, r in enumerate(out)]


# ------------------------------------------------------------------------------------ pure parts

def test_servo_fit_recovers_a_known_map_and_its_interval_covers_it():
    center, scale = 1480.0, -650.0
    rng = np.random.default_rng(3)
    pulses = [1100, 1250, 1400, 1550, 1700, 1850]
    pts = [(p, (p - center) / scale + math.radians(0.3) * rng.standard_normal()) for p in pulses]
    fit = servofit.fit_servo(pts)
    assert abs(fit["center_us"] - center) <= fit["center_us_ci95"]
    assert abs(fit["us_per_rad"] - scale) <= fit["us_per_rad_ci95"]
    assert 0 < fit["center_us_ci95"] < 20 and 0 < fit["us_per_rad_ci95"] < 40
    exact = servofit.fit_servo([(p, (p - center) / scale) for p in pulses])
    assert exact["center_us"] == pytest.approx(center, abs=1e-6)
    assert exact["us_per_rad"] == pytest.approx(scale, rel=1e-9)
    assert exact["residual_rms_deg"] < 1e-9


@pytest.mark.parametrize("pts, needle", [
    ([(1200, 0.1), (1800, 0.5)], "at least 3"),
    ([(1200, 0.1), (1200, 0.12), (1800, 0.5)], "3 different pulses"),
    ([(1450, 0.0), (1500, 0.05), (1550, 0.1)], "span 100 us"),
    ([(1100, 0.0), (1500, 0.0001), (1900, 0.0)], "hardly changes"),
    ([(1100, -0.6), (1300, 0.4), (1500, -0.3), (1700, 0.6)], "do not lie on a line"),
])
def test_servo_fit_refuses_what_it_cannot_support(pts, needle):
    with pytest.raises(ValueError, match=needle):
        servofit.fit_servo(pts)


def test_write_servo_section_edits_in_place_and_keeps_the_rest(tmp_path):
    p = tmp_path / "bench.toml"
    original = ("# my bench\n[plant]\nm = 1.1  # weighed\n\n[servo]\ncenter_us = 1500.0  # factory\n"
                "slew = 6.0\n\n[esc]\narm_time = 1.0\n")
    p.write_text(original)
    msg = bringup.write_servo_section(str(p), {"center_us": 1471.25, "us_per_rad": -612.5})
    text = p.read_text()
    assert "center_us = 1471.25  # factory" in text and "us_per_rad = -612.5" in text
    assert "# my bench" in text and "m = 1.1  # weighed" in text
    assert (tmp_path / "bench.toml.bak").read_text() == original and ".bak" in msg
    edited = p.read_text()
    msg2 = bringup.write_servo_section(str(p), {"center_us": 1480.0, "us_per_rad": -600.0})
    # a second calibration keeps both earlier versions: the first backup is never overwritten
    assert (tmp_path / "bench.toml.bak").read_text() == original
    assert (tmp_path / "bench.toml.bak.1").read_text() == edited
    assert msg2.endswith(f"(the previous file is {tmp_path / 'bench.toml.bak.1'})")
    p.write_text(edited)    # the checks below are about the first edit
    cfg = bringup.load_config(str(p))
    assert (cfg.servo.center_us, cfg.servo.us_per_rad, cfg.servo.slew) == (1471.25, -612.5, 6.0)
    assert cfg.plant.m == 1.1 and cfg.esc.arm_time == 1.0
    assert config.check_file(p) == []

    q = tmp_path / "noservo.toml"
    q.write_text("[esc]\narm_time = 1.0")
    bringup.write_servo_section(str(q), {"center_us": 1490.0, "us_per_rad": 640.0})
    cfg = bringup.load_config(str(q))
    assert (cfg.servo.center_us, cfg.servo.us_per_rad, cfg.esc.arm_time) == (1490.0, 640.0, 1.0)

    d = tmp_path / "dotted.toml"
    d.write_text("servo.center_us = 1500.0\n")
    with pytest.raises(UsageError, match="not a \\[servo\\] table"):
        bringup.write_servo_section(str(d), {"center_us": 1490.0, "us_per_rad": 640.0})
    assert d.read_text() == "servo.center_us = 1500.0\n"


def test_direction_judgement():
    ok, _ = bringup.judge_direction(-0.9, -0.6, "pitch")
    assert ok
    ok, why = bringup.judge_direction(-0.9, -1.2, "pitch")
    assert not ok and "encoder.pitch.sign" in why
    ok, why = bringup.judge_direction(0.0, 0.01, "yaw")
    assert not ok and "moved +0.6 deg" in why


# ------------------------------------------------------------------------------------ bad input

@pytest.mark.parametrize("args, needle", [
    (["calibrate", "esc", "--backend", "serial:///nonexistent/tty"], "--props-off"),
    (["check", "motors", "--backend", "serial:///nonexistent/tty"], "--props-off"),
    (["calibrate", "esc", "--backend", "sim://", "--props-off"], "has no MCU"),
    (["calibrate", "esc", "--backend", "serial:///nonexistent/tty", "--props-off"], "does not exist"),
    (["calibrate", "esc", "--backend", "nope", "--props-off"], "not a URL"),
    (["check", "motors", "--backend", "serial:///x", "--props-off", "--pulse-us", "1500"], "a low pulse"),
    (["check", "motors", "--backend", "serial:///x", "--props-off", "--seconds", "60"], "--seconds"),
    (["calibrate", "servo"], "needs --backend"),
    (["calibrate", "servo", "--backend", "serial:///x", "--pulses", "1200,abc"], "--pulses"),
    (["calibrate", "servo", "--backend", "serial:///x", "--pulses", "1200,1300,3000"], "outside"),
    (["calibrate", "servo", "--points", "1200:1,1500"], "PULSE_US:PHI_DEG"),
    (["calibrate", "servo", "--points", "1200:-20,1500:0"], "at least 3"),
    (["check", "sensors", "--backend", "serial:///x", "--watch", "-1"], "--watch"),
    (["calibrate"], "needs a subcommand"),
    (["check"], "needs a subcommand"),
])
def test_bad_input_exits_2_with_a_message(args, needle):
    r = subprocess.run([PY, "-m", "tdfh_rt", *args], capture_output=True, text=True, env=env(),
                       stdin=subprocess.DEVNULL, timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert needle in r.stderr
    assert "Traceback" not in r.stderr


def test_servo_points_fit_writes_the_config_and_a_bad_config_is_left_alone(tmp_path, cfgfile):
    pts = ",".join(f"{p}:{math.degrees((p - 1475.0) / 655.0):.3f}" for p in (1150, 1300, 1500, 1700, 1850))
    r = subprocess.run([PY, "-m", "tdfh_rt", "calibrate", "servo", "--points", pts, "--config", str(cfgfile)],
                       capture_output=True, text=True, env=env(), timeout=60)
    assert r.returncode == 0, r.stderr
    cfg = bringup.load_config(str(cfgfile))
    assert cfg.servo.center_us == pytest.approx(1475.0, abs=0.02)
    assert cfg.servo.us_per_rad == pytest.approx(655.0, abs=0.02)
    assert cfg.esc.arm_time == 0.5
    bad = tmp_path / "bad.toml"
    bad.write_text("[servo]\ncenter_us = 'middle'\n")
    r = subprocess.run([PY, "-m", "tdfh_rt", "calibrate", "servo", "--points", pts, "--config", str(bad)],
                       capture_output=True, text=True, env=env(), timeout=60)
    assert r.returncode == 2 and "center_us" in r.stderr and "Traceback" not in r.stderr
    assert bad.read_text() == "[servo]\ncenter_us = 'middle'\n"


# ------------------------------------------------------------------------------------ against the MCU

def test_calibrate_esc_goes_max_then_min_inside_the_calibration_mode(tmp_path, cfgfile):
    emu = Emu(tmp_path, "esc", *SLACK, "--config", str(cfgfile))
    op = Operator("calibrate", "esc", "--backend", f"serial://{emu.link}", "--props-off", "--config",
                  str(cfgfile))
    op.answer("Type 'props off'", "props off")
    op.answer("unpowered?", "yes")
    op.answer("max-throttle tones", "ok")
    op.answer("confirmation tones", "ok")
    rc, out, _ = op.finish()
    time.sleep(0.2)
    s = emu.stop()
    assert rc == 0, out
    assert "Done" in out
    segs = [(mr, tr, cal) for mr, tr, dt, cal in durations(outputs(s), s["duration_s"])]
    # every pulse above 800 us happened in calibration mode, and the order was max then min, then off
    assert all(cal == ACTIVE for mr, tr, cal in segs if mr > 800 or tr > 800)
    assert (2000, 2000, ACTIVE) in segs
    i = segs.index((2000, 2000, ACTIVE))
    assert (800, 800, ACTIVE) in segs[i + 1:]
    assert segs[-1] == (800, 800, OFF)
    assert s["mcu"]["outputs"]["mr_us"] == 800 and s["mcu"]["outputs"]["tr_us"] == 800
    assert s["watchdog_trips"] == 0


def test_calibrate_esc_refuses_without_the_typed_confirmation(tmp_path, cfgfile):
    emu = Emu(tmp_path, "noconf", *SLACK, "--config", str(cfgfile))
    op = Operator("calibrate", "esc", "--backend", f"serial://{emu.link}", "--props-off")
    op.answer("Type 'props off'", "yes")
    rc, out, _ = op.finish()
    s = emu.stop()
    assert rc == EXIT_FAILED and "not confirmed" in out
    assert s["calib_frames"] == 0
    assert all(r[1] == 800 and r[2] == 800 for r in outputs(s))


def test_calibrate_esc_abort_at_max_and_end_of_input_zero_the_escs(tmp_path, cfgfile):
    emu = Emu(tmp_path, "abort", *SLACK, "--config", str(cfgfile))
    op = Operator("calibrate", "esc", "--backend", f"serial://{emu.link}", "--props-off", "--rotor", "main")
    op.answer("Type 'props off'", "props off")
    op.answer("unpowered?", "yes")
    op.expect("max-throttle tones")
    # the operator hears the tones first: the MCU drives the max pulse from its next tick, and an
    # input ending within that millisecond would have the calibration exit before any tick drove it
    time.sleep(0.05)
    rc, out, _ = op.finish()          # the input ends at the max step
    time.sleep(0.2)
    s = emu.stop()
    assert rc == EXIT_FAILED and "input ended" in out and "zero command" in out
    segs = durations(outputs(s), s["duration_s"])
    assert any(mr == 2000 and tr == 800 and cal == ACTIVE for mr, tr, _, cal in segs)
    assert segs[-1][:2] == (800, 800) and segs[-1][3] == OFF
    assert s["watchdog_trips"] == 0        # left through EXIT, not by the watchdog


def test_calibrate_esc_is_refused_by_the_mcu_while_the_estop_is_open(tmp_path, cfgfile):
    emu = Emu(tmp_path, "estop", *SLACK, "--config", str(cfgfile), "--fault", "estop@0", "--fault-clock", "start")
    op = Operator("calibrate", "esc", "--backend", f"serial://{emu.link}", "--props-off")
    op.answer("Type 'props off'", "props off")
    op.answer("unpowered?", "yes")
    rc, out, _ = op.finish()
    s = emu.stop()
    assert rc == EXIT_FAILED and "e-stop" in out
    assert all(r[1] == 800 and r[2] == 800 for r in outputs(s))


def test_a_killed_calibration_ends_by_the_mcu_watchdog(tmp_path, cfgfile):
    emu = Emu(tmp_path, "kill", *SLACK, "--config", str(cfgfile))
    op = Operator("calibrate", "esc", "--backend", f"serial://{emu.link}", "--props-off")
    op.answer("Type 'props off'", "props off")
    op.answer("unpowered?", "yes")
    op.expect("max-throttle tones")
    time.sleep(0.3)
    op.p.kill()
    op.p.wait(timeout=10)
    time.sleep(0.5)
    s = emu.stop()
    out = outputs(s)
    assert out[-1][1:3].tolist() == [800, 800] and out[-1][4] == OFF
    at_max = [r for r in out if r[1] == 2000]
    assert at_max and s["mcu"]["flags"] & codec.F_WATCHDOG


def test_check_motors_spins_each_rotor_alone_at_the_low_pulse(tmp_path, cfgfile):
    emu = Emu(tmp_path, "motors", *SLACK, "--config", str(cfgfile))
    op = Operator("check", "motors", "--backend", f"serial://{emu.link}", "--props-off", "--seconds", "1",
                  "--pulse-us", "880", "--config", str(cfgfile))
    op.answer("e-stop in reach", "props off")
    op.answer("Spin the MAIN", "yes")
    op.answer("Did the MAIN", "y")
    op.answer("Spin the TAIL", "yes")
    op.answer("Did the TAIL", "y")
    rc, out, _ = op.finish()
    s = emu.stop()
    assert rc == 0, out
    segs = durations(outputs(s), s["duration_s"])
    driven = [(mr, tr, dt) for mr, tr, dt, _ in segs if mr > 800 or tr > 800]
    assert [(mr, tr) for mr, tr, _ in driven] == [(880, 800), (800, 880)]
    for _, _, dt in driven:
        assert 0.9 < dt < 2.0
    assert s["commands_armed"] > 0 and segs[-1][:2] == (800, 800)
    assert not s["mcu"]["armed"]


@pytest.mark.parametrize("how", ["enter", "input ends"])
def test_check_motors_stops_at_once_on_enter_or_the_inputs_end(tmp_path, cfgfile, how):
    """Enter while a rotor spins stops it at once (the operator's stop); so does the end of the
    input (a closed terminal, a script), which the tool names as such."""
    emu = Emu(tmp_path, "stop", *SLACK, "--config", str(cfgfile))
    op = Operator("check", "motors", "--backend", f"serial://{emu.link}", "--props-off", "--seconds", "8",
                  "--config", str(cfgfile))
    op.answer("e-stop in reach", "props off")
    op.answer("Spin the MAIN", "yes")
    op.expect("MAIN (pitch) rotor at 900 us")
    time.sleep(0.5)             # the rotor spins a while, then the stop
    if how == "enter":
        op.type("")
    rc, out, _ = op.finish()
    s = emu.stop()
    said = "stopped by the operator" if how == "enter" else "stopped: the input ended"
    assert rc == EXIT_FAILED and said in out
    driven = [dt for mr, tr, dt, _ in durations(outputs(s), s["duration_s"]) if mr > 800]
    assert len(driven) == 1 and driven[0] < 3.0
    assert s["mcu"]["outputs"]["mr_us"] == 800 and s["mcu"]["outputs"]["tr_us"] == 800


def test_calibrate_servo_visits_the_pulses_and_writes_the_fit(tmp_path, cfgfile):
    emu = Emu(tmp_path, "servo", *SLACK, "--config", str(cfgfile))
    true_center, true_scale = 1490.0, 620.0      # the "protractor" reads this map, within 0.2 deg
    pulses = [1200, 1350, 1500, 1650, 1800]
    op = Operator("calibrate", "servo", "--backend", f"serial://{emu.link}", "--config", str(cfgfile),
                  "--pulses", ",".join(map(str, pulses)))
    for k, p in enumerate(pulses):
        deg = math.degrees((p - true_center) / true_scale) + (0.2 if k % 2 else -0.2)
        op.answer(f"servo at {p} us", f"{deg:.2f}")
    rc, out, _ = op.finish()
    s = emu.stop()
    assert rc == 0, out
    cfg = bringup.load_config(str(cfgfile))
    assert cfg.servo.center_us == pytest.approx(true_center, abs=3.0)
    assert cfg.servo.us_per_rad == pytest.approx(true_scale, rel=0.02)
    servo = [int(r[3]) for r in outputs(s)]
    seen = [p for p in pulses if p in servo]
    assert seen == pulses
    assert all(r[1] == 800 and r[2] == 800 for r in outputs(s))
    assert servo[-1] == 1500


def test_check_sensors_watch_shows_the_rest_angle_and_the_guided_check_fails_without_motion(tmp_path, cfgfile):
    emu = Emu(tmp_path, "sensors", *SLACK, "--config", str(cfgfile))
    r = subprocess.run([PY, "-m", "tdfh_rt", "check", "sensors", "--backend", f"serial://{emu.link}",
                        "--watch", "1.5"], capture_output=True, text=True, env=env(), timeout=60,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr
    last = r.stdout.strip().splitlines()[-1]
    theta_deg = float(last.split("theta")[1].split("deg")[0])
    assert abs(theta_deg - math.degrees(-0.9)) < 0.5
    rate = float(last.split("samples/s")[0].split()[-1])
    assert rate > 500
    op = Operator("check", "sensors", "--backend", f"serial://{emu.link}")
    op.answer("lower stop", "")
    op.answer("Lift the nose", "")
    op.answer("counter-clockwise", "")
    op.expect("Is it tilted")
    # the operator looks at the servo before answering: the MCU drives the pulse from its next tick,
    # and an answer typed within that millisecond would recentre it before any tick drove it
    time.sleep(0.05)
    op.type("y")
    rc, out, _ = op.finish()
    s = emu.stop()
    assert rc == EXIT_FAILED
    assert "ok     pitch at rest reads" in out
    assert "FAILED pitch moved" in out and "FAILED yaw moved" in out and "ok     servo sign" in out
    assert 1500 + round(0.3 * 636.6) in [int(x[3]) for x in outputs(s)]


def test_a_late_service_call_counts_every_sample_it_takes_not_one(tmp_path, cfgfile):
    """The live rate of ``check sensors`` counts the samples received. A tool held off the CPU (a
    loaded computer) takes a backlog of samples in one call; counting calls showed 113-308
    samples/s on a loaded machine while the MCU sent 1000."""
    from tdfh_rt.backends import open_backend
    emu = Emu(tmp_path, "late", *SLACK, "--config", str(cfgfile))
    cfg = config.load_file(str(cfgfile))
    bench = bringup.Bench(open_backend(f"serial://{emu.link}", cfg, None), cfg)
    try:
        bench.open()
        for _ in range(3):
            n0, seq0, lost0 = bench.samples, bench.sample[3], bench.b.lost
            for _ in range(30):               # held off reading: about 300 samples wait in the pty
                bench._send()                 # (the keep-alive goes on: the MCU's watchdog is not the point)
                time.sleep(0.01)
            bench.service(0.005)
            took = bench.samples - n0
            spanned = (bench.sample[3] - seq0) & 0xFFFF
            assert took > 1 and took == spanned - (bench.b.lost - lost0), (took, spanned)
    finally:
        bench.close()
        emu.stop()


def test_calibrate_esc_over_can_in_one_process(monkeypatch, capsys):
    from hil.emulator import CanEmulator
    from tdfh_rt.cli.main import main
    cfg, scen = config.load(None, "paper")
    emu = CanEmulator(cfg, scen, "virtual", "bringup", nice=0)
    box = {}
    t = threading.Thread(target=lambda: box.setdefault("s", emu.run(30.0)), daemon=True)
    t.start()
    r, w = os.pipe()
    os.write(w, b"props off\nyes\nok\nok\n")
    os.close(w)
    monkeypatch.setattr(bench_cli, "INPUT_FD", r)
    try:
        rc = main(["calibrate", "esc", "--backend", "can://virtual/bringup", "--props-off"])
    finally:
        emu.stop_requested = True
        t.join(timeout=10)
        os.close(r)
    assert rc == 0, capsys.readouterr()
    segs = [(mr, tr, cal) for mr, tr, _, cal in durations(outputs(box["s"]), box["s"]["duration_s"])]
    assert (2000, 2000, ACTIVE) in segs and segs[-1] == (800, 800, OFF)
    assert all(cal == ACTIVE for mr, tr, cal in segs if mr > 800 or tr > 800)
