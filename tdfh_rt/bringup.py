"""Bench bring-up: ``tdfh-rt calibrate esc|servo`` and ``tdfh-rt check motors|sensors``.

These are guided, interactive procedures for a new bench (docs/operator-guide.md). They talk to the
MCU directly over ``serial://`` or ``can://`` (the same backends and the same wire protocol as the
daemon, ``firmware_bridge/PROTOCOL.md``), outside the control loop: there is no controller, and the
daemon must not be running on the same device.

- ``calibrate esc``: the ESCs' throttle-range calibration through the MCU's ESC-calibration mode
  (PROTOCOL.md section 6): ENTER with the magic, CONFIRM with the MCU's token, then PULSE at 2000 us
  (the operator powers the ESCs and waits for their tones), PULSE at 800 us (the tones again), EXIT.
  It refuses to start without ``--props-off`` and asks for a typed confirmation as well.
- ``calibrate servo``: the tilt servo's pulse-to-phi map. The servo is put at several pulses (disarmed,
  the ESCs stay at 800 us) and the operator enters the tilt measured at each; phi = a + b * pulse is
  fitted by least squares and inverted into ``servo.center_us`` and ``servo.us_per_rad``, with 95 %
  confidence intervals, and written into the config.
- ``check motors``: props off, each rotor in turn at a low pulse for a few seconds, armed, after the
  ESCs' arming time at 800 us; the operator confirms that the right rotor turned.
- ``check sensors``: the angles live, and a guided check of the pitch zero and direction, the yaw
  direction and the servo sign.

Safety on every path: while a procedure waits for the operator, a keep-alive goes out every 10 ms
(the MCU's command or calibration watchdog, 50 ms, would zero the outputs otherwise, which is also
what happens if this process dies). Any line typed while a rotor turns stops it. On every exit
(normal, refused, aborted, Ctrl-C, a lost link) calibration mode is left and the zero command
(800 us on both ESCs, servo centred, disarmed) goes out before the device is closed.

Exit codes: 0 done (and every check passed), 1 aborted or a check failed, 2 bad input (arguments,
config, backend, an MCU that does not match), 130 interrupted. Everything here is lifecycle side.
"""

from __future__ import annotations

import math
import os
import select
import sys
import time
from pathlib import Path

from firmware_bridge import codec as C
from tdfh_rt.backends.base import BackendError
from tdfh_rt.errors import EXIT_FAILED, EXIT_OK, EXIT_USAGE, UsageError

KEEPALIVE_S = 0.010          # well inside the MCU's 50 ms watchdogs
CAL_RESULTS = {C.CAL_OK: "ok", C.CAL_REFUSED_ARMED: "refused: the MCU is armed",
               C.CAL_REFUSED_ESTOP: "refused: the e-stop is open or latched (close it first)",
               C.CAL_BAD_MAGIC: "refused: bad magic", C.CAL_BAD_TOKEN: "refused: wrong token",
               C.CAL_NOT_ACTIVE: "refused: calibration mode is not active",
               C.CAL_BAD_PULSE: "refused: pulse outside 800-2000 us", C.CAL_BAD_OP: "refused: bad op"}
MOTOR_PULSE_MAX_US = 1000    # "a low pulse": at most 10 % of the ESC range
SERVO_FIT_MAX_RMS_DEG = 2.0  # a servo map worse than this is refused (a typo, or a binding linkage)


class Aborted(Exception):
    """The procedure stopped before its end: the operator said no, the input ended, or the MCU left
    the expected state. The message says which; the outputs are at zero by the time it is shown."""


# ------------------------------------------------------------------------------------ the console

#: where the answers come from (None: standard input); tests running in-process set a pipe here
INPUT_FD: int | None = None


class Console:
    """Prompts on ``out``, answers read line by line from file descriptor ``fd`` without blocking,
    so the link is serviced (keep-alive, samples) while the operator thinks."""

    def __init__(self, fd: int | None = None, out=None) -> None:
        if fd is None:
            fd = INPUT_FD if INPUT_FD is not None else sys.stdin.fileno()
        self.fd = fd
        self.out = out or sys.stdout
        self._buf = b""
        self._eof = False
        try:
            self.tty = os.isatty(self.fd) and self.out.isatty()
        except (AttributeError, ValueError, OSError):
            self.tty = False

    def say(self, text: str = "") -> None:
        self.out.write(text + "\n")
        self.out.flush()

    def status(self, text: str) -> None:
        """A live line: rewritten in place on a terminal, one line per call otherwise."""
        if self.tty:
            self.out.write("\r\x1b[2K" + text)
        else:
            self.out.write(text + "\n")
        self.out.flush()

    def poll_line(self) -> str | None:
        """A complete line typed so far, or None. Raises Aborted at the end of the input."""
        while b"\n" not in self._buf and not self._eof:
            r, _, _ = select.select([self.fd], [], [], 0)
            if not r:
                break
            data = os.read(self.fd, 1024)
            if not data:
                self._eof = True
                break
            self._buf += data
        if b"\n" in self._buf:
            line, self._buf = self._buf.split(b"\n", 1)
            return line.decode("utf-8", "replace").strip()
        if self._eof:
            if self._buf:
                line, self._buf = self._buf, b""
                return line.decode("utf-8", "replace").strip()
            raise Aborted("no answer: the input ended")
        return None

    def ask(self, prompt: str, bench: "Bench", live=None, live_period: float = 0.25) -> str:
        """Show ``prompt``, service ``bench`` until a line is typed, and return it (stripped).
        ``live()`` returns a status text shown every ``live_period`` seconds meanwhile."""
        self.say(prompt)
        next_live = 0.0
        while True:
            bench.service(0.005)
            if live is not None and time.monotonic() >= next_live:
                next_live = time.monotonic() + (live_period if self.tty else max(live_period, 1.0))
                self.status(live())
            line = self.poll_line()
            if line is not None:
                if live is not None and self.tty:
                    self.out.write("\n")
                return line

    def confirm(self, prompt: str, bench: "Bench", word: str = "yes") -> None:
        """Go on only when exactly ``word`` is typed (case and spaces aside); anything else aborts."""
        ans = self.ask(f"{prompt} Type '{word}' to go on, anything else aborts.", bench)
        if " ".join(ans.lower().split()) != word:
            raise Aborted(f"not confirmed (typed '{ans}', expected '{word}')")

    def yes_no(self, prompt: str, bench: "Bench") -> bool:
        while True:
            ans = self.ask(f"{prompt} [y/n]", bench).lower()
            if ans in ("y", "yes"):
                return True
            if ans in ("n", "no"):
                return False
            self.say("  answer y or n")


# ------------------------------------------------------------------------------------ the MCU link

class Bench:
    """The MCU during bring-up: the backend, what is held (a command or a calibration pulse, resent
    every ``KEEPALIVE_S``), and the latest sample."""

    def __init__(self, backend, cfg) -> None:
        from tdfh_rt.backends.base import Command
        self.b = backend
        self.cfg = cfg
        self.cmd = Command()
        self.center = int(round(cfg.servo.center_us))
        self.cmd.pulse_servo = self.center
        self.mode = "cmd"           # "cmd": self.cmd; "cal": a CALIB PULSE of cal_mr / cal_tr
        self.cal_mr = self.cal_tr = C.ESC_ZERO_US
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
        self.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, self.center, False)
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
                    self.b.send_calib(C.CAL_EXIT)
                self.in_cal = False
            self.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, self.center, False)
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
            self.b.send_calib(C.CAL_PULSE, C.calib_pulse_arg(self.cal_mr, self.cal_tr))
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

    def run_for(self, seconds: float, console: Console | None = None, stop_on_input: bool = False,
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
        return ",".join(n for bit, n in C.SENSOR_FLAG_NAMES.items() if f & bit) or "-"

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
                      f"protocol v{C.PROTOCOL_VERSION}?)")

    def enter_calibration(self) -> None:
        ack = self.calib(C.CAL_ENTER, C.CAL_MAGIC)
        if ack["result"] != C.CAL_OK or ack["state"] != C.CAL_PENDING:
            raise Aborted(f"the MCU did not enter ESC-calibration mode: {CAL_RESULTS.get(ack['result'], ack)}")
        self.in_cal = True
        ack = self.calib(C.CAL_CONFIRM, ack["token"])
        if ack["result"] != C.CAL_OK or ack["state"] != C.CAL_ACTIVE:
            raise Aborted(f"the MCU did not confirm ESC-calibration mode: {CAL_RESULTS.get(ack['result'], ack)}")
        self.cal_since = time.monotonic()
        self.cal_pulse(C.ESC_ZERO_US, C.ESC_ZERO_US)

    def cal_pulse(self, mr: int, tr: int) -> None:
        """Set the calibration pulses; the keep-alive repeats them from now on (set first, so that it
        can never send the previous values after the new ones)."""
        self.cal_mr, self.cal_tr = mr, tr
        self.mode = "cal"
        ack = self.calib(C.CAL_PULSE, C.calib_pulse_arg(mr, tr))
        if ack["result"] != C.CAL_OK:
            raise Aborted(f"the MCU refused the calibration pulse {mr}/{tr} us: "
                          f"{CAL_RESULTS.get(ack['result'], ack)}")

    def _guard(self) -> None:
        """After each receive: the MCU is still in the state this procedure put it in."""
        if self.mode == "cal":
            ack = self.b.calib_ack
            if ack is not None and ack["state"] != C.CAL_ACTIVE:
                raise Aborted("the MCU left ESC-calibration mode (e-stop, watchdog or a reset): "
                              f"{CAL_RESULTS.get(ack['result'], ack)}")
            if time.monotonic() - self.cal_since > 0.1 and not self.flags() & C.F_CALIB:
                raise Aborted("the MCU left ESC-calibration mode (its samples no longer show it)")
        elif self.cmd.armed and time.monotonic() - self.armed_since > 0.1:
            f = self.flags()
            if f & (C.F_ESTOP | C.F_WATCHDOG | C.F_ARM_REFUSED | C.F_ENC_FAULT) or not f & C.F_ARMED:
                raise Aborted(f"the MCU is not driving the ESCs (its flags: {self.flag_names()}); close "
                              "the e-stop, or see the failsafe table of the operator guide")

    def exit_calibration(self) -> None:
        if self.in_cal:
            self.mode = "cmd"
            self.calib(C.CAL_EXIT)
            self.in_cal = False
        self.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, self.center, False)


# ------------------------------------------------------------------------------------ helpers

def load_config(path: str | None):
    """The bench's config file alone (no scenario: bring-up runs none). Bad files raise ConfigError."""
    from tdfh_rt import config as CF
    return CF.load_file(path) if path else CF.Config()


def _open_bench(args):
    from tdfh_rt.backends import BackendURLError, open_backend, parse_url
    cfg = load_config(args.config)
    try:
        scheme = parse_url(args.backend)[0]
        backend = open_backend(args.backend, cfg, None) if scheme in ("serial", "can") else None
    except BackendURLError as e:
        raise UsageError(str(e)) from None
    if backend is None:
        raise UsageError(f"--backend: {args.backend} has no MCU to talk to (allowed: serial://DEVICE or "
                         "can://INTERFACE/CHANNEL; to rehearse, start the HIL emulator: "
                         "python -m hil serial --link run/tdfh.pty, then --backend serial://run/tdfh.pty)")
    return cfg, Bench(backend, cfg)


def _procedure(args, body) -> int:
    """Open the bench, run ``body(bench, console, cfg)``, and zero everything on every way out."""
    import signal

    def _term(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _term)
    console = Console()
    cfg, bench = _open_bench(args)
    try:
        bench.open()
        return body(bench, console, cfg)
    except Aborted as e:
        bench.close()
        console.say(f"aborted: {e}")
        console.say("The ESCs are at the zero command (800 us) and the servo is centred.")
        return EXIT_FAILED
    except KeyboardInterrupt:
        bench.close()
        console.say("\ninterrupted: the ESCs are at the zero command (800 us) and the servo is centred.")
        return 130
    finally:
        bench.close()


def _need_props_off(args, what: str) -> None:
    if not args.props_off:
        raise UsageError(f"{what} drives the rotors: remove both propellers first, then run it again "
                         "with --props-off")


def _deg(rad: float) -> str:
    return f"{math.degrees(rad):+7.2f} deg"


# ------------------------------------------------------------------------------------ calibrate esc

def cmd_calibrate_esc(args) -> int:
    _need_props_off(args, "calibrate esc")
    rotors = {"both": (True, True), "main": (True, False), "tail": (False, True)}[args.rotor]

    def pulses(level: int) -> tuple[int, int]:
        return (level if rotors[0] else C.ESC_ZERO_US, level if rotors[1] else C.ESC_ZERO_US)

    def body(bench: Bench, con: Console, cfg) -> int:
        which = {"both": "both ESCs", "main": "the main-rotor ESC", "tail": "the tail-rotor ESC"}[args.rotor]
        con.say(f"ESC throttle-range calibration of {which} on {bench.b.where}: "
                f"{C.ESC_MAX_US} us (max), then {C.ESC_ZERO_US} us (min).")
        con.say(f"MCU flags: {bench.flag_names()}")
        con.confirm("Are the propellers off both rotors?", bench, word="props off")
        con.confirm("Disconnect the ESCs' power (battery) now. Are they unpowered?", bench)
        bench.enter_calibration()
        con.say("The MCU is in ESC-calibration mode.")
        bench.cal_pulse(*pulses(C.ESC_MAX_US))
        con.say(f"Signal at MAX: {bench.cal_mr} us main, {bench.cal_tr} us tail.")
        ans = con.ask("Now power the ESCs. Wait for their max-throttle tones (see the ESC's manual), "
                      "then type 'ok'. Anything else aborts.", bench)
        if ans.lower() != "ok":
            raise Aborted(f"stopped at the max step (typed '{ans}'); power the ESCs down before "
                          "you start again")
        bench.cal_pulse(*pulses(C.ESC_ZERO_US))
        con.say(f"Signal at MIN: {bench.cal_mr} us main, {bench.cal_tr} us tail.")
        ans = con.ask("Wait for the ESCs' confirmation tones, then type 'ok'.", bench)
        if ans.lower() != "ok":
            raise Aborted(f"not confirmed at the min step (typed '{ans}')")
        bench.exit_calibration()
        con.say(f"Done: {which} now span {C.ESC_ZERO_US}-{C.ESC_MAX_US} us, the range the daemon's "
                "mapping assumes (pulse = 800 + 200 U, 4-10 % duty). The MCU left calibration mode.")
        return EXIT_OK

    return _procedure(args, body)


# ------------------------------------------------------------------------------------ calibrate servo

def fit_servo(points: list[tuple[float, float]]) -> dict:
    """Least squares of phi = a + b * pulse over (pulse_us, phi_rad) points, inverted to the config's
    pulse = center_us + phi * us_per_rad. The pulse is the exact variable, the measured angle the noisy
    one, so the regression is of phi on the pulse. 95 % intervals by the t distribution and the delta
    method. Raises ValueError with the reason when the points cannot support a fit."""
    import numpy as np
    from scipy import stats

    if len(points) < 3:
        raise ValueError(f"{len(points)} point(s): at least 3 are needed for a fit with an error estimate")
    p = np.array([q[0] for q in points], float)
    phi = np.array([q[1] for q in points], float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(phi))):
        raise ValueError("a point is not a finite number")
    if len(set(p.tolist())) < 3:
        raise ValueError("at least 3 different pulses are needed")
    if p.max() - p.min() < 200.0:
        raise ValueError(f"the pulses span {p.max() - p.min():g} us: spread them over at least 200 us")
    n = len(p)
    A = np.column_stack([np.ones(n), p])
    coef, *_ = np.linalg.lstsq(A, phi, rcond=None)
    a, b = float(coef[0]), float(coef[1])
    res = phi - A @ coef
    dof = n - 2
    s2 = float(res @ res) / dof if dof > 0 else 0.0
    cov = s2 * np.linalg.inv(A.T @ A)
    rms_deg = math.degrees(math.sqrt(float(res @ res) / n))
    if abs(math.degrees(b) * 100.0) < 1.0:
        raise ValueError(f"phi hardly changes with the pulse ({math.degrees(b) * 100:.3g} deg per 100 us): "
                         "is the servo connected and powered?")
    if rms_deg > SERVO_FIT_MAX_RMS_DEG:
        raise ValueError(f"the points do not lie on a line: residual {rms_deg:.2f} deg RMS (allowed: "
                         f"{SERVO_FIT_MAX_RMS_DEG:g}); check the entries, and that the linkage does not bind")
    us_per_rad = 1.0 / b
    center = -a / b
    # delta method: d(center)/d(a, b) = (-1/b, a/b^2); d(us_per_rad)/d(a, b) = (0, -1/b^2)
    gc = np.array([-1.0 / b, a / b ** 2])
    gs = np.array([0.0, -1.0 / b ** 2])
    t = float(stats.t.ppf(0.975, dof)) if dof > 0 else float("inf")
    return {"center_us": center, "us_per_rad": us_per_rad,
            "center_us_ci95": t * math.sqrt(max(0.0, float(gc @ cov @ gc))),
            "us_per_rad_ci95": t * math.sqrt(max(0.0, float(gs @ cov @ gs))),
            "residual_rms_deg": rms_deg, "points": n,
            "residuals_deg": [math.degrees(float(r)) for r in res]}


def _servo_fragment(fit: dict) -> dict:
    return {"center_us": round(fit["center_us"], 2), "us_per_rad": round(fit["us_per_rad"], 2)}


def write_servo_section(path: str, values: dict) -> str:
    """Set ``[servo] center_us`` and ``us_per_rad`` in the TOML file at ``path``, keeping every other
    line as it was (comments too). The new text is validated as a config before it replaces the old
    file atomically; the old one is kept as ``PATH.bak``. Returns a one-line description."""
    import re

    from tdfh_rt import config as CF

    old = Path(path).read_text(encoding="utf-8") if os.path.exists(path) else ""
    if old:
        CF.load_file(path)    # refuse to edit a file that is already bad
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
    import tomllib
    try:
        data = tomllib.loads(new)
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"{path}: the edited file would not be valid TOML ({e}); nothing was changed") from None
    CF.config_only(data, source=path)
    got = data.get("servo", {})
    if any(abs(float(got.get(k, math.nan)) - float(v)) > 1e-9 for k, v in values.items()):
        raise UsageError(f"{path}: the edit did not take (the file sets [servo] twice?); nothing was changed")
    from tdfh_rt.fileio import write_atomic
    if old:
        write_atomic(path + ".bak", old)
    write_atomic(path, new)
    return f"wrote [servo] {', '.join(f'{k} = {v}' for k, v in values.items())} into {path}" + \
        (f" (the previous file is {path}.bak)" if old else "")


def _parse_pulses(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--pulses: '{text}' (allowed: comma-separated whole microseconds, e.g. "
                         "1100,1300,1500,1700,1900)") from None
    bad = [v for v in out if not C.SERVO_MIN_US <= v <= C.SERVO_MAX_US]
    if bad:
        raise UsageError(f"--pulses: {bad} outside {C.SERVO_MIN_US}-{C.SERVO_MAX_US} us")
    if len(set(out)) < 3:
        raise UsageError(f"--pulses: '{text}' (allowed: at least 3 different pulses)")
    return out


def _parse_points(text: str) -> list[tuple[float, float]]:
    pts = []
    for item in text.split(","):
        if not item.strip():
            continue
        pulse, sep, deg = item.partition(":")
        try:
            if not sep:
                raise ValueError
            pts.append((float(pulse), math.radians(float(deg))))
        except ValueError:
            raise UsageError(f"--points: '{item}' (allowed: PULSE_US:PHI_DEG, comma-separated, e.g. "
                             "1100:-35.2,1500:0.4,1900:36.1)") from None
        if not C.SERVO_MIN_US <= pts[-1][0] <= C.SERVO_MAX_US or not math.isfinite(pts[-1][1]):
            raise UsageError(f"--points: '{item}': the pulse must be in {C.SERVO_MIN_US}-{C.SERVO_MAX_US} us "
                             "and the angle a finite number")
    return pts


def _report_servo_fit(con: Console, fit: dict, args, cfg_path: str | None) -> int:
    con.say(f"fit over {fit['points']} points: pulse = center_us + phi * us_per_rad with")
    con.say(f"  center_us  = {fit['center_us']:8.2f} +- {fit['center_us_ci95']:.2f} us (95 %)")
    con.say(f"  us_per_rad = {fit['us_per_rad']:8.2f} +- {fit['us_per_rad_ci95']:.2f} us/rad (95 %)")
    con.say(f"  residual {fit['residual_rms_deg']:.2f} deg RMS; residuals (deg): "
            + ", ".join(f"{r:+.2f}" for r in fit["residuals_deg"]))
    values = _servo_fragment(fit)
    lo = values["center_us"] + 0.8 * values["us_per_rad"]
    hi = values["center_us"] - 0.8 * values["us_per_rad"]
    if not (C.SERVO_MIN_US <= min(lo, hi) and max(lo, hi) <= C.SERVO_MAX_US):
        con.say(f"  note: phi = +-0.8 rad would need {min(lo, hi):.0f}-{max(lo, hi):.0f} us, beyond the "
                f"servo output's {C.SERVO_MIN_US}-{C.SERVO_MAX_US} us; keep servo.phi_min/phi_max inside")
    from tdfh_rt import config as CF
    CF.validate_config({"servo": values}, source="the fitted servo map")
    target = args.write or cfg_path
    if target:
        con.say(write_servo_section(target, values))
    else:
        con.say("No --config or --write given; add this to your config:")
        con.say("[servo]\n" + "\n".join(f"{k} = {v}" for k, v in values.items()))
    return EXIT_OK


def cmd_calibrate_servo(args) -> int:
    if args.write:
        from tdfh_rt.fileio import writable_file as _writable_file
        _writable_file(args.write, "--write")
    if args.points:
        if args.backend:
            raise UsageError("--points fits given measurements without the bench: leave out --backend")
        if args.config:
            load_config(args.config)   # a bad config is refused before anything is written
        try:
            fit = fit_servo(_parse_points(args.points))
        except ValueError as e:
            raise UsageError(f"--points: {e}") from None
        return _report_servo_fit(Console(), fit, args, args.config)
    if not args.backend:
        raise UsageError("calibrate servo needs --backend serial://DEVICE or can://IF/CH (or --points "
                         "PULSE:DEG,... to fit measurements taken before)")
    pulses = _parse_pulses(args.pulses)

    def body(bench: Bench, con: Console, cfg) -> int:
        con.say(f"Servo calibration on {bench.b.where}: the ESCs stay at 800 us (disarmed) and the servo "
                f"goes to {len(pulses)} pulses. At each, measure the tail rotor's tilt phi in degrees "
                "(an inclinometer on the tail rotor's mount; 0 = the rotor axis vertical, the tilt that "
                "pushes the nose down positive, as in K(phi) of eq. (10)). 's' skips a pulse.")
        pts = []
        for p in pulses:
            bench.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, p, False)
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
        bench.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, bench.center, False)
        try:
            fit = fit_servo(pts)
        except ValueError as e:
            raise Aborted(f"no fit: {e}") from None
        return _report_servo_fit(con, fit, args, args.config)

    return _procedure(args, body)


# ------------------------------------------------------------------------------------ check motors

def cmd_check_motors(args) -> int:
    _need_props_off(args, "check motors")
    if not C.ESC_ZERO_US < args.pulse_us <= MOTOR_PULSE_MAX_US:
        raise UsageError(f"--pulse-us: {args.pulse_us} (allowed: {C.ESC_ZERO_US + 1} to "
                         f"{MOTOR_PULSE_MAX_US}, a low pulse)")
    if not 0.5 <= args.seconds <= 10.0:
        raise UsageError(f"--seconds: {args.seconds:g} (allowed: 0.5 to 10)")

    def body(bench: Bench, con: Console, cfg) -> int:
        con.say(f"Motor check on {bench.b.where}: each rotor in turn at {args.pulse_us} us for "
                f"{args.seconds:g} s, armed. Type Enter at any time to stop at once.")
        con.confirm("Are the propellers off both rotors, and is the e-stop in reach?", bench, word="props off")
        arm = cfg.esc.arm_time
        results = {}
        for name, label in (("main", "MAIN (pitch) rotor"), ("tail", "TAIL (yaw) rotor")):
            con.confirm(f"Spin the {label} at {args.pulse_us} us for {args.seconds:g} s?", bench)
            bench.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, bench.center, True)
            con.say(f"  arming: {arm:g} s at 800 us")
            if not bench.run_for(arm, con, stop_on_input=True):
                raise Aborted("stopped by the operator")
            mr, tr = (args.pulse_us, C.ESC_ZERO_US) if name == "main" else (C.ESC_ZERO_US, args.pulse_us)
            bench.hold(mr, tr, bench.center, True)
            con.say(f"  {label} at {args.pulse_us} us")
            done = bench.run_for(args.seconds, con, stop_on_input=True)
            bench.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, bench.center, False)
            if not done:
                raise Aborted("stopped by the operator")
            bench.run_for(0.3)
            results[name] = con.yes_no(f"Did the {label} turn, and only that rotor, in its proper "
                                       "direction?", bench)
        bench.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, bench.center, False)
        for name, ok in results.items():
            con.say(f"{name} rotor: {'ok' if ok else 'FAILED (operator)'}")
        if not all(results.values()):
            con.say("Fix the wiring (ESC signal on the wrong MCU output?) or the motor phases "
                    "(swap two motor wires to reverse a motor), then check again.")
            return EXIT_FAILED
        return EXIT_OK

    return _procedure(args, body)


# ------------------------------------------------------------------------------------ check sensors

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


def cmd_check_sensors(args) -> int:
    if args.watch is not None and not 0 <= args.watch <= 86400:
        raise UsageError(f"--watch: {args.watch:g} (allowed: 0 to 86400 s; 0 = until Enter)")

    def body(bench: Bench, con: Console, cfg) -> int:
        t0 = time.monotonic()
        n0 = bench.samples

        def live() -> str:
            th, ps, _f, seq = bench.sample
            rate = (bench.samples - n0) / max(1e-9, time.monotonic() - t0)
            return (f"theta {_deg(th)}  psi {_deg(ps)}  seq {seq}  {rate:6.0f} samples/s  "
                    f"flags {bench.flag_names()}")

        if args.watch is not None:
            con.say(f"Live angles from {bench.b.where} (the ESCs at 800 us, disarmed). "
                    + ("Enter ends." if args.watch == 0 else f"{args.watch:g} s."))
            bench.run_for(args.watch if args.watch else 1e9, con, stop_on_input=True, live=live,
                          eof_stops=not args.watch)
            con.say("")
            con.say(live())
            return EXIT_OK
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
        bench.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, pulse, False)
        ok = con.yes_no(f"4. The servo is at phi = +{phi:g} rad ({pulse} us). Positive phi tilts the tail "
                        "rotor so that its thrust pushes the nose DOWN (K(phi) of eq. (10)). Is it tilted "
                        "that way?", bench)
        bench.hold(C.ESC_ZERO_US, C.ESC_ZERO_US, bench.center, False)
        checks.append((ok, "servo sign " + ("as configured" if ok else "reversed: change the sign of "
                                            "servo.us_per_rad (or run tdfh-rt calibrate servo)")))
        con.say("")
        for ok, text in checks:
            con.say(f"{'ok    ' if ok else 'FAILED'} {text}")
        return EXIT_OK if all(ok for ok, _ in checks) else EXIT_FAILED

    return _procedure(args, body)


# ------------------------------------------------------------------------------------ parser

def register(sub) -> None:
    """``tdfh-rt calibrate esc|servo`` and ``tdfh-rt check motors|sensors``."""
    def common(p, *, backend_required=True):
        p.add_argument("--backend", required=backend_required, default=None, metavar="URL",
                       help="the MCU: serial://DEVICE or can://INTERFACE/CHANNEL")
        p.add_argument("--config", metavar="FILE", help="config TOML (encoder, servo, bridge, esc)")

    cal = sub.add_parser("calibrate", help="bench bring-up: ESC throttle range, tilt servo map")
    cs = cal.add_subparsers(dest="calibrate_cmd", metavar="esc|servo")
    e = cs.add_parser("esc", help="guided ESC throttle-range calibration (props off)")
    common(e)
    e.add_argument("--props-off", action="store_true", help="the propellers are removed (required)")
    e.add_argument("--rotor", choices=("both", "main", "tail"), default="both",
                   help="which ESC(s) to calibrate (default both)")
    e.set_defaults(func=cmd_calibrate_esc)
    s = cs.add_parser("servo", help="fit the servo pulse-to-phi map and write it into the config")
    common(s, backend_required=False)
    s.add_argument("--pulses", default="1100,1300,1500,1700,1900", metavar="US,US,...",
                   help="servo pulses to measure at (default 1100,1300,1500,1700,1900)")
    s.add_argument("--points", metavar="US:DEG,...", help="fit these measurements, without the bench")
    s.add_argument("--write", metavar="FILE", help="config file to write [servo] into (default: --config)")
    s.set_defaults(func=cmd_calibrate_servo)

    chk = sub.add_parser("check", help="bench bring-up: motor test (props off), live sensors")
    ks = chk.add_subparsers(dest="check_cmd", metavar="motors|sensors")
    m = ks.add_parser("motors", help="each rotor at a low pulse, confirmed by the operator (props off)")
    common(m)
    m.add_argument("--props-off", action="store_true", help="the propellers are removed (required)")
    m.add_argument("--pulse-us", type=int, default=900, help="the low pulse (default 900 us, U = 0.5)")
    m.add_argument("--seconds", type=float, default=3.0, help="per rotor (default 3)")
    m.set_defaults(func=cmd_check_motors)
    n = ks.add_parser("sensors", help="live angles; guided check of encoder zero and directions, servo sign")
    common(n)
    n.add_argument("--watch", type=float, default=None, nargs="?", const=0.0, metavar="S",
                   help="only show the angles live, for S seconds (no S: until Enter)")
    n.set_defaults(func=cmd_check_sensors)

    def need_sub(parser, name):
        def f(args) -> int:
            parser.print_help(sys.stderr)
            print(f"error: '{name}' needs a subcommand", file=sys.stderr)
            return EXIT_USAGE
        return f
    cal.set_defaults(func=need_sub(cal, "calibrate"))
    chk.set_defaults(func=need_sub(chk, "check"))
