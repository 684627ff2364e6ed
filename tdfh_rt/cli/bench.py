"""The bring-up commands: ``tdfh-rt calibrate esc|servo`` and ``tdfh-rt check motors|sensors``.

Their arguments, the operator's console (prompts on stdout, answers read without blocking so the
link is serviced meanwhile) and the exit codes: 0 done (and every check passed), 5 aborted or a
check failed, 2 bad input, 130 interrupted. The procedures are ``tdfh_rt.bringup``; the fit is
``tdfh_rt.design.servofit``. See docs/operator-guide.md.
"""

from __future__ import annotations

import math
import os
import select
import signal
import sys
import time

from firmware_bridge import codec
from tdfh_rt import bringup
from tdfh_rt.backends import BackendURLError, open_backend, parse_url
from tdfh_rt.errors import EXIT_FAILED, EXIT_OK, EXIT_USAGE, UsageError
from tdfh_rt.fileio import writable_file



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

    @property
    def input_ended(self) -> bool:
        """The input has ended and every line of it was read."""
        return self._eof and not self._buf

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
            raise bringup.Aborted("no answer: the input ended")
        return None

    def ask(self, prompt: str, bench: bringup.Bench, live=None, live_period: float = 0.25) -> str:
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

    def confirm(self, prompt: str, bench: bringup.Bench, word: str = "yes") -> None:
        """Go on only when exactly ``word`` is typed (case and spaces aside); anything else aborts."""
        ans = self.ask(f"{prompt} Type '{word}' to go on, anything else aborts.", bench)
        if " ".join(ans.lower().split()) != word:
            raise bringup.Aborted(f"not confirmed (typed '{ans}', expected '{word}')")

    def yes_no(self, prompt: str, bench: bringup.Bench) -> bool:
        while True:
            ans = self.ask(f"{prompt} [y/n]", bench).lower()
            if ans in ("y", "yes"):
                return True
            if ans in ("n", "no"):
                return False
            self.say("  answer y or n")


def _open_bench(args):
    cfg = bringup.load_config(args.config)
    try:
        scheme = parse_url(args.backend)[0]
        backend = open_backend(args.backend, cfg, None) if scheme in ("serial", "can") else None
    except BackendURLError as e:
        raise UsageError(str(e)) from None
    if backend is None:
        raise UsageError(f"--backend: {args.backend} has no MCU to talk to (allowed: serial://DEVICE or "
                         "can://INTERFACE/CHANNEL; to rehearse, start the HIL emulator: "
                         "python -m hil serial --link run/tdfh.pty, then --backend serial://run/tdfh.pty)")
    return cfg, bringup.Bench(backend, cfg)


def _procedure(args, body) -> int:
    """Open the bench, run ``body(bench, console, cfg)``, and zero everything on every way out."""
    def _term(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _term)
    console = Console()
    cfg, bench = _open_bench(args)
    try:
        bench.open()
        return body(bench, console, cfg)
    except bringup.Aborted as e:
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


def _parse_pulses(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--pulses: '{text}' (allowed: comma-separated whole microseconds, e.g. "
                         "1100,1300,1500,1700,1900)") from None
    bad = [v for v in out if not codec.SERVO_MIN_US <= v <= codec.SERVO_MAX_US]
    if bad:
        raise UsageError(f"--pulses: {bad} outside {codec.SERVO_MIN_US}-{codec.SERVO_MAX_US} us")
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
        if not codec.SERVO_MIN_US <= pts[-1][0] <= codec.SERVO_MAX_US or not math.isfinite(pts[-1][1]):
            raise UsageError(f"--points: '{item}': the pulse must be in {codec.SERVO_MIN_US}-{codec.SERVO_MAX_US} us "
                             "and the angle a finite number")
    return pts


def _report_servo_fit(con: Console, fit: dict, args, cfg_path: str | None) -> int:
    con.say(f"fit over {fit['points']} points: pulse = center_us + phi * us_per_rad with")
    con.say(f"  center_us  = {fit['center_us']:8.2f} +- {fit['center_us_ci95']:.2f} us (95 %)")
    con.say(f"  us_per_rad = {fit['us_per_rad']:8.2f} +- {fit['us_per_rad_ci95']:.2f} us/rad (95 %)")
    con.say(f"  residual {fit['residual_rms_deg']:.2f} deg RMS; residuals (deg): "
            + ", ".join(f"{r:+.2f}" for r in fit["residuals_deg"]))
    values = bringup.servo_fragment(fit)
    lo = values["center_us"] + 0.8 * values["us_per_rad"]
    hi = values["center_us"] - 0.8 * values["us_per_rad"]
    if not (codec.SERVO_MIN_US <= min(lo, hi) and max(lo, hi) <= codec.SERVO_MAX_US):
        con.say(f"  note: phi = +-0.8 rad would need {min(lo, hi):.0f}-{max(lo, hi):.0f} us, beyond the "
                f"servo output's {codec.SERVO_MIN_US}-{codec.SERVO_MAX_US} us; keep servo.phi_min/phi_max inside")
    from tdfh_rt.config import validate_config  # lazy: pydantic, kept off tdfh-rt --help
    validate_config({"servo": values}, source="the fitted servo map")
    target = args.write or cfg_path
    if target:
        con.say(bringup.write_servo_section(target, values))
    else:
        con.say("No --config or --write given; add this to your config:")
        con.say("[servo]\n" + "\n".join(f"{k} = {v}" for k, v in values.items()))
    return EXIT_OK


def cmd_calibrate_esc(args) -> int:
    _need_props_off(args, "calibrate esc")

    def body(bench, con, cfg) -> int:
        bringup.calibrate_esc(bench, con, args.rotor)
        return EXIT_OK

    return _procedure(args, body)


def cmd_calibrate_servo(args) -> int:
    from tdfh_rt.design.servofit import fit_servo  # lazy: numpy and scipy, kept off tdfh-rt --help
    if args.write:
        writable_file(args.write, "--write")
    if args.points:
        if args.backend:
            raise UsageError("--points fits given measurements without the bench: leave out --backend")
        if args.config:
            bringup.load_config(args.config)   # a bad config is refused before anything is written
        try:
            fit = fit_servo(_parse_points(args.points))
        except ValueError as e:
            raise UsageError(f"--points: {e}") from None
        return _report_servo_fit(Console(), fit, args, args.config)
    if not args.backend:
        raise UsageError("calibrate servo needs --backend serial://DEVICE or can://IF/CH (or --points "
                         "PULSE:DEG,... to fit measurements taken before)")
    pulses = _parse_pulses(args.pulses)

    def body(bench, con, cfg) -> int:
        pts = bringup.measure_servo(bench, con, pulses)
        try:
            fit = fit_servo(pts)
        except ValueError as e:
            raise bringup.Aborted(f"no fit: {e}") from None
        return _report_servo_fit(con, fit, args, args.config)

    return _procedure(args, body)


def cmd_check_motors(args) -> int:
    _need_props_off(args, "check motors")
    if not codec.ESC_ZERO_US < args.pulse_us <= bringup.MOTOR_PULSE_MAX_US:
        raise UsageError(f"--pulse-us: {args.pulse_us} (allowed: {codec.ESC_ZERO_US + 1} to "
                         f"{bringup.MOTOR_PULSE_MAX_US}, a low pulse)")
    if not 0.5 <= args.seconds <= 10.0:
        raise UsageError(f"--seconds: {args.seconds:g} (allowed: 0.5 to 10)")

    def body(bench, con, cfg) -> int:
        ok = bringup.check_motors(bench, con, cfg, args.pulse_us, args.seconds)
        return EXIT_OK if ok else EXIT_FAILED

    return _procedure(args, body)


def cmd_check_sensors(args) -> int:
    if args.watch is not None and not 0 <= args.watch <= 86400:
        raise UsageError(f"--watch: {args.watch:g} (allowed: 0 to 86400 s; 0 = until Enter)")

    def body(bench, con, cfg) -> int:
        return EXIT_OK if bringup.check_sensors(bench, con, cfg, args.watch) else EXIT_FAILED

    return _procedure(args, body)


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
