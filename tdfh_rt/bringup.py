"""Bench bring-up procedures: ESC calibration, the servo measurement, the motor and sensor checks.

They talk to the MCU directly through ``Bench`` (``serial://`` or ``can://``, the daemon's wire
protocol, outside the control loop), and to the operator through a console object passed by the
command (``tdfh_rt.cli.bench``: ``say``, ``ask``, ``confirm``, ``yes_no``, ``status``, ``poll_line``).
While a procedure waits, a keep-alive goes out every 10 ms; on every way out the zero command goes
out. The procedures, their safety and exit codes: docs/operator-guide.md. Lifecycle side.
"""

from __future__ import annotations

import math
import os
import re
import time
import tomllib
from pathlib import Path

from firmware_bridge import codec
from tdfh_rt.backends.base import BackendError, Command
from tdfh_rt.errors import UsageError
from tdfh_rt.fileio import previous_note, write_output

KEEPALIVE_S = 0.010          # well inside the MCU's 50 ms watchdogs
CAL_RESULTS = {codec.CAL_OK: "ok", codec.CAL_REFUSED_ARMED: "refused: the MCU is armed",
               codec.CAL_REFUSED_ESTOP: "refused: the e-stop is open or latched (close it first)",
               codec.CAL_BAD_MAGIC: "refused: bad magic", codec.CAL_BAD_TOKEN: "refused: wrong token",
               codec.CAL_NOT_ACTIVE: "refused: calibration mode is not active",
               codec.CAL_BAD_PULSE: "refused: pulse outside 800-2000 us", codec.CAL_BAD_OP: "refused: bad op"}
MOTOR_PULSE_MAX_US = 1000    # "a low pulse": at most 10 % of the ESC range


class Aborted(Exception):
    """The procedure stopped before its end: the operator said no, the input ended, or the MCU left
    the expected state. The message says which; the outputs are at zero by the time it is shown."""


# ------------------------------------------------------------------------------------ the MCU link

class Bench:
    """The MCU during bring-up: the backend, what is held (a command or a calibration pulse, resent
    every ``KEEPALIVE_S``), and the latest sample."""

    def __init__(self, backend, cfg) -> None:
        self.b = backend
        self.cfg = cfg
        self.cmd = Command()
        self.center = int(round(cfg.servo.center_us))
        self.cmd.pulse_servo = self.center
        self.mode = "cmd"           # "cmd": self.cmd; "cal": a CALIB PULSE of cal_mr / cal_tr
        self.cal_mr = self.cal_tr = codec.ESC_ZERO_US
        self.in_cal = False
        self.next_send = 0.0
        self.sample = None          # (theta, psi, flags, seq)
        self.samples = 0            # samples received from the MCU (all of them, not one per call)
        self.opened = False
        self.cal_since = self.armed_since = 0.0

    # -------------------------------------------------------------- life cycle
    def open(self) -> None:
        try:
            self.b.open()
        except BackendError as e:
            raise UsageError(f"--backend: {e}") from None
        self.opened = True
        self.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, self.center, False)
        end = time.monotonic() + 1.0
        while self.sample is None and time.monotonic() < end:
            self.service(0.01)
        if self.sample is None:
            raise Aborted(f"no sensor sample from the MCU on {self.b.where} within 1 s")

    def close(self) -> None:
        """Leave calibration, zero command (a few times, so that one lost frame does not matter),
        close. Safe to call twice and after a lost link."""
        if not self.opened:
            try:
                self.b.close()
            except Exception:
                pass
            return
        self.opened = False
        try:
            self.mode = "cmd"
            if self.in_cal:
                for _ in range(3):
                    self.b.send_calib(codec.CAL_EXIT)
                self.in_cal = False
            self.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, self.center, False)
            for _ in range(3):
                self._send()
                time.sleep(0.002)
        except Exception:
            pass
        try:
            self.b.close()
        except Exception:
            pass

    # -------------------------------------------------------------- what goes out
    def hold(self, mr: int, tr: int, servo: int, armed: bool) -> None:
        """Hold a COMMAND (sent now and then every KEEPALIVE_S)."""
        c = self.cmd
        if armed and not c.armed:
            self.armed_since = time.monotonic()
        c.pulse_mr, c.pulse_tr, c.pulse_servo, c.armed = int(mr), int(tr), int(servo), bool(armed)
        self.mode = "cmd"
        self._send()

    def _send(self) -> None:
        if self.mode == "cal":
            self.b.send_calib(codec.CAL_PULSE, codec.calib_pulse_arg(self.cal_mr, self.cal_tr))
        else:
            self.cmd.seq = (self.cmd.seq + 1) & 0xFFFF
            self.b.write(self.cmd)
        self.next_send = time.monotonic() + KEEPALIVE_S

    def service(self, timeout: float) -> None:
        """Keep-alive when due, then receive for up to ``timeout`` seconds."""
        if time.monotonic() >= self.next_send:
            self._send()
        try:
            self.b.pump(max(0.0, min(timeout, self.next_send - time.monotonic())))
        except BackendError as e:
            raise Aborted(f"the link to the MCU failed: {e}") from None
        err = getattr(self.b, "error", "")
        if err:
            self.b.error = ""
            raise Aborted(f"the link to the MCU failed: {err}")
        s = self.b.latest()
        if s is not None:
            self.sample = (s.theta, s.psi, self.b.flags, s.seq)
            # every sample decoded counts, also those ``latest`` skipped: a call that was late (a
            # loaded computer) takes several at once, and counting calls would understate the rate
            self.samples = self.b.samples
        self._guard()

    def run_for(self, seconds: float, console=None, stop_on_input: bool = False,
                live=None, eof_stops: bool = True) -> bool:
        """Service for ``seconds``; with ``stop_on_input`` a typed line ends it early (returns False),
        and so does the end of the input unless ``eof_stops`` is false."""
        end = time.monotonic() + seconds
        next_live = 0.0
        while time.monotonic() < end:
            self.service(0.005)
            if live is not None and console is not None and time.monotonic() >= next_live:
                next_live = time.monotonic() + (0.25 if console.tty else 1.0)
                console.status(live())
            if stop_on_input and console is not None:
                try:
                    if console.poll_line() is not None:
                        return False
                except Aborted:
                    if eof_stops:
                        return False
                    stop_on_input = False
        return True

    def flags(self) -> int:
        return self.sample[2] if self.sample else 0

    def flag_names(self) -> str:
        f = self.flags()
        return ",".join(n for bit, n in codec.SENSOR_FLAG_NAMES.items() if f & bit) or "-"

    # -------------------------------------------------------------- ESC-calibration mode
    def calib(self, op: int, arg: int = 0, timeout: float = 0.5) -> dict:
        """Send one CALIB and wait for its CALIB_ACK (the keep-alive keeps running)."""
        self.b.calib_ack = None
        self.b.send_calib(op, arg)
        self.next_send = time.monotonic() + KEEPALIVE_S
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.service(0.005)
            ack = self.b.calib_ack
            if ack is not None and ack["op"] == op:
                return ack
        raise Aborted(f"no CALIB_ACK from the MCU within {timeout:g} s (does its firmware speak "
                      f"protocol v{codec.PROTOCOL_VERSION}?)")

    def enter_calibration(self) -> None:
        ack = self.calib(codec.CAL_ENTER, codec.CAL_MAGIC)
        if ack["result"] != codec.CAL_OK or ack["state"] != codec.CAL_PENDING:
            raise Aborted(f"the MCU did not enter ESC-calibration mode: {CAL_RESULTS.get(ack['result'], ack)}")
        self.in_cal = True
        ack = self.calib(codec.CAL_CONFIRM, ack["token"])
        if ack["result"] != codec.CAL_OK or ack["state"] != codec.CAL_ACTIVE:
            raise Aborted(f"the MCU did not confirm ESC-calibration mode: {CAL_RESULTS.get(ack['result'], ack)}")
        self.cal_since = time.monotonic()
        self.cal_pulse(codec.ESC_ZERO_US, codec.ESC_ZERO_US)

    def cal_pulse(self, mr: int, tr: int) -> None:
        """Set the calibration pulses; the keep-alive repeats them from now on (set first, so that it
        can never send the previous values after the new ones)."""
        self.cal_mr, self.cal_tr = mr, tr
        self.mode = "cal"
        ack = self.calib(codec.CAL_PULSE, codec.calib_pulse_arg(mr, tr))
        if ack["result"] != codec.CAL_OK:
            raise Aborted(f"the MCU refused the calibration pulse {mr}/{tr} us: "
                          f"{CAL_RESULTS.get(ack['result'], ack)}")

    def _guard(self) -> None:
        """After each receive: the MCU is still in the state this procedure put it in."""
        if self.mode == "cal":
            ack = self.b.calib_ack
            if ack is not None and ack["state"] != codec.CAL_ACTIVE:
                raise Aborted("the MCU left ESC-calibration mode (e-stop, watchdog or a reset): "
                              f"{CAL_RESULTS.get(ack['result'], ack)}")
            if time.monotonic() - self.cal_since > 0.1 and not self.flags() & codec.F_CALIB:
                raise Aborted("the MCU left ESC-calibration mode (its samples no longer show it)")
        elif self.cmd.armed and time.monotonic() - self.armed_since > 0.1:
            f = self.flags()
            if f & (codec.F_ESTOP | codec.F_WATCHDOG | codec.F_ARM_REFUSED | codec.F_ENC_FAULT) or not f & codec.F_ARMED:
                raise Aborted(f"the MCU is not driving the ESCs (its flags: {self.flag_names()}); close "
                              "the e-stop, or see the failsafe table of the operator guide")

    def exit_calibration(self) -> None:
        if self.in_cal:
            self.mode = "cmd"
            self.calib(codec.CAL_EXIT)
            self.in_cal = False
        self.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, self.center, False)


# ------------------------------------------------------------------------------------ helpers

def load_config(path: str | None):
    """The bench's config file alone (no scenario: bring-up runs none). Bad files raise ConfigError."""
    from tdfh_rt import config  # lazy: pydantic and numpy, kept off tdfh-rt --help
    return config.load_file(path) if path else config.Config()


def _deg(rad: float) -> str:
    return f"{math.degrees(rad):+7.2f} deg"


def write_servo_section(path: str, values: dict) -> str:
    """Set ``[servo] center_us`` and ``us_per_rad`` in the TOML file at ``path``, keeping every other
    line as it was (comments too). The new text is validated as a config before it replaces the old
    file atomically; the old one is kept as ``PATH.bak`` (``PATH.bak.1``, ... when that exists:
    ``fileio.keep_previous``). Returns a one-line description."""
    from tdfh_rt import config  # lazy: pydantic and numpy, kept off tdfh-rt --help
    old = Path(path).read_text(encoding="utf-8") if os.path.exists(path) else ""
    if old:
        config.load_file(path)    # refuse to edit a file that is already bad
    lines = old.splitlines()
    header = re.compile(r"^\s*\[\s*servo\s*\]\s*(#.*)?$")
    any_header = re.compile(r"^\s*\[")
    start = next((i for i, ln in enumerate(lines) if header.match(ln)), None)
    if start is None:
        if re.search(r"^\s*servo\s*[.=]", old, re.M):
            raise UsageError(f"{path}: its servo settings are not a [servo] table (a dotted key or an "
                             "inline table); write the [servo] lines printed below into it by hand")
        if lines and lines[-1].strip():
            lines.append("")
        lines += ["[servo]"] + [f"{k} = {v}" for k, v in values.items()]
    else:
        end = next((i for i in range(start + 1, len(lines)) if any_header.match(lines[i])), len(lines))
        todo = dict(values)
        for i in range(start + 1, end):
            m = re.match(r"^(\s*)(center_us|us_per_rad)(\s*=\s*)([^#]*?)(\s*#.*)?$", lines[i])
            if m and m.group(2) in todo:
                lines[i] = f"{m.group(1)}{m.group(2)}{m.group(3)}{todo.pop(m.group(2))}{m.group(5) or ''}"
        lines[start + 1:start + 1] = [f"{k} = {v}" for k, v in todo.items()]
    new = "\n".join(lines) + "\n"
    try:
        data = tomllib.loads(new)
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"{path}: the edited file would not be valid TOML ({e}); nothing was changed") from None
    config.config_only(data, source=path)
    got = data.get("servo", {})
    if any(abs(float(got.get(k, math.nan)) - float(v)) > 1e-9 for k, v in values.items()):
        raise UsageError(f"{path}: the edit did not take (the file sets [servo] twice?); nothing was changed")
    bak = write_output(path, new)
    return f"wrote [servo] {', '.join(f'{k} = {v}' for k, v in values.items())} into {path}" + \
        previous_note([bak])


def judge_direction(before: float, after: float, axis: str, min_move: float = math.radians(5.0)) -> tuple[bool, str]:
    """Did the angle move the positive way by at least ``min_move``? (ok, what to do if not)."""
    d = after - before
    if abs(d) < min_move:
        return False, (f"{axis} moved {math.degrees(d):+.1f} deg (expected at least "
                       f"+{math.degrees(min_move):.0f}): is the encoder connected? move it further")
    if d < 0:
        return False, (f"{axis} moved {math.degrees(d):+.1f} deg, the wrong way: set "
                       f"encoder.{axis}.sign to the opposite of its value")
    return True, f"{axis} moved {math.degrees(d):+.1f} deg, the right way"


# ------------------------------------------------------------------------------------ procedures

def servo_fragment(fit: dict) -> dict:
    """The ``[servo]`` values of a fit, rounded as the config is written."""
    return {"center_us": round(fit["center_us"], 2), "us_per_rad": round(fit["us_per_rad"], 2)}


def calibrate_esc(bench: Bench, con, rotor: str) -> None:
    """The ESCs' throttle-range calibration (PROTOCOL.md section 6) of ``rotor`` (both, main or
    tail), guided through ``con``. Returns when done; raises Aborted otherwise."""
    rotors = {"both": (True, True), "main": (True, False), "tail": (False, True)}[rotor]

    def pulses(level: int) -> tuple[int, int]:
        return (level if rotors[0] else codec.ESC_ZERO_US, level if rotors[1] else codec.ESC_ZERO_US)

    which = {"both": "both ESCs", "main": "the main-rotor ESC", "tail": "the tail-rotor ESC"}[rotor]
    con.say(f"ESC throttle-range calibration of {which} on {bench.b.where}: "
            f"{codec.ESC_MAX_US} us (max), then {codec.ESC_ZERO_US} us (min).")
    con.say(f"MCU flags: {bench.flag_names()}")
    con.confirm("Are the propellers off both rotors?", bench, word="props off")
    con.confirm("Disconnect the ESCs' power (battery) now. Are they unpowered?", bench)
    bench.enter_calibration()
    con.say("The MCU is in ESC-calibration mode.")
    bench.cal_pulse(*pulses(codec.ESC_MAX_US))
    con.say(f"Signal at MAX: {bench.cal_mr} us main, {bench.cal_tr} us tail.")
    ans = con.ask("Now power the ESCs. Wait for their max-throttle tones (see the ESC's manual), "
                  "then type 'ok'. Anything else aborts.", bench)
    if ans.lower() != "ok":
        raise Aborted(f"stopped at the max step (typed '{ans}'); power the ESCs down before "
                      "you start again")
    bench.cal_pulse(*pulses(codec.ESC_ZERO_US))
    con.say(f"Signal at MIN: {bench.cal_mr} us main, {bench.cal_tr} us tail.")
    ans = con.ask("Wait for the ESCs' confirmation tones, then type 'ok'.", bench)
    if ans.lower() != "ok":
        raise Aborted(f"not confirmed at the min step (typed '{ans}')")
    bench.exit_calibration()
    con.say(f"Done: {which} now span {codec.ESC_ZERO_US}-{codec.ESC_MAX_US} us, the range the daemon's "
            "mapping assumes (pulse = 800 + 200 U, 4-10 % duty). The MCU left calibration mode.")


def measure_servo(bench: Bench, con, pulses: list[int]) -> list[tuple[float, float]]:
    """Put the servo at each pulse (disarmed) and ask the operator for the tilt there; returns the
    (pulse_us, phi_rad) points measured ('s' skips a pulse)."""
    con.say(f"Servo calibration on {bench.b.where}: the ESCs stay at 800 us (disarmed) and the servo "
            f"goes to {len(pulses)} pulses. At each, measure the tail rotor's tilt phi in degrees "
            "(an inclinometer on the tail rotor's mount; 0 = the rotor axis vertical, the tilt that "
            "pushes the nose down positive, as in K(phi) of eq. (10)). 's' skips a pulse.")
    pts = []
    for p in pulses:
        bench.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, p, False)
        bench.run_for(0.5)
        while True:
            ans = con.ask(f"servo at {p} us: phi in degrees?", bench)
            if ans.lower() in ("s", "skip"):
                break
            try:
                deg = float(ans)
                if not (math.isfinite(deg) and abs(deg) <= 120.0):
                    raise ValueError
            except ValueError:
                con.say(f"  '{ans}' is not an angle in degrees (-120 to 120); again, or 's' to skip")
                continue
            pts.append((float(p), math.radians(deg)))
            break
    bench.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, bench.center, False)
    return pts


def _stopped(con) -> Aborted:
    """Why a run_for that stops on input ended early: a typed line, or the input's end."""
    if getattr(con, "input_ended", False):
        return Aborted("stopped: the input ended (no operator to answer)")
    return Aborted("stopped by the operator")


def check_motors(bench: Bench, con, cfg, pulse_us: int, seconds: float) -> bool:
    """Each rotor in turn at ``pulse_us`` for ``seconds``, armed, confirmed by the operator; True
    when both turned as they should."""
    con.say(f"Motor check on {bench.b.where}: each rotor in turn at {pulse_us} us for "
            f"{seconds:g} s, armed. Type Enter at any time to stop at once.")
    con.confirm("Are the propellers off both rotors, and is the e-stop in reach?", bench, word="props off")
    arm = cfg.esc.arm_time
    results = {}
    for name, label in (("main", "MAIN (pitch) rotor"), ("tail", "TAIL (yaw) rotor")):
        con.confirm(f"Spin the {label} at {pulse_us} us for {seconds:g} s?", bench)
        bench.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, bench.center, True)
        con.say(f"  arming: {arm:g} s at 800 us")
        if not bench.run_for(arm, con, stop_on_input=True):
            raise _stopped(con)
        mr, tr = (pulse_us, codec.ESC_ZERO_US) if name == "main" else (codec.ESC_ZERO_US, pulse_us)
        bench.hold(mr, tr, bench.center, True)
        con.say(f"  {label} at {pulse_us} us")
        done = bench.run_for(seconds, con, stop_on_input=True)
        bench.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, bench.center, False)
        if not done:
            raise _stopped(con)
        bench.run_for(0.3)
        results[name] = con.yes_no(f"Did the {label} turn, and only that rotor, in its proper "
                                   "direction?", bench)
    bench.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, bench.center, False)
    for name, ok in results.items():
        con.say(f"{name} rotor: {'ok' if ok else 'FAILED (operator)'}")
    if not all(results.values()):
        con.say("Fix the wiring (ESC signal on the wrong MCU output?) or the motor phases "
                "(swap two motor wires to reverse a motor), then check again.")
        return False
    return True


def check_sensors(bench: Bench, con, cfg, watch: float | None) -> bool:
    """The angles live (``watch``: seconds, 0 until Enter), or the guided check of the pitch zero
    and direction, the yaw direction and the servo sign; True when every check passed."""
    t0 = time.monotonic()
    n0 = bench.samples

    def live() -> str:
        th, ps, _f, seq = bench.sample
        rate = (bench.samples - n0) / max(1e-9, time.monotonic() - t0)
        return (f"theta {_deg(th)}  psi {_deg(ps)}  seq {seq}  {rate:6.0f} samples/s  "
                f"flags {bench.flag_names()}")

    if watch is not None:
        con.say(f"Live angles from {bench.b.where} (the ESCs at 800 us, disarmed). "
                + ("Enter ends." if watch == 0 else f"{watch:g} s."))
        bench.run_for(watch if watch else 1e9, con, stop_on_input=True, live=live, eof_stops=not watch)
        con.say("")
        con.say(live())
        return True
    enc = cfg.encoder
    checks = []
    con.say(f"Sensor check on {bench.b.where} (the ESCs at 800 us, disarmed).")
    con.ask(f"1. Let the body rest on its lower stop, then press Enter. The config's "
            f"encoder.pitch.zero_angle says the stop is at {_deg(enc.pitch.zero_angle)}.", bench, live=live)
    rest_th = bench.sample[0]
    zero_ok = abs(rest_th - enc.pitch.zero_angle) < math.radians(2.0)
    checks.append((zero_ok, f"pitch at rest reads {_deg(rest_th)}"
                   + ("" if zero_ok else f": the MCU was powered up off the stop, or the stop is "
                      f"not at {_deg(enc.pitch.zero_angle)}: power-cycle the MCU on the stop, or "
                      "measure the stop and set encoder.pitch.zero_angle")))
    con.ask("2. Lift the nose by hand by 10 degrees or more and hold it, then press Enter.", bench, live=live)
    checks.append(judge_direction(rest_th, bench.sample[0], "pitch"))
    ps0 = bench.sample[1]
    con.ask("3. Let the nose down. Turn the body by hand counter-clockwise seen from above (positive "
            "yaw) by 10 degrees or more, then press Enter.", bench, live=live)
    checks.append(judge_direction(ps0, bench.sample[1], "yaw"))
    phi = min(0.3, cfg.servo.phi_max)
    pulse = int(round(cfg.servo.center_us + phi * cfg.servo.us_per_rad))
    bench.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, pulse, False)
    ok = con.yes_no(f"4. The servo is at phi = +{phi:g} rad ({pulse} us). Positive phi tilts the tail "
                    "rotor so that its thrust pushes the nose DOWN (K(phi) of eq. (10)). Is it tilted "
                    "that way?", bench)
    bench.hold(codec.ESC_ZERO_US, codec.ESC_ZERO_US, bench.center, False)
    checks.append((ok, "servo sign " + ("as configured" if ok else "reversed: change the sign of "
                                        "servo.us_per_rad (or run tdfh-rt calibrate servo)")))
    con.say("")
    for ok, text in checks:
        con.say(f"{'ok    ' if ok else 'FAILED'} {text}")
    return all(ok for ok, _ in checks)
