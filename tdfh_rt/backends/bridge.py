"""What the serial and CAN backends share: the MCU's samples in a small queue, the wrap handling of
the sequence, the timestamp and the counts, the HELLO check and the health report.

Takes decoded ``firmware_bridge.codec`` frames; gives one unwrapped ``Sample`` per ``wait``, in order,
with the counts (lost, overflow, flushed) and ``McuResetError`` on an MCU reset. ``_sample``, ``_take``,
``read`` and the handlers are real-time side: scalar code on preallocated lists. The queue, the wraps
and the reset detection are in docs/daemon.md (section "The MCU link").
"""

from __future__ import annotations

import math
import time

from firmware_bridge import codec
from tdfh_rt.backends.base import Backend, BackendError, Command, McuResetError
from tdfh_rt.rt.timing import LatencyHist

TWO_PI = 2.0 * math.pi
_F_INVALID = codec.F_ENC_FAULT | codec.F_ARM_REFUSED    # a sample with either flag is not valid
_F_ESTOP = codec.F_ESTOP
_F_WATCHDOG = codec.F_WATCHDOG
_F_BOOT = codec.F_BOOT
PERIOD_US = 1000        # the MCU samples every millisecond (PROTOCOL.md)
REORDER_MAX = 4         # a frame at most this many sequence numbers back is old, not a reset


class BridgeBackend(Backend):
    """Base of ``serial://`` and ``can://``; subclasses move bytes, this class interprets them."""

    paced = True
    where = "the MCU"

    def __init__(self, cfg) -> None:
        super().__init__()
        self.cfg = cfg
        enc = cfg.encoder
        self.pitch_cpr = enc.pitch.counts_per_rev
        self.yaw_cpr = enc.yaw.counts_per_rev
        self._zp = enc.pitch.zero_angle
        self._zy = enc.yaw.zero_angle
        self._kp = enc.pitch.sign * TWO_PI / self.pitch_cpr
        self._ky = enc.yaw.sign * TWO_PI / self.yaw_cpr
        b = cfg.bridge
        self.hello_timeout = b.hello_timeout
        self.watchdog_max_ms = b.watchdog_max_ms
        self.bad_limit = b.bad_frame_limit
        self.tx_fail_limit = b.tx_fail_limit
        n = b.rx_queue
        self._qn = n
        self._q_seq = [0] * n
        self._q_t = [0] * n
        self._q_th = [0.0] * n
        self._q_ps = [0.0] * n
        self._q_flags = [0] * n
        self._q_arr = [0] * n
        self._q_head = 0
        self._q_len = 0
        self._have = False
        self._seq16 = self._t32 = self._pc32 = self._yc32 = 0
        self._seq = self._t = self._pc = self._yc = 0
        self._zero_servo = int(round(cfg.servo.center_us))
        self._enc = codec.CommandEncoder()     # the 1 kHz command, into buffers allocated once
        # counters
        self.samples = 0
        self.flushed = 0
        self._started = False
        self.lost = 0
        self.duplicates = 0
        self.overflow = 0
        self.tx_frames = 0
        self.tx_failed = 0
        self._tx_streak = 0
        self.h_latency = LatencyHist()     # sample arrival -> its command written
        self._fresh = False
        self.status: dict | None = None
        self.status_count = 0
        self.hello: dict | None = None
        self.hello_ok = False
        self.hello_error = ""
        self.hellos = 0
        self.error = ""
        self._error_kind = BackendError
        self.last_error = ""
        self.resets = 0
        self._running = False          # the handshake is done: a HELLO now is a boot HELLO
        self._hello_req_ns = 0         # when the last HELLO_REQ went out
        # an answer to it may come this late (a repeated request answered twice) and is no boot HELLO
        self._hello_late_ns = int((self.hello_timeout + 1.0) * 1e9)
        self._boot_cleared = False     # BOOT seen clear since the handshake
        self._boot_now = -1            # BOOT in the newest sample (-1: no sample yet)
        self.failures = 0
        self.calib_ack: dict | None = None
        self.calib_acks = 0
        self.s = self.sample
        self.s.valid = False

    # ------------------------------------------------------------------ real-time side
    def _sample(self, flags: int, seq: int, t_us: int, pc: int, yc: int, arrival: int) -> None:
        """One sample from the MCU into the queue. Real-time side."""
        self._boot_now = flags & _F_BOOT
        if flags & _F_BOOT:
            if self._boot_cleared:
                self._boot_cleared = False
                self._reset("its BOOT flag is set again")
        elif self._running:
            self._boot_cleared = True
        if self._have:
            d = (seq - self._seq16) & 0xFFFF
            dt = (t_us - self._t32) & 0xFFFFFFFF
            if d < 0x8000:
                off = dt - d * PERIOD_US
                ok = d != 0 and -500 - 2 * d <= off <= 500 + 2 * d
                if d == 0 and dt == 0:
                    self.duplicates += 1
                    return
            else:
                back = 0x10000 - d
                off = (0x100000000 - dt) - back * PERIOD_US
                ok = back <= REORDER_MAX and -500 <= off <= 500
                if ok:
                    self.duplicates += 1     # an old frame
                    return
            if not ok:
                self._reset(f"sequence/clock discontinuity (seq {self._seq16} -> {seq}, t_us "
                            f"{self._t32} -> {t_us})")
        if self._have:
            if d > 1:
                self.lost += d - 1
            self._seq += d
            self._t += dt
            self._pc += ((pc - self._pc32 + 0x80000000) & 0xFFFFFFFF) - 0x80000000
            self._yc += ((yc - self._yc32 + 0x80000000) & 0xFFFFFFFF) - 0x80000000
        else:
            self._have = True
            self._seq = seq
            self._t = t_us
            self._pc = pc
            self._yc = yc
        self._seq16 = seq
        self._t32 = t_us
        self._pc32 = pc
        self._yc32 = yc
        n = self._qn
        if self._q_len == n:          # the loop fell behind: drop the oldest
            self._q_head = (self._q_head + 1) % n
            self._q_len -= 1
            self.overflow += 1
        i = (self._q_head + self._q_len) % n
        self._q_seq[i] = self._seq
        self._q_t[i] = self._t
        self._q_th[i] = self._zp + self._kp * self._pc
        self._q_ps[i] = self._zy + self._ky * self._yc
        self._q_flags[i] = flags
        self._q_arr[i] = arrival
        self._q_len += 1
        self.samples += 1

    def _on_status(self, payload) -> None:
        """STATUS (10 Hz). Real-time side: one unpack, no dict until health() asks."""
        self._status_raw = bytes(payload)
        self.status_count += 1

    def _on_hello(self, payload) -> None:
        """HELLO: check it, and restart the unwrapping (the MCU may have rebooted). One that no
        HELLO_REQ of ours asked for, after the handshake, is the MCU's boot HELLO: an MCU reset."""
        self.hellos += 1
        self.hello = codec.fields(payload)
        self._have = False
        self.hello_error = self.check_hello(self.hello)
        self.hello_ok = not self.hello_error
        if self._running and time.perf_counter_ns() - self._hello_req_ns > self._hello_late_ns:
            self._reset("a boot HELLO arrived mid-run")

    def _reset(self, why: str) -> None:
        """The MCU rebooted under the run: a failure the loop latches as "MCU reset"; the unwrapping
        restarts on the new counters. Real-time side (rare)."""
        self.resets += 1
        self._have = False
        self._boot_cleared = False
        self._fail(f"the MCU on {self.where} rebooted: {why}", McuResetError)

    def _arming_edge(self, recv) -> None:
        """After a good HELLO: zero commands (disarmed) until a sample shows BOOT clear, so that the
        MCU has had its arming edge before the run can arm, even when a command is lost on the way.
        ``recv(timeout_s)`` receives and decodes. An MCU that sends no sample within 0.1 s is left to
        the run's own checks (stale sample); one whose BOOT stays set for ``bridge.hello_timeout`` is
        refused. Lifecycle side."""
        self._boot_now = -1
        t0 = time.monotonic()
        while True:
            self.write(self.zero_command())
            recv(0.005)
            if self.error:
                raise BackendError(self.error)
            if self._boot_now == 0:
                return
            waited = time.monotonic() - t0
            if self._boot_now == -1 and waited >= 0.1:
                return
            if waited >= self.hello_timeout:
                raise BackendError(f"the MCU on {self.where} still refuses to arm (BOOT flag set) after "
                                   f"{waited:.1f} s of zero commands; refusing to arm")

    def _handshake_done(self) -> None:
        """The HELLO matched and the zero command went out: from now on a HELLO nobody asked for,
        BOOT set again or a discontinuity is an MCU reset. Lifecycle side."""
        self._running = True
        self._boot_cleared = False

    def _sent_hello_req(self) -> None:
        """A HELLO_REQ went out: the HELLO answering it is not a boot HELLO."""
        self._hello_req_ns = time.perf_counter_ns()

    def _on_calib_ack(self, payload) -> None:
        """CALIB_ACK (bring-up only): kept as fields, counted."""
        self.calib_ack = codec.fields(payload)
        self.calib_acks += 1

    def _fail(self, msg: str, kind=BackendError) -> None:
        """A device failure: the next ``read`` raises it (as ``kind``), once (the failsafe it trips
        is latched). Real-time side (rare)."""
        if not self.error:
            self.error = msg
            self._error_kind = kind
        self.last_error = msg
        self.failures += 1

    def _take(self) -> bool:
        """Make the oldest waiting sample the current one (``self.sample``). Real-time side."""
        if not self._q_len:
            return False
        s = self.s
        i = self._q_head
        self._q_head = (i + 1) % self._qn
        self._q_len -= 1
        f = self._q_flags[i]
        s.seq = self._q_seq[i]
        s.t_us = self._q_t[i]
        s.theta = self._q_th[i]
        s.psi = self._q_ps[i]
        s.arrival_ns = self._q_arr[i]
        s.valid = self.hello_ok and not (f & _F_INVALID)
        s.estop = bool(f & _F_ESTOP)
        s.watchdog = bool(f & _F_WATCHDOG)
        self.flags = f
        self._fresh = True
        return True

    def read(self):
        """The current sample: the one ``wait`` made current, unchanged when none arrived; raises a
        pending device failure once. Real-time side."""
        if self.error:
            e = self.error
            self.error = ""
            raise self._error_kind(e)
        return self.s

    def _tx_ok(self, t_ns: int) -> None:
        """A command went out; the first after a fresh sample closes its latency. Real-time side."""
        self.tx_frames += 1
        self._tx_streak = 0
        if self._fresh:
            self._fresh = False
            self.h_latency.add(t_ns - self.s.arrival_ns)

    def _tx_fail(self) -> None:
        """A command could not go out (counted; a streak is a device failure). Real-time side."""
        self.tx_failed += 1
        self._tx_streak += 1
        if self._tx_streak == self.tx_fail_limit:
            self._fail(f"{self.where}: {self._tx_streak} command writes in a row failed "
                       "(the MCU is not reading)")

    # ------------------------------------------------------------------ lifecycle side
    def check_hello(self, h: dict) -> str:
        """'' when the MCU's HELLO fits this daemon, else why not (a clear message)."""
        if h["proto"] != codec.PROTOCOL_VERSION:
            return (f"protocol version mismatch: the MCU on {self.where} speaks v{h['proto']}, this "
                    f"daemon v{codec.PROTOCOL_VERSION}; refusing to arm (update the firmware or the daemon)")
        bad = []
        if h["pitch_cpr"] != self.pitch_cpr:
            bad.append(f"pitch {h['pitch_cpr']} (config encoder.pitch.counts_per_rev = {self.pitch_cpr})")
        if h["yaw_cpr"] != self.yaw_cpr:
            bad.append(f"yaw {h['yaw_cpr']} (config encoder.yaw.counts_per_rev = {self.yaw_cpr})")
        if bad:
            return (f"counts per revolution mismatch: the MCU on {self.where} reports "
                    + " and ".join(bad) + "; refusing to arm")
        if not 1 <= h["wd_ms"] <= self.watchdog_max_ms:
            return (f"the MCU on {self.where} has a command watchdog of {h['wd_ms']} ms (allowed: 1 to "
                    f"bridge.watchdog_max_ms = {self.watchdog_max_ms}); refusing to arm")
        return ""

    # ------------------------------------------------------------------ bring-up (lifecycle side)
    # ``tdfh-rt calibrate`` and ``tdfh-rt check`` (tdfh_rt/bringup.py) talk to the MCU through these,
    # outside the loop: no real-time constraint, and no other user of the backend at the same time.
    def pump(self, timeout_s: float) -> None:
        """Receive and decode what arrives within ``timeout_s`` (samples queue up as in ``wait``)."""
        raise NotImplementedError

    def send_calib(self, op: int, arg: int = 0) -> None:
        """One CALIB frame (ESC-calibration mode, PROTOCOL.md section 6); the MCU answers with a
        CALIB_ACK, which lands in ``calib_ack``."""
        raise NotImplementedError

    def latest(self):
        """The newest waiting sample made current (older waiting ones skipped), or None if none
        arrived since the last call."""
        got = False
        while self._take():
            got = True
        return self.s if got else None

    def drop_queue(self) -> None:
        """Forget the samples received so far (after the handshake). Lifecycle side."""
        self._q_head = self._q_len = 0

    def _begin_flush(self) -> int:
        """Start of the first ``wait``'s flush: the decoded samples waiting are flushed too. Returns
        the ``lost`` count to restore once the first fresh sample is in (``_end_flush``). Lifecycle
        work, once a run."""
        self._started = True
        self.flushed += self._q_len
        self.drop_queue()
        return self.lost

    def _end_flush(self, lost_before: int) -> None:
        """After the first fresh sample: the sequence gap to the last sample before the flush is the
        flush itself, not frames lost in the run. Lifecycle work, once a run."""
        self.lost = lost_before

    def zero_command(self):
        c = Command()
        c.pulse_servo = self._zero_servo
        return c

    def health(self) -> dict:
        st = None
        raw = getattr(self, "_status_raw", None)
        if raw is not None:
            st = codec.fields(raw)
            st["state_bits"] = [n for bit, n in ((codec.S_WATCHDOG, "watchdog"), (codec.S_ESTOP_INPUT, "estop_input"),
                                                 (codec.S_ESTOP_LATCH, "estop_latched"), (codec.S_ARMED, "armed"),
                                                 (codec.S_CALIB, "calib"), (codec.S_LINK, "link"),
                                                 (codec.S_ENC_FAULT, "enc_fault")) if st["state"] & bit]
        return {"url": self.url, "samples": self.samples, "flushed_at_start": self.flushed,
                "lost": self.lost,
                "duplicates": self.duplicates, "overflow": self.overflow,
                "tx_frames": self.tx_frames, "tx_failed": self.tx_failed, "hello": self.hello,
                "hello_ok": self.hello_ok, "hello_error": self.hello_error or None,
                "hellos": self.hellos, "mcu_resets": self.resets, "mcu_status": st, "status_frames": self.status_count,
                "failures": self.failures, "last_error": self.last_error or None,
                "arrival_to_write_us": self.h_latency.summary()}
