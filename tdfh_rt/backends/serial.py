"""``serial://PATH?baud=N``: the bench MCU over a serial device (USB CDC or a UART), with pyserial.

Lifecycle side: ``open`` configures the port and does the HELLO handshake, raising a BackendError that
names the device and the mismatch. Real-time side: ``wait``, ``read``, ``write`` on the raw file
descriptor (``poll``, ``os.read``, one ``os.write`` per command), raising a BackendError when the link
fails. The URL, the handshake, the reconnects and the failure limits are in docs/daemon.md (section
"The MCU link").
"""

from __future__ import annotations

import errno
import os
import select
import termios
import time

import serial

from firmware_bridge import codec
from tdfh_rt.backends import BackendURLError
from tdfh_rt.backends.base import BackendError
from tdfh_rt.backends.bridge import BridgeBackend

MIN_BAUD = 460800
_POLLIN = select.POLLIN
_POLLBAD = select.POLLHUP | select.POLLERR | select.POLLNVAL


class SerialBackend(BridgeBackend):
    paced = True

    def __init__(self, path: str, baud: int, cfg) -> None:
        super().__init__(cfg)
        self.path = path
        self.baud = baud
        self.where = f"'{path}'"
        self.port = None
        self.fd = -1
        self._poll = select.poll()
        self.low_latency: str = "not tried"
        self.reconnect_ns = int(cfg.bridge.reconnect_s * 1e9)
        self._next_reconnect = 0
        self.reconnects = 0
        self.disconnects = 0
        self.rx_bytes = 0
        self.dec = codec.Decoder({codec.SENSOR: self._on_sensor, codec.STATUS: self._on_status,
                              codec.HELLO: self._on_hello, codec.CALIB_ACK: self._on_calib_ack})
        self._arrival = 0
        self._bad_reported = False

    @classmethod
    def from_url(cls, location: str, opts: dict, cfg, scenario, **kw):
        """Lifecycle side: ``serial://PATH?baud=N``."""
        if not location:
            raise BackendURLError("--backend: serial:// needs a device, e.g. serial:///dev/ttyACM0")
        unknown = set(opts) - {"baud"}
        if unknown:
            raise BackendURLError(f"--backend: unknown serial:// option(s) {sorted(unknown)} "
                                  "(allowed: baud)")
        baud = cfg.bridge.baud
        if "baud" in opts:
            v = opts["baud"]
            if not v.isdigit() or not MIN_BAUD <= int(v) <= 12_000_000:
                raise BackendURLError(f"--backend: baud '{v}' (allowed: an integer from {MIN_BAUD} to "
                                      "12000000; 1 kHz sensor frames need >= 460800)")
            baud = int(v)
        return cls(location, baud, cfg)

    # ------------------------------------------------------------------ lifecycle side
    def _open_port(self) -> None:
        try:
            port = serial.Serial(self.path, self.baud, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            if not os.path.exists(self.path):
                raise BackendError(f"serial device '{self.path}' does not exist (the board not "
                                   "plugged in, or an HIL emulator that has not printed its "
                                   "'hil: PTY' line yet)") from None
            msg = str(e)
            if "Errno 13" in msg or "ermission" in msg:
                raise BackendError(f"serial device '{self.path}': permission denied (is the user in "
                                   "the dialout group?)") from None
            if "exclusive" in msg.lower() or "Errno 11" in msg:
                raise BackendError(f"serial device '{self.path}' is in use by another program") from None
            raise BackendError(f"serial device '{self.path}' cannot be opened: {msg}") from None
        try:
            port.set_low_latency_mode(True)
            self.low_latency = "on"
        except (ValueError, OSError, AttributeError, NotImplementedError) as e:
            self.low_latency = f"not supported by this device ({type(e).__name__})"
        self.port = port
        self.fd = port.fd
        self._poll = select.poll()
        self._poll.register(self.fd, _POLLIN)

    def open(self) -> None:
        """Open, handshake, send the zero command. Raises BackendError with a clear message."""
        self._open_port()
        try:
            self.port.reset_input_buffer()
        except Exception:
            pass
        self.dec.reset()
        deadline = time.monotonic() + self.hello_timeout
        next_req = 0.0
        while self.hello is None:
            now = time.monotonic()
            if now >= deadline:
                got = self.dec.frames
                raise BackendError(
                    f"no HELLO from the MCU on '{self.path}' within {self.hello_timeout:g} s "
                    f"({self.rx_bytes} bytes received, {got} valid frames, {self.dec.bad} refused): is "
                    f"it the tdfh firmware (protocol v{codec.PROTOCOL_VERSION}) at {self.baud} baud?")
            if now >= next_req:
                self._send(codec.encode_hello_req())
                self._sent_hello_req()
                next_req = now + 0.2
            self._pump(min(deadline, next_req) - now)
            if self.error:
                raise BackendError(self.error)
            if self.fd < 0:
                raise BackendError(self.last_error)
        if not self.hello_ok:
            raise BackendError(self.hello_error)
        self._arming_edge(self._pump)
        self.drop_queue()
        self._handshake_done()

    def _send(self, frame) -> None:
        try:
            os.write(self.fd, frame)
        except OSError as e:
            raise BackendError(f"serial device '{self.path}': write failed ({e.strerror})") from None

    def _pump(self, timeout_s: float) -> None:
        """Lifecycle-side read with a timeout (the handshake)."""
        if self._poll.poll(max(0.0, timeout_s) * 1000.0):
            self._read_available()

    def pump(self, timeout_s: float) -> None:
        """Bring-up: receive and decode what arrives within ``timeout_s``. Lifecycle side."""
        if self.fd < 0:
            raise BackendError(self.last_error or f"serial device '{self.path}' is closed")
        self._pump(timeout_s)
        if self.fd < 0:
            raise BackendError(self.last_error)

    def send_calib(self, op: int, arg: int = 0) -> None:
        """Bring-up: one CALIB frame. Lifecycle side."""
        self._send(codec.encode_calib(op, arg))

    def close(self) -> None:
        """Zero command, then release the port. Safe to call twice."""
        if self.port is None:
            return
        try:
            if self.fd >= 0:
                os.write(self.fd, codec.encode_command(0, codec.ESC_ZERO_US, codec.ESC_ZERO_US, self._zero_servo,
                                                   False))
                try:
                    self.port.flush()
                except Exception:
                    pass
        except OSError:
            pass
        try:
            self.port.close()
        except Exception:
            pass
        self.port = None
        self.fd = -1

    def _lost(self, why: str) -> None:
        """The device went away (rare path)."""
        self.disconnects += 1
        self._fail(f"serial device '{self.path}' disconnected ({why})")
        try:
            self._poll.unregister(self.fd)
        except Exception:
            pass
        try:
            self.port.close()
        except Exception:
            pass
        self.fd = -1
        self._next_reconnect = time.perf_counter_ns() + self.reconnect_ns

    def _try_reconnect(self) -> None:
        """Reopen a lost device (rare path, at most every ``bridge.reconnect_s``). Samples stay
        invalid until the MCU's HELLO matches again; the failsafe stays latched until a disarm."""
        self._next_reconnect = time.perf_counter_ns() + self.reconnect_ns
        try:
            self._open_port()
        except BackendError:
            self.port = None
            self.fd = -1
            return
        self.reconnects += 1
        self.dec.reset()
        self.hello_ok = False
        self.hello = None
        self._have = False
        try:
            os.write(self.fd, codec.encode_hello_req())
            self._sent_hello_req()
        except OSError:
            pass

    # ------------------------------------------------------------------ real-time side
    def _on_sensor(self, p) -> None:
        """Real-time side."""
        _, flags, seq, t_us, pc, yc = codec.SENSOR_S.unpack(p)
        self._sample(flags, seq, t_us, pc, yc, self._arrival)

    def _read_available(self) -> None:
        """Read what the device has and decode it. Real-time side."""
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return
        except OSError as e:
            self._lost(errno.errorcode.get(e.errno, str(e.errno)))
            return
        if not data:
            self._lost("end of file")
            return
        self._arrival = time.perf_counter_ns()
        self.rx_bytes += len(data)
        self.dec.feed(data)
        if self.dec.bad_streak >= self.bad_limit:
            if not self._bad_reported:
                self._bad_reported = True
                self._fail(f"bad frame stream on '{self.path}': {self.dec.bad_streak} refused frames "
                           f"in a row ({self.dec.bad_crc} CRC errors so far; wrong baud rate or noise?)")
        else:
            self._bad_reported = False

    def _flush_backlog(self) -> None:
        """First wait of the run (once): drop what piled up since open, then wait for the first fresh
        sample (up to ``bridge.hello_timeout``). Lifecycle work, done once."""
        lost_before = self._begin_flush()
        if self.fd >= 0:
            try:
                while self._poll.poll(0):
                    data = os.read(self.fd, 65536)
                    if not data:
                        break
                    self.flushed += len(data) // codec.FRAME_LEN[codec.SENSOR]
                termios.tcflush(self.fd, termios.TCIFLUSH)
            except OSError:
                pass
        self.dec.reset()
        # and the first fresh sample, so that the run does not start on a sample of 'never'
        deadline = time.perf_counter_ns() + int(self.hello_timeout * 1e9)
        while not self._q_len and self.fd >= 0:
            left = deadline - time.perf_counter_ns()
            if left <= 0:
                break
            if self._poll.poll(left * 1e-6):
                self._read_available()
        self._end_flush(lost_before)

    def wait(self, timeout_ns: int) -> bool:
        """Block until a sample is waiting or the timeout passes; make it current. Real-time side."""
        if not self._started:
            self._flush_backlog()
        if self._q_len:
            return self._take()
        if self.fd < 0:
            if time.perf_counter_ns() >= self._next_reconnect:
                self._try_reconnect()
            if self.fd < 0:
                time.sleep(timeout_ns * 1e-9)
                return False
        deadline = time.perf_counter_ns() + timeout_ns
        poll = self._poll.poll
        while True:
            left = deadline - time.perf_counter_ns()
            if left <= 0:
                return False
            ev = poll(left * 1e-6)
            if not ev:
                return False
            if ev[0][1] & _POLLBAD and not ev[0][1] & _POLLIN:
                self._lost("hang-up")
                return False
            self._read_available()
            if self._q_len:
                return self._take()
            if self.fd < 0:
                return False

    def write(self, cmd) -> None:
        """One COMMAND frame, never blocking. Real-time side."""
        if self.fd < 0:
            return
        frame = self._enc.encode(cmd.seq, cmd.pulse_mr, cmd.pulse_tr, cmd.pulse_servo, cmd.armed)
        try:
            n = os.write(self.fd, frame)
        except BlockingIOError:
            self._tx_fail()
            return
        except OSError as e:
            self._lost(errno.errorcode.get(e.errno, str(e.errno)))
            return
        if n == len(frame):
            self._tx_ok(time.perf_counter_ns())
        else:
            self._tx_fail()   # a cut frame: the MCU's decoder refuses it

    def health(self) -> dict:
        h = super().health()
        h.update({"device": self.path, "baud": self.baud, "low_latency": self.low_latency,
                  "rx_bytes": self.rx_bytes, "decoder": self.dec.counters(),
                  "disconnects": self.disconnects, "reconnects": self.reconnects})
        return h
