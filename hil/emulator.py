"""The hardware-in-the-loop emulator: it impersonates the bench MCU over a real pty or a CAN bus.

Takes the link, the plant and MCU options and the faults; runs one tick per millisecond on absolute
deadlines, sleeping and never spinning, never SCHED_FIFO (receive, the MCU's rules, sense, send,
advance the plant); gives the frames on the link and, at the end, ``summary()`` (traffic, watchdog
trips, each fault with ``zero_command_ms`` and ``outputs_zero_ms``). See docs/hil.md.
"""

from __future__ import annotations

import ctypes
import math
import os
import pty
import random
import sys
import time
import tty

from firmware_bridge import codec
from hil.faults import RESETS, Fault
from hil.mcu_core import IMPLEMENTATION, McuCore
from hil.plant import HilPlant

PERIOD_NS = 1_000_000
CATCH_UP_NS = 100_000_000
ENVELOPE_RAD = 1.5
OUTPUT_CHANGES_MAX = 2000  # output changes kept for the summary (bring-up checks); a flight fills it


def _timer_slack(ns: int) -> None:
    """1 us timer slack for this thread, so that sleeping to a deadline wakes close to it."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, ctypes.c_ulong(ns), 0, 0, 0)
    except Exception:
        pass


#: commands after which the host counts as running its loop (for ``host_gone_s``): 0.2 s at 1 kHz
HOST_LOOP_COMMANDS = 200


class Emulator:
    """Transport-independent core; ``SerialEmulator`` and ``CanEmulator`` move the bytes."""

    kind = "?"
    #: which implementation of the MCU's rules ran (the summary says it): the firmware's C core,
    #: in this process through ctypes (hil/mcu_core.py), unless a subclass runs the firmware itself
    mcu_implementation = IMPLEMENTATION

    def __init__(self, cfg, scenario, *, seed: int = 0, wd_ms: int = 50, enc_stuck_ms: int = 500,
                 pitch_cpr: int | None = None, yaw_cpr: int | None = None,
                 proto: int = codec.PROTOCOL_VERSION, rotor_lag: float = 0.05, esc_hz: float = 50.0,
                 servo_slew: float = 5.0, noise_counts: float = 1.0, transport_delay_ms: int = 0,
                 t0_us: int = 0, seq0: int = 0, drift_ppm: float = 0.0, drop: float = 0.0,
                 bitflip: float = 0.0, garbage_rate: float = 0.0, faults: list[Fault] | None = None,
                 fault_clock: str = "arm", nice: int = -10, log=None) -> None:
        self.cfg = cfg
        self.nice = nice
        self.rng = random.Random(seed ^ 0x5EED)
        ticks = max(1, int(round(1000.0 / esc_hz)))
        self.plant = HilPlant(cfg, scenario, rotor_lag=rotor_lag, esc_period_ticks=ticks,
                              servo_period_ticks=ticks, servo_slew=servo_slew, noise_counts=noise_counts,
                              pitch_cpr=pitch_cpr, yaw_cpr=yaw_cpr, seed=seed)
        self._mcu_kw = dict(wd_ms=wd_ms, enc_stuck_ms=enc_stuck_ms,
                            servo_center_us=int(round(cfg.servo.center_us)),
                            pitch_cpr=self.plant.pitch_cpr, yaw_cpr=self.plant.yaw_cpr, proto=proto)
        self.mcu = self._make_mcu(seed or 1)
        self.count0 = (0, 0)      # encoder counts at the last reset-zero (the counters restart)
        self.resets: list[Fault] = []
        self.wd_trips_before = 0  # watchdog trips of the MCUs before the last reset
        self.mcu.seq = seq0 & 0xFFFF
        self.delay = max(0, int(transport_delay_ms))
        self.t0_us = t0_us
        # --drift-ppm: the MCU's tick clock runs at (1 + ppm 1e-6) of the host's; its timestamps
        # count its own ticks (1000 us each), as a real MCU's timer does
        self.period_ns = PERIOD_NS / (1.0 + drift_ppm * 1e-6)
        self.drop = drop
        self.bitflip = bitflip
        self.garbage_rate = garbage_rate
        self.faults = sorted(faults or [], key=lambda f: f.at)
        self.fault_clock = fault_clock
        self.log = log or (lambda msg: print(f"hil: {msg}", file=sys.stderr, flush=True))
        self._pending: list[tuple[int, bytes]] = []   # (apply at tick, payload)
        self._replies: list[bytes] = []
        self.k = 0
        self.t_start_ns = 0
        self.origin_ns: int | None = None
        self.stall_until = 0
        self.disconnected_until = 0
        self.estop = False
        self.enc_line = False     # the board's encoder-fault line (enc-fault)
        self._ends: list[tuple[int, Fault]] = []
        self.last_cmd_ns = 0
        self.stop_requested = False
        # counters
        self.ticks = 0
        self.late_ticks = 0
        self.max_late_ns = 0
        self.skipped_ticks = 0
        self.frames_sent = 0
        self.frames_dropped = 0
        self.frames_stalled = 0
        self.frames_offline = 0
        self.tx_overflow = 0
        self.garbage_bytes = 0
        self.bitflips_tx = 0
        self.bitflips_rx = 0
        self.commands_seen = 0
        self.commands_armed = 0
        self.commands_dropped = 0
        self.hello_requests = 0
        self.calib_frames = 0
        self.first_armed_ns: int | None = None
        self.watchdog: list[dict] = []
        self._wd_seen = 0
        self.max_theta = -math.inf
        self.outputs_zero_ticks = 0
        # every change of the outputs or of the calibration state: [t_s, mr_us, tr_us, servo_us, cal_state]
        self.output_changes: list[list] = []
        self._out_room = True
        self._out_last = (codec.ESC_ZERO_US, codec.ESC_ZERO_US, -1, codec.CAL_OFF)

    def _make_mcu(self, seed: int):
        """A fresh MCU (at start and at each reset): the C core through ctypes."""
        return McuCore(seed=seed, **self._mcu_kw)

    # ------------------------------------------------------------------ transport hooks
    def receive(self) -> list[bytes]:
        raise NotImplementedError

    def send(self, sensor: tuple, extra: list[bytes], garbage: bytes) -> None:
        raise NotImplementedError

    def disconnect(self) -> None:
        pass

    def reconnect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def describe(self) -> dict:
        return {}

    # ------------------------------------------------------------------ utilities
    def now_s(self, ns: int | None = None) -> float:
        return ((ns if ns is not None else time.perf_counter_ns()) - self.t_start_ns) / 1e9

    def _flip(self, data: bytes) -> bytes:
        b = bytearray(data)
        i = self.rng.randrange(len(b) * 8)
        b[i // 8] ^= 1 << (i % 8)
        return bytes(b)

    def _on_payload(self, p, now: int) -> None:
        t = p[0]
        if t == codec.COMMAND:
            _, _seq, mr, tr, word = codec.COMMAND_S.unpack(p)
            armed = bool(word & codec.CMD_ARMED)
            ok = self.mcu.on_command(mr, tr, word & codec.CMD_SERVO_MASK, armed, (word & codec.CMD_RESERVED) >> 13)
            if ok:
                self._count_command(mr, tr, armed, now)
            return
        self._count_request(t)
        reply = self.mcu.on_payload(p)
        if reply is not None:
            self._replies.append(reply)

    def _count_command(self, mr: int, tr: int, armed: bool, now: int) -> None:
        """A command the MCU took: the counters, the fault clock (the first armed command) and the
        time from each fault to the host's first zero command."""
        self.commands_seen += 1
        self.last_cmd_ns = now
        if armed:
            self.commands_armed += 1
            if self.first_armed_ns is None:
                self.first_armed_ns = now
                if self.fault_clock == "arm":
                    self.origin_ns = now
                    self.log(f"first armed command at {self.now_s(now):.3f} s: the fault clock starts")
        elif mr == codec.ESC_ZERO_US and tr == codec.ESC_ZERO_US:
            for f in self.faults:
                if f.injected_ns and f.zero_command_ms is None:
                    f.zero_command_ms = (now - f.injected_ns) / 1e6

    def _count_request(self, t: int) -> None:
        if t == codec.HELLO_REQ:
            self.hello_requests += 1
        elif t == codec.CALIB:
            self.calib_frames += 1

    # ------------------------------------------------------------------ faults
    def _inject(self, f: Fault, now: int) -> None:
        f.injected_ns = now
        f.injected_s = self.now_s(now)
        end = None
        if f.arg is not None and f.kind not in ("drop", "bitflip", "garbage"):
            end = now + int(f.arg * 1e6)
        kind = f.kind
        if kind == "stall":
            self.stall_until = end
        elif kind == "disconnect":
            self.disconnected_until = end
            self.disconnect()
        elif kind == "freeze":
            self.plant.frozen = True
        elif kind == "envelope":
            self.plant.envelope = ENVELOPE_RAD
        elif kind == "servo-stuck":
            self.plant.servo_stuck = True
            f.notes["phi_stuck"] = round(self.plant.phi, 4)
        elif kind == "estop":
            self.estop = True
        elif kind == "enc-fault":
            self.enc_line = True
        elif kind == "drop":
            self.drop = f.arg
        elif kind == "bitflip":
            self.bitflip = f.arg
        elif kind in RESETS:
            self._reboot(f, now)
        if end is not None:
            self._ends.append((end, f))
        self.log(f"fault {kind}" + (f":{f.arg:g}" if f.arg is not None else "") + f" at {f.injected_s:.3f} s")

    def _reboot(self, f: Fault, now: int) -> None:
        """The MCU reboots: a fresh MCU core (disarmed, BOOT set), its sequence and clock restart at 0,
        the boot HELLO goes out with the next frame (not for reset-silent); the encoder counts go on,
        or restart at 0 (reset-zero). The plant keeps flying on the rotors' inertia."""
        self.wd_trips_before += self.mcu.wd_trips
        self.mcu = self._make_mcu(self.mcu.rng or 1)
        self.t0_us = -self.k * 1000                  # the MCU timer restarts: t_us = 0 on this tick
        if f.kind == "reset-zero":
            self.count0 = (self.plant.pc, self.plant.yc)
        if f.kind != "reset-silent":
            self._replies.append(self.mcu.hello())
        self._wd_seen = 0
        f.notes.update({"counts": "restart" if f.kind == "reset-zero" else "continue",
                        "boot_hello": f.kind != "reset-silent", "max_esc_us_after": codec.ESC_ZERO_US,
                        "armed_after": False})
        self.resets.append(f)

    def _end(self, f: Fault, now: int) -> None:
        f.ended_s = self.now_s(now)
        kind = f.kind
        if kind == "freeze":
            self.plant.frozen = False
        elif kind == "envelope":
            self.plant.envelope = None
        elif kind == "servo-stuck":
            self.plant.servo_stuck = False
        elif kind == "estop":
            self.estop = False
        elif kind == "enc-fault":
            self.enc_line = False
        elif kind == "disconnect":
            self.reconnect()
        self.log(f"fault {kind} ended at {f.ended_s:.3f} s")

    def _faults(self, now: int) -> None:
        if self.origin_ns is not None:
            for f in self.faults:
                if not f.injected_ns and now - self.origin_ns >= f.at * 1e9:
                    self._inject(f, now)
        if self._ends:
            for item in list(self._ends):
                if now >= item[0]:
                    self._ends.remove(item)
                    self._end(item[1], now)

    # ------------------------------------------------------------------ the tick
    def _track_outputs(self, mr: int, tr: int, servo: int, cal_state: int, armed: bool, now: int) -> None:
        """The MCU's outputs of this tick, for the summary: what a rebooted MCU drove (it must stay
        at the zero command), the output changes, and the time from each fault to zero outputs."""
        if self.resets:
            n = self.resets[-1].notes
            pulse = mr if mr > tr else tr
            if pulse > n["max_esc_us_after"]:
                n["max_esc_us_after"] = pulse
            if armed:
                n["armed_after"] = True
        if self._out_room:
            out = (mr, tr, servo, cal_state)
            if out != self._out_last:
                self._out_last = out
                self.output_changes.append([round(self.now_s(now), 4), *out])
                self._out_room = len(self.output_changes) < OUTPUT_CHANGES_MAX
        if mr == codec.ESC_ZERO_US and tr == codec.ESC_ZERO_US:
            self.outputs_zero_ticks += 1
            for f in self.faults:
                if f.injected_ns and f.outputs_zero_ms is None and now >= f.injected_ns:
                    f.outputs_zero_ms = (now - f.injected_ns) / 1e6

    def tick(self, now: int) -> None:
        """One millisecond of the MCU and the plant."""
        self._faults(now)
        k = self.k
        online = now >= self.disconnected_until
        if online:
            for p in self.receive():
                if self.drop and self.rng.random() < self.drop:
                    self.commands_dropped += 1
                    continue
                if self.delay:
                    self._pending.append((k + self.delay, p))
                else:
                    self._on_payload(p, now)
        if self._pending:
            due = [p for at, p in self._pending if at <= k]
            if due:
                self._pending = [(at, p) for at, p in self._pending if at > k]
                for p in due:
                    self._on_payload(p, now)
        pl = self.plant
        pc, yc = pl.sense()
        if self.count0 != (0, 0):
            pc = (pc - self.count0[0] + 0x80000000) % 0x100000000 - 0x80000000
            yc = (yc - self.count0[1] + 0x80000000) % 0x100000000 - 0x80000000
        mcu = self.mcu
        t_us = (self.t0_us + k * 1000) & 0xFFFFFFFF
        flags = mcu.tick(pc, yc, self.estop, self.enc_line, t_us)
        self._track_outputs(mcu.out_mr, mcu.out_tr, mcu.out_servo, mcu.cal_state, mcu.armed, now)
        if mcu.wd_trips != self._wd_seen:
            self._wd_seen = mcu.wd_trips
            self.watchdog.append({"t_s": round(self.now_s(now), 4),
                                  "since_last_command_ms": round((now - self.last_cmd_ns) / 1e6, 3)
                                  if self.last_cmd_ns else None,
                                  "mcu_ticks_since_last_command": mcu.now_ms - mcu.last_cmd_ms})
            self.log(f"MCU watchdog tripped at {self.now_s(now):.3f} s")
        sensor = (mcu.frame_seq, t_us, pc, yc, flags)
        extra = self._replies
        self._replies = []
        status = mcu.status()
        if status is not None:
            extra.append(status)
        garbage = b""
        if self.garbage_rate and self.rng.random() < self.garbage_rate * 1e-3:
            garbage = bytes(self.rng.randrange(256) for _ in range(self.rng.randrange(1, 17)))
        for f in self.faults:
            if f.kind == "garbage" and f.injected_ns == now and not f.notes:
                garbage += bytes(self.rng.randrange(256) for _ in range(int(f.arg)))
                f.notes["bytes"] = int(f.arg)
        if not online:
            self.frames_offline += 1
        elif now < self.stall_until:
            self.frames_stalled += 1
        else:
            self.garbage_bytes += len(garbage)
            self.send(sensor, extra, garbage)
        pl.actuate(mcu.out_mr, mcu.out_tr, mcu.out_servo)
        pl.advance()
        if pl.plant.th > self.max_theta:
            self.max_theta = pl.plant.th
        self.k = k + 1
        self.ticks += 1

    def run(self, duration: float | None = None, stop=None, host_gone_s: float | None = None,
            host_wait_s: float | None = None) -> dict:
        """Tick on absolute deadlines until ``duration`` s, ``stop()`` or ``stop_requested``; with
        ``host_gone_s``, also once the host's loop has sent commands (``HOST_LOOP_COMMANDS``) and
        then none for that long while the link was up (the daemon exited); with ``host_wait_s``,
        also when no host's loop has run that long after the start (no daemon came)."""
        end, gone_ns = self._begin(duration, host_gone_s, host_wait_s)
        now = time.perf_counter_ns
        period = self.period_ns       # 1 ms of the MCU's clock in host ns (float: --drift-ppm)
        deadline = float(self.t_start_ns)
        sleep = time.sleep
        while not self.stop_requested and not (stop is not None and stop()):
            t = now()
            if self._ending(t, end, gone_ns):
                break
            if t < deadline:
                sleep((deadline - t) * 1e-9)
                continue
            late = int(t - deadline)
            if late > PERIOD_NS:
                self.late_ticks += 1
            if late > self.max_late_ns:
                self.max_late_ns = late
            if late > CATCH_UP_NS:
                missed = int(late // period)
                self.skipped_ticks += missed
                self.k += missed
                # the MCU's sequence keeps step with its clock: those frames are lost, not renumbered
                self.mcu.seq = (self.mcu.seq + missed) & 0xFFFF
                deadline += missed * period
            self.tick(t)
            deadline += period
        return self.summary()

    def _begin(self, duration: float | None, host_gone_s: float | None,
               host_wait_s: float | None = None) -> tuple[int | None, int]:
        """Before the first tick: timer slack, the CFS nice value, the clocks. Returns the end time
        (ns, or None) and the host-gone limit (ns, 0 = off); keeps the host-wait limit."""
        _timer_slack(1000)
        self.nice_applied = None
        if self.nice:
            try:   # a CFS priority for this thread only (Linux), never a real-time policy
                os.setpriority(os.PRIO_PROCESS, 0, self.nice)
                self.nice_applied = self.nice
            except OSError:
                self.nice_applied = "not permitted"
        self.t_start_ns = time.perf_counter_ns()
        if self.fault_clock == "start":
            self.origin_ns = self.t_start_ns
        self.ended = "stopped"
        self._gone_s = host_gone_s
        self._wait_s = host_wait_s
        self._wait_end = self.t_start_ns + int(host_wait_s * 1e9) if host_wait_s else None
        end = self.t_start_ns + int(duration * 1e9) if duration else None
        return end, int(host_gone_s * 1e9) if host_gone_s else 0

    def _ending(self, t: int, end: int | None, gone_ns: int) -> bool:
        """True (and ``ended`` set) once the duration is over or the host has gone."""
        if end is not None and t >= end:
            self.ended = "duration"
            return True
        # the host's loop has run (a stream of commands, not the one its start-up sends: the
        # daemon's real-time setup can take seconds after that) and then gone quiet
        if (gone_ns and self.commands_seen >= HOST_LOOP_COMMANDS and t - self.last_cmd_ns > gone_ns
                and t - self.disconnected_until > gone_ns):
            self.ended = "host gone"
            self.log(f"no command from the host for {self._gone_s:g} s: it has gone, exiting")
            return True
        if self._wait_end is not None and self.commands_seen < HOST_LOOP_COMMANDS and t >= self._wait_end:
            self.ended = "no host"
            self.log(f"no host ran its loop within {self._wait_s:g} s of the start (--wait-for-host): "
                     "exiting")
            return True
        return False

    def _fault_report(self, f: Fault) -> dict:
        """A fault's report with the operator's clock added: ``scenario_s`` is the daemon's scenario
        time at injection (seconds after the first armed command, less the config's esc.arm_time,
        the ARMING phase); ``injected_s`` stays the emulator's clock (s since it started)."""
        d = f.report()
        d["scenario_s"] = None
        if f.injected_s is not None and self.first_armed_ns is not None:
            d["scenario_s"] = round((f.injected_ns - self.first_armed_ns) / 1e9 - self.cfg.esc.arm_time, 3)
        return d

    def summary(self) -> dict:
        m = self.mcu
        p = self.plant.plant
        return {
            "transport": self.kind, "mcu_implementation": self.mcu_implementation, **self.describe(),
            "nice": getattr(self, "nice_applied", None),
            "ended": getattr(self, "ended", None),
            "duration_s": round(self.now_s(), 3), "ticks": self.ticks, "late_ticks": self.late_ticks,
            "max_late_ms": round(self.max_late_ns / 1e6, 3), "skipped_ticks": self.skipped_ticks,
            "frames_sent": self.frames_sent, "frames_dropped": self.frames_dropped,
            "frames_stalled": self.frames_stalled, "frames_offline": self.frames_offline,
            "tx_overflow": self.tx_overflow, "garbage_bytes": self.garbage_bytes,
            "bitflips_tx": self.bitflips_tx, "bitflips_rx": self.bitflips_rx,
            "commands_seen": self.commands_seen, "commands_armed": self.commands_armed,
            "commands_dropped": self.commands_dropped, "commands_refused": m.rx_bad,
            "hello_requests": self.hello_requests, "calib_frames": self.calib_frames,
            "first_armed_s": None if self.first_armed_ns is None else round(self.now_s(self.first_armed_ns), 4),
            "last_command_s": None if not self.last_cmd_ns else round(self.now_s(self.last_cmd_ns), 4),
            "watchdog_trips": self.wd_trips_before + m.wd_trips, "watchdog": self.watchdog,
            "faults": [self._fault_report(f) for f in self.faults],
            "mcu": {"wd_ms": m.wd_ms, "rx_ok": m.rx_ok, "rx_bad": m.rx_bad, "flags": m.flags,
                    "armed": m.armed, "outputs": {"mr_us": m.out_mr, "tr_us": m.out_tr,
                                                  "servo_us": m.out_servo}},
            "output_changes": self.output_changes,
            "output_changes_complete": self._out_room,
            "plant": {"theta": round(p.th, 5), "psi": round(p.ps, 5),
                      "max_theta": round(self.max_theta, 5) if self.ticks else None},
        }


class SerialEmulator(Emulator):
    """The MCU on a pty: ``link`` is a symlink to the pty's slave side, which the daemon opens."""

    kind = "serial"

    def __init__(self, cfg, scenario, link: str, **kw) -> None:
        super().__init__(cfg, scenario, **kw)
        self.link = link
        self.master = self.slave = -1
        self.pty_name = ""
        self.ptys: list[str] = []
        self.dec = codec.Decoder({t: self._rx_frame for t in (codec.COMMAND, codec.HELLO_REQ, codec.CALIB)})
        self._rx: list[bytes] = []
        self._open()

    def _open(self) -> None:
        m, s = pty.openpty()
        tty.setraw(s)
        os.set_blocking(m, False)
        self.master, self.slave = m, s
        self.pty_name = os.ttyname(s)
        self.ptys.append(self.pty_name)
        tmp = f"{self.link}.{os.getpid()}.tmp"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(self.pty_name, tmp)
        os.replace(tmp, self.link)
        self.log(f"PTY {self.pty_name} (link {self.link})")

    def _rx_frame(self, p) -> None:
        self._rx.append(bytes(p))

    def _flip_rx(self, data: bytes) -> bytes:
        """``--bitflip`` on the host's bytes: each byte flips one bit with the frame's share of P."""
        p = self.bitflip / codec.FRAME_LEN[codec.COMMAND]
        b = None
        for i in range(len(data)):
            if self.rng.random() < p:
                if b is None:
                    b = bytearray(data)
                b[i] ^= 1 << self.rng.randrange(8)
                self.bitflips_rx += 1
        return data if b is None else bytes(b)

    def receive(self) -> list[bytes]:
        if self.master < 0:
            return []
        while True:
            try:
                data = os.read(self.master, 4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if not data:
                break
            if self.bitflip:
                data = self._flip_rx(data)
            before = self.dec.bad
            self.dec.feed(data)
            for _ in range(self.dec.bad - before):
                self.mcu.on_bad_frame()
        out = self._rx
        self._rx = []
        return out

    def _tx_faults(self, f: bytes) -> bytes | None:
        """``--drop`` and ``--bitflip`` on one frame to the host: None when it is lost."""
        if self.drop and self.rng.random() < self.drop:
            self.frames_dropped += 1
            return None
        if self.bitflip and self.rng.random() < self.bitflip:
            self.bitflips_tx += 1
            return self._flip(f)
        return f

    def send(self, sensor: tuple, extra: list[bytes], garbage: bytes) -> None:
        frames = [bytes(codec.encode_sensor(*sensor))] + [bytes(codec.frame(p)) for p in extra]
        buf = bytearray()
        for i, f in enumerate(frames):
            f = self._tx_faults(f)
            if f is None:
                continue
            if i == 0 and garbage:
                buf += garbage
            buf += f
            self.frames_sent += 1
        if not buf or self.master < 0:
            return
        try:
            n = os.write(self.master, buf)
            if n < len(buf):
                self.tx_overflow += 1
        except BlockingIOError:
            self.tx_overflow += 1
        except OSError:
            self.tx_overflow += 1

    def disconnect(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self.master = self.slave = -1
        try:
            if os.readlink(self.link) == self.pty_name:    # ours: never a link someone else made
                os.unlink(self.link)
        except OSError:
            pass
        self.dec.reset()
        self.log("disconnected")

    def reconnect(self) -> None:
        self._open()

    def close(self) -> None:
        if self.master >= 0:
            self.disconnect()

    def describe(self) -> dict:
        return {"link": self.link, "pty": self.pty_name, "ptys": self.ptys,
                "rx_decoder": self.dec.counters()}


class CanEmulator(Emulator):
    """The MCU on a python-can bus (``virtual`` in one process, ``socketcan`` across processes)."""

    kind = "can"

    def __init__(self, cfg, scenario, interface: str, channel: str, bitrate: int | None = None,
                 **kw) -> None:
        super().__init__(cfg, scenario, **kw)
        import can      # lazy: python-can loads only for the CAN emulator
        self.can = can
        self.interface = interface
        self.channel = channel
        extra = {"bitrate": bitrate} if bitrate and interface not in ("virtual", "socketcan") else {}
        self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False, **extra)
        self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in codec.CAN_TO_MCU])
        self.rx_bad = 0
        self.can_frames_sent = 0
        self.log(f"CAN {interface}/{channel}")

    def receive(self) -> list[bytes]:
        out = []
        recv = self.bus.recv
        while True:
            msg = recv(0.0)
            if msg is None:
                break
            if self.bitflip and self.rng.random() < self.bitflip:
                self.bitflips_rx += 1     # the CAN controller's CRC drops a corrupted frame
                continue
            p = codec.payload_of_can(msg.arbitration_id, msg.data)
            if p is None:
                self.rx_bad += 1
                self.mcu.on_bad_frame()
                continue
            out.append(p)
        return out

    def _send(self, cid: int, data: bytes) -> None:
        if self.drop and self.rng.random() < self.drop:
            self.frames_dropped += 1
            return
        if self.bitflip and self.rng.random() < self.bitflip:
            self.bitflips_tx += 1         # caught by the bus CRC: the frame never arrives
            return
        try:
            self.bus.send(self.can.Message(arbitration_id=cid, data=data, is_extended_id=False))
            self.can_frames_sent += 1
        except self.can.CanError:
            self.tx_overflow += 1

    def send(self, sensor: tuple, extra: list[bytes], garbage: bytes) -> None:
        counts, meta = codec.can_sensor(*sensor)
        self._send(codec.CAN_COUNTS, counts)
        self._send(codec.CAN_META, meta)
        self.frames_sent += 1
        for p in extra:
            cid, data = codec.can_of_payload(p)
            self._send(cid, data)
        for i in range(0, len(garbage), 8):   # foreign traffic: META frames that pair with nothing
            self._send(codec.CAN_META, garbage[i:i + 8].ljust(8, b"\0"))

    def close(self) -> None:
        try:
            self.bus.shutdown()
        except Exception:
            pass

    def describe(self) -> dict:
        return {"interface": self.interface, "channel": self.channel, "rx_bad": self.rx_bad,
                "can_frames_sent": self.can_frames_sent}
