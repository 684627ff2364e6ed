"""``can://INTERFACE/CHANNEL``: the bench MCU over classic CAN with python-can.

Lifecycle side as for ``serial://``: the HELLO handshake in ``open``, the zero command in ``close``, a
BackendError that names the interface and channel. Real-time side: ``wait`` calls ``bus.recv(timeout)``
(no Notifier thread), ``write`` sends one preallocated Message rewritten in place; a sample is a COUNTS
+ META pair. The URLs and the framing are in docs/daemon.md (section "The MCU link").
"""

from __future__ import annotations

import time

try:
    import can
except ImportError:     # python-can is a dependency; without it can:// says so (from_url)
    can = None

from firmware_bridge import codec
from tdfh_rt.backends import BackendURLError
from tdfh_rt.backends.base import BackendError
from tdfh_rt.backends.bridge import BridgeBackend


class CanBackend(BridgeBackend):
    paced = True

    def __init__(self, interface: str, channel: str, bitrate: int, cfg) -> None:
        super().__init__(cfg)
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.where = f"can://{interface}/{channel}"
        self.bus = None
        self._counts = None
        self._counts_arrival = 0
        self.pair_errors = 0
        self.bad_frames = 0
        self._bad_streak = 0
        self.rx_frames = 0

    @classmethod
    def from_url(cls, location: str, opts: dict, cfg, scenario, **kw):
        """Lifecycle side: ``can://INTERFACE/CHANNEL[?bitrate=N]``."""
        iface, _, channel = location.partition("/")
        if not iface or not channel or "/" in channel:
            raise BackendURLError(f"--backend: can://{location} (allowed: can://INTERFACE/CHANNEL, e.g. "
                                  "can://socketcan/can0 or can://virtual/tdfh0)")
        if can is None:
            raise BackendURLError("--backend: can:// needs python-can (pip install python-can)")
        if iface not in can.VALID_INTERFACES:
            raise BackendURLError(f"--backend: unknown CAN interface '{iface}' (allowed: python-can "
                                  "interfaces such as socketcan, virtual, pcan, kvaser, slcan)")
        unknown = set(opts) - {"bitrate"}
        if unknown:
            raise BackendURLError(f"--backend: unknown can:// option(s) {sorted(unknown)} (allowed: bitrate)")
        bitrate = cfg.bridge.can_bitrate
        if "bitrate" in opts:
            v = opts["bitrate"]
            if not v.isdigit() or not 500_000 <= int(v) <= 1_000_000:
                raise BackendURLError(f"--backend: bitrate '{v}' (allowed: 500000 to 1000000; the 1 kHz "
                                      "traffic needs 1 Mbit/s)")
            bitrate = int(v)
        return cls(iface, channel, bitrate, cfg)

    # ------------------------------------------------------------------ lifecycle side
    def open(self) -> None:
        extra = {} if self.interface in ("virtual", "socketcan") else {"bitrate": self.bitrate}
        try:
            self.bus = can.Bus(interface=self.interface, channel=self.channel,
                               receive_own_messages=False, **extra)
        except (OSError, can.CanError, ValueError, ImportError) as e:
            raise BackendError(f"CAN {self.interface} channel '{self.channel}' cannot be opened: {e}"
                               + (f" (is it up? ip link show {self.channel})"
                                  if self.interface == "socketcan" else "")) from None
        self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in codec.CAN_FROM_MCU])
        # the message's data is the encoder's buffer (python-can keeps a bytearray as given), so a
        # command is packed straight into it
        self._msg = can.Message(arbitration_id=codec.CAN_CMD, is_extended_id=False, data=self._enc.can_data)
        self._can_error = can.CanError
        deadline = time.monotonic() + self.hello_timeout
        next_req = 0.0
        while self.hello is None:
            now = time.monotonic()
            if now >= deadline:
                hint = (" (the virtual bus reaches only this process: run the daemon and the emulator "
                        "together with python -m hil can)" if self.interface == "virtual" else "")
                raise BackendError(f"no HELLO from the MCU on {self.where} within "
                                   f"{self.hello_timeout:g} s ({self.rx_frames} frames received){hint}")
            if now >= next_req:
                self._send_raw(codec.CAN_HELLO_REQ, bytes((codec.PROTOCOL_VERSION,)))
                self._sent_hello_req()
                next_req = now + 0.2
            self._recv(min(deadline, next_req) - now)
        if not self.hello_ok:
            raise BackendError(self.hello_error)
        self._arming_edge(self._recv)
        self.drop_queue()
        self._handshake_done()

    def _send_raw(self, cid: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        except can.CanError as e:
            raise BackendError(f"CAN {self.where}: send failed ({e})") from None

    def pump(self, timeout_s: float) -> None:
        """Bring-up: receive and decode what arrives within ``timeout_s``. Lifecycle side."""
        self._recv(timeout_s)

    def send_calib(self, op: int, arg: int = 0) -> None:
        """Bring-up: one CALIB frame (0x150). Lifecycle side."""
        self._send_raw(*codec.can_of_payload(codec.calib_payload(op, arg)))

    def close(self) -> None:
        """Zero command, then shut the bus down. Safe to call twice."""
        if self.bus is None:
            return
        try:
            self._msg.data[:] = codec.can_command(0, codec.ESC_ZERO_US, codec.ESC_ZERO_US, self._zero_servo, False)
            self.bus.send(self._msg)
        except Exception:
            pass
        try:
            self.bus.shutdown()
        except Exception:
            pass
        self.bus = None

    # ------------------------------------------------------------------ real-time side
    def _on_frame(self, msg, arrival: int) -> None:
        """One received CAN frame. Real-time side."""
        cid = msg.arbitration_id
        data = msg.data
        self.rx_frames += 1
        if cid == codec.CAN_COUNTS and len(data) == 8:
            self._counts = bytes(data)
            self._counts_arrival = arrival
            self._bad_streak = 0
            return
        if cid == codec.CAN_META and len(data) == 8:
            counts = self._counts
            self._counts = None
            if counts is None or codec.pair_check(counts, data[:7]) != data[7]:
                self.pair_errors += 1
                self._bad()
                return
            self._bad_streak = 0
            pc, yc = codec.COUNTS_S.unpack(counts)
            seq, t_us, flags, _ = codec.META_S.unpack(data)
            self._sample(flags, seq, t_us, pc, yc, arrival)
            return
        p = codec.payload_of_can(cid, data)
        if p is None:
            self.bad_frames += 1
            self._bad()
            return
        self._bad_streak = 0
        t = p[0]
        if t == codec.STATUS:
            self._on_status(p)
        elif t == codec.HELLO:
            self._on_hello(p)
        elif t == codec.CALIB_ACK:
            self._on_calib_ack(p)

    def _bad(self) -> None:
        """Real-time side."""
        self._bad_streak += 1
        if self._bad_streak == self.bad_limit:
            self._fail(f"bad frame stream on {self.where}: {self._bad_streak} refused frames in a row")

    def _recv(self, timeout_s: float) -> None:
        """Everything that arrives within the timeout (at least one wait). Lifecycle/handshake."""
        msg = self.bus.recv(max(0.0, timeout_s))
        while msg is not None:
            self._on_frame(msg, time.perf_counter_ns())
            msg = self.bus.recv(0.0)

    def wait(self, timeout_ns: int) -> bool:
        """Block until a sample is waiting or the timeout passes; make it current. Real-time side."""
        if not self._started:
            lost_before = self._begin_flush()
            while self.bus.recv(0.0) is not None:      # what piled up since open
                self.flushed += 1
            self._counts = None
            end = time.perf_counter_ns() + int(self.hello_timeout * 1e9)   # the first fresh sample
            while not self._q_len and time.perf_counter_ns() < end:
                msg = self.bus.recv(0.01)
                if msg is not None:
                    self._on_frame(msg, time.perf_counter_ns())
            self._end_flush(lost_before)
        if self._q_len:
            return self._take()
        now = time.perf_counter_ns
        deadline = now() + timeout_ns
        recv = self.bus.recv
        while True:
            left = deadline - now()
            if left <= 0:
                return False
            try:
                msg = recv(left * 1e-9)
            except self._can_error as e:
                self._fail(f"CAN {self.where}: receive failed ({e})")
                return False
            if msg is None:
                return False
            self._on_frame(msg, now())
            if self._q_len:
                return self._take()

    def write(self, cmd) -> None:
        """One COMMAND frame (0x100). Real-time side."""
        m = self._msg
        self._enc.encode_can(cmd.seq, cmd.pulse_mr, cmd.pulse_tr, cmd.pulse_servo, cmd.armed)
        try:
            self.bus.send(m)
        except self._can_error:
            self._tx_fail()
            return
        self._tx_ok(time.perf_counter_ns())

    def health(self) -> dict:
        h = super().health()
        h.update({"interface": self.interface, "channel": self.channel, "rx_frames": self.rx_frames,
                  "pair_errors": self.pair_errors, "bad_frames": self.bad_frames})
        return h
